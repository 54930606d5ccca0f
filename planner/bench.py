"""`cg-planner bench`: speed of the planner core (issues 2 and 4, "Speed").

    cg-planner bench                      # Markdown tables on stdout
    cg-planner bench --json out.json      # the same figures as JSON too
    cg-planner bench --json -             # JSON on stdout, tables on stderr
    cg-planner bench --quick --only gramian,metric   # a smoke run

Sections (``--only``):

* ``gramian``: :func:`planner.gramian.constructability_gramian` for 3 and 8 robots over 300
  steps of 0.05 s, with the prior;
* ``metric``: one numeric evaluation of a follower's SAME term (its ``objective_fn``) and of
  its gradient with respect to its control points, with 2 and 7 neighbours;
* ``local``: :class:`planner.optimize.LocalPlanner` (follower, SAME) with 2 and 7 neighbours,
  cold (fresh planner, zero and random initial guesses) and warm (receding re-solves: advance
  1 s along the plans, re-express everything in the leader's new frame, re-solve over the
  shrunk horizon with ``warm=True``);
* ``central``: :class:`planner.optimize.CentralPlanner`, lambda_min, cold and warm; 3 robots
  (``--central-robots 8``), its Hessian as ``--central-hessian`` says (default auto);
* ``baseline``: the same local problems solved by scipy SLSQP on the control points only, with
  finite-difference gradients, single shooting, the same bounds and the same collision and
  connectivity samples evaluated numerically; compared with the cold CasADi/IPOPT solve from
  the same initial guess.

Scenarios follow the paper's Section VI: leader at the origin, followers 2-5 m apart (3
robots) or within 3 m of the centroid and >= 2 m apart (8 robots: every pair within Dl..Du
reach), random smooth neighbour plans with |u| <= 1, P0 = diag(0.4, 0.4, 0.4, 0.3), range
variance r = 0.3 Ts (0.1 Ts for 8 robots) with Ts = 0.05 s read as the continuous intensity
R = r Ts, N = 6 control points (8 for 8 robots), tf = 15 s.  Every run is seeded.

Times are wall-clock seconds of the whole public call (``solve``/``metric`` evaluation),
with the process CPU time alongside: the build machine is shared, and CPU time shows how
much of a wall time is waiting for a core.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import casadi as ca
import numpy as np
import scipy
from scipy.optimize import minimize

from planner.gramian import constructability_gramian, inverse_noise_pairs, prior_info_z
from planner.model import KAPPA, rot_z, wrap_angle
from planner.optimize import (_EVAL_KINDS, CENTRAL_HESSIANS, CentralPlanner, LocalPlanner,
                              NeighbourInfo, Objective, PlannerConfig, Role, _build_local,
                              predict_poses, spanning_tree)
from planner.spline import InputSpline

__all__ = ["register", "run", "machine_info", "Scenario", "local_scenario", "slsqp_baseline"]

SECTIONS = ("gramian", "metric", "local", "central", "baseline")

TS_S = 0.05                                 # EKF sampling period Ts
P0 = np.diag([0.4, 0.4, 0.4, 0.3])          # initial covariance (m^2, m^2, m^2, rad^2)
TF_S = 15.0                                 # fixed final time
ADVANCE_S = 1.0                             # receding re-solve: advance along the plan
WARM_CHAIN = 3                              # warm re-solves per scenario
NEIGHBOUR_SPEED = 0.5                       # random plans: control points in +-0.5 (|u| <= 1)


def _team_settings(n_robots: int) -> tuple[int, float]:
    """(control points N, discrete range variance r in m^2) of the paper for a team size."""
    return (6, 0.3 * TS_S) if n_robots <= 3 else (8, 0.1 * TS_S)


def noise_intensity(n_robots: int) -> float:
    """R = r Ts (m^2 s): the continuous intensity of a discrete variance r every Ts."""
    return _team_settings(n_robots)[1] * TS_S


# ----------------------------------------------------------------------------- machine
def machine_info() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        nproc = len(os.sched_getaffinity(0))
    except AttributeError:                       # pragma: no cover - non-Linux
        nproc = os.cpu_count()
    info = {"nproc": nproc, "cpu_model": cpu, "python": platform.python_version(),
            "casadi": ca.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "platform": platform.platform(), "loadavg_start": list(os.getloadavg())}
    try:
        root = Path(__file__).resolve().parent.parent
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--",
                                "planner/optimize.py", "planner/gramian.py",
                                "planner/metrics.py", "planner/model.py", "planner/spline.py"],
                               capture_output=True, text=True, timeout=5).stdout
        info["git_head"] = head or None
        info["planner_core_modified"] = [ln[3:] for ln in dirty.splitlines() if ln.strip()]
    except (OSError, subprocess.SubprocessError):
        info["git_head"] = None
    return info


# ----------------------------------------------------------------------------- stats
def _stats(times) -> dict:
    t = np.asarray([x for x in times if np.isfinite(x)], dtype=float)
    if t.size == 0:
        return {"n": 0, "median_s": float("nan"), "p90_s": float("nan"),
                "min_s": float("nan"), "max_s": float("nan")}
    return {"n": int(t.size), "median_s": float(np.median(t)),
            "p90_s": float(np.percentile(t, 90)), "min_s": float(t.min()),
            "max_s": float(t.max())}


def _timed(fn, *args, **kwargs):
    """(result, wall s, process CPU s) of one call."""
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - w0, time.process_time() - c0


# ----------------------------------------------------------------------------- scenarios
def random_formation(rng: np.random.Generator, n_robots: int) -> np.ndarray:
    """Global poses (N, 4) in the leader's frame: leader at the origin with yaw 0.

    3 robots: followers 2-5 m from the leader and from each other.  More robots: all within
    3 m of the origin (every pair <= 6 m < Du) and >= 2 m apart, z within +-0.75 m.
    """
    for _ in range(10000):
        q = np.zeros((n_robots, KAPPA))
        ok = True
        for k in range(1, n_robots):
            for _ in range(2000):
                if n_robots <= 3:
                    p = rng.uniform(-5.0, 5.0, 3)
                    p[2] = rng.uniform(-0.5, 0.5)
                else:
                    p = np.append(rng.uniform(-3.0, 3.0, 2), rng.uniform(-0.75, 0.75))
                    if np.linalg.norm(p[:2]) > 3.0:
                        continue
                d = np.linalg.norm(q[:k, :3] - p, axis=1)
                hi = 5.0 if n_robots <= 3 else 6.0
                if np.all(d >= 2.0) and np.all(d <= hi):
                    break
            else:
                ok = False
                break
            q[k, :3] = p
            q[k, 3] = rng.uniform(-np.pi, np.pi)
        if ok:
            return q
    raise RuntimeError("could not draw a formation")          # pragma: no cover


def random_plan(rng: np.random.Generator, t_start_s: float, duration_s: float, n_ctrl: int,
                amplitude: float = NEIGHBOUR_SPEED) -> InputSpline:
    """A random smooth plan (a cubic B-spline of random control points, |u| <= amplitude)."""
    return InputSpline(t_start_s, duration_s, rng.uniform(-amplitude, amplitude, (KAPPA, n_ctrl)))


def reframe(poses: np.ndarray, leader: np.ndarray) -> np.ndarray:
    """Poses (.., 4) in a fixed frame -> the frame of ``leader``'s pose (leader at the origin)."""
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    out = np.empty_like(poses)
    out[:, :3] = (poses[:, :3] - leader[:3]) @ rot_z(float(leader[3]))
    out[:, 3] = wrap_angle(poses[:, 3] - leader[3])
    return out


