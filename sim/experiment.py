"""`cg-sim experiment`: Monte Carlo reproduction of the paper's Tables I and III.

Protocol (Section VI): fixed initial configurations with a connected sensing graph x random
initial-guess paths x EKF initial conditions drawn from N(x(t0), P0).  For each
(configuration, path, metric) the closed loop (EKF + online replanning over the shrinking
horizon [t, tf]) is flown once, with the first initial condition; the executed trajectory is
then run by the EKF with every initial condition and fresh range noise ("each trajectory is
executed 10 times with a different initial condition for the EKF").  The random baseline
executes the initial guesses with the sensing graph taken as fully connected.

Reported per metric: the mean of lambda_max(P(tf)), trace(P(tf)) and the RMSE of x(tf)
(SI units, positions and yaw together, as the paper), with standard errors, beside the
paper's values, and the ratios to random.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict, dataclass, replace

import numpy as np

from flight.cli import int_at_least
from planner import optimize as op
from planner.model import (D_UP_M, is_connected, leader_frame_state, propagate_global,
                           rigidity_eigenvalue, rot_z, sensing_graph)
from planner.spline import InputSpline
from sim.kinematic import METRICS, EpisodeConfig, experiment_planner, plan_episode, replay

__all__ = ["Protocol", "initial_configurations", "random_paths", "run_protocol", "summarize",
           "markdown_table", "register", "task_inputs", "refly"]

log = logging.getLogger(__name__)

P0_DIAG = np.array([0.4, 0.4, 0.4, 0.3])     # paper: 0.4 m^2 per position axis, 0.3 rad^2 yaw

PAPER = {
    3: {"random": (0.091548, 0.12742, 0.1286), "lambda_min": (0.011747, 0.017749, 0.0362),
        "same": (0.019641, 0.023787, 0.0466)},
    8: {"random": (0.028253, 0.041103, 0.0621), "lambda_min": (0.00082939, 0.0027855, 0.0052),
        "same": (0.0087442, 0.015267, 0.0249), "trace": (0.023022, 0.029117, 0.0513)},
}


@dataclass(frozen=True)
class Protocol:
    """The Monte Carlo protocol; defaults are the paper's 3-robot values."""

    n_robots: int = 3
    n_configs: int = 4
    n_paths: int = 10
    n_inits: int = 10
    metrics: tuple[str, ...] = ("random", "lambda_min", "same", "trace")
    seed: int = 0
    vz_scale: float = 0.2       # vertical control points drawn in +-0.2 (not in the paper)
    episode: EpisodeConfig = EpisodeConfig()

    def __post_init__(self) -> None:
        for name in ("n_robots", "n_configs", "n_paths", "n_inits"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"{name}: must be a positive integer, got {v!r}")
        if self.n_robots < 2:
            raise ValueError("n_robots: need at least 2 robots")
        if self.n_configs > 4:
            raise ValueError("n_configs: at most 4 fixed configurations")
        bad = [m for m in self.metrics if m not in METRICS]
        if bad or not self.metrics:
            raise ValueError(f"metrics: expected a subset of {METRICS}, got {self.metrics}")

    @classmethod
    def paper(cls, n_robots: int, **overrides) -> "Protocol":
        """The paper's setting: N = 6, r = 0.3 Ts for 3 robots; N = 8, r = 0.1 Ts for 8."""
        if n_robots == 8:
            ep = EpisodeConfig(range_var_factor=0.1, planner=experiment_planner(n_ctrl=8))
        else:
            ep = EpisodeConfig()
        return cls(n_robots=n_robots, episode=overrides.pop("episode", ep), **overrides)


_FIXED_3 = [
    # (x, y, z, yaw) of robots 1 (leader), 2, 3; every follower within Du of the leader
    [[0, 0, 0, 0], [3.0, 0.0, 0.0, 1.57], [0.0, 3.0, 0.0, -1.57]],
    [[0, 0, 0, 0], [4.0, 0.0, 0.0, 3.14], [-4.0, 0.0, 0.0, 0.5]],
    [[0, 0, 0, 0], [4.0, 0.0, 0.5, 2.0], [2.0, 3.46, -0.5, -2.0]],
    [[0, 0, 0, 0], [2.0, -1.0, 0.0, 1.0], [1.5, 2.0, 0.3, -1.0]],
]


