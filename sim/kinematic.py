"""The fast first-order world of the paper's simulations (eq. 1, perfect velocity tracking).

One episode: N robots fly [0, tf] under ZOH inputs at the EKF period Ts; every Ts each
ordered pair within Du (or every pair, for the non-optimized baseline, as in the paper)
yields a range of variance r; the EKFs run on those ranges and the robots' own velocities;
the planner replans every ``replan_period_s`` over the shrinking horizon [t, tf].

:func:`plan_episode` flies the closed loop (planner + EKF) and returns the inputs that were
executed; :func:`replay` runs the EKF on a given input sequence with a given initial estimate
and fresh noise.  The experiment executes each planned trajectory with several EKF initial
conditions (Section VI of the paper), so planning and replaying are separate.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, field

import numpy as np

from planner import gramian as gm
from planner import optimize as op
from planner.estimation import (CentralizedEKF, DecentralizedEKF, EstimationConfig,
                                RangeMeasurement)
from planner.model import D_LOW_M, D_UP_M, KAPPA, leader_frame_state, propagate_global, \
    wrap_angle
from planner.safety import RangeGuard, RangeGuardMonitor
from planner.spline import InputSpline

__all__ = ["EpisodeConfig", "experiment_planner", "PlannedEpisode", "Replay", "measure_ranges", "plan_episode",
           "replay", "METRICS"]

METRICS = ("random", "lambda_min", "same", "trace")

# experiments measure estimation, not real time: a generous solver cap (the daemon's is 0.5 s)
EXPERIMENT_WALL_CAP_S = 30.0


def experiment_planner(**overrides) -> op.PlannerConfig:
    """The planner configuration of kinematic experiments (the defaults, a 30 s cap)."""
    return op.PlannerConfig(**{"max_wall_time_s": EXPERIMENT_WALL_CAP_S, **overrides})


@dataclass(frozen=True)
class EpisodeConfig:
    """One kinematic episode.  Defaults: the paper's 3-robot setting where it gives values."""

    ts_s: float = 0.05                 # EKF period (not in the paper; 20 Hz)
    tf_s: float = 15.0                 # fixed final time (paper)
    range_var_factor: float = 0.3      # r = factor * Ts m^2 (paper: 0.3 for 3, 0.1 for 8 robots)
    replan_period_s: float = 3.0       # T_r of the shrinking-horizon replanning
    min_horizon_s: float = 1.5         # no replanning when less remains
    d_low_m: float = D_LOW_M
    d_up_m: float = D_UP_M
    planner: op.PlannerConfig = field(default_factory=experiment_planner)
    range_guard: bool = True           # optimized metrics fly with planner.safety's guard

    @property
    def r_m2(self) -> float:
        return self.range_var_factor * self.ts_s

    @property
    def intensity_m2_s(self) -> float:
        return self.r_m2 * self.ts_s

    @property
    def n_steps(self) -> int:
        return int(round(self.tf_s / self.ts_s))

    def estimation(self, fully_connected: bool = False) -> EstimationConfig:
        """The filters' configuration; ``fully_connected`` (the random baseline, every pair
        measured at any distance) lets them use ranges beyond Du, which they reject
        otherwise (until session 10 the baseline's ranges beyond Du were generated and then
        dropped by its filters)."""
        return EstimationConfig(ts_s=self.ts_s, range_var_m2=self.r_m2,
                                d_up_m=math.inf if fully_connected else self.d_up_m)


def measure_ranges(q, rng, r_m2: float, d_up_m: float, fully_connected: bool):
    """Ranges of every ordered pair (i, j), i != j, within Du (or all): {(i, j): d}."""
    p = q[:, :3]
    n = p.shape[0]
    out = {}
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            d = float(np.linalg.norm(p[j] - p[i]))
            if fully_connected or d <= d_up_m:
                out[(i, j)] = d + float(rng.normal(0.0, np.sqrt(r_m2)))
    return out


