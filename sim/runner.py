"""`cg-sim run`: a SITL run of the whole swarm, recorded.

One process (this one) owns the MuJoCo world, the PX4-like autopilots, the ranging radio
and the simulation clock; every vehicle's planner daemon is a separate ``cg-planner run``
process talking MAVLink over UDP loopback and Zenoh over TCP loopback, exactly as on
hardware.  ``docs/sitl.md`` has the picture; the phases:

1. world + fleet start; one MAVLink tap per vehicle (a two-client UDP router that records
   both directions into ``vehicle<id>.tlog``); the daemons are spawned (their start-up
   overlaps the take-off);
2. take-off: the runner, as a ground station (system id 255) through the tap, arms every
   vehicle and sends NAV_TAKEOFF; the daemons' side of the taps is closed meanwhile;
3. hand-over: once every vehicle hovers and every daemon is alive on Zenoh, the taps open
   to the daemons, the clock and the radio start (daemon time 0 = hand-over); each daemon
   engages (stream, OFFBOARD, arm) and flies its plans for ``duration_s``;
4. the daemons are stopped (SIGINT: zero velocity, stream stopped), the ground station
   lands every vehicle and waits for the auto-disarm;
5. metrics (the experiment's table), plots, JSON.

Lockstep (default): daemons run ``--clock sim``; the simulator publishes clock step k,
waits until every daemon has acknowledged it (:class:`sim.clock.TickBarrier`), then steps
the physics to k + 1; the daemons' solvers, setpoint streams and OFFBOARD engagement run
on simulation time, so a seeded run is reproducible (``docs/sitl.md``).
Real time (``--realtime``): daemons on wall clocks, the simulation paced to the wall clock.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from flight import frames
from flight.cli import int_at_least, positive_float
from flight import protocol
from flight.link import (LOCKSTEP_MARKER_COMPONENT_ID, LOCKSTEP_MARKER_SYSTEM_ID, FlightError,
                         LinkConfig, ReceiveMonitor, TickedCommand, VehicleLink, lockstep_marker,
                         parse_lockstep_marker)
from flight.protocol import mavlink2
from flight.tlog import TlogWriter
from planner.daemon import LOCKSTEP_NAMED_LOST_S
from planner.model import leader_frame_state, rigidity_eigenvalue, rot_z, wrap_angle
from planner.peers import (SIMULATOR_QOS, Kind, PeerBus, Plan, State, Status, TickAck,
                           zenoh_config)
from sim.autopilot import AutopilotConfig, FlightMode, LandedState
from sim.clock import ClockPublisher, Pacer, TickBarrier
from sim.experiment import P0_DIAG, initial_configurations, markdown_table, summarize
from sim.faults import (DAEMON_SIDE, ClockJumpFault, FreezeFault, KillFault, MavlinkLossFault,
                        RangeDropoutFault, RangeOutlierFault, RestartFault, check_faults,
                        daemon_spec, fault_arg, fault_spec)
from sim.radio import RadioDriver
from sim.radio_model import RadioConfig, RangingRadioModel
from sim.vehicles import FleetConfig, SitlFleet
from sim.world import BoxObstacle, ground_poses

__all__ = ["RunConfig", "RunError", "RunResult", "SitlRun", "run", "register"]

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
_GCS_SYSTEM_ID = 255
_GCS_COMPONENT_ID = 190          # MAV_COMP_ID_MISSIONPLANNER


#: IPOPT wall-time caps of the daemons (RunConfig.max_solve_s = None).  Real time: a solve
#: must fit T_r.  Lockstep: a safety net only; IPOPT's iteration limit ends a solve first
#: (a solve stopped by the wall clock would make the run depend on the machine's load).
REALTIME_MAX_SOLVE_S = 2.0
LOCKSTEP_MAX_SOLVE_S = 30.0


class RunError(RuntimeError):
    """A run could not complete (a daemon died, a vehicle would not take off, ...)."""


@dataclass(frozen=True)
class RunConfig:
    """One SITL run.  Defaults: the paper's 3-robot scenario (configuration 0 of the
    experiment), 15 s, SAME, the paper's idealised radio."""

    n_robots: int = 3
    duration_s: float = 15.0
    metric: str = "same"
    seed: int = 0
    realtime: bool = False
    out_dir: str = "out/sitl"
    configuration: int = 0           # initial configuration of sim.experiment
    takeoff_alt_m: float = 5.0       # hover height before the hand-over (plans command up to
                                     # 0.8 m/s down; the daemon's altitude floor, 0.5 m above
                                     # home by default, stops a descent: planner.safety)
    speed: float | None = None       # lockstep: at most this x real time (None: as fast as
                                     # the daemons acknowledge their ticks)
    clock_period_s: float = 0.05     # = the daemons' EKF period Ts
    stall_timeout_s: float = 60.0    # lockstep: a daemon that has not acknowledged a tick
    # after this long (wall) is an error (a tick holds one solve, <= max_solve_s, and an EKF
    # batch re-solve, which has taken > 10 s on a loaded machine)
    startup_timeout_s: float = 120.0  # wall time for every daemon to appear on Zenoh
    radio: RadioConfig = field(default_factory=RadioConfig)
    replan_period_s: float = 1.0
    max_solve_s: float | None = None  # IPOPT wall cap; None: 2 s in real time (the paper-rate
                                     # 0.5 s times out on a loaded 2-core machine with 3
                                     # daemons and the simulator), LOCKSTEP_MAX_SOLVE_S in
                                     # lockstep (a capped solve depends on the load)
    solve_deadline_s: float = 3.0    # a result later than this is late (real time; in
                                     # lockstep a solve takes no simulation time)
    plan_max_age_s: float = 5.0
    daemon_log_level: str = "WARNING"
    swarm: str | None = None         # default: sitl<pid>
    obstacles: tuple[BoxObstacle, ...] = ()   # static boxes (ranges through them are NLOS)
    faults: tuple = ()               # sim.faults dataclasses (cg-sim run --fault), mission time
    horizon_mode: str = "fixed_tf"   # the paper's tf = duration_s; "receding": a horizon of
    receding_horizon_s: float = 15.0  # this length replanned to the end (cg-sim soak)

    @property
    def solve_cap_s(self) -> float:
        """The daemons' IPOPT wall-time cap (``planner.max_solve_s``)."""
        if self.max_solve_s is not None:
            return float(self.max_solve_s)
        return REALTIME_MAX_SOLVE_S if self.realtime else LOCKSTEP_MAX_SOLVE_S

    def __post_init__(self) -> None:
        if not isinstance(self.n_robots, int) or not 2 <= self.n_robots <= 8:
            raise ValueError(f"robots: need an integer in [2, 8], got {self.n_robots!r}")
        if not (math.isfinite(self.duration_s) and 1.0 <= self.duration_s <= 600.0):
            raise ValueError(f"duration: need 1 to 600 s, got {self.duration_s!r}")
        if self.metric not in ("same", "trace"):
            raise ValueError(f"metric: the daemon plans with same or trace, got {self.metric!r}")
        if self.horizon_mode not in ("fixed_tf", "receding"):
            raise ValueError(f"horizon_mode: fixed_tf or receding, got {self.horizon_mode!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: need a non-negative integer, got {self.seed!r}")
        if not 0 <= self.configuration < 4:
            raise ValueError(f"configuration: need 0..3, got {self.configuration!r}")
        for name in ("takeoff_alt_m", "speed", "clock_period_s", "stall_timeout_s",
                     "startup_timeout_s", "replan_period_s", "max_solve_s", "solve_deadline_s",
                     "plan_max_age_s"):
            v = getattr(self, name)
            if v is None and name in ("speed", "max_solve_s"):
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: need a positive number, got {v!r}")
        if self.takeoff_alt_m < 1.5:
            raise ValueError("takeoff_alt_m: at least 1.5 m")
        if self.stall_timeout_s <= LOCKSTEP_NAMED_LOST_S:
            # a daemon frozen right after its TickAck leaves its neighbours waiting that long
            # for the Plan the ack names (the ack, at a higher priority, can overtake it):
            # a shorter stall timeout names them as stalled too
            raise ValueError(f"stall_timeout_s: need more than the daemons' wait for a named "
                             f"message ({LOCKSTEP_NAMED_LOST_S:.0f} s), got "
                             f"{self.stall_timeout_s!r}")
        check_faults(self.faults, self.n_robots, self.duration_s, self.realtime)


@dataclass(frozen=True)
class RunResult:
    """What a run measured (times in simulation seconds from the hand-over)."""

    record: dict                      # the experiment's record keys + run figures
    summary: dict
    table: str
    files: tuple[str, ...]
    initial_rmse: float
    final_rmse: float
    wall_s: float
    sim_s: float


# ------------------------------------------------------------------------------ taps
class MavlinkTap:
    """A UDP router between one autopilot and two clients (ground station, daemon).

    The autopilot sees one partner (``ap_sock``); each client sends to its own port of the
    tap, and gets every autopilot packet while it is enabled.  Every packet crossing is
    written to the .tlog (time stamps: ``epoch0 + sim time``); the daemon's velocity
    setpoints are decoded on the way (``setpoints``: sim time, vx, vy, vz FLU, yaw rate, of
    every one forwarded to the autopilot during the run; ``setpoints_at_stop``: those the
    daemon sent at its shutdown, forwarded once it exited), and what became of each is counted
    (``setpoint_counts``: read from the daemon, forwarded, dropped while the daemon's side
    was closed, dropped by a ``mavlink-loss`` fault, failed to send).
    Polled by the simulation loop, so forwarding happens in simulation order.

    Every hop is counted, so that a poll can wait for what was sent and has not arrived
    yet (under load the kernel delivers loopback datagrams late): ``n_from`` datagrams read
    from each client socket, ``n_to_ap`` sent to the autopilot, ``n_from_ap`` read from it,
    ``n_to_port`` sent to each client port.  The daemon's lockstep markers
    (:func:`flight.link.lockstep_marker`) are read here and not forwarded;
    :meth:`mark` sends the tap's own to the daemon.
    """

    CLIENTS = ("gcs", "daemon")
    #: wall time a poll waits for datagrams known to be on their way
    WAIT_S = 5.0

    def __init__(self, vehicle_id: int, ap_address: tuple[str, int], ap_sock: socket.socket,
                 tlog_path: Path, epoch0: float) -> None:
        self.vehicle_id = vehicle_id
        self.ap_address = ap_address
        self.ap_sock = ap_sock
        self.socks: dict[str, socket.socket] = {}
        self.peer: dict[str, tuple[str, int] | None] = {c: None for c in self.CLIENTS}
        self.enabled = {"gcs": True, "daemon": False}
        for c in self.CLIENTS:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            self.socks[c] = s
        self.tlog = TlogWriter(tlog_path).open()
        self.epoch0 = epoch0
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._marker_mav = mavlink2.MAVLink(None, srcSystem=LOCKSTEP_MARKER_SYSTEM_ID,
                                            srcComponent=LOCKSTEP_MARKER_COMPONENT_ID)
        self.setpoints: list[tuple[float, float, float, float, float]] = []
        self.setpoints_at_stop: list[tuple[float, float, float, float, float]] = []
        self.daemon_stopped = False      # set once its daemon exited (setpoints_at_stop)
        self.setpoint_counts = {"read": 0, "forwarded": 0, "dropped_closed": 0,
                                "dropped_link_lost": 0, "send_failed": 0,
                                "undecodable_datagrams": 0}
        self.packets = {"to_vehicle": 0, "from_vehicle": 0, "dropped": 0}
        self.n_from = {c: 0 for c in self.CLIENTS}
        self.n_to_ap = 0
        self.n_from_ap = 0
        self.n_to_port: dict[int, int] = {}
        self.daemon_marker: tuple[int, int] | None = None
        self.late_waits = 0
        # fault injection (mavlink-loss): while set, no packet crosses between the autopilot
        # and the daemon, either way (the lockstep markers still do: they are the
        # simulation's bookkeeping, not the vehicle's traffic); counted
        self.link_lost = False
        # a daemon the fault plan froze or killed: no autopilot packet goes to it (the
        # markers still do, with unchanged counts).  A stopped process reads nothing; the
        # kernel would buffer ~200 datagrams and drop the rest, which the lockstep
        # accounting (markers count what was sent) cannot tell from late ones: the daemon
        # waited 5 s per step after SIGCONT before this.  Without the markers it waited for
        # the first one after the thaw, by when its neighbours' acknowledgements it needed
        # for its first (old) step had been pruned: a 30 s stall
        self.held = False
        self.fault_dropped = {"from_daemon": 0, "to_daemon": 0, "held_to_daemon": 0}

    def port(self, client: str) -> int:
        return self.socks[client].getsockname()[1]

    def _read_clients(self, sim_time_s: float) -> None:
        stamp = self.epoch0 + sim_time_s
        for c, s in self.socks.items():
            while True:
                try:
                    data, addr = s.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    break
                self.n_from[c] += 1
                # the client's address is learnt even while closed, so that the autopilot's
                # packets reach it from the first step after opening (not from its next
                # heartbeat, a wall-time event: a lockstep run would depend on it)
                self.peer[c] = addr
                sps = []
                if c == "daemon":
                    mark = parse_lockstep_marker(data)
                    if mark is not None:
                        if self.daemon_marker is None or mark[0] > self.daemon_marker[0]:
                            self.daemon_marker = mark
                        continue
                    sps = self._setpoints_in(data, sim_time_s)
                    self.setpoint_counts["read"] += len(sps)
                if not self.enabled[c]:
                    self.packets["dropped"] += 1
                    self.setpoint_counts["dropped_closed"] += len(sps)
                    continue
                if c == "daemon" and self.link_lost:
                    self.fault_dropped["from_daemon"] += 1
                    self.setpoint_counts["dropped_link_lost"] += len(sps)
                    continue
                try:
                    self.ap_sock.sendto(data, self.ap_address)
                except OSError:
                    self.setpoint_counts["send_failed"] += len(sps)
                    continue
                self.n_to_ap += 1
                self.packets["to_vehicle"] += 1
                self.tlog.write(data, stamp)
                (self.setpoints_at_stop if self.daemon_stopped else self.setpoints).extend(sps)
                self.setpoint_counts["forwarded"] += len(sps)

    def _wait(self, socks, done) -> bool:
        """Wait (select) until ``done()``; False after WAIT_S (counted in late_waits)."""
        deadline = time.monotonic() + self.WAIT_S
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                self.late_waits += 1
                log.warning("vehicle %d tap: datagrams announced but not arrived after %.0f s",
                            self.vehicle_id, self.WAIT_S)
                return False
            select.select(socks, [], [], min(left, 0.01))
        return True

    def poll(self, sim_time_s: float, ap_sent: int | None = None,
             gcs_sent: int | None = None) -> None:
        """Forward what the clients sent (with ``gcs_sent``: after the ground station's
        datagrams up to that count have arrived), then what the autopilot sent (with
        ``ap_sent``: all of its datagrams up to that count)."""
        self._read_clients(sim_time_s)
        if gcs_sent is not None and self.n_from["gcs"] < gcs_sent:
            def gcs_in():
                self._read_clients(sim_time_s)
                return self.n_from["gcs"] >= gcs_sent
            self._wait([self.socks["gcs"]], gcs_in)
        stamp = self.epoch0 + sim_time_s
        while True:
            try:
                data, _ = self.ap_sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError, OSError):
                if ap_sent is not None and self.n_from_ap < ap_sent and \
                        self._wait([self.ap_sock], lambda: self._readable(self.ap_sock)):
                    continue
                break
            self.n_from_ap += 1
            self.packets["from_vehicle"] += 1
            self.tlog.write(data, stamp)
            for c, s in self.socks.items():
                addr = self.peer[c]
                if c == "daemon" and self.enabled[c] and (self.link_lost or self.held):
                    self.fault_dropped["held_to_daemon" if self.held else "to_daemon"] += 1
                    continue
                if self.enabled[c] and addr is not None:
                    try:
                        s.sendto(data, addr)
                    except OSError:
                        continue
                    self.n_to_port[addr[1]] = self.n_to_port.get(addr[1], 0) + 1

    @staticmethod
    def _readable(sock) -> bool:
        return bool(select.select([sock], [], [], 0)[0])

    def sent_to_port(self, port: int) -> int:
        """Datagrams forwarded to a client bound to ``port``."""
        return self.n_to_port.get(port, 0)

    def mark(self, step: int) -> None:
        """Lockstep: tell the daemon that everything of the steps before ``step`` has been
        sent to it (a marker carrying the count), before the Clock of ``step`` goes out."""
        addr = self.peer["daemon"]
        if not self.enabled["daemon"] or addr is None:
            return
        try:
            self.socks["daemon"].sendto(
                lockstep_marker(self._marker_mav, step, self.sent_to_port(addr[1])), addr)
        except OSError:
            pass

    def wait_daemon(self, step: int, sim_time_s: float) -> bool:
        """Lockstep, after the daemon acknowledged ``step``: read (and forward) everything
        its tick sent, i.e. up to its marker of ``step`` (False if it does not come)."""
        def done():
            self._read_clients(sim_time_s)
            m = self.daemon_marker
            return m is not None and m[0] >= step and self.n_from["daemon"] >= m[1] + 1
        return self._wait([self.socks["daemon"]], done)

    def _setpoints_in(self, data: bytes, t: float) -> list[tuple]:
        """The body-frame velocity setpoints in one datagram of the daemon's, as recorded
        (t, vx, vy, vz FLU, yaw rate FLU)."""
        try:
            msgs = self._parser.parse_buffer(data) or []
        except Exception:   # noqa: BLE001 - recording must never break forwarding
            self.setpoint_counts["undecodable_datagrams"] += 1
            return []
        out = []
        for m in msgs:
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.coordinate_frame == 8:
                v = frames.frd_to_flu([m.vx, m.vy, m.vz])
                w = float(frames.yaw_rate_frd_to_flu(m.yaw_rate))
                out.append((t, float(v[0]), float(v[1]), float(v[2]), w))
        return out

    def close(self) -> None:
        for s in self.socks.values():
            s.close()
        self.ap_sock.close()
        self.tlog.close()


