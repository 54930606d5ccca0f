"""`cg-planner run` and `cg-planner status`: the daemon wired to real adapters.

This is the edge of the planner: it may import ``flight`` (pymavlink) and ``planner.peers``
(zenoh); :mod:`planner.daemon` sees them only through :mod:`planner.ports`.

::

    cg-planner run --id 2 --swarm alpha [--config swarm.toml] [--mavlink CONN] [--zenoh FILE]
    cg-planner status --swarm alpha [--once] [--json] [--zenoh FILE]
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from flight import protocol
from flight.cli import positive_float
from flight.link import (LOCKSTEP_MARKER_NAME, CommandError, FlightError, LinkConfig,
                         ReceiveMonitor, SetpointStreamer, StreamerConfig, TickedCommand,
                         TickedOffboardEngagement, VehicleLink)
from flight.protocol import mavlink2
from planner.config import SwarmConfig, load_swarm_config
from planner.daemon import Daemon
from planner.fault_injection import (FaultySolverWorker, SolverFaultSpec, ZenohFaultSpec,
                                     daemon_fault_spec, parse_daemon_fault, with_counters)
from planner.peers import Kind, PeerBus, zenoh_config
from planner.peers.faulty import FaultyPeerBus, ReceiveDropFilter
from planner.peers.wire import Health
from planner.ports import LockstepClock, VehicleTelemetry, WallClock

__all__ = ["FlightLinkAdapter", "register", "cmd_run", "cmd_status", "status_table"]

log = logging.getLogger(__name__)


class FlightLinkAdapter:
    """:class:`planner.ports.VehicleLinkPort` over ``flight.link`` (VehicleLink + streamer).

    ``lockstep``: the streamer must be tick-driven; every MAVLink message the daemon sends
    goes out inside a tick (setpoints: :meth:`tick_done` pumps the stream; the telemetry
    requests and the engagement are :class:`flight.link.TickedCommand` sequences), and
    :meth:`sync` waits until every packet the vehicle sent has been handled.
    """

    #: lockstep: wall time :meth:`sync` waits for the receive thread
    SYNC_TIMEOUT_S = 5.0

    def __init__(self, link: VehicleLink, streamer: SetpointStreamer, lockstep: bool = False,
                 monitor: ReceiveMonitor | None = None) -> None:
        self.link = link
        self.streamer = streamer
        self.lockstep = bool(lockstep)
        if self.lockstep and not streamer.config.tick_driven:
            raise ValueError("lockstep needs a tick-driven setpoint streamer")
        self._requested = False
        self._requests: list[TickedCommand] = []
        self._engagement: TickedOffboardEngagement | None = None
        self._rx = monitor   # lockstep: created before the link connected
        self.sync_timeouts = 0
        self._last_tick_s: float | None = None

    def counters(self) -> dict[str, int]:
        """The MAVLink receive path's counters (flight.link.VehicleLink.counters), and the
        velocity setpoints the stream handed to the socket (``mavlink.setpoints_sent``)."""
        return {**self.link.counters(), "mavlink.setpoints_sent": self.streamer.sent_count}

    def telemetry(self) -> VehicleTelemetry:
        snap = self.link.telemetry()
        if snap.link_alive and not self._requested:
            self._requested = True
            if self.lockstep:
                self._requests = [
                    TickedCommand(self.link, protocol.MAV_CMD_SET_MESSAGE_INTERVAL,
                                  (float(msg_id), 1e6 / rate),
                                  f"set interval of message {msg_id} to {rate:g} Hz")
                    for msg_id, rate in self.link.config.telemetry_rates_hz]
            else:
                threading.Thread(target=self._request, name="cg-telemetry-request",
                                 daemon=True).start()
        vel, yaw, pos = snap.vel_body_flu_m_s, snap.yaw_rate_flu_rad_s, snap.pos_local_ned_m
        return VehicleTelemetry(
            link_alive=snap.link_alive, vel_body_flu_m_s=vel.value,
            yaw_rate_flu_rad_s=yaw.value, velocity_age_s=max(vel.age_s, yaw.age_s),
            armed=snap.armed.value, mode=snap.mode.value, stream=self.streamer.status.value,
            alt_above_home_m=None if pos.value is None else -pos.value[2],
            altitude_age_s=pos.age_s)

    def _request(self) -> None:
        try:
            self.link.request_telemetry()
        except (FlightError, ValueError) as exc:
            log.warning("telemetry request: %s", exc)

    def start_stream(self) -> None:
        self.streamer.start()

    def stop_stream(self) -> None:
        self.streamer.stop()

    def update_setpoint(self, vel_body_flu_m_s, yaw_rate_flu_rad_s: float, stamp_s: float) -> None:
        self.streamer.update(vel_body_flu_m_s, yaw_rate_flu_rad_s, stamp_s)

    def engage(self) -> None:
        self.link.engage_offboard(self.streamer)

    # -- lockstep
    def engage_poll(self) -> bool:
        """One tick of the engagement; True once in OFFBOARD and armed.  A failure raises
        (the next call starts over)."""
        if self._engagement is None:
            self._engagement = TickedOffboardEngagement(self.link, self.streamer)
        try:
            done = self._engagement.poll()
        except Exception:
            self._engagement = None
            raise
        if done is None:
            return False
        self._engagement = None
        return True

    def sync(self, step: int) -> None:
        """Wait until the receive thread has handled every packet the simulator sent before
        clock step ``step`` (its lockstep marker says how many; flight.link.ReceiveMonitor)."""
        if self._rx is not None and not self._rx.synced(step, self.SYNC_TIMEOUT_S):
            self.sync_timeouts += 1
            log.warning("lockstep step %d: MAVLink packets of the step not all handled after "
                        "%.1f s (marker %s, %d received)", step, self.SYNC_TIMEOUT_S,
                        self._rx.marker, self._rx.received)

    def tick_done(self, step: int | None = None, final: bool = False) -> None:
        """End of a tick: advance the telemetry requests, send the setpoint due (``final``:
        the last one, now), then the lockstep marker of ``step`` (the simulator waits for it
        and for every datagram before it)."""
        if self._requests and not final:
            try:
                if self._requests[0].poll() is not None:
                    self._requests.pop(0)
            except CommandError as exc:
                log.warning("%s", exc)
                self._requests.pop(0)
        now = self.link.clock()
        if final or (step is not None and self._last_tick_s is not None
                     and now <= self._last_tick_s):
            # the last one, now; or a tick at which the clock did not advance (a backward
            # jump held it): one setpoint per tick still goes out, else the autopilot would
            # fly the previous one until its offboard-loss failsafe
            self.streamer._last_pump_s = None
        if step is not None:
            self._last_tick_s = now
        self.streamer.pump()
        if step is not None and not final:
            link = self.link
            link.send_message(mavlink2.MAVLink_named_value_int_message(
                link.stats().packets_sent & 0xFFFFFFFF, LOCKSTEP_MARKER_NAME, int(step)))


def _zenoh(args) -> object:
    return zenoh_config(config_file=args.zenoh, listen=args.listen or None,
                        connect=args.connect or None)


def cmd_run(args) -> int:
    cfg = load_swarm_config(args.config) if args.config else SwarmConfig()
    vid = args.id
    if vid not in cfg.swarm.vehicle_ids:
        raise ValueError(f"--id {vid} is not in swarm.vehicle_ids {list(cfg.swarm.vehicle_ids)}")
    cfg.initial_estimate(vid)   # a follower without x0: a clear error before any I/O
    conn = args.mavlink or cfg.vehicle(vid).mavlink
    link_cfg = (LinkConfig(connection=conn, target_system=args.sysid or vid) if conn
                else LinkConfig.px4_sitl(vid - 1, target_system=args.sysid or vid))
    zcfg = _zenoh(args)
    bus = PeerBus(args.swarm, vid, leader_id=cfg.swarm.leader_id)
    rx_faults = [f for f in args.test_fault or ()
                 if isinstance(f, ZenohFaultSpec) and f.receive_side]
    if rx_faults:      # test only: what this daemon receives from chosen senders is lost
        ReceiveDropFilter(rx_faults, vid, bus.keys, bus.inbox.count, bus.limits).install(bus)
    stop = threading.Event()

    def on_signal(signum, _frame):
        log.info("signal %d: shutting down", signum)
        stop.set()
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    bus.open(zcfg)
    try:
        lockstep = args.clock == "sim"
        clock = LockstepClock(bus) if lockstep else WallClock()
        link = VehicleLink(link_cfg, clock=clock.now_s)
        monitor = ReceiveMonitor(link) if lockstep else None
        try:
            link.connect()
        except (FlightError, OSError) as exc:
            print(f"cg-planner: error: vehicle link {link_cfg.connection}: {exc}", file=sys.stderr)
            return 1
        try:
            streamer = SetpointStreamer(link, StreamerConfig(rate_hz=cfg.daemon.setpoint_rate_hz,
                                                             tick_driven=lockstep))
            adapter = FlightLinkAdapter(link, streamer, lockstep=lockstep, monitor=monitor)
            faults = list(args.test_fault or ())
            zenoh_faults = [f for f in faults
                            if isinstance(f, ZenohFaultSpec) and not f.receive_side]
            solver_faults = [f for f in faults if isinstance(f, SolverFaultSpec)]
            daemon_bus = FaultyPeerBus(bus, zenoh_faults, clock, vid) if zenoh_faults else bus
            daemon = Daemon(vid, cfg, link=adapter,
                            bus=daemon_bus, ranges=bus, clock=clock, lockstep=lockstep)
            if solver_faults:      # test only: the worker is replaced before it starts
                daemon.worker = FaultySolverWorker(daemon.planner, clock, solver_faults)
                with_counters(daemon, daemon.worker.counters)
            if faults:
                log.warning("test faults injected: %s", ", ".join(map(daemon_fault_spec, faults)))
            log.info("daemon %d of swarm %s: mavlink %s", vid, args.swarm, link_cfg.connection)
            cpu0 = time.process_time()
            wall0 = time.monotonic()
            daemon.run(stop)
            if args.stats_out:
                _write_stats(Path(args.stats_out), daemon, time.process_time() - cpu0,
                             time.monotonic() - wall0)
        except FlightError as exc:
            print(f"cg-planner: error: {exc}", file=sys.stderr)
            return 1
        finally:
            link.close()
    finally:
        bus.close()   # withdraws the liveliness token
    return 0


def _write_stats(path: Path, daemon: Daemon, cpu_s: float, wall_s: float) -> None:
    data = {"vehicle_id": daemon.vehicle_id, "cpu_s": cpu_s, "wall_s": wall_s,
            "counters": daemon.counters(),
            "plan_publications": daemon.plan_publications, "plan_uses": daemon.plan_uses,
            "x_hat": daemon.snapshot().x_hat.tolist(), "P": daemon.snapshot().P.tolist()}
    path.write_text(json.dumps(data))


# ----------------------------------------------------------------------------- status
def _health_words(h: int) -> str:
    missing = [f.name.lower() for f in Health if f and f is not Health.NONE and not h & f]
    return "ok" if not missing else "no " + ",".join(missing)


def status_rows(bus: PeerBus, arrivals: dict, window_s: float) -> list[dict]:
    statuses, states = bus.latest_statuses(), bus.latest_states()
    alive = bus.alive()
    rows = []
    for vid in sorted(set(statuses) | set(states) | set(alive)):
        st, es = statuses.get(vid), states.get(vid)
        rates = {k.value: round(arrivals.get((k, vid), 0) / window_s, 2)
                 for k in (Kind.STATE, Kind.PLAN, Kind.STATUS)}
        rejected = 0 if st is None else sum(v for k, v in st.counters.items() if ".rejected." in k)
        rows.append({
            "vehicle_id": vid, "alive": vid in alive,
            "mode": None if st is None else st.mode.value,
            "health": None if st is None else _health_words(int(st.health)),
            "trace_P": None if es is None else float(np.trace(es.P)),
            "neighbours": [] if st is None else list(st.neighbour_ids),
            "last_solve_s": None if st is None else st.last_solve_duration_s,
            "rates_hz": rates, "rejected": rejected,
            "counters": {} if st is None else dict(st.counters),
        })
    return rows


def status_table(rows: list[dict]) -> str:
    head = f"{'id':>3} {'alive':5} {'mode':9} {'trace(P)':>9} {'solve s':>7} {'state/s':>7} " \
           f"{'plan/s':>6} {'rej':>5}  neighbours  health"
    lines = [head]
    for r in rows:
        tp = "-" if r["trace_P"] is None else f"{r['trace_P']:.4f}"
        sv = "-" if r["last_solve_s"] is None else f"{r['last_solve_s']:.3f}"
        lines.append(f"{r['vehicle_id']:>3} {str(r['alive']).lower():5} {r['mode'] or '-':9} "
                     f"{tp:>9} {sv:>7} {r['rates_hz']['state']:>7} {r['rates_hz']['plan']:>6} "
                     f"{r['rejected']:>5}  {','.join(map(str, r['neighbours'])) or '-':10}  "
                     f"{r['health'] or '-'}")
    return "\n".join(lines)


def cmd_status(args) -> int:
    bus = PeerBus(args.swarm, None)
    arrivals: dict = {}
    lock = threading.Lock()

    def on_msg(msg):
        with lock:
            key = (msg.kind, msg.vehicle_id)
            arrivals[key] = arrivals.get(key, 0) + 1
    bus.on_message(on_msg, kinds=[Kind.STATE, Kind.PLAN, Kind.STATUS])
    bus.open(_zenoh(args))
    try:
        while True:
            with lock:
                arrivals.clear()
            t0 = time.monotonic()
            time.sleep(args.interval)
            with lock:
                rows = status_rows(bus, dict(arrivals), time.monotonic() - t0)
            if args.json:
                print(json.dumps({"swarm": args.swarm, "vehicles": rows}), flush=True)
            else:
                print(f"swarm {args.swarm} at {time.strftime('%H:%M:%S')}\n{status_table(rows)}\n",
                      flush=True)
            if args.once:
                return 0
    except KeyboardInterrupt:
        return 0
    finally:
        bus.close()


def _add_zenoh(p) -> None:
    p.add_argument("--zenoh", metavar="CONFIG", help="Zenoh JSON5 config file (routers, TLS, "
                   "auth, access control); default: peer on loopback, no multicast")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh listen endpoint")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="Zenoh connect endpoint")


def register(subparsers) -> None:
    p = subparsers.add_parser("run", help="run one vehicle's planner daemon")
    p.add_argument("--id", type=int, required=True, help="vehicle id (1 = leader by default)")
    p.add_argument("--swarm", required=True, help="swarm name (Zenoh key prefix cg/<swarm>)")
    p.add_argument("--config", help="swarm TOML config (default: built-in paper values)")
    p.add_argument("--mavlink", metavar="CONN", help="MAVLink connection (default: the config's "
                   "vehicles.<id>.mavlink, else PX4 SITL udpin:127.0.0.1:14540+id-1)")
    p.add_argument("--sysid", type=int, help="vehicle MAVLink system id (default: --id)")
    p.add_argument("--clock", choices=("wall", "sim"), default="wall",
                   help="wall: time.time(); sim: lockstep with cg/<swarm>/clock: one tick per "
                        "step, acknowledged on cg/<swarm>/tick/<id>, solves and setpoints on "
                        "simulation time")
    p.add_argument("--stats-out", help="write counters, plan publication/use times and CPU "
                   "time as JSON at exit (benchmarks)")
    p.add_argument("--log-level", default="INFO")
    p.add_argument("--test-fault", type=_test_fault_arg, action="append", default=[],
                   metavar="SPEC",
                   help="TEST ONLY (cg-sim run --fault): misbehave on purpose; repeatable: "
                        "zenoh-drop:share=P,keys=plan|state|twist|status[,from=I|J][,at=T,"
                        "for=D,seed=S] (from=: what this daemon receives from I, J) | "
                        "zenoh-delay:delay=S[,share=P],keys=K[,...] | zenoh-reorder:share=P,"
                        "keys=K[,...] | solver-slow:delay=S[,at=T,for=D] | "
                        "solver-fail[:at=T,for=D] (planner.fault_injection)")
    _add_zenoh(p)
    p.set_defaults(func=_with_logging(cmd_run))
    s = subparsers.add_parser("status", help="live table of a swarm's vehicles")
    s.add_argument("--swarm", required=True)
    s.add_argument("--once", action="store_true", help="one snapshot, then exit")
    s.add_argument("--json", action="store_true", help="JSON lines instead of a table")
    s.add_argument("--interval", type=positive_float, default=2.0, help="refresh period, s")
    s.add_argument("--log-level", default="WARNING")
    _add_zenoh(s)
    s.set_defaults(func=_with_logging(cmd_status))


def _test_fault_arg(text: str):
    try:
        return parse_daemon_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _with_logging(fn):
    def wrapped(args):
        logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        return fn(args)
    return wrapped