@dataclass
class PlannedEpisode:
    """The executed inputs (K, N, 4) of a closed-loop run and what the planner did."""

    metric: str
    inputs: np.ndarray
    true_poses: np.ndarray             # (K+1, N, 4)
    solve_times_s: list[float]
    solve_status: dict[str, int]
    guard_events: dict[str, int] = field(default_factory=dict)
    # solves that had to drop their tree edges ("connectivity relaxed"), replanning instants
    # a robot skipped for want of a neighbour in range, robot-steps beyond Du of everyone
    connectivity: dict[str, int] = field(default_factory=dict)


@dataclass
class Replay:
    """EKF outcome on one executed trajectory with one initial condition."""

    lambda_max_p: float
    trace_p: float
    rmse: float
    nees: float
    lambda_max_p_t: np.ndarray        # (K+1,)
    x_hat: np.ndarray                 # (K+1, N-1, 4)


def _decentralized_filters(x0_hat, cfg: EpisodeConfig, fully_connected: bool = False):
    est = cfg.estimation(fully_connected)
    return {i: DecentralizedEKF(i, x0_hat[i - 1], config=est) for i in range(1, x0_hat.shape[0] + 1)}


def _step_filters(filters, u, ranges):
    """Predict every follower, then update with the ranges that involve it (neighbours'
    predicted estimates, Remark 1: the leader's current twist only)."""
    for i, f in filters.items():
        f.predict(u[i], u[0])
    snapshot = {i: (f.x_hat_i, f.P_i) for i, f in filters.items()}
    for i, f in filters.items():
        meas = []
        for (a, b), d in ranges.items():
            if i not in (a, b):
                continue
            other = b if a == i else a
            if other == 0:
                meas.append(RangeMeasurement(d, 0))
            else:
                meas.append(RangeMeasurement(d, other, *snapshot[other]))
        if meas:
            f.update(meas)


def _decentralized_p(filters):
    blocks = [filters[i].P_i for i in sorted(filters)]
    return gm.NumpyOps.block_diag(blocks)


def _central_update(ekf: CentralizedEKF, ranges):
    if ranges:
        pairs = list(ranges.keys())
        ekf.update(pairs, np.array([ranges[p] for p in pairs]))