def advance(pose: np.ndarray, plan: InputSpline | None, t_s: float, dt_s: float) -> np.ndarray:
    """Pose after dt_s along a plan from t_s (fine ZOH steps of 0.05 s; hover without plan)."""
    n = max(1, int(round(dt_s / 0.05)))
    return predict_poses(pose, plan, t_s, dt_s, n)[-1]


@dataclass
class Scenario:
    """One local problem of a follower: everything :meth:`LocalPlanner.solve` takes."""

    cfg: PlannerConfig
    n_robots: int
    me: int                        # index of the planning follower
    poses: np.ndarray              # (N, 4) poses at t0 in the leader frame at t0
    plans: list                    # neighbours' plans (index me: unused)
    parent: dict                   # spanning tree
    t0_s: float = 0.0

    @property
    def horizon_s(self) -> float:
        return TF_S - self.t0_s

    def prior(self) -> np.ndarray:
        return prior_info_z(P0, float(self.poses[self.me, 3]))

    def neighbours(self) -> list[NeighbourInfo]:
        inv = 2.0 / noise_intensity(self.n_robots)
        out = []
        for j in range(self.n_robots):
            if j == self.me:
                continue
            tree = self.parent.get(self.me) == j or self.parent.get(j) == self.me
            out.append(NeighbourInfo(j, self.poses[j].copy(), self.plans[j], inv, tree,
                                     prior_info_z(P0, float(self.poses[j, 3])) if j else None))
        return out

    def solve_args(self):
        return (self.t0_s, self.horizon_s, self.poses[self.me].copy(), self.prior(),
                self.neighbours())

    def advanced(self, own_plan: InputSpline | None, dt_s: float = ADVANCE_S) -> "Scenario":
        """The scenario dt_s later: every robot moved along its plan, poses re-expressed in
        the leader's frame at the new instant (plans are body-frame: unchanged)."""
        moved = np.array([advance(self.poses[j], own_plan if j == self.me else self.plans[j],
                                  self.t0_s, dt_s) for j in range(self.n_robots)])
        return replace(self, poses=reframe(moved, moved[0]), t0_s=self.t0_s + dt_s)


def planner_config(n_robots: int, wall_cap_s: float) -> PlannerConfig:
    n_ctrl, _ = _team_settings(n_robots)
    return PlannerConfig(n_ctrl=n_ctrl, max_wall_time_s=wall_cap_s)


def local_scenario(rng: np.random.Generator, n_neighbours: int,
                   wall_cap_s: float = 5.0) -> Scenario:
    """A follower with ``n_neighbours`` neighbours (a team of n_neighbours + 1 robots)."""
    n = n_neighbours + 1
    cfg = planner_config(n, wall_cap_s)
    poses = random_formation(rng, n)
    parent = spanning_tree(poses[:, :3])
    me = 1 + int(np.argmin(np.linalg.norm(poses[1:, :3], axis=1)))   # a follower near the leader
    plans = [None if j == me else random_plan(rng, 0.0, TF_S, cfg.n_ctrl) for j in range(n)]
    return Scenario(cfg, n, me, poses, plans, parent)


# ----------------------------------------------------------------------------- sections
def bench_gramian(rng, repeats: int) -> list[dict]:
    rows = []
    for n in (3, 8):
        k_steps, dt = 300, 0.05
        q0 = random_formation(rng, n)
        t = np.arange(k_steps) * dt
        freq = rng.uniform(0.02, 0.25, (n, KAPPA))
        phase = rng.uniform(0, 2 * np.pi, (n, KAPPA))
        inputs = 0.8 * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None])
        prior = np.kron(np.eye(n - 1), np.linalg.inv(P0))
        kwargs = {"noise_var": noise_intensity(n), "prior_info": prior}
        constructability_gramian(q0, inputs, dt, **kwargs)                 # warm-up
        walls, cpus = [], []
        for _ in range(repeats):
            g, w, c = _timed(constructability_gramian, q0, inputs, dt, **kwargs)
            walls.append(w)
            cpus.append(c)
        rows.append({"robots": n, "steps": k_steps, "dt_s": dt, "size": int(g.shape[0]),
                     "lambda_min": float(np.linalg.eigvalsh(g)[0]),
                     "wall": _stats(walls), "cpu": _stats(cpus)})
    return rows


def _per_call(fn, args, calls: int, batches: int) -> tuple[list, list]:
    walls, cpus = [], []
    fn(*args)
    for _ in range(batches):
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(calls):
            fn(*args)
        walls.append((time.perf_counter() - w0) / calls)
        cpus.append((time.process_time() - c0) / calls)
    return walls, cpus


