"""Problem 1 of the paper in CasADi: CG-optimal inputs, decentralized and centralized.

Each robot plans its own inputs as clamped B-splines (Remark 2): the decision variables are
its 4 x N control points, boxed by the input limits (convex hull).  Prediction happens in
the fixed frame of the leader at planning time t (Problem 1, last line: ``q(t) = (0,
x_hat(t))``): the robot's own poses follow from its control points (exact ZOH kinematics
on K steps), its neighbours' from their broadcast estimates and plans.  The CG block is
computed with the same kernels as planner.gramian (composite Simpson on step ends and
midpoints), so the optimizer's objective is the number the rest of the project reports.

Objectives (:class:`Objective`)

* ``same`` (eq. 37, decentralized): a follower maximizes the generalized-mean lambda_min of
  its own diagonal block ``G~c^{ii}(-inf, tf) = Phi~_i^T (P~_i^-1 + G~o^{ii}) Phi~_i``.
* ``trace`` (eq. 35, decentralized): the trace of that block.
* the leader has no block of its own.  It maximizes what its edges add to its neighbours'
  blocks: for each neighbour j the same metric of ``Phi~_j^T (P~_j^-1 + G~o^{jj}_{(1,j)})
  Phi~_j``, where ``G~o^{jj}_{(1,j)}`` is the information of the pair (leader, j) only.
  Everything in it is 1-hop data (j's estimate, covariance and plan).  See docs/math.md.
* ``lambda_min`` (eq. 36, centralized baseline): all robots' control points at once, the
  generalized mean over all eigenvalues of G~c(-inf, tf) with the full prior.

Constraints (not all in the paper; docs/math.md gives the reasons)

* input box on the control points (Remark 2);
* collision: distance to each neighbour >= yl over the horizon.  Distances are sampled at the
  2K+1 quadrature instants and aggregated per neighbour by a Kreisselmeier-Steinhauser soft
  minimum (a smooth lower bound of the sampled minimum).  Between two samples h/2 apart the
  distance can drop by at most L h / 4 with L = 2 sqrt(3) u_max the largest closing speed,
  so the constraint asks for yl + L h / 4: the continuous-time predicted distance is >= yl.
* connectivity: beyond Du the weight and its gradient vanish and an unconstrained optimizer
  loses robots for good (REFERENCE.md).  Each edge of a spanning tree rooted at the leader
  (given by the caller, e.g. :func:`spanning_tree`) is kept within ``keep_within_m`` (default
  Dl = 5 m) over the horizon by a soft maximum, by both of its ends.

Solver: IPOPT with exact Hessian, built once per problem shape (role, neighbour slots, K,
N, objective) and re-solved with new parameters; warm start from the previous solution
refit on the shifted horizon (primal) and the previous multipliers; a wall-time cap.  A solve
cut short by the cap (or the iteration limit) still yields a plan when its last iterate is
feasible, checked on the plan's own poses, and better than the plan in force
(``SolveStatus.FEASIBLE``); otherwise, and on any failure, the previous plan stays in force
and the result says so (:class:`SolveStatus`).
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache

import casadi as ca
import numpy as np

from planner.gramian import diagonal_block, pair_information, phi_tilde, simpson_weights
from planner.metrics import DEFAULT_P, check_exponent, generalized_mean_min, trace_metric
from planner.model import (D_LOW_M, D_UP_M, KAPPA, SensingRange, interleave_samples,
                           propagate_columns, sample_columns, step_columns)
from planner.spline import DEFAULT_DEGREE, InputSpline, basis_matrix

__all__ = [
    "Objective",
    "Role",
    "SolveStatus",
    "PlannerConfig",
    "COLLISION_RULES",
    "CENTRAL_HESSIANS",
    "CENTRAL_EXACT_MAX_ROBOTS",
    "advance_pose",
    "IN_FORCE",
    "NeighbourInfo",
    "PlanResult",
    "LocalPlanner",
    "CentralPlanner",
    "predict_poses",
    "spanning_tree",
    "local_view",
    "position_sigma_m",
    "clearance_m",
    "decentralized_round",
]

log = logging.getLogger(__name__)

#: Violation of a collision or connectivity row (m) tolerated when an interrupted solve's
#: iterate is checked: IPOPT's own constr_viol_tol (1e-4, unscaled), so an interrupted
#: iterate meets the standard of a converged one.  The collision rows already include the
#: L h / 4 sampling margin (0.54 m at the defaults).
FEASIBILITY_TOL_M = 1e-4
# IPOPT's acceptable_constr_viol_tol (its default): how far a plan accepted at the acceptable
# level may miss a constraint row
ACCEPTABLE_VIOLATION_M = 1e-2
#: A guess (the plan in force, shifted) "breaks a constraint" only beyond this violation (m):
#: converged plans sit on their active rows and miss them by up to FEASIBILITY_TOL_M, and
#: such a plan must not be replaced by a worse iterate for it.
GUESS_VIOLATION_M = 1e-3
#: Relative gain in the metric over the initial guess for which an interrupted solve's
#: feasible iterate replaces the plan in force (a smaller one is not worth a new plan).
MIN_IMPROVEMENT = 1e-3


#: default of ``own_plan`` arguments: the planner's own plan in force (``current``)
IN_FORCE = object()
#: PlannerConfig.collision_rule values
COLLISION_RULES = ("halfspace", "distance")
#: PlannerConfig.central_hessian values
CENTRAL_HESSIANS = ("auto", "exact", "limited-memory")
#: ``central_hessian = "auto"``: the exact Hessian up to this many robots, the limited-memory
#: one above.  Measured (docs/results.md, "Centralized planner for 8 robots"): 3 robots
#: build the exact-Hessian instance in 2-3 s; 8 robots did not within 8 GB, and with the
#: Hessian supplied another way an iteration of the lifted problem took 2.6 s.
CENTRAL_EXACT_MAX_ROBOTS = 3


class Objective(str, enum.Enum):
    SAME = "same"
    TRACE = "trace"
    LAMBDA_MIN = "lambda_min"


class Role(str, enum.Enum):
    LEADER = "leader"
    FOLLOWER = "follower"


class SolveStatus(str, enum.Enum):
    OPTIMAL = "optimal"
    ACCEPTABLE = "acceptable"           # IPOPT's acceptable tolerance reached
    FEASIBLE = "feasible"               # cap hit, but the last iterate is feasible and better
                                        # than the guess (the plan in force, shifted): taken
    TIMEOUT = "timeout"                 # wall-time cap hit; previous plan kept
    ITERATION_LIMIT = "iteration_limit"  # previous plan kept
    INFEASIBLE = "infeasible"           # previous plan kept
    FAILED = "failed"                   # any other solver failure; previous plan kept
    NOT_SOLVED = "not_solved"           # nothing to solve (e.g. horizon too short)

    @property
    def accepted(self) -> bool:
        """A new plan came out of the solve (converged, or a feasible interrupted iterate)."""
        return self in (SolveStatus.OPTIMAL, SolveStatus.ACCEPTABLE, SolveStatus.FEASIBLE)

    @property
    def converged(self) -> bool:
        """IPOPT reached its (acceptable) tolerance."""
        return self in (SolveStatus.OPTIMAL, SolveStatus.ACCEPTABLE)


_IPOPT_STATUS = {
    "Solve_Succeeded": SolveStatus.OPTIMAL,
    "Solved_To_Acceptable_Level": SolveStatus.ACCEPTABLE,
    "Maximum_WallTime_Exceeded": SolveStatus.TIMEOUT,
    "Maximum_CpuTime_Exceeded": SolveStatus.TIMEOUT,
    "Maximum_Iterations_Exceeded": SolveStatus.ITERATION_LIMIT,
    "Infeasible_Problem_Detected": SolveStatus.INFEASIBLE,
}


@dataclass(frozen=True)
class PlannerConfig:
    """Parameters of Problem 1.  Defaults are the paper's values where it gives them."""

    n_ctrl: int = 6                 # control points per channel (paper: 6 for 3 robots, 8 for 8)
    degree: int = DEFAULT_DEGREE    # cubic B-splines
    n_steps: int = 24               # K: ZOH steps of the horizon (not in the paper)
    u_low: float = -1.0             # input limits ul, uu (paper: -1, 1) on every channel
    u_up: float = 1.0
    p: int = DEFAULT_P              # exponent of eqs. (36)-(37)
    d_low_m: float = D_LOW_M        # sensing weight thresholds (paper: 5, 7 m)
    d_up_m: float = D_UP_M
    collision_m: float = 1.0        # yl: minimum inter-robot distance (not given in the paper)
    keep_within_m: float = D_LOW_M  # spanning-tree edges stay within this distance
    # a pair found closer than the collision distance at planning time must separate at
    # least this fast until it is clear again (otherwise the problem is infeasible)
    separation_speed_m_s: float = 0.25
    # a spanning-tree edge found longer than keep_within_m at planning time must shrink at
    # least this fast until it is within (a group cut off from the leader must come back)
    edge_shrink_speed_m_s: float = 0.5
    # the last relaxation of an infeasible problem's tree edges: instead of hard rows, each
    # tree edge's growth beyond max(keep_within_m, d0) is penalized, this weight times the
    # mean over the samples of its square (objective scaled to ~1 at the initial guess)
    edge_penalty_per_m2: float = 10.0
    # how a robot keeps yl from a neighbour's predicted samples (docs/math.md):
    # "halfspace": on its own side of the plane between its own plan in force and the
    # neighbour's, at every sample, with half the requirement (consistent when both ends
    # replan at once, as daemons do; optional, docs/daemon.md); "distance": the distance
    # itself (the default; exact when the
    # neighbour's plan is the one it will fly: a sequential, Gauss-Seidel round)
    collision_rule: str = "distance"
    # "halfspace": the samples within this time of the planning instant use the half-space
    # rows, later ones the distance rows (the plan is flown only until the next replan, and
    # half-spaces all the way forbid a pair to circle each other within one horizon)
    halfspace_window_s: float = math.inf
    max_wall_time_s: float = 0.5
    # the centralized planner's Hessian: "exact" (the lifted multiple-shooting problem, as
    # the local planners), "limited-memory" (single shooting, IPOPT's L-BFGS), or "auto"
    # (exact up to CENTRAL_EXACT_MAX_ROBOTS robots)
    central_hessian: str = "auto"
    relax_connectivity: bool = True   # on an infeasible solve, retry with relaxed tree edges
    max_iter: int = 200
    tol: float = 1e-4
    # warm-started re-solves (the receding-horizon replans) stop at the first iterate at
    # IPOPT's acceptable level: scaled KKT error <= warm_acceptable_tol and every row within
    # ACCEPTABLE_VIOLATION_M, for warm_acceptable_iter consecutive iterates.  IPOPT spent
    # the iterations after it polishing a nearly flat objective: stopping there halves a
    # warm solve, for plans of 0.9997 (median; worst 0.97) of the fully converged re-solve's
    # metric (docs/performance.md, session 13)
    warm_acceptable_tol: float = 1e-2
    warm_acceptable_iter: int = 1

    def __post_init__(self) -> None:
        SensingRange(self.d_low_m, self.d_up_m)
        check_exponent(self.p)
        if int(self.n_ctrl) != self.n_ctrl or self.n_ctrl < self.degree + 1:
            raise ValueError(f"n_ctrl: must be an integer >= degree + 1, got {self.n_ctrl!r}")
        if int(self.n_steps) != self.n_steps or self.n_steps < 2:
            raise ValueError(f"n_steps: must be an integer >= 2, got {self.n_steps!r}")
        if not (np.isfinite(self.u_low) and np.isfinite(self.u_up) and self.u_low < self.u_up):
            raise ValueError("u_low, u_up: must be finite with u_low < u_up")
        if not (0.0 < self.collision_m < self.keep_within_m <= self.d_up_m):
            raise ValueError("collision_m, keep_within_m: need 0 < collision_m < keep_within_m <= d_up_m")
        if self.collision_rule not in COLLISION_RULES:
            raise ValueError(f"collision_rule: expected one of {COLLISION_RULES}, "
                             f"got {self.collision_rule!r}")
        if self.central_hessian not in CENTRAL_HESSIANS:
            raise ValueError(f"central_hessian: expected one of {CENTRAL_HESSIANS}, "
                             f"got {self.central_hessian!r}")
        if not (self.halfspace_window_s > 0):      # inf allowed: the whole horizon
            raise ValueError(f"halfspace_window_s: must be > 0, got {self.halfspace_window_s!r}")
        for name in ("max_wall_time_s", "tol", "warm_acceptable_tol", "separation_speed_m_s",
                     "edge_shrink_speed_m_s", "edge_penalty_per_m2"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be finite and > 0, got {value!r}")
        for name in ("max_iter", "warm_acceptable_iter"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise ValueError(f"{name}: must be a positive integer, got {value!r}")
        if self.warm_acceptable_tol < self.tol:
            raise ValueError(f"warm_acceptable_tol: must be >= tol ({self.tol!r}), "
                             f"got {self.warm_acceptable_tol!r}")

    @property
    def n_samples(self) -> int:
        return 2 * self.n_steps + 1

    @property
    def max_closing_speed_m_s(self) -> float:
        return 2.0 * np.sqrt(3.0) * max(abs(self.u_low), abs(self.u_up))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        shape = (KAPPA, self.n_ctrl)
        return np.full(shape, self.u_low), np.full(shape, self.u_up)

    def collision_lower_bounds(self, d0_m: float, clearance_m: float, horizon_s: float) -> np.ndarray:
        """Lower bounds of the collision rows ``d_s - required >= lb_s`` of one pair.

        0 (the full requirement ``yl + clearance + L h / 4``) when the pair starts clear of
        it; a pair already inside at the planning instant (estimated distance ``d0_m``) must
        instead separate at ``separation_speed_m_s`` until it is clear: ``d_s >= min(required,
        d0 + v_sep t_s)``, which keeps the problem feasible without ever allowing it closer.
        """
        h = horizon_s / self.n_steps
        required = self.collision_m + clearance_m + self.max_closing_speed_m_s * h / 4.0
        t_s = 0.5 * h * np.arange(1, self.n_samples)
        return np.minimum(0.0, d0_m + self.separation_speed_m_s * t_s - required)


@dataclass(frozen=True)
class NeighbourInfo:
    """What robot i knows of a neighbour j at planning time (all 1-hop data).

    Attributes
    ----------
    vehicle_id : j (0 is the leader).
    pose0 : (4,) j's pose at t in the fixed frame (the leader frame at t): zeros for the
        leader, j's broadcast estimate x_hat_j otherwise.
    plan : j's latest plan, or None (then j is predicted to hover: zero inputs).
    inv_noise : 1/R_ij + 1/R_ji in 1/(m^2 s) (both directed ranges of the pair).
    tree_edge : True if (i, j) is an edge of the connectivity tree (kept within range).
    prior_info_z : (4, 4) j's P~_j^-1 (only the leader's objective uses it).
    clearance_m : extra distance kept from j beyond yl, for the uncertainty of the two
        estimates (the collision constraint acts on estimated positions).
    """

    vehicle_id: int
    pose0: np.ndarray
    plan: InputSpline | None
    inv_noise: float
    tree_edge: bool = False
    prior_info_z: np.ndarray | None = None
    clearance_m: float = 0.0


@dataclass(frozen=True)
class PlanResult:
    """Outcome of one solve.  ``plan`` is the plan in force after it: the new one if the
    solve was accepted; after a failed solve the previous one (``kept_previous``), or, if
    that one was unsafe (``LocalPlanner``: see its ``solve``), a braking plan of zero inputs
    (``kept_previous`` False, status not accepted); None if there was none."""

    status: SolveStatus
    plan: InputSpline | None
    objective: float            # metric value of ``plan`` (nan if unknown)
    objective_initial: float    # metric value of the initial guess
    iterations: int
    solve_time_s: float
    kept_previous: bool
    message: str = ""
    #: wall seconds IPOPT spent in each CasADi function (``f``, ``grad_f``, ``g``,
    #: ``jac_g``, ``hess_l``: objective, its gradient, constraints, their Jacobian, the
    #: Lagrangian's Hessian); the rest of ``solve_time_s`` is IPOPT's own (the KKT
    #: factorizations, line search)
    eval_wall_s: dict = field(default_factory=dict)
    #: iterations whose KKT matrix IPOPT had to regularize (its inertia correction: a
    #: non-convex step, solved again with a shifted Hessian)
    regularized_iterations: int = 0
    #: how far the solver's last iterate misses its worst inequality row (collision or
    #: connectivity, m, re-evaluated on the poses the control points give; 0 if it meets
    #: them all, nan if unknown)
    max_violation_m: float = float("nan")


_EVAL_KINDS = ("f", "grad_f", "g", "jac_g", "hess_l")


def _eval_breakdown(stats: dict) -> tuple[dict, int]:
    evals = {k: float(stats.get(f"t_wall_nlp_{k}", 0.0)) for k in _EVAL_KINDS}
    reg = (stats.get("iterations") or {}).get("regularization_size") or []
    return evals, int(sum(1 for r in reg if r > 0))


# ----------------------------------------------------------------------------- helpers
def predict_poses(pose0, plan: InputSpline | None, t0_s: float, horizon_s: float,
                  n_steps: int) -> np.ndarray:
    """Poses (2K+1, 4) at the optimizer's quadrature instants of [t0, t0 + horizon].

    Inputs are the plan's values at the step midpoints held over each step (clamped outside
    the plan's domain); no plan means hovering.
    """
    h = horizon_s / n_steps
    u = np.zeros((n_steps, KAPPA)) if plan is None else plan.zoh_inputs(h, n_steps, t0_s)
    cols = sample_columns(tuple(np.asarray(pose0, dtype=float)), u[:, 0], u[:, 1], u[:, 2],
                          u[:, 3], h)
    return np.stack(cols, axis=-1)


def advance_pose(pose, plan, t_from_s: float, t_to_s: float,
                 max_step_s: float = 0.05) -> np.ndarray:
    """Pose (4,) at ``t_to_s`` of a robot at ``pose`` at ``t_from_s`` flying ``plan``
    (an InputSpline, a PlanSequence, or None: hovering), in ZOH steps of at most
    ``max_step_s``.  ``t_to_s <= t_from_s`` returns the pose unchanged."""
    pose = np.asarray(pose, dtype=float)
    span = float(t_to_s) - float(t_from_s)
    if not span > 0.0:
        return pose.copy()
    n_steps = max(1, int(np.ceil(span / max_step_s)))
    return predict_poses(pose, plan, t_from_s, span, n_steps)[-1]


def spanning_tree(positions_m, d_up_m: float = D_UP_M) -> dict[int, int]:
    """Parent of each robot in a BFS tree of the sensing graph rooted at the leader (0).

    Ties go to the closest robot.  Robots not connected to the leader get no parent.
    """
    p = np.asarray(positions_m, dtype=float)
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    parent: dict[int, int] = {}
    frontier = [0]
    seen = {0}
    while frontier:
        nxt = []
        for k in frontier:
            for j in np.argsort(d[k]):
                j = int(j)
                if j not in seen and d[k, j] <= d_up_m:
                    seen.add(j)
                    parent[j] = k
                    nxt.append(j)
        frontier = nxt
    return parent


def position_sigma_m(info_z) -> float:
    """Largest position standard deviation of an estimate from its z information (m)."""
    if info_z is None:
        return 0.0
    cov = np.linalg.inv(np.asarray(info_z, dtype=float))
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (cov[:3, :3] + cov[:3, :3].T))[-1], 0.0)))


