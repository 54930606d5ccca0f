"""Benchmark of the planner daemon: CPU per vehicle at the default rates, and the end-to-end
latency from a neighbour's plan publication to its use in a solve.

Runs N ``cg-planner run`` processes (wall clock, default config except the initial
estimates), each against a perfect-tracking scripted MAVLink vehicle on UDP loopback, with
a scripted radio publishing ranges over Zenoh from the vehicles' true trajectories (the test
parts of ``tests/daemon/helpers.py``: this benchmark needs the source checkout).  At the
end each daemon writes its counters, CPU time and plan publication/use times
(``--stats-out``).

    .venv/bin/python -m planner.daemon_bench [--vehicles 3] [--duration 30] [--json out.json]

Figures (see docs/daemon.md):

* CPU per vehicle: the daemon process's CPU time (user + system, all threads: loop, EKF,
  solver, Zenoh, MAVLink) divided by the wall time of its run, in % of one core;
* publication -> receipt: a neighbour's publish time (its clock) to the first tick-time
  callback of the consumer (its clock; same host, same ``time.time()``);
* publication -> use: to the submission of the first solve that uses that plan (bounded
  by the replanning period T_r: a plan waits for the consumer's next replan).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
POSES = {1: (0.0, 0.0, 0.0, 0.0), 2: (3.0, 0.5, 0.0, 0.3), 3: (-0.5, 3.5, 0.2, -0.2),
         4: (-3.0, -1.0, 0.0, 0.5), 5: (1.0, -3.5, -0.2, -0.4)}


def _pct(values, q):
    return float(np.percentile(values, q)) if len(values) else float("nan")


def run(n: int, duration_s: float, workdir: Path, extra_toml: str = "") -> dict:
    from planner.peers import PeerBus
    from tests.daemon.helpers import Hub, ScriptedRadio, TrackingVehicle

    ids = list(range(1, n + 1))
    cfg = workdir / "swarm.toml"
    veh_tables = "".join(
        f"\n[vehicles.{i}]\nx0 = {[POSES[i][0] + 0.3, POSES[i][1] - 0.3, POSES[i][2], POSES[i][3]]}\n"
        for i in ids if i != 1)
    cfg.write_text(f"[swarm]\nvehicle_ids = {ids}\nleader_id = 1\n{extra_toml}\n{veh_tables}")
    hub = Hub()
    radio_bus = PeerBus("bench", None).open(hub.config())
    vehicles = {i: TrackingVehicle(i, POSES[i]).start() for i in ids}
    radio = ScriptedRadio(radio_bus, vehicles).start()
    procs = {}
    cmd = [str(ROOT / ".venv" / "bin" / "cg-planner")]
    if not Path(cmd[0]).exists():
        cmd = [sys.executable, "-m", "planner.cli"]
    try:
        for i in ids:
            host, port = vehicles[i].address
            procs[i] = subprocess.Popen(
                cmd + ["run", "--id", str(i), "--swarm", "bench", "--config", str(cfg),
                       "--mavlink", f"udpout:{host}:{port}", "--stats-out",
                       str(workdir / f"stats{i}.json"), "--log-level", "ERROR"] + hub.cli_args(),
                cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                stdout=subprocess.DEVNULL, stderr=open(workdir / f"daemon{i}.log", "w"))
        time.sleep(duration_s)
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for p in procs.values():
            p.wait(timeout=60)
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
        radio.stop()
        for v in vehicles.values():
            v.close()
        radio_bus.close()
    stats = {i: json.loads((workdir / f"stats{i}.json").read_text()) for i in ids}
    pubs = {i: {seq: t for seq, t in s["plan_publications"]} for i, s in stats.items()}
    receipt, use = [], []
    for i, s in stats.items():
        for nbr, seq, seen, used in s["plan_uses"]:
            t_pub = pubs.get(nbr, {}).get(seq)
            if t_pub is not None:
                receipt.append(seen - t_pub)
                use.append(used - t_pub)
    out = {"vehicles": n, "duration_s": duration_s, "per_vehicle": {}}
    for i, s in stats.items():
        c = s["counters"]
        out["per_vehicle"][i] = {
            "cpu_pct_of_one_core": 100.0 * s["cpu_s"] / s["wall_s"],
            "loop_cpu_pct": 0.1 * c.get("cpu.loop_ms", 0) / s["wall_s"],
            "solver_cpu_pct": 0.1 * c.get("cpu.solver_ms", 0) / s["wall_s"],
            "ekf_cpu_pct": 0.1 * c.get("cpu.ekf_ms", 0) / s["wall_s"],
            "wall_s": s["wall_s"], "ticks": c.get("tick.count", 0),
            "tick_overruns": c.get("tick.overruns", 0),
            "solves_accepted": c.get("solve.accepted", 0),
            "solves_submitted": c.get("solve.submitted", 0),
            "solve_failures": {k: v for k, v in c.items() if k.startswith("solve.")
                               and k not in ("solve.accepted", "solve.submitted")},
            "rejected": {k: v for k, v in c.items() if ".rejected." in k},
        }
    ms = 1e3
    out["plan_publication_to_receipt_ms"] = {
        "n": len(receipt), "p50": _pct(receipt, 50) * ms, "p90": _pct(receipt, 90) * ms,
        "max": (max(receipt) * ms if receipt else float("nan"))}
    out["plan_publication_to_use_ms"] = {
        "n": len(use), "p50": _pct(use, 50) * ms, "p90": _pct(use, 90) * ms,
        "max": (max(use) * ms if use else float("nan"))}
    try:
        out["load_average"] = os.getloadavg()
    except OSError:
        pass
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m planner.daemon_bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=3, choices=range(2, 6))
    ap.add_argument("--duration", type=float, default=30.0, help="run time after start, s")
    ap.add_argument("--max-solve-s", type=float, default=None,
                    help="planner.max_solve_s (default: the config default, 0.5 s)")
    ap.add_argument("--json", help="write the figures to this file")
    args = ap.parse_args(argv)
    extra = "" if args.max_solve_s is None else f"[planner]\nmax_solve_s = {args.max_solve_s}\n"
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory() as d:
        result = run(args.vehicles, args.duration, Path(d), extra)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
