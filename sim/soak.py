"""`cg-sim soak`: a long lockstep SITL run with faults, and each process's memory and CPU.

The run is ``cg-sim run`` (:class:`sim.runner.SitlRun`, the same world, autopilots,
radio, clock and ``cg-planner run`` daemons) with two differences:

* the daemons plan on a **receding horizon** (``--horizon``, default 15 s, the paper's
  tf) replanned every T_r (``--replan-period``, default 1 s) to the end of the mission, instead of the paper's single
  fixed final time (a 600 s fixed tf would be one plan stretched over ten minutes);
  ``--horizon fixed`` keeps the paper's;
* a :class:`sim.resources.ResourceSampler` samples every daemon and the runner itself
  every ``--sample-period`` simulated seconds of the mission: RSS and high-water mark
  (``/proc/<pid>/status``), CPU time (``/proc/<pid>/stat``) in all and per thread group
  (Zenoh's named runtime threads apart from Python's), the 1-minute load average.

Files in ``--out`` (besides those of ``cg-sim run``): ``resources.jsonl`` (one line per
sample, flushed as it is taken: a run stopped early, by Ctrl-C or an error, keeps what it
recorded), ``resources.json`` (the summary of :func:`sim.resources.summarize`: RSS first /
last / max, the least-squares memory growth in MB per simulated minute with its standard
error, CPU seconds per simulated second and CPU share of one core per process; the run's
config and record when it completed; wall time; load), ``resources.png`` (RSS and CPU
share over simulated time, one line per process).  ``cg-sim soak --report DIR`` rebuilds
the last two from ``DIR/resources.jsonl`` (e.g. after a run was killed).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from flight.cli import int_at_least, positive_float
from flight.link import FlightError
from sim.faults import fault_arg
from sim.resources import ResourceSampler, plot, read_samples, summarize
from sim.runner import RunConfig, RunError, SitlRun, _bar, _config_dict, _jsonable

__all__ = ["soak", "report", "register"]

log = logging.getLogger(__name__)

#: samples within this much simulated time of the mission's start are left out of the
#: memory-growth fit (the first solves build and warm up the CasADi / IPOPT structures)
WARMUP_S = 30.0


def _daemon_stats(out: Path, ids) -> dict:
    """Each daemon's own CPU split (``--stats-out``: cpu.loop_ms, cpu.solver_ms, total)."""
    res = {}
    for vid in ids:
        try:
            d = json.loads((out / f"daemon{vid}.json").read_text())
        except (OSError, ValueError):
            continue
        c = d.get("counters", {})
        res[f"daemon{vid}"] = {"cpu_s": d.get("cpu_s"), "wall_s": d.get("wall_s"),
                               "loop_cpu_s": c.get("cpu.loop_ms", 0) / 1e3,
                               "solver_cpu_s": c.get("cpu.solver_ms", 0) / 1e3,
                               "solves": c.get("solve.submitted", 0),
                               "accepted": c.get("solve.accepted", 0),
                               "ticks": c.get("tick.count", 0),
                               "peer_timeouts": c.get("lockstep.peer_timeout", 0)}
    return res


def report(out: str | Path, extra: dict | None = None, warmup_s: float = WARMUP_S) -> dict:
    """Write ``resources.json`` and ``resources.png`` of ``out/resources.jsonl``; return the
    summary (``extra`` is merged into the JSON)."""
    out = Path(out)
    if not (out / "resources.jsonl").is_file():
        raise ValueError(f"no resources.jsonl in {out}")
    header, samples = read_samples(out / "resources.jsonl")
    summary = summarize(samples, warmup_s=warmup_s)
    data = {"header": header, "n_samples": len(samples),
            "t_sim_last_s": samples[-1]["t_sim_s"] if samples else None,
            "wall_last_s": samples[-1]["wall_s"] if samples else None,
            "load1": [s["load1"] for s in samples], "warmup_s": warmup_s,
            "processes": summary, **(extra or {})}
    (out / "resources.json").write_text(json.dumps(_jsonable(data), indent=1))
    if samples:
        plot(samples, out / "resources.png",
             f"{header.get('robots', '?')} vehicles, lockstep, per process")
    return data