def initial_configurations(n_robots: int, n_configs: int = 4) -> list[np.ndarray]:
    """Fixed initial configurations (N, 4) with a connected initial sensing graph.

    3 robots: the four hand-made ones above.  Otherwise: seeded random placements, each new
    robot 2-4.5 m from an earlier one and >= 1.5 m from all, re-drawn until connected.
    """
    if n_robots == 3:
        return [np.array(c, dtype=float) for c in _FIXED_3[:n_configs]]
    out = []
    for k in range(n_configs):
        rng = np.random.default_rng(1000 + k)
        while True:
            q = np.zeros((n_robots, 4))
            for i in range(1, n_robots):
                for _ in range(1000):
                    base = q[rng.integers(0, i), :3]
                    r, a = rng.uniform(2.0, 4.5), rng.uniform(-np.pi, np.pi)
                    cand = base + np.array([r * np.cos(a), r * np.sin(a), rng.uniform(-0.5, 0.5)])
                    if np.all(np.linalg.norm(q[:i, :3] - cand, axis=1) >= 1.5):
                        break
                q[i, :3] = cand
                q[i, 3] = rng.uniform(-np.pi, np.pi)
            if is_connected(sensing_graph(q[:, :3], D_UP_M)):
                out.append(q)
                break
    return out


def random_paths(rng, n_robots: int, cfg: EpisodeConfig, vz_scale: float) -> list[InputSpline]:
    """Random initial-guess inputs: control points uniform in the input box (vz scaled)."""
    pc = cfg.planner
    plans = []
    for _ in range(n_robots):
        c = rng.uniform(pc.u_low, pc.u_up, size=(4, pc.n_ctrl))
        c[2] *= vz_scale
        plans.append(InputSpline(0.0, cfg.tf_s, c, pc.degree))
    return plans


def task_inputs(proto: Protocol, ci: int, pi: int, metric: str):
    """The seeded inputs of one (configuration, path, metric) task: (q0, initial plans, EKF
    initial conditions, noise generator), as every run of the protocol draws them."""
    q0 = initial_configurations(proto.n_robots, proto.n_configs)[ci]
    path_rng = np.random.default_rng([proto.seed, ci, pi])
    plans = random_paths(path_rng, proto.n_robots, proto.episode, proto.vz_scale)
    x_true0 = leader_frame_state(q0)
    init_rng = np.random.default_rng([proto.seed, ci, pi, 7])
    inits = [x_true0 + init_rng.normal(size=x_true0.shape) * np.sqrt(P0_DIAG)
             for _ in range(proto.n_inits)]
    noise_rng = np.random.default_rng([proto.seed, ci, pi, METRICS.index(metric)])
    return q0, plans, inits, noise_rng


def refly(proto: Protocol, ci: int, pi: int, metric: str):
    """Re-fly one task's closed loop (optimized metrics) with ``plan_episode``'s diagnostics.

    Returns (PlannedEpisode, diagnostics).  Deterministic for a fixed BLAS thread count
    (``cg-sim`` sets one thread; other counts change the last bits and the closed loop is
    chaotic) and as long as no solve hits the wall cap.
    """
    if metric == "random":
        raise ValueError("refly: the random baseline has no closed loop")
    q0, plans, inits, noise_rng = task_inputs(proto, ci, pi, metric)
    diag: dict = {}
    return plan_episode(q0, plans, metric, inits[0], noise_rng, proto.episode, diag), diag


def _task(args):
    """One (configuration, path, metric): plan once, replay with every initial condition."""
    proto, ci, pi, metric = args
    q0, plans, inits, noise_rng = task_inputs(proto, ci, pi, metric)
    start = time.perf_counter()
    if metric == "random":
        k = proto.episode.n_steps
        ts = proto.episode.ts_s
        inputs = np.stack([p.evaluate_clamped((np.arange(k) + 0.5) * ts) for p in plans], axis=1)
        planned = None
    else:
        planned = plan_episode(q0, plans, metric, inits[0], noise_rng, proto.episode)
        inputs = planned.inputs
    plan_s = time.perf_counter() - start
    true = propagate_global(q0, inputs, proto.episode.ts_s)
    n = proto.n_robots
    iu = np.triu_indices(n, 1)
    dist = np.linalg.norm(true[:, :, None, :3] - true[:, None, :, :3], axis=-1)[:, iu[0], iu[1]]
    rig = np.array([rigidity_eigenvalue(true[k, :, :3]) for k in range(0, true.shape[0], 5)])
    solve = np.array(planned.solve_times_s if planned else [])
    records, series = [], None
    for mi, x0 in enumerate(inits):
        rep = replay(q0, inputs, x0, noise_rng, proto.episode, fully_connected=metric == "random")
        records.append({
            "configuration": ci, "path": pi, "init": mi, "metric": metric,
            "lambda_max_P_tf": rep.lambda_max_p, "trace_P_tf": rep.trace_p, "rmse": rep.rmse,
            "nees": rep.nees,
            "solve_time_median_s": float(np.median(solve)) if solve.size else None,
            "solve_time_p90_s": float(np.percentile(solve, 90)) if solve.size else None,
            "solve_time_max_s": float(solve.max()) if solve.size else None,
            "n_solves": int(solve.size),
            "solve_status": planned.solve_status if planned else {},
            "min_distance_m": float(dist.min()), "min_rigidity_eigenvalue": float(rig.min()),
            "plan_wall_s": plan_s,
            "guard": dict(planned.guard_events) if planned else {},
            "connectivity": dict(planned.connectivity) if planned else {},
        })
        if mi == 0:
            series = {"true": true, "x_hat": rep.x_hat, "lambda_max_p_t": rep.lambda_max_p_t,
                      "rigidity": rig}
    return (ci, pi, metric), records, series