def plan_episode(q0, initial_plans: list[InputSpline], metric: str, x0_hat, rng,
                 cfg: EpisodeConfig, diagnostics: dict | None = None) -> PlannedEpisode:
    """Fly the closed loop: EKF + replanning with ``metric`` (one of :data:`METRICS`).

    ``random`` executes the initial plans with the sensing graph taken as fully connected
    (the paper's baseline).  ``same``/``trace`` use the decentralized EKF and each robot's
    local planner (one Gauss-Seidel pass: each robot plans with the latest plans of its
    neighbours); ``lambda_min`` the centralized EKF and planner.

    Optimized metrics fly with the range guard (planner.safety, ``cfg.range_guard``): a
    robot whose measured range to a neighbour falls below yl + the guard band brakes and
    replans at once; every plan keeps the band as extra clearance.
    """
    if metric not in METRICS:
        raise ValueError(f"metric: expected one of {METRICS}, got {metric!r}")
    q0 = np.asarray(q0, dtype=float)
    n = q0.shape[0]
    k_steps, ts = cfg.n_steps, cfg.ts_s
    pc = cfg.planner
    plans = {i: initial_plans[i] for i in range(n)}
    inv = gm.inverse_noise_pairs(cfg.intensity_m2_s, n)
    est = cfg.estimation()
    central = metric == "lambda_min"
    guarded = metric != "random" and cfg.range_guard
    guard = RangeGuard(pc.collision_m, float(np.sqrt(cfg.r_m2)), pc.max_closing_speed_m_s, ts)
    band = guard.plan_margin_m if guarded else 0.0
    monitors = {i: RangeGuardMonitor(guard) for i in range(n)}
    if central:
        ekf = CentralizedEKF(n, x0_hat, config=est)
        cplanner = op.CentralPlanner(pc, n)
    else:
        filters = _decentralized_filters(x0_hat, cfg)
        objective = op.Objective.TRACE if metric == "trace" else op.Objective.SAME
        planners = {i: op.LocalPlanner(pc, op.Role.LEADER if i == 0 else op.Role.FOLLOWER,
                                       n - 1, objective) for i in range(n)}
    q = q0.copy()
    inputs = np.zeros((k_steps, n, KAPPA))
    true = np.zeros((k_steps + 1, n, KAPPA))
    true[0] = q
    solve_times, status = [], {}
    guard_events = {"trips": 0, "brake_steps": 0, "guard_replans": 0}
    conn = {"relaxed_solves": 0, "no_neighbour_skips": 0, "recovery_solves": 0,
            "isolated_robot_steps": 0}
    diag = diagnostics
    if diag is not None:
        diag.update(solves=[], trees=[], x_hat=np.zeros((k_steps + 1, n - 1, KAPPA)),
                    brake=np.zeros((k_steps, n), dtype=bool))

    def estimates():
        if central:
            return ekf.x_hat.copy()
        return np.stack([filters[i].x_hat_i for i in range(1, n)])

    def note(t, robot, parent, tree_nbrs, res):
        if diag is not None:
            diag["solves"].append({"t": t, "robot": robot, "parent": parent.get(robot),
                                   "tree": tree_nbrs, "status": res.status.value,
                                   "kept_previous": res.kept_previous, "message": res.message,
                                   "solve_s": res.solve_time_s})

    def record(res):
        solve_times.append(res.solve_time_s)
        status[res.status.value] = status.get(res.status.value, 0) + 1
        conn["relaxed_solves"] += "connectivity relaxed" in res.message

    def replan(robots, t, horizon, first):
        if central:
            x_hat = ekf.x_hat
            poses0 = np.vstack([np.zeros(KAPPA), x_hat])
            prior = gm.prior_info_z_full(np.linalg.inv(ekf.P), x_hat[:, 3])
            parent = op.spanning_tree(poses0[:, :3], cfg.d_up_m)
            sig = [0.0] + [op.position_sigma_m(np.linalg.inv(ekf.P_i(i))) for i in range(1, n)]
            clear = np.array([[band + op.clearance_m(a, b) for b in sig] for a in sig])
            res, all_plans = cplanner.solve(t, horizon, poses0, prior, inv,
                                            [(p, c) for c, p in parent.items()],
                                            initial=[plans[i] for i in range(n)] if first else None,
                                            warm=not first, clearance=clear)
            record(res)
            if diag is not None:
                diag["trees"].append((t, dict(parent)))
                note(t, "all", parent, sorted(parent.items()), res)
            if all_plans is not None:
                plans.update({i: all_plans[i] for i in range(n)})
            for i in range(n):
                monitors[i].plan_replaced(t)
            return
        poses0 = np.vstack([np.zeros(KAPPA)] + [filters[i].x_hat_i for i in range(1, n)])
        priors = {i: filters[i].info_z() for i in range(1, n)}
        parent = op.spanning_tree(poses0[:, :3], cfg.d_up_m)
        if diag is not None:
            diag["trees"].append((t, dict(parent)))
        # one asynchronous (Gauss-Seidel) pass: each robot plans with the latest plans of
        # its neighbours, as staggered replanning on vehicles would
        for i in robots:
            view = op.local_view(i, poses0, plans, inv, parent, priors, cfg.d_up_m,
                                 guard_band_m=band)
            in_tree = i == 0 or i in parent
            if not view or not in_tree:
                # nobody within range, or a group cut off from the leader: the robot plans
                # its way back instead of flying on (which lost robots in Table III,
                # docs/results.md).  Its tree edge is the nearest robot of the leader's tree
                # by the broadcast estimates (communication outreaches the ranging radio), a
                # long edge that must shrink at edge_shrink_speed_m_s; every robot is in its
                # view for collision avoidance (beyond Du they add no information)
                conn["no_neighbour_skips"] += not view      # (name kept: no neighbour in range)
                conn["recovery_solves"] += 1
                anchors = [j for j in range(n) if j != i and (j == 0 or j in parent)] \
                    or [j for j in range(n) if j != i]
                d = np.linalg.norm(poses0[anchors, :3] - poses0[i, :3], axis=1)
                view = op.local_view(i, poses0, plans, inv,
                                     {**parent, i: anchors[int(np.argmin(d))]}, priors,
                                     np.inf, guard_band_m=band)
            res = planners[i].solve(t, horizon, poses0[i], priors.get(i), view,
                                    initial=plans[i] if first else None, warm=not first)
            record(res)
            note(t, i, parent, [nb.vehicle_id for nb in view if nb.tree_edge], res)
            if res.plan is not None:
                plans[i] = res.plan
            monitors[i].plan_replaced(t)

    replan_every = max(1, int(round(cfg.replan_period_s / ts)))
    last_ranges: dict = {}
    if diag is not None:
        diag["x_hat"][0] = estimates()
    for k in range(k_steps):
        t = k * ts
        horizon = cfg.tf_s - t
        can_plan = metric != "random" and horizon >= cfg.min_horizon_s
        actions = {}
        if guarded:
            for i in range(n):
                mine = {b: d for (a, b), d in last_ranges.items() if a == i}
                actions[i] = monitors[i].step(t, mine)
        if can_plan and k % replan_every == 0:
            replan(range(n), t, horizon, first=k == 0)
        elif can_plan and any(a.replan for a in actions.values()):
            guard_events["guard_replans"] += 1
            replan(range(n) if central else [i for i, a in actions.items() if a.replan],
                   t, horizon, first=False)
        u = np.stack([plans[i].evaluate_clamped(t + 0.5 * ts)[0] for i in range(n)])
        for i, a in actions.items():
            if a.brake:            # even a fresh plan waits for the range to clear
                u[i] = 0.0
                guard_events["brake_steps"] += 1
                if diag is not None:
                    diag["brake"][k, i] = True
        inputs[k] = u
        q = propagate_global(q, u[None], ts)[1]
        true[k + 1] = q
        ranges = measure_ranges(q, rng, cfg.r_m2, cfg.d_up_m, fully_connected=metric == "random")
        last_ranges = ranges
        if central:
            ekf.predict(u)
            _central_update(ekf, ranges)
        else:
            _step_filters(filters, u, ranges)
        if diag is not None:
            diag["x_hat"][k + 1] = estimates()
    guard_events["trips"] = sum(m.n_trips for m in monitors.values())
    d = np.linalg.norm(true[:, :, None, :3] - true[:, None, :, :3], axis=-1)
    d[:, np.arange(n), np.arange(n)] = np.inf
    conn["isolated_robot_steps"] = int(np.sum(d.min(axis=2) > cfg.d_up_m))
    return PlannedEpisode(metric, inputs, true, solve_times, status, guard_events, conn)