class _MissionProfile:
    """``--profile``: wall time of the runner's mission loop by part (the barrier wait per
    clock step, the physics with the taps, MuJoCo alone, the radio, the taps' lockstep
    waits), by wrapping those methods of one :class:`SitlRun` (instrumentation only: no
    input of the run changes)."""

    def __init__(self, run: SitlRun) -> None:
        self.run = run
        self.total: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.steps: list[tuple[int, float]] = []     # (clock step, barrier wait wall s)
        self.mission_wall_s = 0.0
        orig_start, orig_handover, orig_mission = run._start, run._handover, run._mission

        def start(*a):
            orig_start(*a)
            self._wrap(run, "_step", "physics_with_taps")
            self._wrap(run.fleet, "step", "mujoco")
            for tap in run.taps:
                self._wrap(tap, "wait_daemon", "tap_wait_daemon")
            wait_all = run.barrier.wait_all

            def timed_wait(step, *a, **k):
                t0 = time.perf_counter()
                try:
                    return wait_all(step, *a, **k)
                finally:
                    dt = time.perf_counter() - t0
                    self.steps.append((step, dt))
                    self._add("barrier_wait", dt)
            run.barrier.wait_all = timed_wait

        def handover(*a):
            orig_handover(*a)
            self._wrap(run.radio, "sample", "radio")
            self._wrap(run.clock, "publish", "clock_publish")

        def mission():
            t0 = time.monotonic()
            try:
                orig_mission()
            finally:
                self.mission_wall_s = time.monotonic() - t0
        run._start, run._handover, run._mission = start, handover, mission

    def _add(self, key: str, dt: float) -> None:
        self.total[key] = self.total.get(key, 0.0) + dt
        self.calls[key] = self.calls.get(key, 0) + 1

    def _wrap(self, obj, name: str, key: str) -> None:
        f = getattr(obj, name)

        def w(*a, **k):
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                if self.run.phase == "mission":
                    self._add(key, time.perf_counter() - t0)
        setattr(obj, name, w)

    def summary(self) -> dict:
        waits = sorted(dt for _, dt in self.steps)
        slow = [dt for dt in waits if dt > 0.3]
        fast = [dt for dt in waits if dt <= 0.3]
        return {"mission_wall_s": self.mission_wall_s, "steps": len(waits),
                "parts_wall_s": {k: round(v, 3) for k, v in self.total.items()},
                "parts_calls": dict(self.calls),
                "steps_over_0.3s": len(slow), "steps_over_0.3s_wall_s": round(sum(slow), 3),
                "other_steps_wall_s": round(sum(fast), 3),
                "other_steps_median_s": round(fast[len(fast) // 2], 4) if fast else None,
                "barrier_wait_per_step_s": [[k, round(dt, 4)] for k, dt in self.steps]}


def soak(cfg: RunConfig, period_s: float = 5.0, progress=None, profile: bool = False) -> dict:
    """Run ``cfg`` with the sampler; return the report (the run's record in ``record`` if it
    completed, ``status`` otherwise).  Exceptions of the run propagate after the report is
    written."""
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run = SitlRun(cfg, progress)
    prof = _MissionProfile(run) if profile else None
    me = os.getpid()

    def procs() -> dict[str, int]:
        d = {"runner": me}
        for p in list(run.daemons):
            if p.proc.returncode is None:
                d[f"daemon{p.vehicle_id}"] = p.proc.pid
        return d

    def mission_time():
        th, fleet = run.t_handover, run.fleet
        if th is None or fleet is None or run.phase != "mission":
            return None
        return fleet.world.time_s - th

    sampler = ResourceSampler(out / "resources.jsonl", procs, period_s,
                              meta={"robots": cfg.n_robots, "duration_s": cfg.duration_s,
                                    "faults": _config_dict(cfg)["faults"]})
    sampler.watch(mission_time)
    wall0, load0 = time.monotonic(), os.getloadavg()
    status, record = "completed", None
    try:
        res = run.run()
        record = res.record
    except KeyboardInterrupt:
        status = "interrupted"
        raise
    except Exception as exc:
        status = f"error: {exc}"
        raise
    finally:
        sampler.close()
        extra = {"status": status, "config": _config_dict(cfg), "wall_s": time.monotonic() - wall0,
                 "load_at_start": load0, "load_at_end": os.getloadavg(),
                 "daemon_stats": _daemon_stats(out, run.ids), "record": record}
        if prof is not None:
            extra["profile"] = prof.summary()
        data = report(out, extra)
    return data


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "soak", help="long lockstep SITL run with faults; memory and CPU of every daemon",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, default=8, help="number of vehicles, 2..8 (default 8)")
    p.add_argument("--duration", type=positive_float, default=600.0,
                   help="mission length, simulated s (default 600)")
    p.add_argument("--sample-period", type=positive_float, default=5.0,
                   help="simulated s between resource samples (default 5)")
    p.add_argument("--horizon", default="15",
                   help="receding planning horizon in s (default 15), or 'fixed' for the "
                        "paper's fixed final time tf = --duration")
    p.add_argument("--replan-period", type=positive_float, default=RunConfig.replan_period_s,
                   help="T_r: seconds between replans (default %(default)s; the paper's "
                        "experiments in docs/results.md replan every 3 s)")
    p.add_argument("--plan-max-age", type=positive_float, default=RunConfig.plan_max_age_s,
                   help="safety.plan_max_age_s of every daemon: a plan older than this is "
                        "not flown (default %(default)s s; keep it above 2 T_r, so that one "
                        "failed solve does not expire the plan in force)")
    p.add_argument("--takeoff-alt", type=positive_float, default=5.0,
                   help="hover height before the hand-over, m (default 5)")
    p.add_argument("--metric", choices=("same", "trace"), default="same")
    p.add_argument("--seed", type=int_at_least(0), default=0)
    p.add_argument("--out", default="out/soak", help="output directory (default out/soak)")
    p.add_argument("--fault", type=fault_arg, action="append", default=[], metavar="SPEC",
                   help="a fault, as for cg-sim run --fault (repeatable)")
    p.add_argument("--stall-timeout", type=positive_float, default=600.0,
                   help="wall s a daemon may take to acknowledge a tick before the run ends "
                        "with an error (default 600: eight daemons' cold solves, each retried "
                        "once when infeasible and capped at 30 s, took > 60 s at load 10-15)")
    p.add_argument("--profile", action="store_true",
                   help="also time the runner's mission loop by part and the barrier wait of "
                        "every clock step (resources.json, 'profile')")
    p.add_argument("--report", metavar="DIR",
                   help="only rebuild DIR/resources.json and .png from DIR/resources.jsonl")
    p.add_argument("--log-level", default="WARNING")
    p.add_argument("--daemon-log-level", default="WARNING")
    p.set_defaults(func=_main)


def _print_summary(data: dict) -> None:
    print(f"{data['n_samples']} samples, mission time up to {data['t_sim_last_s']} s, "
          f"wall {data.get('wall_s') or data['wall_last_s']:.0f} s; status "
          f"{data.get('status', 'report')}")
    print("process    RSS first -> last (max) MB   growth MB/sim-min (+-se, n)   "
          "CPU s/sim-s   CPU share")
    for name, s in data["processes"].items():
        if s is None:
            continue
        f = s["rss_fit"]
        fit = "-" if f is None else f"{f['mb_per_sim_min']:+.3f} (+-{f['se']:.3f}, {f['n']})"
        print(f"{name:10s} {s['rss_first_mb']:7.1f} -> {s['rss_last_mb']:7.1f} "
              f"({s['rss_max_mb']:7.1f})   {fit:28s}  {s['cpu_s_per_sim_s'] or 0:8.3f}   "
              f"{s['cpu_share'] or 0:6.3f}")


def _print_daemon_stats(data: dict) -> None:
    for name, d in sorted((data.get("daemon_stats") or {}).items()):
        print(f"{name}: own CPU {d['cpu_s'] or 0:.1f} s, solver {d['solver_cpu_s']:.1f} s in "
              f"{d['solves']} solves ({d['accepted']} accepted), loop {d['loop_cpu_s']:.1f} s "
              f"in {d['ticks']} ticks")


def _main(args) -> int:
    if args.report:
        data = report(args.report)
        _print_summary(data)
        return 0
    signal.signal(signal.SIGINT, signal.default_int_handler)   # as cg-sim run (Ctrl-C)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("planner.peers.bus").setLevel(logging.ERROR)
    logging.getLogger("sim.autopilot").setLevel(logging.ERROR)
    if args.horizon == "fixed":
        horizon = {"horizon_mode": "fixed_tf"}
    else:
        horizon = {"horizon_mode": "receding", "receding_horizon_s": positive_float(args.horizon)}
    cfg = RunConfig(n_robots=args.robots, duration_s=args.duration, metric=args.metric,
                    seed=args.seed, out_dir=args.out, takeoff_alt_m=args.takeoff_alt,
                    daemon_log_level=str(args.daemon_log_level).upper(),
                    faults=tuple(args.fault), stall_timeout_s=args.stall_timeout,
                    replan_period_s=args.replan_period, plan_max_age_s=args.plan_max_age,
                    **horizon)
    sys.stderr.write(f"cg-sim soak: {cfg.n_robots} vehicles, {cfg.duration_s:g} s, "
                     f"{len(cfg.faults)} faults, samples every {args.sample_period:g} s, "
                     f"output in {cfg.out_dir}\n")
    try:
        data = soak(cfg, args.sample_period, _bar(sys.stderr), profile=args.profile)
    except (RunError, FlightError, OSError) as exc:
        sys.stderr.write(f"\ncg-sim soak: error: {exc}\n")
        _print_summary(json.loads((Path(cfg.out_dir) / "resources.json").read_text()))
        return 1
    except KeyboardInterrupt:
        sys.stderr.write("\ncg-sim soak: interrupted; every daemon stopped; what was sampled "
                         "is in resources.json, what was recorded in recording.npz (complete "
                         "False)\n")
        _print_summary(json.loads((Path(cfg.out_dir) / "resources.json").read_text()))
        return 130
    sys.stderr.write("\n")
    _print_summary(data)
    _print_daemon_stats(data)
    if "profile" in data:
        pr = data["profile"]
        print(f"mission loop {pr['mission_wall_s']:.1f} s wall, {pr['steps']} clock steps: "
              f"{pr['steps_over_0.3s']} waited > 0.3 s at the barrier ({pr['steps_over_0.3s_wall_s']:.1f} s), "
              f"the others {pr['other_steps_wall_s']:.1f} s (median {pr['other_steps_median_s']} s)")
        print("  " + ", ".join(f"{k} {v:.2f} s" for k, v in pr["parts_wall_s"].items()))
    for f in ("resources.jsonl", "resources.json", "resources.png"):
        print(f"wrote {Path(cfg.out_dir) / f}")
    return 0