def run_protocol(proto: Protocol, jobs: int = 1, progress=None):
    """Run every task; returns (records, series of configuration 0 / path 0 per metric)."""
    tasks = [(proto, ci, pi, m) for ci in range(proto.n_configs) for pi in range(proto.n_paths)
             for m in proto.metrics]
    records, series = [], {}

    def collect(results):
        nonlocal records
        for done, (key, recs, ser) in enumerate(results, start=1):
            records += recs
            if key[0] == 0 and key[1] == 0:
                series[key[2]] = ser
            if progress:
                progress(done, len(tasks))
    if jobs > 1:
        ctx = mp.get_context("fork" if sys.platform != "win32" else "spawn")
        with ctx.Pool(jobs) as pool:
            collect(pool.imap_unordered(_task, tasks))
    else:
        collect(map(_task, tasks))
    records.sort(key=lambda r: (r["configuration"], r["path"], r["init"], METRICS.index(r["metric"])))
    return records, series


def summarize(records, metrics) -> dict:
    out = {}
    for m in metrics:
        rows = [r for r in records if r["metric"] == m]
        if not rows:
            continue
        entry = {"runs": len(rows)}
        for key in ("lambda_max_P_tf", "trace_P_tf", "rmse", "nees", "min_distance_m",
                    "min_rigidity_eigenvalue"):
            v = np.array([r[key] for r in rows], dtype=float)
            entry[key] = {"mean": float(v.mean()),
                          "stderr": float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else 0.0,
                          "median": float(np.median(v)), "min": float(v.min())}
        st = [r["solve_time_median_s"] for r in rows if r["solve_time_median_s"] is not None]
        entry["solve_time_median_s"] = float(np.median(st)) if st else None
        out[m] = entry
    if "random" in out:
        base = out["random"]
        for m, e in out.items():
            e["ratio_random_over"] = {k: base[k]["mean"] / e[k]["mean"]
                                      for k in ("lambda_max_P_tf", "trace_P_tf", "rmse")}
    return out