def bench_metric(rng, repeats: int, quick: bool) -> list[dict]:
    rows = []
    for n_nb in (2, 7):
        sc = local_scenario(rng, n_nb)
        planner = LocalPlanner(sc.cfg, Role.FOLLOWER, n_nb, Objective.SAME)
        values, _ = planner.parameters(*sc.solve_args())
        built, w_build, _ = _timed(_build_local, sc.cfg, Role.FOLLOWER, n_nb, Objective.SAME)
        p_num = ca.DM(built.params.pack(values))
        c_num = ca.DM(random_plan(rng, 0.0, TF_S, sc.cfg.n_ctrl, 1.0).control_points.ravel())
        c_sym = ca.SX.sym("c", built.n_c)
        p_sym = ca.SX.sym("p", p_num.shape[0])
        f_sym = built.objective_fn(c_sym, p_sym)
        grad_fn = ca.Function("same_grad", [c_sym, p_sym], [ca.gradient(f_sym, c_sym)])
        both_fn = ca.Function("same_val_grad", [c_sym, p_sym], [f_sym, ca.gradient(f_sym, c_sym)])
        calls = 20 if quick else 200
        row = {"neighbours": n_nb, "n_ctrl": sc.cfg.n_ctrl, "n_steps": sc.cfg.n_steps,
               "samples": sc.cfg.n_samples, "variables": built.n_c,
               "build_problem_s": w_build,
               "value": float(built.objective_fn(c_num, p_num)),
               "calls_per_batch": calls}
        for name, fn in (("eval", built.objective_fn), ("gradient", grad_fn),
                         ("eval_and_gradient", both_fn)):
            w, c = _per_call(fn, (c_num, p_num), calls, repeats)
            row[name] = {"wall": _stats(w), "cpu": _stats(c), "sx_nodes": int(fn.n_nodes())
                         if hasattr(fn, "n_nodes") else None}
        # cross-check the gradient against central differences (a benchmark of a wrong
        # gradient is worthless)
        g = np.asarray(grad_fn(c_num, p_num)).ravel()
        cn = np.asarray(c_num).ravel()
        eps = 1e-6
        fd = np.array([(float(built.objective_fn(cn + eps * e, p_num))
                        - float(built.objective_fn(cn - eps * e, p_num))) / (2 * eps)
                       for e in np.eye(cn.size)])
        row["gradient_fd_rel_err"] = float(np.max(np.abs(g - fd)) / max(np.max(np.abs(fd)), 1e-300))
        rows.append(row)
    return rows


def _status_counts(results) -> dict:
    counts: dict = {}
    for r in results:
        counts[r.status.value] = counts.get(r.status.value, 0) + 1
    return counts


def _time_split(res: list) -> dict:
    """Medians over the solves of where IPOPT's time went: each CasADi function's share of
    the solve (``PlanResult.eval_wall_s``), IPOPT's own share (the rest: KKT
    factorizations, line search) and the share of iterations with a regularized KKT."""
    res = [r for r in res if r.solve_time_s > 0 and r.iterations > 0]
    if not res:
        return {}
    out = {f"{k}_share": float(np.median([r.eval_wall_s.get(k, 0.0) / r.solve_time_s
                                          for r in res])) for k in _EVAL_KINDS}
    out["ipopt_own_share"] = float(np.median(
        [1.0 - sum(r.eval_wall_s.values()) / r.solve_time_s for r in res]))
    out["per_iteration_ms"] = float(np.median([1e3 * r.solve_time_s / r.iterations for r in res]))
    out["hess_l_per_iteration_ms"] = float(np.median(
        [1e3 * r.eval_wall_s.get("hess_l", 0.0) / r.iterations for r in res]))
    out["regularized_iterations_share"] = float(np.median(
        [r.regularized_iterations / r.iterations for r in res]))
    return out


def _solve_summary(records: list) -> dict:
    """records: (PlanResult, wall, cpu)."""
    res = [r for r, _, _ in records]
    ok = [r for r in res if r.status.converged]      # the gain of converged solves only
    return {"wall": _stats([w for _, w, _ in records]), "cpu": _stats([c for _, _, c in records]),
            "ipopt_wall": _stats([r.solve_time_s for r in res]),
            "iterations_median": float(np.median([r.iterations for r in res])) if res else float("nan"),
            "iterations_max": int(max([r.iterations for r in res], default=0)),
            "status": _status_counts(res),
            "time_split": _time_split(res),
            "objective_gain_median": float(np.median([r.objective / r.objective_initial
                                                      for r in ok])) if ok else float("nan")}


def _vs_converged(cfg: PlannerConfig, n_nb: int, state, sc: Scenario, res) -> float:
    """Metric of a warm re-solve's plan over that of the same re-solve (same plan in force,
    same multipliers) run to IPOPT's full tolerance: what stopping warm re-solves at the
    acceptable level (``PlannerConfig.warm_acceptable_tol``) gives away.  NaN if either
    solve did not converge."""
    full = replace(cfg, warm_acceptable_tol=10 * cfg.tol, warm_acceptable_iter=5)
    ref = LocalPlanner(full, Role.FOLLOWER, n_nb, Objective.SAME)
    ref.current, ref._lam = state
    out = ref.solve(*sc.solve_args(), warm=True)
    if not (res.status.converged and out.status.converged):
        return float("nan")
    return float(res.objective / out.objective)


def _ratio_summary(ratios: list) -> dict:
    r = np.asarray([x for x in ratios if np.isfinite(x)])
    if not r.size:
        return {"runs": 0}
    return {"runs": int(r.size), "median": float(np.median(r)), "min": float(r.min()),
            "max": float(r.max())}


def _prime_local(sc: Scenario, n_nb: int) -> float:
    """Build the problem and both IPOPT instances (untimed in the solves); returns seconds."""
    t0 = time.perf_counter()
    built = _build_local(sc.cfg, Role.FOLLOWER, n_nb, Objective.SAME)
    built.solver(sc.cfg, False)
    built.solver(sc.cfg, True)
    return time.perf_counter() - t0