def clearance_m(sigma_i_m: float, sigma_j_m: float, n_sigma: float = 2.0,
                cap_m: float = 1.0) -> float:
    """Extra collision clearance for two uncertain estimates: n_sigma (sigma_i + sigma_j),
    capped (an early, very uncertain estimate would otherwise forbid any motion)."""
    return float(min(n_sigma * (sigma_i_m + sigma_j_m), cap_m))


def _halfspace_normals(own_ref_m, nbr_m, own0_m) -> tuple[np.ndarray, np.ndarray]:
    """Per sample, the unit vector from a neighbour's predicted position to the robot's own
    plan in force (n_samples, 3) and their distance (n_samples,).  Where the two coincide
    the direction between the positions now is used (then the x axis): any unit vector
    keeps the half-space rows well defined, and the lower bounds decide what they ask."""
    diff = np.asarray(own_ref_m, dtype=float) - np.asarray(nbr_m, dtype=float)
    d_ref = np.linalg.norm(diff, axis=1)
    now = np.asarray(own0_m, dtype=float) - np.asarray(nbr_m, dtype=float)[0]
    fallback = now / np.linalg.norm(now) if np.linalg.norm(now) > 1e-6 else np.array([1.0, 0, 0])
    normals = np.where((d_ref > 1e-6)[:, None], diff / np.maximum(d_ref, 1e-6)[:, None],
                       fallback)
    return normals, d_ref


def local_view(i: int, poses0, plans: dict, inv_noise, parent: dict[int, int],
               prior_infos_z: dict | None = None, d_comm_m: float = D_UP_M,
               clearance_sigmas: float = 2.0, guard_band_m: float = 0.0) -> list[NeighbourInfo]:
    """Robot i's 1-hop view at planning time: the robots within communication range.

    ``poses0`` (N, 4): poses at t in the fixed frame (leader: zeros, others: estimates);
    ``plans``: latest plan per robot (missing or None: predicted to hover); ``inv_noise``:
    (N, N) from planner.gramian.inverse_noise_pairs; ``parent``: connectivity tree
    (:func:`spanning_tree`); ``prior_infos_z``: P~_j^-1 per robot (for the leader's objective
    and the collision clearance, ``clearance_sigmas`` standard deviations, see
    :func:`clearance_m`); ``guard_band_m``: added to every clearance, the margin a range
    guard needs (:attr:`planner.safety.RangeGuard.plan_margin_m`) so that plans stay out of
    its band with the range noise to spare.
    """
    poses0 = np.asarray(poses0, dtype=float)
    d = np.linalg.norm(poses0[:, :3] - poses0[i, :3], axis=1)
    infos = prior_infos_z or {}
    sigma_i = position_sigma_m(infos.get(i))
    out = []
    for j in np.argsort(d):
        j = int(j)
        if j == i or d[j] > d_comm_m:
            continue
        tree = parent.get(i) == j or parent.get(j) == i
        out.append(NeighbourInfo(j, poses0[j], plans.get(j), float(inv_noise[i, j]), tree,
                                 infos.get(j), guard_band_m + clearance_m(
                                     sigma_i, position_sigma_m(infos.get(j)), clearance_sigmas)))
    return out


class _Params:
    """Named slices of one flat CasADi parameter vector."""

    def __init__(self) -> None:
        self._parts: list[tuple[str, tuple[int, int], ca.SX]] = []
        self.size = 0

    def add(self, name: str, rows: int, cols: int = 1) -> ca.SX:
        sym = ca.SX.sym(name, rows, cols)
        self._parts.append((name, (rows, cols), sym))
        self.size += rows * cols
        return sym

    def index(self, name: str) -> int:
        """Offset of a scalar parameter in the flat vector."""
        k = 0
        for n, (rows, cols), _ in self._parts:
            if n == name:
                return k
            k += rows * cols
        raise KeyError(name)

    def vector(self) -> ca.SX:
        return ca.vertcat(*[ca.vec(s) for _, _, s in self._parts])

    def pack(self, values: dict) -> np.ndarray:
        out = []
        for name, (rows, cols), _ in self._parts:
            v = np.asarray(values[name], dtype=float)
            if v.size != rows * cols:
                raise ValueError(f"parameter {name}: expected {rows}x{cols} values, got {v.shape}")
            out.append(np.reshape(v, (rows, cols), order="C").ravel(order="F"))
        return np.concatenate(out)


def _ipopt_options(cfg: PlannerConfig, warm: bool, hessian: str = "exact") -> dict:
    opts = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.tol": cfg.tol,
        "ipopt.acceptable_tol": 10 * cfg.tol,
        "ipopt.acceptable_iter": 5,
        "ipopt.acceptable_constr_viol_tol": ACCEPTABLE_VIOLATION_M,
        "ipopt.max_iter": int(cfg.max_iter),
        "ipopt.max_wall_time": float(cfg.max_wall_time_s),
        "ipopt.mu_strategy": "adaptive",
        "ipopt.linear_solver": "mumps",
        # AMD ordering: 3.5x less CPU than MUMPS's default on the centralized problem
        # (docs/performance.md), no change on the local ones
        "ipopt.mumps_pivot_order": 0,
        # enter the restoration phase early while the iterates stay infeasible: an
        # infeasible problem (conflicting tree edges) is then reported as infeasible, which
        # starts the relaxations of LocalPlanner.solve, instead of ending at the iteration
        # limit, which on some machines' floating point it did (47 iterations against 200
        # on the conflicting-edges test); no change on feasible problems (cg-planner bench:
        # the same iterations)
        "ipopt.expect_infeasible_problem": "yes",
    }
    if hessian == "limited-memory":
        opts["ipopt.hessian_approximation"] = "limited-memory"
    if warm:
        opts.update({"ipopt.warm_start_init_point": "yes",
                     "ipopt.warm_start_bound_push": 1e-6,
                     "ipopt.warm_start_mult_bound_push": 1e-6,
                     "ipopt.mu_init": 1e-4,
                     "ipopt.acceptable_tol": float(cfg.warm_acceptable_tol),
                     "ipopt.acceptable_iter": int(cfg.warm_acceptable_iter)})
    return opts


@dataclass
class _Shooting:
    """A robot's predicted poses at the quadrature instants, in two equivalent forms.

    ``single``: poses as explicit functions of the control points (cheap to evaluate; used
    for reporting and for the initial values).  ``multiple``: step inputs and node poses as
    extra decision variables tied by equality constraints (multiple shooting), so every
    sample's term depends on a handful of variables and the Hessian of the Lagrangian stays
    sparse (its dense single-shooting form costs ~2 million SX nodes for 2 neighbours).
    """

    single: tuple
    multiple: tuple
    variables: ca.SX          # lifted inputs and node poses
    residuals: ca.SX          # == 0 at a consistent point
    initial: ca.SX            # values of ``variables`` from ``single``


def _own_samples(ctrl_flat, pose0, h, cfg: PlannerConfig) -> _Shooting:
    """Own poses at the 2K+1 quadrature instants from the flat control points (CasADi)."""
    k_steps = cfg.n_steps
    mids_t = (np.arange(k_steps) + 0.5) / k_steps
    b_mid = ca.DM(basis_matrix(mids_t, cfg.n_ctrl, cfg.degree, 1.0))
    u_expr = b_mid @ ca.reshape(ctrl_flat, cfg.n_ctrl, KAPPA)          # (K, 4)
    p0 = tuple(pose0[k] for k in range(KAPPA))
    single = sample_columns(p0, u_expr[:, 0], u_expr[:, 1], u_expr[:, 2], u_expr[:, 3], h)
    nodes = propagate_columns(p0, u_expr[:, 0], u_expr[:, 1], u_expr[:, 2], u_expr[:, 3], h)
    u = ca.SX.sym("u", k_steps, KAPPA)
    x = ca.SX.sym("q", k_steps, KAPPA)                                 # poses at t_1..t_K
    starts = tuple(ca.vertcat(p0[k], x[:-1, k]) for k in range(KAPPA))
    ucols = (u[:, 0], u[:, 1], u[:, 2], u[:, 3])
    nxt = step_columns(starts, *ucols, h)
    mids = step_columns(starts, *ucols, h / 2.0)
    multiple = interleave_samples(starts, mids, tuple(x[-1, k] for k in range(KAPPA)))
    residuals = ca.vertcat(ca.vec(u - u_expr), *[nxt[k] - x[:, k] for k in range(KAPPA)])
    initial = ca.vertcat(ca.vec(u_expr), ca.vec(ca.horzcat(*[n[1:] for n in nodes])))
    return _Shooting(single, multiple, ca.vertcat(ca.vec(u), ca.vec(x)), residuals, initial)


def _distance(a_cols, b_cols):
    dx, dy, dz = a_cols[0] - b_cols[0], a_cols[1] - b_cols[1], a_cols[2] - b_cols[2]
    return ca.sqrt(dx * dx + dy * dy + dz * dz + 1e-18)


def _metric(block, objective: Objective, p: int):
    if objective is Objective.TRACE:
        return trace_metric(block)
    return generalized_mean_min(block, p)


def _vech(m):
    """Lower-triangular entries of a symmetric matrix (column by column)."""
    n = m.shape[0]
    return ca.vertcat(*[m[i, j] for j in range(n) for i in range(j, n)])


def _unvech(v, n: int):
    out = ca.SX(n, n)
    k = 0
    for j in range(n):
        for i in range(j, n):
            out[i, j] = v[k]
            if i != j:
                out[j, i] = v[k]
            k += 1
    return out


@dataclass
class _Built:
    """A problem shape, lifted: x = [control points; vech of each CG block].

    The metric (an inverse and a matrix power of the block) is a function of the block's 10
    (or n(n+1)/2) entries only; making those entries decision variables tied by equality
    constraints keeps the Hessian of the Lagrangian sparse in structure and about 30x
    cheaper to build and evaluate than the Hessian of the composed objective.
    """

    params: _Params
    n_c: int                        # control-point variables
    n_lift: int                     # lifted block entries
    n_ineq: int                     # inequality constraints (collision, connectivity)
    nlp: dict
    objective_fn: ca.Function       # (c, p) -> metric (unscaled, to be maximized)
    lift_fn: ca.Function            # (c, p) -> lifted entries at c
    constraints_fn: ca.Function     # (c, p) -> inequality rows at c (single shooting)
    hessian: str = "exact"          # IPOPT's Hessian: "exact" or "limited-memory"
    solvers: dict = field(default_factory=dict)

    def solver(self, cfg: PlannerConfig, warm: bool):
        if warm not in self.solvers:
            self.solvers[warm] = ca.nlpsol("cg_plan", "ipopt", self.nlp,
                                           _ipopt_options(cfg, warm, self.hessian))
        return self.solvers[warm]


def _lifted(par: _Params, c, shootings: Sequence[_Shooting], assemble, metric_of,
            penalty_of=None) -> _Built:
    """Assemble the lifted NLP.

    ``assemble(list of sample tuples) -> (information matrices, inequalities)`` builds the
    observability sums G~o (which depend on every sample) and the collision/connectivity
    constraints; ``metric_of(information matrices, sample tuples)`` is maximized (it adds the
    prior and the transition to tf, which depend on the final poses only).  The information
    entries become decision variables tied by equality constraints, so no Hessian term
    couples all samples with the final pose.  ``assemble`` is called on the multiple-shooting
    samples for the NLP and on the single-shooting ones for evaluation and initial values.
    ``penalty_of(sample tuples)``, if given, is added to the (scaled, minimized) objective.
    """
    p_vec = par.vector()
    samples_m = [s.multiple for s in shootings]
    infos, ineq = assemble(samples_m)
    info_scale = p_vec[par.index("info_scale")]
    lifted_vars, ties = [], []
    for k, info in enumerate(infos):
        vb = _vech(info) / info_scale
        b = ca.SX.sym(f"b{k}", vb.shape[0])
        lifted_vars.append(b)
        ties.append(vb - b)
    lifted_infos = [info_scale * _unvech(b, info.shape[0]) for b, info in zip(lifted_vars, infos)]
    scale = p_vec[par.index("scale")]
    x = ca.vertcat(c, *[s.variables for s in shootings], *lifted_vars)
    ineq_vec = ca.vertcat(*ineq)
    g = ca.vertcat(ineq_vec, *[s.residuals for s in shootings], *ties)
    f = -metric_of(lifted_infos, samples_m) / scale
    if penalty_of is not None:
        f = f + penalty_of(samples_m)
    nlp = {"x": x, "p": p_vec, "f": f, "g": g}
    samples_s = [s.single for s in shootings]
    infos_single, ineq_single = assemble(samples_s)
    init = ca.vertcat(*[s.initial for s in shootings],
                      *[_vech(b) / info_scale for b in infos_single])
    n_lift = int(x.shape[0] - c.shape[0])
    return _Built(par, c.shape[0], n_lift, int(ineq_vec.shape[0]), nlp,
                  ca.Function("metric", [c, p_vec], [metric_of(infos_single, samples_s)]),
                  ca.Function("lift", [c, p_vec], [init]),
                  ca.Function("constraints", [c, p_vec], [ca.vertcat(*ineq_single)]))


def _constraint_block(own_cols, nbr_cols, h, cfg, clearance, halfspace=None):
    """Collision and connectivity constraints to one neighbour, one per sample (>= 0 when
    satisfied): ``d - (yl + L h / 4)`` and ``max(keep_within, d0 - v_edge t_s) - d``.

    ``halfspace`` = (normals, d_ref, inside) (``collision_rule`` "halfspace"): at the samples
    with ``inside`` 1 (those within ``halfspace_window_s``) the collision row is
    ``n_s . (p_s - q_s) - (d_ref_s + required) / 2`` instead, n_s the unit vector from the
    neighbour's predicted sample q_s to the robot's own plan in force at s (``d_ref_s``
    apart): the robot stays on its side of the plane halfway between the two plans in
    force, at half the requirement from it.  The neighbour, replanning at the same time
    from the same two plans, keeps the other half, so the pair keeps the whole requirement
    whatever both choose (the distance row guarantees it only against the neighbour's old
    plan, which it may be leaving at that very moment).  The lower bounds of
    :meth:`PlannerConfig.collision_lower_bounds` are halved for these rows.  Later samples
    keep the distance row: they are replanned before they are flown.

    Per-sample rows keep the Hessian of the Lagrangian sparse (an aggregated soft minimum
    couples every sample with every other one).  Sample 0 is the present, which no decision
    can change, so it is left out (otherwise robots found too close would make every
    problem infeasible).  For the same reason a tree edge found longer than keep_within at
    the planning instant (``d0``: sample 0, parameters only) must shrink at
    ``edge_shrink_speed_m_s`` until it is within, and never grow: ``keep_within - d`` alone
    asked a 6.9 m edge to be at 5 m h/2 later, the problem was infeasible, and the retry
    without tree edges let robots fly off (docs/results.md, Table III).
    """
    d_all = _distance(own_cols, nbr_cols)
    d = d_all[1:]
    required = cfg.collision_m + clearance + cfg.max_closing_speed_m_s * h / 4.0
    t_s = ca.DM(0.5 * np.arange(1, d_all.shape[0])) * h
    allowed = ca.fmax(cfg.keep_within_m, d_all[0] - cfg.edge_shrink_speed_m_s * t_s)
    if halfspace is None:
        return [d - required, allowed - d]
    normals, d_ref, inside = halfspace
    along = sum(normals[1:, k] * (own_cols[k][1:] - nbr_cols[k][1:]) for k in range(3))
    w = inside[1:]
    return [w * (along - 0.5 * (d_ref[1:] + required)) + (1 - w) * (d - required), allowed - d]


@lru_cache(maxsize=32)
def _build_local(cfg: PlannerConfig, role: Role, n_slots: int, objective: Objective) -> _Built:
    par = _Params()
    pose0 = par.add("pose0", KAPPA)
    h = par.add("h", 1)
    par.add("scale", 1)
    par.add("info_scale", 1)
    prior = par.add("prior", KAPPA, KAPPA) if role is Role.FOLLOWER else None
    slots = []
    inside = par.add("hs_inside", cfg.n_samples) if cfg.collision_rule == "halfspace" else None
    for k in range(n_slots):
        slot = {"active": par.add(f"active{k}", 1), "inv_noise": par.add(f"inv_noise{k}", 1),
                "clear": par.add(f"clear{k}", 1), "pos": par.add(f"pos{k}", cfg.n_samples, 3),
                "edge_w": par.add(f"edge_w{k}", 1)}
        if cfg.collision_rule == "halfspace":
            slot["halfspace"] = (par.add(f"normal{k}", cfg.n_samples, 3),
                                 par.add(f"dref{k}", cfg.n_samples, 1), inside)
        if role is Role.LEADER:
            slot["ref"] = par.add(f"ref{k}", KAPPA)
            slot["phi"] = par.add(f"phi{k}", KAPPA, KAPPA)
            slot["prior"] = par.add(f"prior{k}", KAPPA, KAPPA)
        slots.append(slot)
    c = ca.SX.sym("c", KAPPA * cfg.n_ctrl)
    shooting = _own_samples(c, pose0, h, cfg)
    quad_w = ca.DM(simpson_weights(cfg.n_steps, 1.0)) * h
    nbr_pos = [tuple(s["pos"][:, k] for k in range(3)) for s in slots]
    ref = (pose0[0], pose0[1], pose0[2], pose0[3])

    def assemble(samples):
        own_pos = samples[0][:3]
        if role is Role.FOLLOWER:
            infos = [diagonal_block(own_pos, ref, nbr_pos, quad_w,
                                    [s["active"] * s["inv_noise"] for s in slots],
                                    cfg.d_low_m, cfg.d_up_m)]
        else:
            infos = [diagonal_block(pos, tuple(s["ref"][k] for k in range(4)), [own_pos], quad_w,
                                    [s["active"] * s["inv_noise"]], cfg.d_low_m, cfg.d_up_m)
                     for s, pos in zip(slots, nbr_pos)]
        ineq = []
        for s, pos in zip(slots, nbr_pos):
            ineq += _constraint_block(own_pos, pos, h, cfg, s["clear"], s.get("halfspace"))
        return infos, ineq

    def metric_of(infos, samples):
        if role is Role.FOLLOWER:
            phi = phi_tilde(ref, tuple(samples[0][k][-1] for k in range(4)))
            return _metric(phi.T @ (prior + infos[0]) @ phi, objective, cfg.p)
        total = 0.0
        for s, info in zip(slots, infos):
            block = s["phi"].T @ (s["prior"] + info) @ s["phi"]
            total = total + s["active"] * _metric(block, objective, cfg.p)
        return total

    def penalty_of(samples):
        return sum(s["edge_w"] * _edge_growth_penalty(samples[0][:3], pos, cfg)
                   for s, pos in zip(slots, nbr_pos))
    return _lifted(par, c, [shooting], assemble, metric_of, penalty_of)


def _edge_growth_penalty(own_cols, nbr_cols, cfg):
    """Mean over the samples after the present of ``max(0, d - max(keep_within, d0))^2``
    (m^2): how far a tree edge grows beyond what it may (the elastic relaxation of
    :meth:`LocalPlanner.solve`)."""
    d_all = _distance(own_cols, nbr_cols)
    cap = ca.fmax(cfg.keep_within_m, d_all[0])
    excess = ca.fmax(0.0, d_all[1:] - cap)
    return ca.sumsqr(excess) / excess.shape[0]


@lru_cache(maxsize=8)
def _build_central(cfg: PlannerConfig, n_robots: int, objective: Objective) -> _Built:
    par = _Params()
    poses0 = par.add("poses0", n_robots, KAPPA)
    h = par.add("h", 1)
    par.add("scale", 1)
    par.add("info_scale", 1)
    m = KAPPA * (n_robots - 1)
    prior = par.add("prior", m, m)
    inv_noise = par.add("inv_noise", n_robots, n_robots)
    clearance = par.add("clearance", n_robots, n_robots)
    c = ca.SX.sym("c", n_robots * KAPPA * cfg.n_ctrl)
    per = KAPPA * cfg.n_ctrl
    shootings = [_own_samples(c[r * per:(r + 1) * per], poses0[r, :].T, h, cfg)
                 for r in range(n_robots)]
    quad_w = ca.DM(simpson_weights(cfg.n_steps, 1.0)) * h
    refs = [tuple(poses0[r, k] for k in range(KAPPA)) for r in range(n_robots)]

    def assemble(samples):
        g_o = ca.SX.zeros(m, m)
        ineq = []
        for i in range(n_robots):
            for j in range(i + 1, n_robots):
                ii, ij, jj = pair_information(samples[i][:3], samples[j][:3], refs[i], refs[j],
                                              quad_w, inv_noise[i, j], cfg.d_low_m, cfg.d_up_m)
                bi, bj = KAPPA * (i - 1), KAPPA * (j - 1)
                if i > 0:
                    g_o[bi:bi + KAPPA, bi:bi + KAPPA] += ii
                    g_o[bi:bi + KAPPA, bj:bj + KAPPA] += ij
                    g_o[bj:bj + KAPPA, bi:bi + KAPPA] += ij.T
                g_o[bj:bj + KAPPA, bj:bj + KAPPA] += jj
                ineq += _constraint_block(samples[i][:3], samples[j][:3], h, cfg, clearance[i, j])
        return [g_o], ineq

    def metric_of(infos, samples):
        phi = ca.diagcat(*[phi_tilde(refs[r], tuple(samples[r][k][-1] for k in range(KAPPA)))
                           for r in range(1, n_robots)])
        gram = phi.T @ (prior + infos[0]) @ phi
        return trace_metric(gram) if objective is Objective.TRACE \
            else generalized_mean_min(gram, cfg.p)
    return _lifted(par, c, shootings, assemble, metric_of)


@lru_cache(maxsize=8)
def _build_central_single(cfg: PlannerConfig, n_robots: int, objective: Objective) -> _Built:
    """The centralized problem in single shooting, for IPOPT's limited-memory Hessian.

    Decision variables are the control points only; the objective and the inequality rows
    are the lifted problem's single-shooting functions (the same metric and constraints).
    Its exact Hessian is dense in all 4 N n variables, and the lifted form's KKT system
    couples every sample through the ties of the n-1 blocks of G~o, so beyond a few robots
    neither is affordable (docs/results.md, "Centralized planner for 8 robots"); L-BFGS on
    4 N n variables is.
    """
    lifted = _build_central(cfg, n_robots, objective)
    c = ca.SX.sym("c", lifted.n_c)
    p = ca.SX.sym("p", lifted.params.size)
    scale = p[lifted.params.index("scale")]
    nlp = {"x": c, "p": p, "f": -lifted.objective_fn(c, p) / scale,
           "g": lifted.constraints_fn(c, p)}
    return _Built(lifted.params, lifted.n_c, 0, lifted.n_ineq, nlp, lifted.objective_fn,
                  ca.Function("lift", [c, p], [ca.SX(0, 1)]), lifted.constraints_fn,
                  hessian="limited-memory")


def _status_from(stats: dict) -> SolveStatus:
    return _IPOPT_STATUS.get(stats.get("return_status", ""), SolveStatus.FAILED)


def _check_finite(name: str, value, shape=None) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _initial_guess(cfg: PlannerConfig, t0_s: float, horizon_s: float,
                   warm: InputSpline | None) -> np.ndarray:
    lo, hi = cfg.bounds()
    if warm is None:
        # hovering is a stationary point of every metric (no motion, no new directions):
        # start from a slow circle instead (forward speed and yaw rate at 30 % of the box)
        guess = np.zeros((KAPPA, cfg.n_ctrl))
        guess[0] = 0.3 * cfg.u_up
        guess[3] = 0.3 * cfg.u_up
        return guess
    shifted = warm.resampled(t0_s, horizon_s, cfg.n_ctrl)
    return np.clip(shifted.control_points, lo, hi)


class _Solver:
    """Shared solve logic: bounds, scaling, warm start, status, keeping the previous plan."""

    def __init__(self, cfg: PlannerConfig) -> None:
        self.cfg = cfg
        self._lam: tuple[np.ndarray, np.ndarray] | None = None

    @staticmethod
    def _scaled(built: _Built, x0: np.ndarray, values: dict) -> np.ndarray:
        """Parameter vector whose objective scale is the metric of the initial guess, so
        IPOPT sees an objective of order one."""
        metric0 = float(built.objective_fn(x0, built.params.pack({**values, "scale": 1.0})))  # c only
        return built.params.pack({**values, "scale": max(abs(metric0), 1e-9)})

    def _run(self, built: _Built, c0: np.ndarray, p: np.ndarray, lbg_ineq: np.ndarray,
             t0_s: float, horizon_s: float, n_robots_in_x: int,
             previous: InputSpline | None, warm: bool) -> tuple[PlanResult, list[InputSpline]]:
        cfg = self.cfg
        lo, hi = cfg.bounds()
        lbc = np.tile(lo.ravel(), n_robots_in_x)
        ubc = np.tile(hi.ravel(), n_robots_in_x)
        c0 = np.clip(c0, lbc, ubc)
        x0 = np.concatenate([c0, np.asarray(built.lift_fn(c0, p)).ravel()])
        free = np.full(built.n_lift, np.inf)
        lbx, ubx = np.concatenate([lbc, -free]), np.concatenate([ubc, free])
        lbg = np.concatenate([lbg_ineq, np.zeros(built.n_lift)])
        ubg = np.concatenate([np.full(built.n_ineq, np.inf), np.zeros(built.n_lift)])
        use_warm = warm and self._lam is not None and self._lam[0].size == x0.size \
            and self._lam[1].size == lbg.size
        solver = built.solver(cfg, use_warm)
        kwargs = {"x0": x0, "p": p, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        if use_warm:
            kwargs["lam_x0"], kwargs["lam_g0"] = self._lam
        start = time.perf_counter()
        sol = solver(**kwargs)
        elapsed = time.perf_counter() - start
        stats = solver.stats()
        status = _status_from(stats)
        # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor); the plan must honour the box
        c_opt = np.clip(np.asarray(sol["x"]).ravel()[:built.n_c], lbc, ubc)
        metric0 = float(built.objective_fn(c0, p))
        violation = self._violation(built, c_opt, p, lbg_ineq)
        per = KAPPA * cfg.n_ctrl
        if status in (SolveStatus.TIMEOUT, SolveStatus.ITERATION_LIMIT) \
                and int(stats.get("iter_count", 0)) > 0 \
                and self._usable_iterate(built, c_opt, c0, p, lbg_ineq, metric0, violation):
            status = SolveStatus.FEASIBLE
            elapsed = time.perf_counter() - start        # the check is part of the solve
        if status.accepted and np.all(np.isfinite(c_opt)):
            metric = float(built.objective_fn(c_opt, p))
            # multipliers for the next warm start: a converged solve's, or an interrupted
            # one's if it was itself warm-started (then they are closer to the new point
            # than the older converged ones; a cold interrupted solve's are not)
            if status.converged or use_warm:
                self._lam = (np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel())
            plans = [InputSpline(t0_s, horizon_s, c_opt[r * per:(r + 1) * per]
                                 .reshape(KAPPA, cfg.n_ctrl).copy(), cfg.degree)
                     for r in range(n_robots_in_x)]
            return PlanResult(status, plans[0], metric, metric0, int(stats.get("iter_count", 0)),
                              elapsed, False, stats.get("return_status", ""),
                              *_eval_breakdown(stats), violation), plans
        log.warning("solve %s (%s); keeping the previous plan", status.value,
                    stats.get("return_status"))
        return PlanResult(status, previous, float("nan"), metric0, int(stats.get("iter_count", 0)),
                          elapsed, True, stats.get("return_status", ""),
                          *_eval_breakdown(stats), violation), []

    @staticmethod
    def _violation(built: _Built, c: np.ndarray, p: np.ndarray, lbg_ineq: np.ndarray) -> float:
        """Largest miss (m) of an inequality row at control points ``c``, on the poses they
        give (single shooting): 0 if every row holds, nan if ``c`` or a row is not finite."""
        if not np.all(np.isfinite(c)):
            return float("nan")
        g = np.asarray(built.constraints_fn(c, p), dtype=float).ravel()
        if not np.all(np.isfinite(g)):
            return float("nan")
        miss = np.where(np.isfinite(lbg_ineq), lbg_ineq - g, -np.inf)   # -inf: a row not imposed
        return float(max(0.0, miss.max())) if miss.size else 0.0

    @staticmethod
    def _usable_iterate(built: _Built, c: np.ndarray, c0: np.ndarray, p: np.ndarray,
                        lbg_ineq: np.ndarray, metric0: float, violation: float) -> bool:
        """An interrupted solve's last iterate is worth flying if it satisfies every
        inequality to ``FEASIBILITY_TOL_M``, re-evaluated in single shooting (on the poses
        the plan really gives, not on IPOPT's not yet consistent lifted variables), has a
        finite metric, and either the initial guess (the plan in force, shifted to the new
        horizon) misses a row by more than ``GUESS_VIOLATION_M`` or the iterate improves
        the guess's metric by at least ``MIN_IMPROVEMENT`` (relative).  ``violation``:
        :meth:`_violation` of ``c``."""
        if not violation <= FEASIBILITY_TOL_M:          # nan included
            return False
        metric = float(built.objective_fn(c, p))
        if not np.isfinite(metric):
            return False
        if not _Solver._violation(built, c0, p, lbg_ineq) <= GUESS_VIOLATION_M:
            return True
        return bool(metric > metric0 + MIN_IMPROVEMENT * abs(metric0))


def _flat(ctrl: np.ndarray) -> np.ndarray:
    """(4, N) control points -> the solver's layout (channel-major, N per channel)."""
    return np.asarray(ctrl, dtype=float).reshape(KAPPA, -1).ravel()


class LocalPlanner(_Solver):
    """One robot's decentralized planner (SAME or trace), built once per shape.

    Parameters
    ----------
    config : PlannerConfig
    role : Role.LEADER for robot 1, Role.FOLLOWER otherwise.
    n_slots : number of neighbour slots the problem is built for (unused slots are masked).
    objective : Objective.SAME or Objective.TRACE.
    """

    def __init__(self, config: PlannerConfig, role: Role, n_slots: int,
                 objective: Objective = Objective.SAME) -> None:
        super().__init__(config)
        objective = Objective(objective)
        if objective is Objective.LAMBDA_MIN:
            raise ValueError("objective: lambda_min is centralized; use CentralPlanner")
        if int(n_slots) != n_slots or n_slots < 1:
            raise ValueError(f"n_slots: must be a positive integer, got {n_slots!r}")
        self.role = Role(role)
        self.n_slots = int(n_slots)
        self.objective = objective
        self.current: InputSpline | None = None

    @property
    def built(self) -> _Built:
        return _build_local(self.cfg, self.role, self.n_slots, self.objective)

    def prepare(self) -> None:
        """Build the problem and both IPOPT instances (cold and warm-started) now, so that
        the first solves do not pay for them (about 0.5 s each on the build machine)."""
        built = self.built
        for warm in (False, True):
            built.solver(self.cfg, warm)

    def parameters(self, t0_s: float, horizon_s: float, own_pose0, own_prior_info_z,
                   neighbours: Sequence[NeighbourInfo],
                   own_plan: InputSpline | None | object = IN_FORCE) -> tuple[dict, np.ndarray]:
        """Named parameter values and constraint lower bounds of one solve (validated).

        ``own_plan``: the robot's plan in force as its neighbours know it (the half-space
        collision rows are built from it); default :attr:`current`, None: hovering."""
        cfg = self.cfg
        if own_plan is IN_FORCE:
            own_plan = self.current
        if not (np.isfinite(horizon_s) and horizon_s > 0):
            raise ValueError(f"horizon_s: must be finite and > 0, got {horizon_s!r}")
        pose0 = _check_finite("own_pose0", own_pose0, (KAPPA,))
        if len(neighbours) > self.n_slots:
            raise ValueError(f"neighbours: {len(neighbours)} exceed the {self.n_slots} slots")
        total_inv_noise = sum(float(nb.inv_noise) for nb in neighbours)
        values: dict = {"pose0": pose0, "h": horizon_s / cfg.n_steps, "scale": 1.0,
                        "info_scale": max(horizon_s * total_inv_noise, 1.0)}
        if self.role is Role.FOLLOWER:
            values["prior"] = _check_finite("own_prior_info_z", own_prior_info_z, (KAPPA, KAPPA))
        lbg = []
        n_con = cfg.n_samples - 1
        far = np.tile(pose0[:3] + np.array([1e3, 0.0, 0.0]), (cfg.n_samples, 1))
        halfspace = cfg.collision_rule == "halfspace"
        if halfspace:
            own_ref = predict_poses(pose0, own_plan, t0_s, horizon_s, cfg.n_steps)[:, :3]
            t_rel = 0.5 * (horizon_s / cfg.n_steps) * np.arange(cfg.n_samples)
            inside = (t_rel <= cfg.halfspace_window_s + 1e-9).astype(float)
            values["hs_inside"] = inside
        for k in range(self.n_slots):
            if k < len(neighbours):
                nb = neighbours[k]
                nb_pose0 = _check_finite(f"neighbours[{k}].pose0", nb.pose0, (KAPPA,))
                inv_noise = float(nb.inv_noise)
                if not (np.isfinite(inv_noise) and inv_noise >= 0):
                    raise ValueError(f"neighbours[{k}].inv_noise: must be finite and >= 0")
                poses = predict_poses(nb_pose0, nb.plan, t0_s, horizon_s, cfg.n_steps)
                clear = float(nb.clearance_m)
                if not (np.isfinite(clear) and clear >= 0):
                    raise ValueError(f"neighbours[{k}].clearance_m: must be finite and >= 0")
                values.update({f"active{k}": 1.0, f"inv_noise{k}": inv_noise,
                               f"clear{k}": clear, f"pos{k}": poses[:, :3], f"edge_w{k}": 0.0})
                d0 = float(np.linalg.norm(poses[0, :3] - pose0[:3]))
                lb = cfg.collision_lower_bounds(d0, clear, horizon_s)
                if halfspace:
                    normals, d_ref = _halfspace_normals(own_ref, poses[:, :3], pose0[:3])
                    values.update({f"normal{k}": normals, f"dref{k}": d_ref})
                    lb = lb * (1.0 - 0.5 * inside[1:])   # each end keeps half (_constraint_block)
                lbg += list(lb)
                lbg += [0.0 if nb.tree_edge else -np.inf] * n_con
                if self.role is Role.LEADER:
                    prior_j = np.eye(KAPPA) * 0.0 if nb.prior_info_z is None else \
                        _check_finite(f"neighbours[{k}].prior_info_z", nb.prior_info_z, (KAPPA, KAPPA))
                    values.update({f"ref{k}": poses[0], f"phi{k}": phi_tilde(poses[0], poses[-1]),
                                   f"prior{k}": prior_j})
            else:
                values.update({f"active{k}": 0.0, f"inv_noise{k}": 0.0, f"clear{k}": 0.0,
                               f"pos{k}": far, f"edge_w{k}": 0.0})
                if halfspace:
                    values.update({f"normal{k}": np.tile([1.0, 0.0, 0.0], (cfg.n_samples, 1)),
                                   f"dref{k}": np.zeros(cfg.n_samples)})
                lbg += [-np.inf] * (2 * n_con)
                if self.role is Role.LEADER:
                    values.update({f"ref{k}": np.zeros(KAPPA), f"phi{k}": np.eye(KAPPA),
                                   f"prior{k}": np.eye(KAPPA)})
        return values, np.asarray(lbg, dtype=float)

    def metric(self, control_points, t0_s, horizon_s, own_pose0, own_prior_info_z,
               neighbours) -> float:
        """The objective's metric (to be maximized) of given control points (4, N)."""
        values, _ = self.parameters(t0_s, horizon_s, own_pose0, own_prior_info_z, neighbours,
                                    None)
        return float(self.built.objective_fn(_flat(control_points), self.built.params.pack(values)))

    def solve(self, t0_s: float, horizon_s: float, own_pose0, own_prior_info_z,
              neighbours: Sequence[NeighbourInfo], initial: InputSpline | None = None,
              warm: bool = True, own_plan: InputSpline | None | object = IN_FORCE) -> PlanResult:
        """Solve robot i's Problem 1 over [t0, t0 + horizon] in the leader frame at t0.

        ``own_pose0``: (4,) own pose at t0 in that frame (x_hat_i; zeros for the leader).
        ``own_prior_info_z``: P~_i^-1 (followers).  ``initial``: initial guess (default:
        the current plan shifted to the new horizon, else a slow circle).  An infeasible
        problem with tree edges is retried (``relax_connectivity``) with each tree edge only
        kept from growing, then, if that is infeasible too, with the tree edges elastic (their
        growth penalized, ``edge_penalty_per_m2``, instead of forbidden); the result's
        message says which.  A failed solve keeps the plan in force unless it is unsafe
        (:meth:`_kept_plan_unsafe`): then the plan becomes zero inputs (braking).
        ``own_plan``: the plan in force as the neighbours know it (:meth:`parameters`).
        """
        values, lbg = self.parameters(t0_s, horizon_s, own_pose0, own_prior_info_z, neighbours,
                                      own_plan)
        guess = initial if initial is not None else self.current
        x0 = _flat(_initial_guess(self.cfg, t0_s, horizon_s, guess))
        p = self._scaled(self.built, x0, values)
        result, plans = self._run(self.built, x0, p, lbg, t0_s, horizon_s, 1, self.current, warm)
        if result.status is SolveStatus.INFEASIBLE and self.cfg.relax_connectivity \
                and any(nb.tree_edge for nb in neighbours):
            # connectivity is a performance constraint, collision a safety one: rather than
            # keep a plan that no longer fits the others', relax the tree edges and retry,
            # in two stages: first a long edge need no longer shrink (it still may not
            # grow); only if that is infeasible too do the tree edges become elastic: each
            # may grow, at a cost.  Dropping them at once let a robot with two conflicting
            # edges fly off, and a leader with six let five robots lose it (docs/results.md)
            elastic = {**values, **{f"edge_w{k}": self.cfg.edge_penalty_per_m2
                                    for k, nb in enumerate(neighbours) if nb.tree_edge}}
            for stage, relaxed, p_stage in (
                    ("tree edges may not grow", self._not_growing(lbg, values, neighbours), p),
                    ("tree edges elastic", self._without_tree_edges(lbg, len(neighbours)),
                     self._scaled(self.built, x0, elastic))):
                if np.array_equal(relaxed, lbg):    # no edge longer than keep_within: the
                    continue                        # first stage is the same problem
                retry, plans = self._run(self.built, x0, p_stage, relaxed, t0_s, horizon_s, 1,
                                         self.current, False)
                result = replace(retry, message=f"connectivity relaxed ({stage}); {retry.message}",
                                 solve_time_s=result.solve_time_s + retry.solve_time_s,
                                 iterations=result.iterations + retry.iterations)
                if retry.status is not SolveStatus.INFEASIBLE:
                    break
        if plans:
            self.current = plans[0]
        elif self.current is not None:
            unsafe = self._kept_plan_unsafe(self.current, own_pose0, t0_s, horizon_s, values,
                                            neighbours)
            if unsafe:
                # the plan in force would bring the robot within yl of a neighbour's plan,
                # or stretch a tree edge beyond what it is now (the neighbours have
                # re-planned without honouring it: flying it on lost a robot in Table III):
                # brake (zero inputs) instead of flying it
                self.current = InputSpline(t0_s, horizon_s,
                                           np.zeros((KAPPA, self.cfg.n_ctrl)), self.cfg.degree)
                result = replace(result, plan=self.current, kept_previous=False,
                                 message=f"{result.message}; previous plan {unsafe}: braking")
        return result

    def _edge_d0(self, values: dict, k: int) -> float:
        """Distance to neighbour slot k at the planning instant (sample 0)."""
        return float(np.linalg.norm(np.asarray(values[f"pos{k}"])[0]
                                    - np.asarray(values["pose0"])[:3]))

    def _connectivity_rows(self, k: int) -> slice:
        """Neighbour slot k's connectivity rows in the inequality vector (see
        :meth:`parameters`: per slot, n_con collision rows, then n_con connectivity rows)."""
        n_con = self.cfg.n_samples - 1
        return slice((2 * k + 1) * n_con, (2 * k + 2) * n_con)

    def _not_growing(self, lbg: np.ndarray, values: dict, neighbours) -> np.ndarray:
        """Lower bounds with each tree edge's row ``allowed(t) - d >= 0`` turned into
        ``max(keep_within, d0) - d >= 0``: the shrink requirement of a long edge lifted."""
        cfg = self.cfg
        h = float(values["h"])
        t_s = 0.5 * h * np.arange(1, cfg.n_samples)
        out = lbg.copy()
        for k, nb in enumerate(neighbours):
            if nb.tree_edge:
                d0 = self._edge_d0(values, k)
                allowed = np.maximum(cfg.keep_within_m, d0 - cfg.edge_shrink_speed_m_s * t_s)
                out[self._connectivity_rows(k)] = allowed - max(cfg.keep_within_m, d0)
        return out

    def _without_tree_edges(self, lbg: np.ndarray, n_neighbours: int) -> np.ndarray:
        out = lbg.copy()
        for k in range(n_neighbours):
            out[self._connectivity_rows(k)] = -np.inf
        return out

    def _kept_plan_unsafe(self, plan: InputSpline, own_pose0, t0_s: float, horizon_s: float,
                          values: dict, neighbours) -> str:
        """Why ``plan`` may not be flown on (empty if it may).

        * "unsafe": it comes within yl of a neighbour's predicted samples;
        * "stretches a tree edge": over the plan's own time span (not the held last input
          beyond it) a tree edge grows beyond ``max(keep_within, d0)`` (d0: the edge now)
          by more than the plan's own solve could have left it: the distance between a
          sample of this grid and the nearest one of the plan's grid (h/4 apart at most,
          the collision margin's argument: ``L h / 4``) plus IPOPT's acceptable violation.
          Such a plan is replaced by braking only if hovering is clear of every neighbour
          (a stopped robot can sit in a neighbour's path too).
        """
        cfg = self.cfg
        h = horizon_s / cfg.n_steps
        own = predict_poses(own_pose0, plan, t0_s, horizon_s, cfg.n_steps)[1:, :3]
        t_s = t0_s + 0.5 * h * np.arange(1, cfg.n_samples)
        inside = t_s <= plan.t_end_s + 1e-9
        slack = cfg.max_closing_speed_m_s * h / 4.0 + ACCEPTABLE_VIOLATION_M
        stretched = False
        hover_clear = True
        for k, nb in enumerate(neighbours):
            nbr = np.asarray(values[f"pos{k}"])[1:]
            d = np.linalg.norm(own - nbr, axis=1)
            if np.min(d) < cfg.collision_m:
                return "unsafe"
            hover_clear &= bool(np.min(np.linalg.norm(nbr - np.asarray(own_pose0)[:3], axis=1))
                                >= cfg.collision_m)
            if nb.tree_edge and np.any(inside) and np.max(d[inside]) > max(
                    cfg.keep_within_m, self._edge_d0(values, k)) + slack:
                stretched = True
        return "stretches a tree edge" if stretched and hover_clear else ""


class CentralPlanner(_Solver):
    """The centralized baseline: all robots' control points, lambda_min (eq. 36) of G~c."""

    def __init__(self, config: PlannerConfig, n_robots: int,
                 objective: Objective = Objective.LAMBDA_MIN) -> None:
        super().__init__(config)
        if int(n_robots) != n_robots or n_robots < 2:
            raise ValueError(f"n_robots: must be an integer >= 2, got {n_robots!r}")
        self.n_robots = int(n_robots)
        self.objective = Objective(objective)
        self.current: list[InputSpline] | None = None

    @property
    def hessian(self) -> str:
        """The Hessian this planner's problem uses, "exact" or "limited-memory"
        (``config.central_hessian`` with "auto" resolved)."""
        mode = self.cfg.central_hessian
        if mode == "auto":
            return "exact" if self.n_robots <= CENTRAL_EXACT_MAX_ROBOTS else "limited-memory"
        return mode

    @property
    def built(self) -> _Built:
        if self.hessian == "limited-memory":
            return _build_central_single(self.cfg, self.n_robots, self.objective)
        return _build_central(self.cfg, self.n_robots, self.objective)

    def parameters(self, horizon_s, poses0, prior_info_z, inv_noise, tree_edges, clearance=None):
        n = self.n_robots
        m = KAPPA * (n - 1)
        if not (np.isfinite(horizon_s) and horizon_s > 0):
            raise ValueError(f"horizon_s: must be finite and > 0, got {horizon_s!r}")
        values = {"poses0": _check_finite("poses0", poses0, (n, KAPPA)),
                  "h": horizon_s / self.cfg.n_steps, "scale": 1.0,
                  "info_scale": max(horizon_s * float(np.sum(inv_noise)) / n, 1.0),
                  "prior": _check_finite("prior_info_z", prior_info_z, (m, m)),
                  "inv_noise": _check_finite("inv_noise", inv_noise, (n, n)),
                  "clearance": np.zeros((n, n)) if clearance is None
                  else _check_finite("clearance", clearance, (n, n))}
        lbg = []
        edges = {tuple(sorted(e)) for e in tree_edges}
        q = values["poses0"]
        for i in range(n):
            for j in range(i + 1, n):
                n_con = self.cfg.n_samples - 1
                d0 = float(np.linalg.norm(q[i, :3] - q[j, :3]))
                lbg += list(self.cfg.collision_lower_bounds(d0, float(values["clearance"][i, j]),
                                                            horizon_s))
                lbg += [0.0 if (i, j) in edges else -np.inf] * n_con
        return values, np.asarray(lbg, dtype=float)

    def metric(self, control_points: Sequence, horizon_s, poses0, prior_info_z, inv_noise) -> float:
        values, _ = self.parameters(horizon_s, poses0, prior_info_z, inv_noise, [])
        x = np.concatenate([_flat(c) for c in control_points])
        return float(self.built.objective_fn(x, self.built.params.pack(values)))

    def solve(self, t0_s: float, horizon_s: float, poses0, prior_info_z, inv_noise,
              tree_edges=(), initial: Sequence[InputSpline] | None = None,
              warm: bool = True, clearance=None) -> tuple[PlanResult, list[InputSpline] | None]:
        """Solve for all robots at once; returns (result of robot 1, all plans in force).

        ``clearance``: optional (N, N) extra collision distances (see :func:`clearance_m`).
        """
        values, lbg = self.parameters(horizon_s, poses0, prior_info_z, inv_noise, tree_edges,
                                      clearance)
        guesses = initial if initial is not None else self.current
        x0 = np.concatenate([_flat(_initial_guess(self.cfg, t0_s, horizon_s,
                                                  None if guesses is None else guesses[r]))
                             for r in range(self.n_robots)])
        p = self._scaled(self.built, x0, values)
        result, plans = self._run(self.built, x0, p, lbg, t0_s, horizon_s, self.n_robots,
                                  None if self.current is None else self.current[0], warm)
        if plans:
            self.current = plans
        return result, self.current


def decentralized_round(solve_one, plans: dict[int, InputSpline | None], order: Sequence[int],
                        *, jacobi: bool = True, max_rounds: int = 5,
                        settle_tol: float = 1e-3) -> tuple[dict[int, InputSpline | None], int]:
    """In-process decentralized iterations: each robot re-solves given the others' plans.

    ``solve_one(i, plans) -> PlanResult`` solves robot i's local problem with the
    neighbours' plans taken from ``plans``.  Jacobi: every robot uses the previous round's
    plans; otherwise (Gauss-Seidel / asynchronous) each uses the latest.  Stops when no
    control point moves by more than ``settle_tol`` or after ``max_rounds``.

    Returns (plans, rounds used).
    """
    current = dict(plans)
    for rnd in range(1, max_rounds + 1):
        snapshot = dict(current)
        moved = 0.0
        for i in order:
            res = solve_one(i, snapshot if jacobi else current)
            if res.plan is not None:
                old = current.get(i)
                if old is not None and old.control_points.shape == res.plan.control_points.shape:
                    moved = max(moved, float(np.max(np.abs(old.control_points
                                                           - res.plan.control_points))))
                else:
                    moved = np.inf
                current[i] = res.plan
        if moved <= settle_tol:
            return current, rnd
    return current, max_rounds