def markdown_table(summary: dict, n_robots: int) -> str:
    paper = PAPER.get(n_robots, {})
    lines = ["| metric | runs | lambda_max(P_tf) | trace(P_tf) | RMSE | random/metric (lmax, tr, RMSE) "
             "| paper lambda_max / trace / RMSE | paper ratio lmax | min dist [m] |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m, e in summary.items():
        def fmt(k):
            return f"{e[k]['mean']:.4g} ± {e[k]['stderr']:.2g}"
        ratio = e.get("ratio_random_over", {})
        rt = ", ".join(f"{ratio[k]:.2f}" for k in ("lambda_max_P_tf", "trace_P_tf", "rmse")) \
            if ratio else "-"
        pv = paper.get(m)
        pr = paper.get("random")
        ptxt = " / ".join(f"{v:.4g}" for v in pv) if pv else "-"
        pratio = f"{pr[0] / pv[0]:.1f}" if pv and pr else "-"
        lines.append(f"| {m} | {e['runs']} | {fmt('lambda_max_P_tf')} | {fmt('trace_P_tf')} | "
                     f"{fmt('rmse')} | {rt} | {ptxt} | {pratio} | {e['min_distance_m']['min']:.2f} |")
    return "\n".join(lines)


def write_plots(series: dict, proto: Protocol, out_dir: str) -> list[str]:
    """PNG plots of configuration 0 / path 0 / first initial condition, per metric."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(out_dir, exist_ok=True)
    files = []
    ts = proto.episode.ts_s
    metrics = [m for m in proto.metrics if m in series]
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.5 * len(metrics), 4.2), squeeze=False)
    for ax, m in zip(axes[0], metrics):
        true, x_hat = series[m]["true"], series[m]["x_hat"]
        lead = true[:, 0]
        est = lead[:, None, :3] + np.einsum("kab,knb->kna", rot_z(lead[:, 3]), x_hat[:, :, :3])
        for i in range(true.shape[1]):
            line, = ax.plot(true[:, i, 0], true[:, i, 1], lw=1.5,
                            color="k" if i == 0 else f"C{i}", label=f"robot {i + 1}" + (" (leader)" if i == 0 else ""))
            ax.plot(true[0, i, 0], true[0, i, 1], "o", color=line.get_color())
            if i > 0:
                ax.plot(est[:, i - 1, 0], est[:, i - 1, 1], ":", color=line.get_color())
        ax.set_title(f"{m}: true (solid), estimated (dotted)")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.axis("equal")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    files.append(os.path.join(out_dir, "trajectories.png"))
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    for key, ylabel, name, step in (("lambda_max_p_t", "lambda_max(P(t))", "lambda_max_P.png", 1),
                                    ("rigidity", "rigidity eigenvalue", "rigidity.png", 5)):
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for m in metrics:
            v = series[m][key]
            ax.plot(np.arange(v.size) * ts * step, v, label=m)
        ax.set_yscale("log" if key == "lambda_max_p_t" else "linear")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(ylabel)
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        files.append(os.path.join(out_dir, name))
        fig.savefig(files[-1], dpi=110)
        plt.close(fig)
    return files


def _progress(stream):
    start = time.perf_counter()

    def show(done, total):
        width = 30
        fill = int(width * done / total)
        elapsed = time.perf_counter() - start
        eta = elapsed / done * (total - done) if done else 0.0
        stream.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {done}/{total} tasks "
                     f"{elapsed:6.0f} s elapsed, ~{eta:4.0f} s left")
        if done == total:
            stream.write("\n")
        stream.flush()
    return show


def _metrics_arg(text: str) -> tuple[str, ...]:
    items = tuple(t.strip() for t in text.split(",") if t.strip())
    bad = [m for m in items if m not in METRICS]
    if bad or not items:
        raise argparse.ArgumentTypeError(f"expected a comma list of {', '.join(METRICS)}")
    return items


def register(sub) -> None:
    p = sub.add_parser("experiment", help="Monte Carlo reproduction of the paper's tables",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--robots", type=int, choices=(3, 8), default=3)
    p.add_argument("--metrics", type=_metrics_arg, default=None,
                   help="comma list of random,lambda_min,same,trace (default: all)")
    p.add_argument("--configs", type=int_at_least(1), default=4)
    p.add_argument("--paths", type=int_at_least(1), default=10)
    p.add_argument("--inits", type=int_at_least(1), default=10)
    p.add_argument("--jobs", type=int_at_least(1), default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--replan-period", type=float, default=None, metavar="S",
                   help="replanning period T_r in s (default 3)")
    p.add_argument("--central-hessian", choices=op.CENTRAL_HESSIANS, default=None,
                   help="lambda_min's Hessian (default auto: exact for 3 robots, "
                        "limited-memory for 8; docs/results.md)")
    p.add_argument("--quick", action="store_true",
                   help="1 configuration x 3 paths x 2 initial conditions")
    p.add_argument("--json", metavar="FILE", help="write every record and the summary")
    p.add_argument("--plots", metavar="DIR", help="write PNG plots")
    p.set_defaults(func=_main)


def _main(args) -> int:
    metrics = args.metrics or ("random", "lambda_min", "same", "trace")
    configs, paths, inits = (1, 3, 2) if args.quick else (args.configs, args.paths, args.inits)
    proto = Protocol.paper(args.robots, n_configs=configs, n_paths=paths, n_inits=inits,
                           metrics=metrics, seed=args.seed)
    if args.replan_period is not None:
        if not (np.isfinite(args.replan_period) and args.replan_period > 0):
            raise ValueError("--replan-period: must be > 0")
        proto = replace(proto, episode=replace(proto.episode, replan_period_s=args.replan_period))
    if args.central_hessian is not None:
        ep = proto.episode
        proto = replace(proto, episode=replace(ep, planner=replace(
            ep.planner, central_hessian=args.central_hessian)))
    logging.getLogger("planner.optimize").setLevel(logging.ERROR)
    sys.stderr.write(f"cg-sim experiment: {args.robots} robots, {configs} configurations x "
                     f"{paths} paths x {inits} initial conditions, metrics {', '.join(metrics)}, "
                     f"{args.jobs} job(s)\n")
    start = time.perf_counter()
    records, series = run_protocol(proto, args.jobs, _progress(sys.stderr))
    summary = summarize(records, metrics)
    print(markdown_table(summary, args.robots))
    print(f"\n{len(records)} runs in {time.perf_counter() - start:.0f} s; Ts = "
          f"{proto.episode.ts_s} s, r = {proto.episode.range_var_factor} Ts m^2, T_r = "
          f"{proto.episode.replan_period_s} s, K = {proto.episode.planner.n_steps}, "
          f"N = {proto.episode.planner.n_ctrl}, yl = {proto.episode.planner.collision_m} m")
    if args.json:
        payload = {"protocol": _jsonable(asdict(proto)), "summary": summary, "records": records}
        with open(args.json, "w") as fh:
            json.dump(payload, fh, indent=1)
    if args.plots:
        for f in write_plots(series, proto, args.plots):
            print(f"plot: {f}")
    return 0


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj
