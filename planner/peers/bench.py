"""Benchmark of the peer bus on loopback: burst loss under DROP vs BLOCK, one-way latency,
codec cost, and how long a BLOCK publisher stalls on a frozen subscriber.

    python -m planner.peers.bench [--burst 50000] [--latency 2000] [--json out.json]

The receiver runs in a separate process (a real PeerBus, so every message goes through
decode and validation); latency uses CLOCK_MONOTONIC, shared by processes on one host.
Figures go to stdout (and optionally a JSON file); docs/peers.md quotes them.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np

from planner.peers.bus import DEFAULT_QOS, PeerBus
from planner.peers.config import zenoh_config
from planner.peers.wire import Kind, Plan, State, decode, message_time_s

_log = logging.getLogger(__name__)
SWARM = "bench"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _plan(seq: int, n: int = 6) -> Plan:
    return Plan(vehicle_id=2, seq=seq, t_start_s=1.0, duration_s=15.0,
                control_points=np.full((4, n), 0.1), x_hat=np.zeros(4), P=np.eye(4) * 0.4)


def _state(t_s: float) -> State:
    return State(vehicle_id=2, t_s=t_s, x_hat=np.zeros(4), P=np.eye(4) * 0.4)


# ------------------------------------------------------------------ receiver process

def _receiver(port: int, quiet_s: float) -> None:
    """Child: listen on ``port``, report per-phase counts/latencies as JSON lines on stdout."""
    latencies: list[float] = []

    def on_state(msg) -> None:
        latencies.append(time.monotonic() - message_time_s(msg))

    bus = PeerBus(SWARM, 3, range_queue_size=1)
    bus.on_message(on_state, kinds=[Kind.STATE, Kind.PLAN])
    bus.open(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]))
    out = sys.stdout
    try:
        for line in sys.stdin:  # commands from the parent
            cmd = line.strip()
            if cmd == "ready?":
                bus.wait_until(lambda: 2 in bus.alive(), 10.0)
                out.write(json.dumps({"ready": 2 in bus.alive()}) + "\n")
            elif cmd == "count":
                # wait until the stream has been quiet for quiet_s, then report
                last, since = -1, time.monotonic()
                while time.monotonic() - since < quiet_s:
                    c = bus.counters().get("plan.received", 0)
                    if c != last:
                        last, since = c, time.monotonic()
                    time.sleep(0.02)
                c = bus.counters()
                out.write(json.dumps({"received": c.get("plan.received", 0),
                                      "accepted": c.get("plan.accepted", 0)}) + "\n")
            elif cmd == "latencies":
                out.write(json.dumps({"latencies": latencies}) + "\n")
                latencies = []
            elif cmd == "reset":
                latencies = []
                bus.close()
                bus = PeerBus(SWARM, 3, range_queue_size=1)
                bus.on_message(on_state, kinds=[Kind.STATE, Kind.PLAN])
                bus.open(zenoh_config(listen=[f"tcp/127.0.0.1:{port}"]))
                out.write(json.dumps({"reset": True}) + "\n")
            elif cmd == "quit":
                break
            out.flush()
    finally:
        bus.close()


class _Child:
    def __init__(self, port: int, quiet_s: float):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "planner.peers.bench", "--receiver", str(port),
             "--quiet", str(quiet_s)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def ask(self, cmd: str) -> dict:
        assert self.proc.stdin and self.proc.stdout
        self.proc.stdin.write(cmd + "\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.send_signal(signal.SIGCONT)
                self.ask("quit")
            except (BrokenPipeError, ValueError, json.JSONDecodeError):
                pass
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _sender(port: int, congestion) -> PeerBus:
    qos = dict(DEFAULT_QOS)
    qos[Kind.PLAN] = replace(qos[Kind.PLAN], congestion_control=congestion)
    bus = PeerBus(SWARM, 2, qos=qos, kinds=[])
    bus.open(zenoh_config(listen=[], connect=[f"tcp/127.0.0.1:{port}"]))
    if not bus.wait_until(lambda: 3 in bus.alive(), 10.0):
        raise RuntimeError("receiver not seen")
    return bus


def _burst(child: _Child, port: int, congestion, n: int) -> dict:
    bus = _sender(port, congestion)
    try:
        if not child.ask("ready?")["ready"]:
            raise RuntimeError("receiver did not see the sender")
        msgs = [_plan(i + 1) for i in range(n)]
        t0 = time.perf_counter()
        for m in msgs:
            bus.publish_plan(m)
        dt = time.perf_counter() - t0
        got = child.ask("count")
    finally:
        bus.close()
    child.ask("reset")
    return {"congestion": str(congestion).split(".")[-1], "sent": n,
            "received": got["received"], "accepted": got["accepted"],
            "lost_pct": 100.0 * (n - got["received"]) / n, "publish_s": dt,
            "publish_rate_msg_s": n / dt}


def _latency(child: _Child, port: int, n: int, period_s: float, kind: Kind) -> dict:
    bus = _sender(port, DEFAULT_QOS[Kind.PLAN].congestion_control)
    try:
        child.ask("ready?")
        child.ask("latencies")  # discard
        for i in range(n):
            if kind is Kind.STATE:
                bus.publish_state(_state(time.monotonic()))
            else:
                bus.publish_plan(replace(_plan(i + 1), t_start_s=time.monotonic()))
            time.sleep(period_s)
        time.sleep(0.2)
        lat = np.array(child.ask("latencies")["latencies"]) * 1e6
    finally:
        bus.close()
    child.ask("reset")
    q = DEFAULT_QOS[kind]
    return {"kind": kind.value, "express": q.express, "priority": str(q.priority).split(".")[-1],
            "messages": n, "received": int(lat.size), "period_s": period_s,
            "p50_us": float(np.percentile(lat, 50)), "p90_us": float(np.percentile(lat, 90)),
            "p99_us": float(np.percentile(lat, 99)), "max_us": float(lat.max())}


def _frozen(child: _Child, port: int, n: int) -> dict:
    """Publish plans (BLOCK) while the receiver process is SIGSTOPped: the longest put."""
    bus = _sender(port, DEFAULT_QOS[Kind.PLAN].congestion_control)
    try:
        child.ask("ready?")
        child.proc.send_signal(signal.SIGSTOP)
        worst, t_all = 0.0, time.perf_counter()
        sent = 0
        for i in range(n):
            t0 = time.perf_counter()
            try:
                bus.publish_plan(_plan(i + 1))
            except Exception as exc:  # a closed link may surface as an error
                _log.warning("put failed after %d: %s", i, exc)
                break
            worst = max(worst, time.perf_counter() - t0)
            sent += 1
            if time.perf_counter() - t_all > 20.0:
                break
        total = time.perf_counter() - t_all
        still_linked = bool(bus.session.info.peers_zid())
    finally:
        child.proc.send_signal(signal.SIGCONT)
        bus.close()
    return {"sent": sent, "total_s": total, "longest_put_s": worst,
            "link_still_up": still_linked}


def _frozen_at_rate(child: _Child, port: int, rate_hz: float, limit_s: float) -> dict:
    """States at ``rate_hz`` (and a plan every 10th) to a SIGSTOPped receiver: the longest
    put, and when the sender's presence view drops the frozen vehicle (lease expiry)."""
    bus = _sender(port, DEFAULT_QOS[Kind.PLAN].congestion_control)
    left: list[float] = []
    bus.on_presence(on_leave=lambda vid: left.append(time.monotonic()) if vid == 3 else None)
    try:
        child.ask("ready?")
        child.proc.send_signal(signal.SIGSTOP)
        t_stop = time.monotonic()
        worst, i = 0.0, 0
        while not left and time.monotonic() - t_stop < limit_s:
            t0 = time.perf_counter()
            bus.publish_state(_state(time.monotonic()))
            if i % 10 == 0:
                bus.publish_plan(_plan(i + 1))
            worst = max(worst, time.perf_counter() - t0)
            i += 1
            time.sleep(max(0.0, 1.0 / rate_hz - (time.perf_counter() - t0)))
    finally:
        child.proc.send_signal(signal.SIGCONT)
        bus.close()
    return {"rate_hz": rate_hz, "states_sent": i, "longest_put_ms": worst * 1e3,
            "frozen_peer_dropped_after_s": (left[0] - t_stop) if left else None}


def _codec(reps: int = 20000) -> dict:
    plan, state = _plan(1), _state(1.0)
    res = {}
    for name, msg in (("plan_n6", plan), ("state", state)):
        data = msg.encode()
        t0 = time.perf_counter()
        for _ in range(reps):
            msg.encode()
        t_enc = (time.perf_counter() - t0) / reps
        t0 = time.perf_counter()
        for _ in range(reps):
            decode(data)
        t_dec = (time.perf_counter() - t0) / reps
        res[name] = {"bytes": len(data), "encode_us": t_enc * 1e6, "decode_validate_us": t_dec * 1e6}
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m planner.peers.bench", description=__doc__)
    ap.add_argument("--burst", type=int, default=50000, help="messages per burst")
    ap.add_argument("--latency", type=int, default=2000, help="messages for the latency run")
    ap.add_argument("--period", type=float, default=0.001, help="latency run period, s")
    ap.add_argument("--frozen", type=int, default=200000,
                    help="plans published at a frozen receiver (0: skip)")
    ap.add_argument("--json", help="also write the figures to this file")
    ap.add_argument("--receiver", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--quiet", type=float, default=1.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    if args.receiver is not None:
        _receiver(args.receiver, args.quiet)
        return 0

    import zenoh
    from importlib.metadata import version
    results: dict = {"host_cpus": os.cpu_count(), "loadavg_1min_before": os.getloadavg()[0],
                     "eclipse_zenoh": version("eclipse-zenoh"), "codec": _codec()}
    port = _free_port()
    child = _Child(port, args.quiet)
    try:
        results["burst"] = [_burst(child, port, cc, args.burst)
                            for cc in (zenoh.CongestionControl.DROP, zenoh.CongestionControl.BLOCK)]
        results["latency"] = [_latency(child, port, args.latency, args.period, k)
                              for k in (Kind.STATE, Kind.PLAN)]
        if args.frozen:
            results["frozen_receiver_at_50hz"] = _frozen_at_rate(child, port, 50.0, 20.0)
            child.ask("reset")
            results["frozen_receiver_burst_block"] = _frozen(child, port, args.frozen)
    finally:
        child.close()
    results["loadavg_1min_after"] = os.getloadavg()[0]
    text = json.dumps(results, indent=2)
    sys.stdout.write(text + "\n")
    if args.json:
        with open(args.json, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