def bench_local(rng, repeats: int, wall_cap_s: float, with_baseline: bool, with_local: bool,
                baseline_repeats: int) -> tuple[list, list]:
    local_rows, base_rows = [], []
    for n_nb in (2, 7):
        scenarios = [local_scenario(rng, n_nb, wall_cap_s) for _ in range(repeats)]
        guesses = [random_plan(rng, 0.0, TF_S, scenarios[0].cfg.n_ctrl) for _ in range(repeats)]
        build_s = _prime_local(scenarios[0], n_nb)
        capped_cfg = replace(scenarios[0].cfg, max_wall_time_s=PlannerConfig().max_wall_time_s)
        if with_local:
            _build_local(capped_cfg, Role.FOLLOWER, n_nb, Objective.SAME).solver(capped_cfg, False)
        cold_zero, cold_rand, warm, capped, warm_vs_converged = [], [], [], [], []
        warm_problems = []     # (scenario, plan in force, our warm record): the baseline's
        nb_rep = min(baseline_repeats, repeats) if with_baseline else 0
        if with_local or with_baseline:
            for k_sc, (sc, guess) in enumerate(zip(scenarios, guesses)):
                lp = LocalPlanner(sc.cfg, Role.FOLLOWER, n_nb, Objective.SAME)
                rec = _timed(lp.solve, *sc.solve_args(), initial=guess, warm=False)
                cold_rand.append(rec)
                if not with_local and k_sc >= nb_rep:
                    continue
                cur, plan = sc, lp.current
                for _ in range(WARM_CHAIN):
                    if plan is None:
                        break
                    cur = cur.advanced(plan)
                    state = (lp.current, lp._lam)
                    warm.append(_timed(lp.solve, *cur.solve_args(), warm=True))
                    if with_local:
                        warm_vs_converged.append(
                            _vs_converged(sc.cfg, n_nb, state, cur, warm[-1][0]))
                    if k_sc < nb_rep:
                        warm_problems.append((cur, state[0], warm[-1]))
                    plan = lp.current
                if not with_local:
                    continue
                lz = LocalPlanner(sc.cfg, Role.FOLLOWER, n_nb, Objective.SAME)
                cold_zero.append(_timed(lz.solve, *sc.solve_args(), warm=False))
                # the same cold solve under the daemon's default cap: what a capped solve
                # yields (SolveStatus.FEASIBLE: its feasible, improving last iterate)
                lc = LocalPlanner(capped_cfg, Role.FOLLOWER, n_nb, Objective.SAME)
                res_c = lc.solve(*sc.solve_args(), initial=guess, warm=False)
                capped.append((res_c.status.value, res_c.objective / rec[0].objective
                               if res_c.plan is not None and not res_c.kept_previous
                               and rec[0].status.converged else float("nan")))
        if with_local:
            cfg = scenarios[0].cfg
            local_rows.append({
                "neighbours": n_nb, "n_ctrl": cfg.n_ctrl, "n_steps": cfg.n_steps,
                "variables": _build_local(cfg, Role.FOLLOWER, n_nb, Objective.SAME).n_c,
                "build_s": build_s, "wall_cap_s": wall_cap_s,
                "cold_zero": _solve_summary(cold_zero), "cold_random": _solve_summary(cold_rand),
                "warm": _solve_summary(warm),
                "warm_vs_converged": _ratio_summary(warm_vs_converged),
                "default_cap_cold": {
                    "status": dict(Counter(st for st, _ in capped)),
                    "metric_vs_uncapped_median": float(np.nanmedian([r for _, r in capped]))
                    if any(np.isfinite(r) for _, r in capped) else float("nan")},
                "over_default_cap": {
                    "cold": int(sum(w > PlannerConfig().max_wall_time_s
                                    for _, w, _ in cold_zero + cold_rand)),
                    "warm": int(sum(w > PlannerConfig().max_wall_time_s for _, w, _ in warm))}})
        if with_baseline:
            base = []
            for sc, guess, (ours, w_ours, c_ours) in list(zip(scenarios, guesses, cold_rand))[:nb_rep]:
                out, w, c = _timed(slsqp_baseline, sc, guess)
                base.append({**out, "wall_s": w, "cpu_s": c, "ours_wall_s": w_ours,
                             "ours_cpu_s": c_ours,
                             "ours_objective": ours.objective, "ours_status": ours.status.value,
                             "ours_iterations": ours.iterations,
                             "ours_violation_m": constraint_violation(sc, ours.plan)})
            # the receding-horizon re-solves: SLSQP from the same guess as ours (the plan
            # in force, shifted to the new horizon), against our warm-started solve
            base_warm = []
            for cur, in_force, (ours, w_ours, c_ours) in warm_problems:
                out, w, c = _timed(slsqp_baseline, cur, in_force)
                base_warm.append({"wall_s": w, "cpu_s": c, "ours_wall_s": w_ours,
                                  "ours_cpu_s": c_ours, "objective": out["objective"],
                                  "success": out["success"], "nfev": out["nfev"],
                                  "ours_objective": ours.objective})
            bw = [b["wall_s"] for b in base]
            base_rows.append({
                "warm": _baseline_comparison(base_warm) if base_warm else {"runs": []},
                "neighbours": n_nb, **_baseline_comparison(base),
                "speed_ratio_per_run_median": float(np.median(
                    np.asarray(bw) / np.asarray([b["ours_wall_s"] for b in base]))),
                "baseline_cpu": _stats([b["cpu_s"] for b in base]),
                "baseline_objective_median": float(np.median([b["objective"] for b in base])),
                "ours_objective_median": float(np.nanmedian([b["ours_objective"] for b in base])),
                "baseline_objective_time_share": float(
                    np.sum([b["objective_time_s"] for b in base]) / np.sum(bw)),
                "baseline_constraint_time_share": float(
                    np.sum([b["constraint_time_s"] for b in base]) / np.sum(bw))})
    return local_rows, base_rows


def _baseline_comparison(runs: list) -> dict:
    """SLSQP against our solve on the same problems: the fields common to the cold and the
    receding-horizon comparisons (runs: dicts with wall_s, cpu_s, ours_wall_s, ours_cpu_s,
    objective, ours_objective, success, nfev)."""
    bw, ow = [r["wall_s"] for r in runs], [r["ours_wall_s"] for r in runs]
    return {"runs": runs, "baseline_wall": _stats(bw), "ours_wall": _stats(ow),
            "speed_ratio_median": float(np.median(bw) / np.median(ow)),
            "speed_ratio_cpu_median": float(np.median([r["cpu_s"] for r in runs])
                                            / np.median([r["ours_cpu_s"] for r in runs])),
            "objective_ratio_per_run_median": float(np.nanmedian(
                [r["ours_objective"] / r["objective"] for r in runs])),
            "baseline_success": int(sum(r["success"] for r in runs)),
            "baseline_nfev_median": float(np.median([r["nfev"] for r in runs]))}