def replay(q0, inputs, x0_hat, rng, cfg: EpisodeConfig, fully_connected: bool,
           centralized: bool = False) -> Replay:
    """Run the EKF on an executed input sequence with fresh range noise."""
    q0 = np.asarray(q0, dtype=float)
    n = q0.shape[0]
    est = cfg.estimation(fully_connected)
    true = propagate_global(q0, inputs, cfg.ts_s)
    x_true = leader_frame_state(true)
    if centralized:
        ekf = CentralizedEKF(n, x0_hat, config=est)
    else:
        filters = _decentralized_filters(x0_hat, cfg, fully_connected)
    lam = np.zeros(inputs.shape[0] + 1)
    x_hat = np.zeros((inputs.shape[0] + 1, n - 1, KAPPA))

    def state():
        if centralized:
            return ekf.x_hat, ekf.P
        return np.stack([filters[i].x_hat_i for i in range(1, n)]), _decentralized_p(filters)
    xh, p = state()
    lam[0], x_hat[0] = np.linalg.eigvalsh(p)[-1], xh
    for k in range(inputs.shape[0]):
        ranges = measure_ranges(true[k + 1], rng, cfg.r_m2, cfg.d_up_m, fully_connected)
        if centralized:
            ekf.predict(inputs[k])
            _central_update(ekf, ranges)
        else:
            _step_filters(filters, inputs[k], ranges)
        xh, p = state()
        lam[k + 1], x_hat[k + 1] = np.linalg.eigvalsh(p)[-1], xh
    err = x_hat[-1] - x_true[-1]
    err[:, 3] = wrap_angle(err[:, 3])
    e = err.ravel()
    return Replay(float(lam[-1]), float(np.trace(p)), float(np.sqrt(np.mean(e * e))),
                  float(e @ np.linalg.solve(p, e)), lam, x_hat)