def _consecutive_udp_sockets(n: int) -> tuple[int, list[socket.socket]]:
    """Bind n UDP sockets on consecutive loopback ports (the autopilots send to base + k)."""
    rng = np.random.default_rng()
    for _ in range(200):
        base = int(rng.integers(30000, 60000 - n))
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
                s.setblocking(False)
            return base, socks
        except OSError:
            for s in socks:
                s.close()
    raise RunError("could not find free consecutive UDP ports for the MAVLink taps")


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------ daemons
@dataclass
class DaemonProcess:
    vehicle_id: int
    proc: subprocess.Popen
    log_path: Path
    stats_path: Path

    def tail(self, n: int = 12) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return "(no log)"
        return "\n".join("    " + line for line in lines[-n:]) or "    (empty log)"


def _swarm_toml(cfg: RunConfig, x0: dict[int, np.ndarray]) -> str:
    ids = list(range(1, cfg.n_robots + 1))
    fixed = cfg.horizon_mode == "fixed_tf"
    lines = ["# written by cg-sim run", "[swarm]", f"vehicle_ids = {ids}", "leader_id = 1", "",
             "[estimation]", f"ts_s = {cfg.clock_period_s}",
             f"range_var_m2 = {cfg.radio.noise_variance_m2}", "",
             "[planner]", f'objective = "{cfg.metric}"', f'horizon_mode = "{cfg.horizon_mode}"',
             f"horizon_s = {cfg.duration_s if fixed else cfg.receding_horizon_s}",
             f"replan_period_s = {cfg.replan_period_s}",
             f"max_solve_s = {cfg.solve_cap_s}", f"solve_deadline_s = {cfg.solve_deadline_s}",
             f"d_up_m = {cfg.radio.max_range_m}" if cfg.radio.max_range_m > 5.0 else "",
             f"seed = {cfg.seed}", "",
             "[safety]", "auto_engage = true", f"plan_max_age_s = {cfg.plan_max_age_s}", ""]
    for vid, x in x0.items():
        lines += [f"[vehicles.{vid}]", f"x0 = [{', '.join(f'{v:.6f}' for v in x)}]", ""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ the run
class SitlRun:
    """One run (see the module docstring).  ``run()`` returns a :class:`RunResult`;
    everything it started is stopped on return, on an exception and on Ctrl-C."""

    def __init__(self, config: RunConfig, progress=None) -> None:
        self.cfg = config
        self.progress = progress
        self.ids = tuple(range(1, config.n_robots + 1))
        self.swarm = config.swarm or f"sitl{os.getpid()}"
        self.out = Path(config.out_dir)
        self.fleet: SitlFleet | None = None
        self.taps: list[MavlinkTap] = []
        self.daemons: list[DaemonProcess] = []
        self.bus: PeerBus | None = None
        self.gcs: list[VehicleLink] = []
        self._lock = threading.Lock()
        self.states: list[tuple[float, int, float, np.ndarray, np.ndarray]] = []
        self.plans: list[dict] = []
        self.statuses: dict[int, Status] = {}
        self.solve_times: list[float] = []
        self.truth_t: list[float] = []
        self.truth_q: list[np.ndarray] = []
        self.offset_s = 0.0                   # daemon time = sim time + offset
        self.t_handover: float | None = None
        self.phase = "start"
        self._gcs_monitors: list[tuple[ReceiveMonitor, int, int]] = []   # (monitor, tap, port)
        self._gcs_links: dict[int, list[VehicleLink]] = {}   # every ground-station link per tap
        self._last_progress = 0.0
        self._daemons_stopped = False
        # fault injection: the plan's events as they happened, which daemons the plan
        # killed / froze, and what each vehicle did (mission time, s)
        self.fault_events: list[dict] = []
        self.killed: set[int] = set()
        self.frozen: set[int] = set()
        self._daemon_cmds: dict[int, tuple[list, dict]] = {}   # restart: how each was started
        self.restarting: dict[int, int] = {}    # restarted, not yet acknowledged: spawn step
        self._fault_done: set[tuple[int, str]] = set()
        self._jump_ranges0: dict[int, int] = {}
        self.ap_modes: dict[int, list] = {v: [] for v in self.ids}
        self.daemon_status: dict[int, list] = {v: [] for v in self.ids}
        # every Status the observer accepts, one JSON line each (statuses.jsonl: written as
        # they come, not kept in memory), and how many per vehicle
        self._status_file = None
        self.status_recorded: dict[int, int] = {}
        self.vehicle_setpoints: dict[int, dict] = {}   # autopilots' counts after landing

    # -------------------------------------------------------------- messages
    def _on_message(self, msg) -> None:
        with self._lock:
            if isinstance(msg, State):
                self.states.append((msg.t_s - self.offset_s, msg.vehicle_id, msg.t_s,
                                    np.array(msg.x_hat), np.array(msg.P)))
            elif isinstance(msg, Plan):
                self.plans.append({"vehicle_id": msg.vehicle_id, "seq": msg.seq,
                                   "t_start_s": msg.t_start_s - self.offset_s,
                                   "duration_s": msg.duration_s, "degree": msg.degree,
                                   "control_points": np.asarray(msg.control_points).tolist()})
            elif isinstance(msg, Status):
                if self._status_file is not None:
                    self._status_file.write(json.dumps({
                        "vehicle_id": msg.vehicle_id, "t_s": msg.t_s, "mode": msg.mode.value,
                        "health": int(msg.health), "neighbour_ids": list(msg.neighbour_ids),
                        "last_solve_duration_s": msg.last_solve_duration_s,
                        "counters": dict(msg.counters)}) + "\n")
                    self.status_recorded[msg.vehicle_id] = \
                        self.status_recorded.get(msg.vehicle_id, 0) + 1
                if self.t_handover is not None and msg.vehicle_id in self.daemon_status:
                    log_v = self.daemon_status[msg.vehicle_id]
                    entry = [round(msg.t_s - self.offset_s - self.t_handover, 6),
                             msg.mode.value, list(msg.neighbour_ids)]
                    if not log_v or log_v[-1][1:] != entry[1:]:
                        log_v.append(entry)
                prev = self.statuses.get(msg.vehicle_id)
                if msg.last_solve_duration_s > 0 and (
                        prev is None or prev.last_solve_duration_s != msg.last_solve_duration_s):
                    self.solve_times.append(msg.last_solve_duration_s)
                self.statuses[msg.vehicle_id] = msg

    # -------------------------------------------------------------- helpers
    def _check_daemons(self) -> None:
        if self._daemons_stopped:
            return
        for d in self.daemons:
            rc = d.proc.poll()
            if rc is not None and d.vehicle_id not in self.killed:   # planned deaths only
                raise RunError(f"planner daemon {d.vehicle_id} exited with status {rc} during "
                               f"{self.phase}; last lines of {d.log_path}:\n{d.tail()}")

    def _show(self, t: float, force: bool = False) -> None:
        if self.progress is None:
            return
        now = time.monotonic()
        if not force and now - self._last_progress < 0.25:
            return
        self._last_progress = now
        self.progress(self.phase, t, self)

    def _step(self, n: int = 1) -> None:
        """``n`` physics steps; before each, the taps forward everything the clients and the
        autopilots have sent (waiting for datagrams counted as sent but not yet delivered)
        and each autopilot is told how many it must have read in its step."""
        fleet = self.fleet
        for _ in range(n):
            t = fleet.world.time_s
            for k, tap in enumerate(self.taps):
                ap = fleet.autopilots[k]
                tap.poll(t, ap_sent=ap.stats.messages_sent, gcs_sent=self._gcs_sent(k))
                ap.expect_packets = tap.n_to_ap
            fleet.step()
            if len(self.truth_t) == 0 or fleet.world.time_s >= self.truth_t[-1] + 0.01 - 1e-9:
                self.truth_t.append(fleet.world.time_s)
                self.truth_q.append(fleet.world.poses())

    def _step_until(self, cond, timeout_sim_s: float, pacer: Pacer | None, what: str,
                    script=None) -> None:
        """Step the physics 5 steps (10 ms) at a time until ``cond()``; between steps the
        ground station's ``script`` (a generator: see :meth:`_gcs_script`) takes one step
        after its links have handled every packet (so the run does not depend on thread
        timing); its errors end the run."""
        t_end = self.fleet.world.time_s + timeout_sim_s
        k = 0
        while True:
            if script is not None:
                for mon, k, port in self._gcs_monitors:
                    mon.drained(5.0, self.taps[k].sent_to_port(port))
                try:
                    next(script)
                except StopIteration:
                    script = None
                except (FlightError, ValueError) as exc:
                    raise RunError(f"{what}: {exc}") from exc
            if script is None and cond():
                return
            if self.fleet.world.time_s > t_end:
                raise RunError(f"{what}: not done after {timeout_sim_s:.0f} s of simulation")
            self._step(5)
            k += 1
            if pacer is not None:
                pacer.wait(self.fleet.world.time_s)
            if k % 20 == 0:
                self._check_daemons()
                self._show(self.fleet.world.time_s)

    def _gcs_script(self, action: str):
        """The ground station, one step per call (a generator driven by :meth:`_step_until`
        on simulation time): connect a link to every vehicle through its tap, wait for
        their heartbeats and home altitude, then arm and take off, or land, each vehicle in
        turn (:class:`flight.link.TickedCommand`: sent between physics steps, acknowledged
        on simulation time)."""
        cfg = self.cfg

        def sim_clock() -> float:
            return self.fleet.world.time_s

        links = []
        for tap in self.taps:
            link = VehicleLink(LinkConfig(
                connection=f"udpout:127.0.0.1:{tap.port('gcs')}",
                target_system=tap.vehicle_id, source_system=_GCS_SYSTEM_ID,
                source_component=_GCS_COMPONENT_ID, ack_timeout_s=2.0), clock=sim_clock)
            monitor = ReceiveMonitor(link)
            link.connect()
            links.append(link)
            self.gcs.append(link)
            k = self.taps.index(tap)
            self._gcs_links.setdefault(k, []).append(link)
            self._gcs_monitors.append((monitor, k, link.local_address[1]))
        # the taps learn the links' addresses (their first heartbeat, sent at connect) before
        # the simulation goes on: forwarding must not start at a thread-timing-dependent step
        for link, tap in zip(links, self.taps):
            self._learn_peer(tap, "gcs", link.local_address[1])
        t0 = sim_clock()
        while not all(link.vehicle is not None and link.telemetry().link_alive for link in links):
            if sim_clock() > t0 + 20.0:
                raise FlightError("no heartbeat from the vehicles within 20 s of simulation")
            yield
        t0 = sim_clock()
        while sim_clock() < t0 + 0.6:        # GLOBAL_POSITION_INT (5 Hz) -> home AMSL
            yield
        for k, link in enumerate(links):
            if action == "takeoff":
                commands = [(protocol.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0), "arm"),
                            link.takeoff_command(cfg.takeoff_alt_m + self.q0[k, 2])]
            else:
                commands = [(protocol.MAV_CMD_DO_SET_MODE,
                             protocol.mode_command_params(link.autopilot, "LAND"),
                             "set mode LAND")]
            for command, params, name in commands:
                cmd = TickedCommand(link, command, params, name)
                while cmd.poll() is None:
                    yield

    def _learn_peer(self, tap: MavlinkTap, client: str, port: int | None = None) -> None:
        """Block (wall time, no stepping) until ``tap`` has heard from its ``client`` (on
        ``port``, if given)."""
        deadline = time.monotonic() + self.cfg.startup_timeout_s
        while True:
            tap._read_clients(self.fleet.world.time_s)
            peer = tap.peer[client]
            if peer is not None and (port is None or peer[1] == port):
                return
            if time.monotonic() > deadline:
                raise RunError(f"vehicle {tap.vehicle_id}: no datagram from its {client} link "
                               f"within {self.cfg.startup_timeout_s:.0f} s")
            self._check_daemons()
            select.select([tap.socks[client]], [], [], 0.05)

    def _gcs_sent(self, k: int) -> int:
        """Datagrams the ground-station links of tap ``k`` have sent (open or closed)."""
        return sum(link.stats().packets_sent for link in self._gcs_links.get(k, ()))

    def _close_gcs(self) -> None:
        for link in self.gcs:
            try:
                link.close()
            except Exception:  # noqa: BLE001
                log.exception("closing a ground-station link")
        self.gcs = []
        self._gcs_monitors = []

    # -------------------------------------------------------------- run
    def run(self) -> RunResult:
        cfg = self.cfg
        wall0 = time.monotonic()
        self.out.mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng([cfg.seed, 8])
        q0 = initial_configurations(cfg.n_robots, cfg.configuration + 1)[cfg.configuration]
        self.q0 = q0
        x_true0 = leader_frame_state(q0)
        x0 = {vid: x_true0[vid - 2] + rng.normal(size=4) * np.sqrt(P0_DIAG) for vid in self.ids[1:]}
        self.x0 = x0
        toml = self.out / "swarm.toml"
        toml.write_text(_swarm_toml(cfg, x0))
        epoch0 = time.time()
        completed = False
        try:
            self._start(q0, epoch0, toml)
            self._takeoff()
            self._handover(epoch0)
            self._mission()
            self._stop_daemons()
            self._land()
            completed = True
        finally:
            self._shutdown()
            if not completed:
                # Ctrl-C or an error: what was recorded is kept (a long soak stopped at
                # its 56th simulated second wrote nothing to analyse)
                try:
                    self._write_recording(partial=True)
                except Exception:  # noqa: BLE001 - the run's own exception matters more
                    log.exception("writing the partial recording")
        wall = time.monotonic() - wall0
        return self._results(wall)

    def _start(self, q0, epoch0: float, toml: Path) -> None:
        cfg = self.cfg
        self.phase = "start"
        base, ap_socks = _consecutive_udp_sockets(cfg.n_robots)
        poses = ground_poses([[q[0], q[1], q[3]] for q in q0])
        fleet_cfg = FleetConfig(n_vehicles=cfg.n_robots, poses=poses, local_port_base=0,
                                remote_port_base=base, autopilot=AutopilotConfig(),
                                obstacles=tuple(cfg.obstacles))
        self.fleet = SitlFleet(fleet_cfg)
        try:
            self.fleet.start()
        finally:
            for k, s in enumerate(ap_socks):
                if self.fleet.autopilots:
                    ap_addr = ("127.0.0.1", self.fleet.local_ports[k])
                    self.taps.append(MavlinkTap(k + 1, ap_addr, s,
                                                self.out / f"vehicle{k + 1}.tlog", epoch0))
                else:
                    s.close()
        hub = f"tcp/127.0.0.1:{_free_tcp_port()}"
        self.bus = PeerBus(self.swarm, None, leader_id=1, qos=SIMULATOR_QOS,
                           kinds=[Kind.STATE, Kind.PLAN, Kind.STATUS, Kind.TWIST, Kind.TICK])
        self.barrier = TickBarrier(self.ids)
        self._status_file = open(self.out / "statuses.jsonl", "w")
        self.bus.on_message(self._on_message, kinds=[Kind.STATE, Kind.PLAN, Kind.STATUS])
        self.bus.on_message(self.barrier.on_message, kinds=TickBarrier.kinds)
        self.bus.open(zenoh_config(listen=[hub]))
        env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        for k, tap in enumerate(self.taps):
            vid = k + 1
            logp = self.out / f"daemon{vid}.log"
            stats = self.out / f"daemon{vid}.json"
            cmd = [sys.executable, "-m", "planner.cli", "run", "--id", str(vid),
                   "--swarm", self.swarm, "--config", str(toml),
                   "--mavlink", f"udpout:127.0.0.1:{tap.port('daemon')}",
                   "--clock", "wall" if cfg.realtime else "sim",
                   "--stats-out", str(stats), "--log-level", cfg.daemon_log_level,
                   "--listen", "tcp/127.0.0.1:0", "--connect", hub]
            for i, f in enumerate(cfg.faults):     # test-only faults inside the daemon
                if isinstance(f, DAEMON_SIDE) and f.vehicle in (None, vid):
                    cmd += ["--test-fault", daemon_spec(f, seed=1000 * cfg.seed + i)]
            self._daemon_cmds[vid] = (cmd, env)
            with open(logp, "w") as fh:
                proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                        stdin=subprocess.DEVNULL, cwd=ROOT, env=env,
                                        start_new_session=True)
            self.daemons.append(DaemonProcess(vid, proc, logp, stats))
            log.info("daemon %d: pid %d, %s", vid, proc.pid, " ".join(cmd))

    def _takeoff(self) -> None:
        cfg = self.cfg
        self.phase = "takeoff"
        pacer = Pacer(1.0) if cfg.realtime else Pacer(8.0)
        pacer.reset(self.fleet.world.time_s)
        aps = self.fleet.autopilots

        def airborne():
            return all(ap.mode == FlightMode.HOLD and ap.landed_state == LandedState.IN_AIR
                       for ap in aps)
        self._step_until(airborne, 60.0, pacer, "take-off", self._gcs_script("takeoff"))
        self._close_gcs()
        for tap in self.taps:
            tap.enabled["gcs"] = False

    def _handover(self, epoch0: float) -> None:
        cfg = self.cfg
        self.phase = "daemons starting"
        pacer = Pacer(1.0)
        pacer.reset(self.fleet.world.time_s)
        deadline = time.monotonic() + cfg.startup_timeout_s
        while not set(self.ids) <= self.bus.alive():
            self._check_daemons()
            if time.monotonic() > deadline:
                missing = sorted(set(self.ids) - self.bus.alive())
                raise RunError(f"daemons {missing} did not appear on Zenoh within "
                               f"{cfg.startup_timeout_s:.0f} s")
            if cfg.realtime:        # the world goes on in real time; lockstep waits
                self._step(5)
                pacer.wait(self.fleet.world.time_s)
            else:
                time.sleep(0.05)
            self._show(self.fleet.world.time_s)
        # every tap knows its daemon's address (the daemon's link is up): from the first step
        # on, the autopilot's packets reach the daemon whatever the daemon's start-up took
        for tap in self.taps:
            self._learn_peer(tap, "daemon")
        t = self.fleet.world.time_s
        self.t_handover = t
        # daemon time: 0 at the hand-over (lockstep), or the wall clock (real time)
        self.offset_s = (time.time() if cfg.realtime else 0.0) - t
        self.radio = RadioDriver(
            RangingRadioModel(cfg.n_robots, cfg.radio, rng=np.random.default_rng([cfg.seed, 9]),
                              line_of_sight=self.fleet.world.line_of_sight),
            self.bus, self.ids, time_offset_s=self.offset_s,
            faults=[f for f in cfg.faults if isinstance(f, (RangeDropoutFault, RangeOutlierFault))],
            fault_time_origin_s=t, fault_rng=np.random.default_rng([cfg.seed, 10]))
        self.clock = ClockPublisher(self.bus, cfg.clock_period_s, time_offset_s=self.offset_s)
        for tap in self.taps:
            tap.enabled["daemon"] = True
        log.info("hand-over at %.2f s of simulation", t)

    def _mission(self) -> None:
        cfg = self.cfg
        self.phase = "mission"
        fleet = self.fleet
        t_end = self.t_handover + cfg.duration_s
        speed = 1.0 if cfg.realtime else cfg.speed
        pacer = Pacer(speed) if speed is not None else None
        if pacer is not None:
            pacer.reset(fleet.world.time_s)
        steps_per_tick = max(1, round(cfg.clock_period_s / fleet.world.timestep_s))
        alive = lambda: all(d.proc.poll() is None for d in self.daemons  # noqa: E731
                            if d.vehicle_id not in self.killed)
        while fleet.world.time_s < t_end - 1e-9:
            t = fleet.world.time_s
            if self.clock.due(t):
                self._inject_faults(t - self.t_handover)
                if not cfg.realtime:
                    for tap in self.taps:
                        tap.mark(self.clock.step)
                msg = self.clock.publish(t)
                if not cfg.realtime:
                    self._stand_in_acks(msg)
                if not cfg.realtime and not self.barrier.wait_all(msg.step, cfg.stall_timeout_s,
                                                                  alive):
                    self._check_daemons()
                    behind = self.barrier.behind(msg.step)
                    tails = "\n".join(f"  last lines of {d.log_path}:\n{d.tail(6)}"
                                      for d in self.daemons if d.vehicle_id in behind)
                    raise RunError(f"daemons {behind} did not acknowledge clock step "
                                   f"{msg.step} (t = {msg.t_s:.2f} s) within "
                                   f"{cfg.stall_timeout_s:.0f} s of wall time\n{tails}")
                if not cfg.realtime:
                    out = self.barrier.released()
                    for tap in self.taps:
                        if tap.vehicle_id not in out:
                            tap.wait_daemon(msg.step, t)
            for _ in range(steps_per_tick):
                self._step()
                self.radio.sample(fleet.world.time_s, fleet.world.positions_enu_m())
            self._log_autopilot_modes(fleet.world.time_s - self.t_handover)
            if pacer is not None:
                pacer.wait(fleet.world.time_s)
            if self.clock.step % 4 == 0:
                self._check_daemons()
            self._show(fleet.world.time_s)

    # -------------------------------------------------------------- faults
    def _daemon(self, vid: int) -> DaemonProcess:
        return next(d for d in self.daemons if d.vehicle_id == vid)

    def _event(self, t_m: float, fault, what: str, **extra) -> None:
        ev = {"t_s": round(t_m, 6), "fault": fault_spec(fault), "event": what, **extra}
        self.fault_events.append(ev)
        log.warning("fault at t = %.2f s: %s (%s)", t_m, what, fault_spec(fault))

    def _inject_faults(self, t_m: float) -> None:
        """Apply the fault plan's process and link events due at mission time ``t_m`` (called
        once per clock tick, before the tick's Clock goes out: a daemon is killed or frozen
        between two of its ticks, after it acknowledged the previous one)."""
        for k, f in enumerate(self.cfg.faults):
            if isinstance(f, (RangeDropoutFault, RangeOutlierFault, *DAEMON_SIDE)):
                continue      # in the radio driver, in the daemons
            if isinstance(f, ClockJumpFault):
                if (k, "start") not in self._fault_done and t_m >= f.at_s - 1e-9:
                    self._fault_done.add((k, "start"))
                    before = self.clock.time_offset_s
                    self.clock.time_offset_s += f.by_s      # the Clock messages ...
                    self.radio.time_offset_s += f.by_s      # ... and the range stamps
                    self._event(t_m, f, f"clock jumped by {f.by_s:+g} s", step=self.clock.step,
                                daemon_time_before_s=round(t_m + before - self.offset_s, 6),
                                daemon_time_after_s=round(t_m + self.clock.time_offset_s
                                                          - self.offset_s, 6))
                    self._jump_ranges0[k] = self.radio.stats.total
                elif (f.by_s < 0 and (k, "end") not in self._fault_done
                      and (k, "start") in self._fault_done and t_m >= f.at_s - f.by_s - 1e-9):
                    # backward: the simulation clock is where the daemons' was before the
                    # jump; what the radio stamped in between repeats times already seen
                    self._fault_done.add((k, "end"))
                    self._event(t_m, f, "clock caught up with the time before the jump",
                                step=self.clock.step, ranges_published_in_repeated_time=(
                                    self.radio.stats.total - self._jump_ranges0[k]))
                continue
            tap = self.taps[f.vehicle - 1]
            if (k, "start") not in self._fault_done and t_m >= f.at_s - 1e-9:
                self._fault_done.add((k, "start"))
                d = self._daemon(f.vehicle)
                if isinstance(f, (KillFault, RestartFault)):
                    self.killed.add(f.vehicle)
                    self.barrier.release(f.vehicle)
                    tap.held = True
                    try:
                        os.killpg(d.proc.pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                    try:
                        rc = d.proc.wait(5.0)
                    except subprocess.TimeoutExpired:
                        rc = None
                    self._event(t_m, f, "daemon killed (SIGKILL)", vehicle=f.vehicle,
                                exit_code=rc, last_ack_step=self.barrier.steps().get(f.vehicle))
                elif isinstance(f, FreezeFault):
                    self.frozen.add(f.vehicle)
                    self.barrier.release(f.vehicle)
                    tap.held = True
                    os.killpg(d.proc.pid, signal.SIGSTOP)
                    self._event(t_m, f, "daemon frozen (SIGSTOP)", vehicle=f.vehicle,
                                last_ack_step=self.barrier.steps().get(f.vehicle))
                elif isinstance(f, MavlinkLossFault):
                    tap.link_lost = True
                    self._event(t_m, f, "MAVLink link lost", vehicle=f.vehicle)
            if ((k, "start") in self._fault_done and (k, "end") not in self._fault_done
                    and not isinstance(f, KillFault) and t_m >= f.end_s - 1e-9):
                self._fault_done.add((k, "end"))
                if isinstance(f, FreezeFault):
                    self._thaw(f.vehicle)
                    self._event(t_m, f, "daemon resumed (SIGCONT)", vehicle=f.vehicle)
                elif isinstance(f, RestartFault):
                    self._restart(f, t_m)
                else:
                    tap.link_lost = False
                    self._event(t_m, f, "MAVLink link restored", vehicle=f.vehicle,
                                dropped=dict(tap.fault_dropped))

    def _thaw(self, vid: int) -> None:
        if vid not in self.frozen:
            return
        self.frozen.discard(vid)
        self.taps[vid - 1].held = False
        self.barrier.rejoin(vid)
        try:
            os.killpg(self._daemon(vid).proc.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass

    def _restart(self, f: RestartFault, t_m: float) -> None:
        """A fresh `cg-planner run` for the killed vehicle (the same command, its own log):
        its death is an error again; it stays out of the barrier until it acknowledges a
        step of its own (it joins a flight in progress: docs/daemon.md)."""
        vid = f.vehicle
        cmd, env = self._daemon_cmds[vid]
        old = self._daemon(vid)
        logp = self.out / f"daemon{vid}.restart.log"
        with open(logp, "w") as fh:
            proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, cwd=ROOT, env=env,
                                    start_new_session=True)
        self.daemons[self.daemons.index(old)] = DaemonProcess(vid, proc, logp, old.stats_path)
        self.killed.discard(vid)
        self.taps[vid - 1].held = False
        self.restarting[vid] = self.clock.step
        self._event(t_m, f, "daemon restarted", vehicle=vid, pid=proc.pid)

    def _check_restarts(self, t_m: float) -> None:
        ticks = self.bus.latest_ticks()     # the barrier ignores released daemons' acks
        for vid, step0 in list(self.restarting.items()):
            got = ticks[vid].step if vid in ticks else -1
            if got >= step0:      # its own acknowledgement (no stand-ins since the spawn)
                del self.restarting[vid]
                self.barrier.rejoin(vid)
                # its ack may already be of the step the barrier waits for: count it
                self.barrier.on_message(ticks[vid])
                f = next(g for g in self.cfg.faults
                         if isinstance(g, RestartFault) and g.vehicle == vid)
                self._event(t_m, f, "restarted daemon back in the barrier", vehicle=vid,
                            first_ack_step=got)

    def _stand_in_acks(self, clock) -> None:
        """Lockstep: for each daemon out of the barrier (killed or frozen by the plan),
        acknowledge ``clock``'s step in its name, naming the same State, twist and Plan as
        its last own acknowledgement.  The daemons' lockstep sync waits for every
        neighbour that ever acknowledged (``planner.daemon``, ``_sync_peers``: 30 s of wall
        time per step); this simulation-only message tells them the step has nothing new
        from that vehicle, which is what they would see on hardware (no barrier): its last
        messages, then nothing; they drop it by their own ``safety.neighbour_timeout_s``."""
        if self.restarting:
            self._check_restarts(clock.t_s - self.offset_s - self.t_handover)
        for vid in sorted(self.barrier.released()):
            if vid in self.restarting:   # its own process is starting: no stand-ins
                continue
            last = self.barrier.last_ack(vid)
            ack = TickAck(vid, clock.step, clock.t_s,
                          last.state_t_s if last else -1.0, last.twist_t_s if last else -1.0,
                          last.plan_seq if last else 0)
            try:
                self.bus._publish(ack, vid)   # the observer bus has no vehicle id of its own
            except Exception:  # noqa: BLE001 - counted by the bus; the run goes on
                log.exception("stand-in acknowledgement for daemon %d failed", vid)

    def _log_autopilot_modes(self, t_m: float) -> None:
        for k, ap in enumerate(self.fleet.autopilots):
            log_v = self.ap_modes[k + 1]
            name = ap.mode.name
            if not log_v or log_v[-1][1] != name:
                log_v.append([round(t_m, 6), name])

    def _fault_record(self) -> dict:
        """faults.json / record["faults"]: the plan, what happened when, what each vehicle
        did (autopilot flight mode changes, daemon Status mode and neighbour changes, plans
        published after each fault's start), the radio faults' counts."""
        with self._lock:
            plans = [(p["vehicle_id"], p["t_start_s"] - self.t_handover) for p in self.plans]
            status = {v: list(x) for v, x in self.daemon_status.items()}
        counts = getattr(self.radio, "fault_counts", []) if hasattr(self, "radio") else []
        radio_k = [k for k, f in enumerate(self.cfg.faults)
                   if isinstance(f, (RangeDropoutFault, RangeOutlierFault))]
        daemons = self._daemon_reports()
        faults = []
        for k, f in enumerate(self.cfg.faults):
            entry = {"spec": fault_spec(f), "kind": f.kind,
                     "params": {n: (list(v) if isinstance(v, tuple) else
                                    (None if isinstance(v, float) and not math.isfinite(v) else v))
                                for n, v in asdict(f).items()},
                     "events": [e for e in self.fault_events if e["fault"] == fault_spec(f)]}
            if k in radio_k:
                entry["counts"] = dict(counts[radio_k.index(k)]) if counts else {}
            else:
                entry["plans_after_start"] = {
                    v: sum(1 for pv, ts in plans if pv == v and ts >= f.at_s) for v in self.ids}
            if isinstance(f, DAEMON_SIDE):      # what the daemons counted about it
                entry["daemons"] = {v: {n: c for n, c in daemons[v]["counters"].items()
                                        if n.startswith(("fault.", "solve."))}
                                    for v in self.ids if v in daemons
                                    and f.vehicle in (None, v)}
            faults.append(entry)
        return {"faults": faults, "events": list(self.fault_events),
                "daemons": daemons, "observer_counters": self.bus.counters() if self.bus else {},
                "autopilot_modes": {v: list(x) for v, x in self.ap_modes.items()},
                "daemon_status": status,
                "offboard_losses_in_mission": dict(getattr(self, "offboard_losses", {})),
                "tap_fault_dropped": {t.vehicle_id: dict(t.fault_dropped) for t in self.taps}}

    def _daemon_reports(self) -> dict:
        """What each daemon that exited normally wrote with ``--stats-out``: its counters
        (without the MAVLink and CPU ones), its plan publications [seq, t] and each first
        use of a neighbour's plan [neighbour, seq, t_start, t_used, age] (daemon time; the
        start time from the observer's copy of the Plan, None if it never saw that one)."""
        with self._lock:
            starts = {(p["vehicle_id"], p["seq"]): p["t_start_s"] + self.offset_s
                      for p in self.plans}        # back in daemon time
        out = {}
        for d in self.daemons:
            try:
                data = json.loads(d.stats_path.read_text())
            except (OSError, ValueError):
                continue
            uses = []
            for nbr, seq, _seen, used in data.get("plan_uses", []):
                t0 = starts.get((nbr, seq))
                uses.append([nbr, seq, t0, used, None if t0 is None else round(used - t0, 6)])
            out[d.vehicle_id] = {
                "counters": {n: c for n, c in data.get("counters", {}).items()
                             if not n.startswith(("mavlink.", "cpu."))},
                "plan_publications": data.get("plan_publications", []),
                "neighbour_plan_uses": uses}
        return out

    def _stop_daemons(self) -> None:
        self.phase = "stopping daemons"
        self._daemons_stopped = True
        self.offboard_losses = {k + 1: ap.stats.offboard_losses
                                for k, ap in enumerate(self.fleet.autopilots)}
        with self._lock:
            self.modes_at_mission_end = {v: st.mode.value for v, st in self.statuses.items()}
        for d in self.daemons:
            if d.proc.poll() is None:
                d.proc.send_signal(signal.SIGINT)
        pacer = Pacer(1.0)
        pacer.reset(self.fleet.world.time_s)
        deadline = time.monotonic() + 15.0
        while any(d.proc.poll() is None for d in self.daemons) and time.monotonic() < deadline:
            if not self.cfg.realtime:
                # lockstep: the simulation waits for the shutdowns (a daemon's last zero
                # setpoint goes out before it exits), so they happen at one simulated time
                time.sleep(0.02)
                continue
            if self.clock.due(self.fleet.world.time_s):
                self.clock.publish(self.fleet.world.time_s)
            self._step(5)
            pacer.wait(self.fleet.world.time_s)
        for d in self.daemons:
            if d.proc.poll() is None:
                log.warning("daemon %d ignored SIGINT for 15 s: killed", d.vehicle_id)
                _kill_group(d.proc)
        self.exit_codes = {d.vehicle_id: d.proc.returncode for d in self.daemons}
        self._forward_last_datagrams()
        for tap in self.taps:
            tap.enabled["daemon"] = False
            tap.enabled["gcs"] = True

    def _forward_last_datagrams(self) -> None:
        """What each daemon sent before it exited (its shutdown's zero setpoint) goes to its
        vehicle now, as it would on hardware: read up to the number of datagrams the daemon
        counted as sent (``mavlink.sent`` in its ``--stats-out``; a killed daemon wrote
        none).  Before this, the taps closed first and the last zero setpoint never reached
        the vehicle (it flew the mission's last command until the ground station's LAND)."""
        t = self.fleet.world.time_s
        for d in self.daemons:
            try:
                sent = json.loads(d.stats_path.read_text())["counters"].get("mavlink.sent", 0)
            except (OSError, ValueError, KeyError):
                continue
            tap = self.taps[d.vehicle_id - 1]
            tap.daemon_stopped = True

            def read_all(tap=tap, sent=sent) -> bool:
                tap._read_clients(t)
                return tap.n_from["daemon"] >= sent
            tap._wait([tap.socks["daemon"]], read_all)

    def _land(self) -> None:
        self.phase = "landing"
        pacer = Pacer(1.0) if self.cfg.realtime else Pacer(8.0)
        pacer.reset(self.fleet.world.time_s)
        aps = self.fleet.autopilots
        self._step_until(lambda: all(not ap.armed for ap in aps), 60.0, pacer, "landing",
                         self._gcs_script("land"))
        self._close_gcs()
        self.vehicle_setpoints = {
            k + 1: {"received": ap.stats.setpoints_accepted + ap.stats.setpoints_rejected,
                    "accepted": ap.stats.setpoints_accepted,
                    "datagrams_received": ap.stats.packets_received}
            for k, ap in enumerate(aps)}

    def _shutdown(self) -> None:
        self._close_gcs()
        for vid in list(self.frozen):   # a stopped process takes no SIGTERM
            self._thaw(vid)
        for d in self.daemons:
            if d.proc.poll() is None:
                try:
                    os.killpg(d.proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + 5.0
        for d in self.daemons:
            try:
                d.proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _kill_group(d.proc)
        for tap in self.taps:
            tap.close()
        if self.bus is not None:
            self.bus.close()
        if self._status_file is not None:
            with self._lock:
                self._status_file.close()
                self._status_file = None
        if self.fleet is not None:
            self.fleet.close()

    # -------------------------------------------------------------- results
    def _results(self, wall_s: float) -> RunResult:
        cfg = self.cfg
        th = self.t_handover
        tt = np.array(self.truth_t)
        tq = np.stack(self.truth_q)
        followers = self.ids[1:]

        def truth_at(t):
            k = int(np.clip(np.searchsorted(tt, t), 0, tt.size - 1))
            return leader_frame_state(tq[k])

        with self._lock:
            states = list(self.states)
        latest: dict[int, tuple] = {}
        # time series on a 0.1 s grid: latest state of each follower at or before t
        grid = np.arange(th, th + cfg.duration_s + 1e-9, 0.1)
        series_lmax, series_rmse, est_xy = [], [], {v: [] for v in followers}
        si = 0
        states.sort(key=lambda s: (s[0], s[1]))   # arrival order is not the run's
        for t in grid:
            while si < len(states) and states[si][0] <= t + 1e-9:
                latest[states[si][1]] = states[si]
                si += 1
            xs, ps, errs_t = [], [], []
            for v in followers:
                if v in latest:      # compared with the truth at the estimate's own time
                    ts_v, x, P = latest[v][0], latest[v][3], latest[v][4]
                else:
                    ts_v, x, P = th, self.x0[v], np.diag(P0_DIAG)
                xs.append(x)
                ps.append(P)
                e = x - truth_at(ts_v)[v - 2]
                e[3] = float(wrap_angle(e[3]))
                errs_t.append(e)
            err = np.stack(errs_t)
            series_rmse.append(float(np.sqrt(np.mean(err ** 2))))
            series_lmax.append(max(float(np.linalg.eigvalsh(p)[-1]) for p in ps))
            q_lead = tq[int(np.clip(np.searchsorted(tt, t), 0, tt.size - 1))][0]
            for v, x in zip(followers, xs):
                est_xy[v].append(q_lead[:2] + rot_z(q_lead[3])[:2, :2] @ x[:2])
        # final: the last state of each follower, against the truth at its own time
        final = {}
        for s in states:
            final[s[1]] = s
        missing = [v for v in followers if v not in final]
        if missing:
            raise RunError(f"no State message from followers {missing}: their EKFs never ran "
                           f"(see {self.out}/daemon<id>.log)")
        errs, blocks = [], []
        for v in followers:
            t, _, _, x, P = final[v]
            xt = truth_at(t)[v - 2]
            e = x - xt
            e[3] = float(wrap_angle(e[3]))
            errs.append(e)
            blocks.append(P)
        e = np.concatenate(errs)
        Pb = np.zeros((4 * len(blocks), 4 * len(blocks)))
        for k, P in enumerate(blocks):
            Pb[4 * k:4 * k + 4, 4 * k:4 * k + 4] = P
        x_init = np.stack([self.x0[v] for v in followers])
        e0 = x_init - truth_at(th)
        e0[:, 3] = wrap_angle(e0[:, 3])
        init_rmse = float(np.sqrt(np.mean(e0 ** 2)))
        mission = (tt >= th) & (tt <= th + cfg.duration_s)
        qm = tq[mission]
        iu = np.triu_indices(cfg.n_robots, 1)
        dist = np.linalg.norm(qm[:, :, None, :3] - qm[:, None, :, :3], axis=-1)[:, iu[0], iu[1]]
        rig = np.array([rigidity_eigenvalue(q[:, :3]) for q in qm[::50]])
        record = {
            "metric": cfg.metric, "lambda_max_P_tf": float(np.linalg.eigvalsh(Pb)[-1]),
            "trace_P_tf": float(np.trace(Pb)), "rmse": float(np.sqrt(np.mean(e ** 2))),
            "nees": float(e @ np.linalg.solve(Pb, e)),
            "min_distance_m": float(dist.min()), "min_rigidity_eigenvalue": float(rig.min()),
            "solve_time_median_s": float(np.median(self.solve_times)) if self.solve_times else None,
            "initial_rmse": init_rmse, "min_height_m": float(qm[:, :, 2].min()),
            "n_plans": len(self.plans), "n_states": len(states),
            "ranges_published": self.radio.stats.total,
            "clock_ticks": self.clock.step, "barrier_stalls": self.barrier.stalls,
            "daemon_exit_codes": getattr(self, "exit_codes", {}),
            "modes_at_mission_end": getattr(self, "modes_at_mission_end", {}),
            "wall_s": wall_s, "sim_s": float(tt[-1]), "t_handover_s": float(th),
            "mission_sim_s": cfg.duration_s,
            "faults": self._fault_record() if cfg.faults else None,
            "records": self._records_account(),
        }
        summary = summarize([record], [cfg.metric])
        table = markdown_table(summary, cfg.n_robots)
        files = list(self._write(record, summary, grid - th, series_lmax, series_rmse, est_xy,
                                 tt, tq, th))
        return RunResult(record, summary, table, tuple(files), init_rmse, record["rmse"],
                         wall_s, float(tt[-1]))

    def _records_account(self) -> dict:
        """How the records' setpoints and Status messages add up (records.json; F11 of
        docs/reliability.md), per vehicle:

        * ``setpoints``: ``sent`` by the daemon (``mavlink.setpoints_sent`` of its
          ``--stats-out``; None if it wrote none, e.g. killed), what its tap ``read``,
          ``forwarded`` to the autopilot, dropped while the daemon's side was closed
          (``dropped_closed``), by a ``mavlink-loss`` fault (``dropped_link_lost``), failed
          to send; ``recorded`` in recording.npz (``setpoints_<id>`` and, of those sent at
          the daemon's shutdown, ``recorded_at_stop`` in ``setpoints_at_stop_<id>``); what
          the autopilot ``received`` (and accepted) after landing; how many of the
          datagrams the tap sent it never read (UDP on loopback: 0 unless the kernel
          dropped one);
        * ``status``: ``published`` by the daemon (``status.published``; None as above) and
          ``recorded`` in statuses.jsonl.
        """
        sent, published = {}, {}
        for d in self.daemons:
            try:
                c = json.loads(d.stats_path.read_text())["counters"]
            except (OSError, ValueError, KeyError):
                continue
            sent[d.vehicle_id] = c.get("mavlink.setpoints_sent", 0)
            published[d.vehicle_id] = c.get("status.published", 0)
        setpoints = {}
        for tap in self.taps:
            v = tap.vehicle_id
            ap = self.vehicle_setpoints.get(v, {})
            setpoints[v] = {"sent": sent.get(v), **tap.setpoint_counts,
                            "recorded": len(tap.setpoints) + len(tap.setpoints_at_stop),
                            "recorded_at_stop": len(tap.setpoints_at_stop),
                            "vehicle_received": ap.get("received"),
                            "vehicle_accepted": ap.get("accepted"),
                            # the ground station's share of these counts follows wall time
                            # (its heartbeats): only their difference is the run's
                            "datagrams_lost_to_vehicle": None if not ap else
                            tap.n_to_ap - ap["datagrams_received"]}
        with self._lock:
            recorded = dict(self.status_recorded)
        status = {v: {"published": published.get(v), "recorded": recorded.get(v, 0)}
                  for v in self.ids}
        return {"setpoints": setpoints, "status": status}

    def _write(self, record, summary, t_rel, lmax, rmse, est_xy, tt, tq, th):
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        out = self.out
        mission = (tt >= th) & (tt <= th + self.cfg.duration_s)
        fig, ax = plt.subplots(figsize=(6, 5.5))
        for k, vid in enumerate(self.ids):
            q = tq[mission][:, k]
            line, = ax.plot(q[:, 0], q[:, 1], lw=1.5, label=f"vehicle {vid} true")
            ax.plot(q[0, 0], q[0, 1], "o", color=line.get_color())
            if vid in est_xy:
                xy = np.array(est_xy[vid])
                ax.plot(xy[:, 0], xy[:, 1], ":", color=line.get_color(), label=f"vehicle {vid} est.")
        ax.set_title(f"SITL run, {self.cfg.metric}: true (solid), estimated (dotted)")
        ax.set_xlabel("x east [m]")
        ax.set_ylabel("y north [m]")
        ax.axis("equal")
        ax.legend(fontsize=7)
        fig.tight_layout()
        files = [str(out / "trajectories.png")]
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
        fig, ax1 = plt.subplots(figsize=(6.5, 4))
        ax1.plot(t_rel, lmax, label="lambda_max(P(t))")
        ax1.plot(t_rel, rmse, label="RMSE(t)")
        ax1.set_yscale("log")
        ax1.set_xlabel("t since hand-over [s]")
        ax1.legend()
        ax1.grid(alpha=0.3)
        fig.tight_layout()
        files.append(str(out / "lambda_max_P.png"))
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
        files += self._write_recording()
        if record.get("faults") is not None:
            (out / "faults.json").write_text(json.dumps(_jsonable(record["faults"]), indent=1))
            files.append(str(out / "faults.json"))
        (out / "records.json").write_text(json.dumps(_jsonable(record["records"]), indent=1))
        files += [str(out / "records.json"), str(out / "statuses.jsonl")]
        files += [str(t.tlog.path) for t in self.taps]
        return files

    def _write_recording(self, partial: bool = False) -> list[str]:
        """recording.npz (truth, States, setpoints) and plans.json, from what the run has
        recorded so far; ``partial`` (an interrupted or failed run) marks the file with
        ``complete`` False and leaves ``t_handover`` NaN if the hand-over never came."""
        out = self.out
        with self._lock:
            st = sorted(self.states, key=lambda s: (s[0], s[1]))
            plans = sorted(self.plans, key=lambda p: (p["t_start_s"], p["vehicle_id"], p["seq"]))
            tt = np.array(self.truth_t, dtype=float)
            tq = np.stack(self.truth_q) if self.truth_q else np.zeros((0, self.cfg.n_robots, 4))
        th = float("nan") if self.t_handover is None else float(self.t_handover)
        sp = {f"setpoints_{t.vehicle_id}": np.array(t.setpoints).reshape(-1, 5) for t in self.taps}
        sp.update({f"setpoints_at_stop_{t.vehicle_id}": np.array(t.setpoints_at_stop).reshape(-1, 5)
                   for t in self.taps})
        rec = out / "recording.npz"
        np.savez_compressed(
            rec, truth_t=tt, truth_poses=tq, t_handover=th, complete=not partial,
            state_t=np.array([s[0] for s in st]), state_vehicle=np.array([s[1] for s in st]),
            state_x_hat=np.array([s[3] for s in st]).reshape(-1, 4),
            state_P=np.array([s[4] for s in st]).reshape(-1, 4, 4), **sp)
        (out / "plans.json").write_text(json.dumps(plans))
        return [str(rec), str(out / "plans.json")]


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    try:
        proc.wait(5.0)
    except subprocess.TimeoutExpired:
        log.error("daemon pid %d survived SIGKILL", proc.pid)


def run(config: RunConfig, progress=None) -> RunResult:
    return SitlRun(config, progress).run()


# ------------------------------------------------------------------------------ CLI
def _bar(stream):
    start = time.monotonic()

    def show(phase: str, t: float, r: SitlRun) -> None:
        width = 30
        if r.t_handover is not None and phase == "mission":
            done = min(1.0, (t - r.t_handover) / r.cfg.duration_s)
            what = f"mission {t - r.t_handover:5.1f}/{r.cfg.duration_s:.0f} s"
        else:
            done = 0.0 if r.t_handover is None else 1.0
            what = f"{phase} (sim {t:5.1f} s)"
        fill = int(width * done)
        stream.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {what:32s} wall "
                     f"{time.monotonic() - start:5.1f} s")
        stream.flush()
    return show


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="SITL run: MuJoCo world + one cg-planner daemon per vehicle, recorded",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=3, help="number of vehicles, 2..8 (default 3)")
    p.add_argument("--duration", type=positive_float, default=15.0,
                   help="mission length after the hand-over, simulated s (default 15)")
    p.add_argument("--metric", choices=("same", "trace"), default="same")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--out", default="out/sitl", help="output directory (default out/sitl)")
    p.add_argument("--realtime", action="store_true",
                   help="daemons on wall clocks, simulation paced to real time "
                        "(default: lockstep on the simulation clock)")
    p.add_argument("--speed", type=positive_float, default=None,
                   help="lockstep: at most this x real time (default: as fast as the daemons "
                        "acknowledge their ticks)")
    p.add_argument("--json", metavar="FILE", help="write the record and summary as JSON")
    p.add_argument("--config", type=int, default=0, choices=range(4), dest="configuration",
                   help="initial configuration of the experiment (0..3, default 0)")
    p.add_argument("--obstacle", type=obstacle_arg, action="append", default=[],
                   metavar="CX,CY,CZ,HX,HY,HZ[,YAW]",
                   help="a static box: centre (ENU, m), half extents (m), yaw (rad); "
                        "repeatable; ranges through it get the radio's NLOS bias")
    p.add_argument("--fault", type=fault_arg, action="append", default=[], metavar="SPEC",
                   help="inject a fault (repeatable; mission seconds, wire ids): "
                        "kill:vehicle=V,at=T | freeze:vehicle=V,at=T,for=D | "
                        "mavlink-loss:vehicle=V,at=T,for=D | range-dropout:at=T,for=D[,pair=I-J] "
                        "| range-outlier:share=P,bias=B[,at=T,for=D][,pair=I-J] | "
                        "zenoh-drop:share=P,keys=plan|state|twist|status[,vehicle=V,at=T,for=D] "
                        "(per link, on V's receive side: add from=I[|J]) "
                        "| zenoh-delay:delay=S[,share=P],keys=K[,...] | zenoh-reorder:share=P,"
                        "keys=K[,...] | solver-slow:vehicle=V,delay=S[,at=T,for=D] | "
                        "solver-fail:vehicle=V[,at=T,for=D] | clock-jump:at=T,by=S "
                        "(docs/sitl.md)")
    p.add_argument("--log-level", default="WARNING")
    p.add_argument("--daemon-log-level", default="WARNING")
    p.set_defaults(func=_main)