# ----------------------------------------------------------------------------- baseline
def _own_positions(sc: Scenario, ctrl_flat: np.ndarray) -> np.ndarray:
    plan = InputSpline(sc.t0_s, sc.horizon_s, ctrl_flat.reshape(KAPPA, sc.cfg.n_ctrl))
    return predict_poses(sc.poses[sc.me], plan, sc.t0_s, sc.horizon_s, sc.cfg.n_steps)[:, :3]


def _constraint_values(sc: Scenario, ctrl_flat: np.ndarray, nbr_pos: list, tree: list,
                       clear: list | None = None) -> np.ndarray:
    """Same rows as the planner's (planner.optimize): at every sample after the present
    (sample 0, which no decision changes, is left out as in the planner) and neighbour,
    ``d - (yl + clearance + L h / 4) - lb >= 0`` with the separation rule's lower bound
    ``lb`` (``PlannerConfig.collision_lower_bounds``: a pair found too close must separate),
    and on tree edges ``max(keep_within, d0 - v_edge t) - d >= 0`` (an edge found too long
    must shrink)."""
    cfg = sc.cfg
    own_all = _own_positions(sc, ctrl_flat)
    own = own_all[1:]
    h = sc.horizon_s / cfg.n_steps
    required = cfg.collision_m + cfg.max_closing_speed_m_s * h / 4.0
    t_s = 0.5 * h * np.arange(1, cfg.n_samples)
    rows = []
    for k, (pos, is_tree) in enumerate(zip(nbr_pos, tree)):
        clearance = clear[k] if clear else 0.0
        d0 = float(np.linalg.norm(own_all[0] - pos[0]))
        d = np.linalg.norm(own - pos[1:], axis=1)
        rows.append(d - required - clearance
                    - cfg.collision_lower_bounds(d0, clearance, sc.horizon_s))
        if is_tree:
            rows.append(np.maximum(cfg.keep_within_m, d0 - cfg.edge_shrink_speed_m_s * t_s) - d)
    return np.concatenate(rows)


def constraint_violation(sc: Scenario, plan: InputSpline | None) -> float:
    """Largest violation (m) of the sampled collision/connectivity rows by a plan (0: feasible)."""
    if plan is None:
        return float("nan")
    nbrs = sc.neighbours()
    pos = [predict_poses(nb.pose0, nb.plan, sc.t0_s, sc.horizon_s, sc.cfg.n_steps)[:, :3]
           for nb in nbrs]
    g = _constraint_values(sc, plan.control_points.ravel(), pos, [nb.tree_edge for nb in nbrs],
                           [float(getattr(nb, "clearance_m", 0.0)) for nb in nbrs])
    return float(max(0.0, -g.min()))


def slsqp_baseline(sc: Scenario, guess: InputSpline, max_iter: int = 200) -> dict:
    """The straightforward baseline: scipy SLSQP on the control points, FD gradients.

    Objective: -metric / metric(c0) from the built problem's ``objective_fn`` (single
    shooting, evaluated numerically); bounds: the same box; constraints: the planner's
    collision and connectivity rows at the same 2K+1 samples, evaluated in numpy with
    :func:`planner.optimize.predict_poses`.
    """
    cfg = sc.cfg
    n_nb = sc.n_robots - 1
    planner = LocalPlanner(cfg, Role.FOLLOWER, n_nb, Objective.SAME)
    values, _ = planner.parameters(*sc.solve_args())
    built = planner.built
    p = built.params.pack(values)
    fn = built.objective_fn
    c0 = np.clip(guess.resampled(sc.t0_s, sc.horizon_s, cfg.n_ctrl).control_points.ravel(),
                 cfg.u_low, cfg.u_up)
    scale = max(abs(float(fn(c0, p))), 1e-9)
    nbrs = sc.neighbours()
    nbr_pos = [predict_poses(nb.pose0, nb.plan, sc.t0_s, sc.horizon_s, cfg.n_steps)[:, :3]
               for nb in nbrs]
    tree = [nb.tree_edge for nb in nbrs]
    clear = [float(getattr(nb, "clearance_m", 0.0)) for nb in nbrs]
    counter = {"f": 0, "g": 0, "f_s": 0.0, "g_s": 0.0}

    def objective(c):
        counter["f"] += 1
        t = time.perf_counter()
        out = -float(fn(c, p)) / scale
        counter["f_s"] += time.perf_counter() - t
        return out

    def cons(c):
        counter["g"] += 1
        t = time.perf_counter()
        out = _constraint_values(sc, c, nbr_pos, tree, clear)
        counter["g_s"] += time.perf_counter() - t
        return out

    res = minimize(objective, c0, method="SLSQP",
                   bounds=[(cfg.u_low, cfg.u_up)] * c0.size,
                   constraints=[{"type": "ineq", "fun": cons}],
                   options={"maxiter": max_iter, "ftol": 1e-6})
    plan = InputSpline(sc.t0_s, sc.horizon_s, res.x.reshape(KAPPA, cfg.n_ctrl).clip(cfg.u_low, cfg.u_up))
    return {"success": bool(res.success), "message": str(res.message), "nit": int(res.nit),
            "nfev": counter["f"], "ncons": counter["g"], "objective_time_s": counter["f_s"],
            "constraint_time_s": counter["g_s"],
            "objective": float(fn(plan.control_points.ravel(), p)),
            "objective_initial": scale, "violation_m": constraint_violation(sc, plan)}


# ----------------------------------------------------------------------------- central
def bench_central(rng, repeats: int, wall_cap_s: float, n_robots: int = 3,
                  hessian: str = "auto") -> dict:
    n = n_robots
    cfg = replace(planner_config(n, wall_cap_s), central_hessian=hessian)
    inv = inverse_noise_pairs(noise_intensity(n), n)
    cold_zero, cold_rand, warm = [], [], []
    cp0 = CentralPlanner(cfg, n)
    t_build = time.perf_counter()
    cp0.built.solver(cfg, False)
    cp0.built.solver(cfg, True)
    build_s = time.perf_counter() - t_build

    def args(poses, t0):
        prior = np.zeros((KAPPA * (n - 1),) * 2)
        for i in range(1, n):
            s = slice(KAPPA * (i - 1), KAPPA * i)
            prior[s, s] = prior_info_z(P0, float(poses[i, 3]))
        parent = spanning_tree(poses[:, :3])
        return (t0, TF_S - t0, poses, prior, inv, [(p, c) for c, p in parent.items()])

    for _ in range(repeats):
        poses = random_formation(rng, n)
        guess = [random_plan(rng, 0.0, TF_S, cfg.n_ctrl) for _ in range(n)]
        cp = CentralPlanner(cfg, n)
        (res, plans), w, c = _timed(cp.solve, *args(poses, 0.0), initial=guess, warm=False)
        cold_rand.append((res, w, c))
        t0, cur = 0.0, poses
        for _ in range(WARM_CHAIN):
            if plans is None:
                break
            moved = np.array([advance(cur[j], plans[j], t0, ADVANCE_S) for j in range(n)])
            cur, t0 = reframe(moved, moved[0]), t0 + ADVANCE_S
            (res, plans), w, c = _timed(cp.solve, *args(cur, t0), warm=True)
            warm.append((res, w, c))
        cz = CentralPlanner(cfg, n)
        (res, _), w, c = _timed(cz.solve, *args(poses, 0.0), warm=False)
        cold_zero.append((res, w, c))
    return {"robots": n, "n_ctrl": cfg.n_ctrl, "n_steps": cfg.n_steps, "hessian": cp0.hessian,
            "variables": cp0.built.n_c, "build_s": build_s, "wall_cap_s": wall_cap_s,
            "cold_zero": _solve_summary(cold_zero), "cold_random": _solve_summary(cold_rand),
            "warm": _solve_summary(warm)}


# ----------------------------------------------------------------------------- report
def _ms(x) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{1e3 * x:.3g}" if x < 1e-2 \
        else f"{1e3 * x:.1f}"


def _status_str(counts: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "-"


def markdown(report: dict) -> str:
    m = report["machine"]
    out = ["# cg-planner bench", "",
           f"Machine: {m['nproc']} CPUs, {m['cpu_model']}; Python {m['python']}, casadi "
           f"{m['casadi']}, numpy {m['numpy']}, scipy {m['scipy']}; load average "
           f"{' / '.join(f'{x:.2f}' for x in m['loadavg_start'])} at start, "
           f"{' / '.join(f'{x:.2f}' for x in m.get('loadavg_end', [float('nan')] * 3))} at end "
           f"(1/5/15 min); git {m.get('git_head')}"
           + (f" with uncommitted {', '.join(m['planner_core_modified'])}"
              if m.get("planner_core_modified") else "") + ".",
           f"Settings: {report['settings']['summary']}", ""]
    if "gramian" in report:
        out += ["## constructability_gramian (300 steps of 0.05 s, with prior)", "",
                "| robots | size | median ms | p90 ms | CPU median ms | runs |",
                "| ---: | ---: | ---: | ---: | ---: | ---: |"]
        for r in report["gramian"]:
            out.append(f"| {r['robots']} | {r['size']} | {_ms(r['wall']['median_s'])} | "
                       f"{_ms(r['wall']['p90_s'])} | {_ms(r['cpu']['median_s'])} | {r['wall']['n']} |")
        out.append("")
    if "metric" in report:
        out += ["## One evaluation of a follower's SAME term (CasADi VM, numeric)", "",
                "| neighbours | N ctrl | samples | eval median ms | eval p90 ms | gradient median ms "
                "| gradient p90 ms | eval+gradient median ms | gradient vs FD rel. err |",
                "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for r in report["metric"]:
            out.append(f"| {r['neighbours']} | {r['n_ctrl']} | {r['samples']} | "
                       f"{_ms(r['eval']['wall']['median_s'])} | {_ms(r['eval']['wall']['p90_s'])} | "
                       f"{_ms(r['gradient']['wall']['median_s'])} | "
                       f"{_ms(r['gradient']['wall']['p90_s'])} | "
                       f"{_ms(r['eval_and_gradient']['wall']['median_s'])} | "
                       f"{r['gradient_fd_rel_err']:.1e} |")
        out.append("")

    def solve_rows(label, s):
        return (f"| {label} | {_ms(s['wall']['median_s'])} | {_ms(s['wall']['p90_s'])} | "
                f"{_ms(s['cpu']['median_s'])} | {s['iterations_median']:.0f} "
                f"(max {s['iterations_max']}) | {_status_str(s['status'])} | "
                f"{s['objective_gain_median']:.3g} | {s['wall']['n']} |")

    head = ["| case | median ms | p90 ms | CPU median ms | iterations median | status | "
            "metric / initial (median) | runs |",
            "| --- | ---: | ---: | ---: | ---: | --- | ---: | ---: |"]
    if "local" in report:
        out += ["## Local solves (follower, SAME; LocalPlanner.solve wall time)", ""] + head
        for r in report["local"]:
            for key, label in (("cold_zero", "cold, zero guess"), ("cold_random", "cold, random guess"),
                               ("warm", "warm re-solve (+1 s)")):
                out.append(solve_rows(f"{r['neighbours']} nbrs, {label}", r[key]))
        out.append("")
        out += ["Problem build (first use of a shape, both IPOPT instances): "
                + ", ".join(f"{r['neighbours']} neighbours {r['build_s']:.2f} s" for r in report["local"])
                + ". Solves over the planner's default 0.5 s cap: "
                + ", ".join(f"{r['neighbours']} nbrs cold {r['over_default_cap']['cold']}, "
                            f"warm {r['over_default_cap']['warm']}" for r in report["local"]) + ".",
                "The cold random-guess solves again under that cap: "
                + ", ".join(f"{r['neighbours']} nbrs {_status_str(r['default_cap_cold']['status'])}"
                            f" (metric of the plans taken / uncapped, median "
                            f"{r['default_cap_cold']['metric_vs_uncapped_median']:.2f})"
                            for r in report["local"] if "default_cap_cold" in r) + "."]
        vs = [r for r in report["local"] if r.get("warm_vs_converged", {}).get("runs")]
        if vs:
            out.append("Warm re-solves stop at IPOPT's acceptable level (warm_acceptable_tol "
                       f"{report['settings']['warm_acceptable_tol']:g}); their plans' metric "
                       "over the same re-solves run to the full tolerance: "
                       + ", ".join(f"{r['neighbours']} nbrs median "
                                   f"{r['warm_vs_converged']['median']:.4f} (min "
                                   f"{r['warm_vs_converged']['min']:.4f}, "
                                   f"{r['warm_vs_converged']['runs']} runs)" for r in vs) + ".")
        out.append("")
    split_rows = [(f"{r['neighbours']} nbrs, {label}", r[key])
                  for r in report.get("local", [])
                  for key, label in (("cold_random", "cold, random guess"), ("warm", "warm re-solve"))]
    if "central" in report:
        split_rows += [("centralized, cold, random guess", report["central"]["cold_random"]),
                       ("centralized, warm re-solve", report["central"]["warm"])]
    split_rows = [(label, s["time_split"]) for label, s in split_rows if s.get("time_split")]
    if split_rows:
        out += ["## Where a solve's time goes (medians over the solves; shares of IPOPT's wall time)",
                "", "| case | per iteration ms | Hessian | constraint Jacobian | constraints | "
                "objective + gradient | IPOPT's own (KKT factorizations, line search) | "
                "Hessian per iteration ms | iterations with a regularized KKT |",
                "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for label, t in split_rows:
            out.append(f"| {label} | {t['per_iteration_ms']:.2f} | {100 * t['hess_l_share']:.0f}% | "
                       f"{100 * t['jac_g_share']:.0f}% | {100 * t['g_share']:.0f}% | "
                       f"{100 * (t['f_share'] + t['grad_f_share']):.0f}% | "
                       f"{100 * t['ipopt_own_share']:.0f}% | {t['hess_l_per_iteration_ms']:.2f} | "
                       f"{100 * t['regularized_iterations_share']:.0f}% |")
        out.append("")
    if "central" in report:
        c = report["central"]
        out += [f"## Centralized lambda_min, {c['robots']} robots, {c['hessian']} Hessian "
                "(CentralPlanner.solve wall time)",
                ""] + head
        for key, label in (("cold_zero", "cold, zero guess"), ("cold_random", "cold, random guess"),
                           ("warm", "warm re-solve (+1 s)")):
            out.append(solve_rows(label, c[key]))
        out += ["", f"Problem build: {c['build_s']:.2f} s.", ""]
    if "baseline" in report:
        out += ["## Baseline: scipy SLSQP, finite differences, single shooting (same problem, "
                "same random initial guesses)", "",
                "| neighbours | SLSQP median ms | SLSQP p90 ms | ours (cold) median ms | "
                "speed ratio (wall / CPU) | SLSQP metric (median) | ours metric (median) | ours / SLSQP metric "
                "| SLSQP success | SLSQP f evals | SLSQP time in f / constraints | runs |",
                "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
        for r in report["baseline"]:
            out.append(f"| {r['neighbours']} | {_ms(r['baseline_wall']['median_s'])} | "
                       f"{_ms(r['baseline_wall']['p90_s'])} | {_ms(r['ours_wall']['median_s'])} | "
                       f"{r['speed_ratio_median']:.1f}x / {r['speed_ratio_cpu_median']:.1f}x | "
                       f"{r['baseline_objective_median']:.4g} | "
                       f"{r['ours_objective_median']:.4g} | {r['objective_ratio_per_run_median']:.3g} | "
                       f"{r['baseline_success']}/{len(r['runs'])} | {r['baseline_nfev_median']:.0f} | "
                       f"{100 * r['baseline_objective_time_share']:.0f}% / "
                       f"{100 * r['baseline_constraint_time_share']:.0f}% | "
                       f"{len(r['runs'])} |")
        out.append("")
        warm_rows = [r for r in report["baseline"] if r.get("warm", {}).get("runs")]
        if warm_rows:
            out += ["Receding-horizon re-solves (+1 s), SLSQP from the same shifted plan in force "
                    "as our warm-started solve:", "",
                    "| neighbours | SLSQP median ms | ours (warm) median ms | speed ratio (wall / CPU) "
                    "| ours / SLSQP metric | SLSQP success | SLSQP f evals | runs |",
                    "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
            for r in warm_rows:
                w = r["warm"]
                out.append(f"| {r['neighbours']} | {_ms(w['baseline_wall']['median_s'])} | "
                           f"{_ms(w['ours_wall']['median_s'])} | {w['speed_ratio_median']:.1f}x / "
                           f"{w['speed_ratio_cpu_median']:.1f}x | "
                           f"{w['objective_ratio_per_run_median']:.3g} | "
                           f"{w['baseline_success']}/{len(w['runs'])} | "
                           f"{w['baseline_nfev_median']:.0f} | {len(w['runs'])} |")
            out.append("")
    if report.get("targets"):
        out += ["## Targets (issue 4)", "", "| target | measured | met |", "| --- | --- | --- |"]
        for t in report["targets"]:
            out.append(f"| {t['target']} | {t['measured']} | {'yes' if t['met'] else 'NO'} |")
        out.append("")
    out.append(f"Total bench time {report['elapsed_s']:.1f} s.")
    return "\n".join(out) + "\n"


def _targets(report: dict) -> list[dict]:
    out = []
    loc = {r["neighbours"]: r for r in report.get("local", [])}
    for n_nb, limit in ((2, 0.020), (7, 0.050)):
        if n_nb in loc:
            med = loc[n_nb]["warm"]["wall"]["median_s"]
            out.append({"target": f"warm local median <= {limit * 1e3:.0f} ms, {n_nb} neighbours",
                        "measured": f"{_ms(med)} ms", "value_s": med, "met": bool(med <= limit)})
    for n_nb, r in loc.items():
        for key in ("cold_zero", "cold_random"):
            med = r[key]["wall"]["median_s"]
            out.append({"target": f"cold local median <= 400 ms, {n_nb} neighbours ({key})",
                        "measured": f"{_ms(med)} ms", "value_s": med, "met": bool(med <= 0.400)})
    if report.get("central", {}).get("robots") == 3:
        for key in ("cold_zero", "cold_random", "warm"):
            med = report["central"][key]["wall"]["median_s"]
            out.append({"target": f"centralized 3 robots median <= 1 s ({key}, "
                                  f"{report['central']['hessian']} Hessian)",
                        "measured": f"{_ms(med)} ms", "value_s": med, "met": bool(med <= 1.0)})
    for r in report.get("baseline", []):
        ratio = r["speed_ratio_median"]
        out.append({"target": f">= 10x faster than SLSQP, {r['neighbours']} neighbours (cold vs cold)",
                    "measured": f"{ratio:.1f}x", "value": ratio, "met": bool(ratio >= 10.0)})
        if r.get("warm", {}).get("runs"):
            ratio = r["warm"]["speed_ratio_median"]
            out.append({"target": f">= 10x faster than SLSQP, {r['neighbours']} neighbours "
                                  "(re-solve from the same shifted plan)",
                        "measured": f"{ratio:.1f}x", "value": ratio, "met": bool(ratio >= 10.0)})
    return out


def run(sections=SECTIONS, repeats: int = 10, quick: bool = False, seed: int = 0,
        wall_cap_s: float = 5.0, baseline_repeats: int = 5, central_repeats: int | None = None,
        central_wall_cap_s: float = 30.0, central_robots: int = 3,
        central_hessian: str = "auto") -> dict:
    """Run the selected sections; returns the JSON-ready report."""
    start = time.perf_counter()
    rng = np.random.default_rng(seed)
    report: dict = {"machine": machine_info(), "settings": {
        "seed": seed, "repeats": repeats, "quick": quick, "wall_cap_s": wall_cap_s,
        "central_wall_cap_s": central_wall_cap_s, "central_robots": central_robots,
        "central_hessian": central_hessian,
        "Ts_s": TS_S, "P0_diag": np.diag(P0).tolist(), "tf_s": TF_S,
        "range_variance_m2": {"3": _team_settings(3)[1], "8": _team_settings(8)[1]},
        "noise_intensity_m2s": {"3": noise_intensity(3), "8": noise_intensity(8)},
        "n_ctrl": {"3": _team_settings(3)[0], "8": _team_settings(8)[0]},
        "n_steps": PlannerConfig().n_steps, "advance_s": ADVANCE_S, "warm_chain": WARM_CHAIN,
        "warm_acceptable_tol": PlannerConfig().warm_acceptable_tol,
        "warm_acceptable_iter": PlannerConfig().warm_acceptable_iter,
        "summary": (f"seed {seed}, {repeats} repeats{' (quick)' if quick else ''}; tf = {TF_S:g} s, "
                    f"Ts = {TS_S} s, P0 = diag(0.4, 0.4, 0.4, 0.3), R = r Ts with r = 0.3 Ts "
                    f"(3 robots, N = 6) / 0.1 Ts (8 robots, N = 8), K = {PlannerConfig().n_steps} "
                    f"steps, wall cap {wall_cap_s:g} s (central {central_wall_cap_s:g} s), warm = {WARM_CHAIN} re-solves "
                    f"{ADVANCE_S:g} s apart after each cold solve.")}}
    if "gramian" in sections:
        report["gramian"] = bench_gramian(rng, max(repeats, 3) if quick else 5 * repeats)
    if "metric" in sections:
        report["metric"] = bench_metric(rng, repeats, quick)
    if "local" in sections or "baseline" in sections:
        local, base = bench_local(rng, repeats, wall_cap_s, "baseline" in sections,
                                  "local" in sections, baseline_repeats)
        if "local" in sections:
            report["local"] = local
        if "baseline" in sections:
            report["baseline"] = base
    if "central" in sections:
        report["central"] = bench_central(
            rng, central_repeats if central_repeats else max(1, repeats // 2), central_wall_cap_s,
            central_robots, central_hessian)
    report["targets"] = _targets(report)
    report["machine"]["loadavg_end"] = list(os.getloadavg())
    report["elapsed_s"] = time.perf_counter() - start
    return report


def _parse_sections(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in SECTIONS]
    if bad or not names:
        raise ValueError(f"--only: unknown section(s) {', '.join(bad) or '(none)'}; "
                         f"choose from {', '.join(SECTIONS)}")
    return names


def _main(args: argparse.Namespace) -> int:
    sections = _parse_sections(args.only) if args.only else SECTIONS
    if args.repeats is not None and args.repeats < 1:
        raise ValueError("--repeats: must be >= 1")
    if not (math.isfinite(args.wall_cap) and args.wall_cap > 0):
        raise ValueError("--wall-cap: must be > 0")
    repeats = args.repeats if args.repeats is not None else (2 if args.quick else 10)
    report = run(sections, repeats=repeats, quick=args.quick, seed=args.seed,
                 wall_cap_s=args.wall_cap,
                 baseline_repeats=args.baseline_repeats if args.baseline_repeats else
                 (1 if args.quick else 5),
                 central_repeats=args.central_repeats, central_wall_cap_s=args.central_wall_cap,
                 central_robots=args.central_robots, central_hessian=args.central_hessian)
    text = markdown(report)
    to_stdout = args.json == "-"
    (sys.stderr if to_stdout else sys.stdout).write(text)
    if args.json:
        blob = json.dumps(report, indent=2, allow_nan=True, default=float)
        if to_stdout:
            sys.stdout.write(blob + "\n")
        else:
            Path(args.json).write_text(blob + "\n")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="time the Gramian, the metric, local/central solves and an SLSQP baseline",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", metavar="FILE", help="also write the figures as JSON ('-': stdout, "
                   "the tables then go to stderr)")
    p.add_argument("--repeats", type=int, default=None,
                   help="scenarios per solve case and timing batches (default 10; 2 with --quick)")
    p.add_argument("--baseline-repeats", type=int, default=None,
                   help="SLSQP runs per case (default 5; 1 with --quick)")
    p.add_argument("--quick", action="store_true", help="few repeats (smoke test)")
    p.add_argument("--only", metavar="LIST", help=f"comma-separated sections: {','.join(SECTIONS)}")
    p.add_argument("--seed", type=int, default=0, help="RNG seed (default 0)")
    p.add_argument("--wall-cap", type=float, default=5.0,
                   help="IPOPT wall-time cap per solve in the benchmark, s (default 5; the "
                        "planner's own default is 0.5 s and would truncate slow solves)")
    p.add_argument("--central-repeats", type=int, default=None,
                   help="scenarios of the centralized problem (default repeats // 2)")
    p.add_argument("--central-robots", type=int, choices=(3, 8), default=3,
                   help="robots of the centralized problem (default 3, the issue's target)")
    p.add_argument("--central-hessian", choices=CENTRAL_HESSIANS, default="auto",
                   help="the centralized problem's Hessian (default auto: exact for 3 robots, "
                        "limited-memory above)")
    p.add_argument("--central-wall-cap", type=float, default=30.0,
                   help="IPOPT wall-time cap per centralized solve, s (default 30)")
    p.set_defaults(func=_main)