def obstacle_arg(text: str) -> BoxObstacle:
    """``CX,CY,CZ,HX,HY,HZ[,YAW]`` -> :class:`BoxObstacle` (argparse type)."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers CX,CY,CZ,HX,HY,HZ[,YAW], got {text!r}")
    if len(v) not in (6, 7):
        raise argparse.ArgumentTypeError(f"expected 6 or 7 numbers CX,CY,CZ,HX,HY,HZ[,YAW], got {text!r}")
    try:
        return BoxObstacle(tuple(v[:3]), tuple(v[3:6]), v[6] if len(v) == 7 else 0.0)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc))


def _main(args) -> int:
    # Ctrl-C (SIGINT) stops the run and exits 130 even when this process inherited SIGINT
    # ignored (a background job of a non-interactive shell, e.g. a test suite started with
    # `make test &`): Python then installs no KeyboardInterrupt handler, and a run sent
    # SIGINT flew its whole mission and exited 0 (the Ctrl-C test's intermittent failure)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    level = getattr(logging, str(args.log_level).upper(), None)
    if not isinstance(level, int):
        raise ValueError(f"--log-level: unknown level {args.log_level!r}")
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if level > logging.INFO:   # the observer's per-message rejections are the daemons' business
        logging.getLogger("planner.peers.bus").setLevel(logging.ERROR)
        logging.getLogger("sim.autopilot").setLevel(logging.ERROR)   # expected failsafes at the end
    if args.robots != 3 and args.configuration != 0:
        raise ValueError("--config applies to 3 robots only")
    cfg = RunConfig(n_robots=args.robots, duration_s=args.duration, metric=args.metric,
                    seed=args.seed, realtime=args.realtime, out_dir=args.out,
                    configuration=args.configuration, speed=args.speed,
                    daemon_log_level=str(args.daemon_log_level).upper(),
                    obstacles=tuple(args.obstacle), faults=tuple(args.fault))
    sys.stderr.write(f"cg-sim run: {cfg.n_robots} vehicles, {cfg.duration_s:g} s, {cfg.metric}, "
                     f"seed {cfg.seed}, {'real time' if cfg.realtime else 'lockstep'}, "
                     f"output in {cfg.out_dir}\n")
    try:
        res = run(cfg, _bar(sys.stderr))
    except (RunError, FlightError, OSError) as exc:
        sys.stderr.write(f"\ncg-sim run: error: {exc}\n")
        return 1
    except KeyboardInterrupt:
        sys.stderr.write(f"\ncg-sim run: interrupted; every daemon stopped; what was recorded "
                         f"is in {Path(cfg.out_dir) / 'recording.npz'} (complete False)\n")
        return 130
    sys.stderr.write("\n")
    print(res.table)
    r = res.record
    print(f"\nRMSE {res.initial_rmse:.3f} at the hand-over -> {res.final_rmse:.3f} at the end; "
          f"{r['n_plans']} plans, {r['ranges_published']} ranges, min height "
          f"{r['min_height_m']:.2f} m; {res.sim_s:.1f} s simulated in {res.wall_s:.1f} s wall")
    for f in res.files:
        print(f"wrote {f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"config": _jsonable(_config_dict(cfg)), "record": _jsonable(r),
                       "summary": res.summary}, fh, indent=1)
    return 0


def _config_dict(cfg: RunConfig) -> dict:
    d = asdict(cfg)
    d["faults"] = [fault_spec(f) for f in cfg.faults]
    return d


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj
