"""Range-only EKFs for the leader-frame relative poses (paper Sections II-A, II-C, IV-A, Remark 1).

Two filters over the leader-frame state of eq. (2), ``x_i = (1p_i, 1psi_i)`` (m, rad; frames
and units as in :mod:`planner.model`):

* :class:`CentralizedEKF` -- one EKF over the whole ``x = (x_2, ..., x_N)`` (shape
  ``(N-1)*4``), fed with every range of the group: the reference the decentralized filter is
  compared with, and the estimator behind the centralized planning baseline;
* :class:`DecentralizedEKF` -- the EKF of one follower ``i`` over its own ``x_i`` (4 states),
  fed with every range that involves ``i`` (its own ``d_ij`` and the ``d_ji`` it receives),
  using the neighbours' broadcast estimates ``x_hat_j`` and covariance blocks ``P_j``.  The
  neighbour's uncertainty is *considered* (added to the measurement covariance as
  ``H_j P_j H_j^T``, correlated between the measurements of one step that share the same
  neighbour), consistently with the block-diagonal approximation of eq. (17).

The leader (array index 0, robot 1 of the paper) has no state: it sits at the origin of its
own frame.  Robot indices are 0-based array indices everywhere; the state of array robot
``k >= 1`` is ``x[k-1]``.

Conventions (``docs/estimation.md`` has the long form):

* sampling period ``Ts`` (default 0.05 s); inputs are zero-order hold over each period and the
  prediction is the exact step :func:`planner.model.leader_frame_step`;
* one range measurement ``d_ij = ||p_j - p_i|| + nu``, ``nu ~ N(0, r)``: ``r`` is the discrete
  variance of one sample (default ``0.3 * Ts`` m^2, the paper's value read as a discrete
  variance); the continuous intensity that the Gramian uses is ``R = r * Ts`` (m^2 s);
* process noise: white relative-velocity noise of intensity ``q_vel_m2_s`` (per position axis)
  and yaw-rate noise ``q_yaw_rad2_s``; ``Q = diag(q_vel, q_vel, q_vel, q_yaw) * Ts`` per robot.

Consistency.  A plain EKF started from the paper's ``P0`` (0.63 m, 0.55 rad standard
deviations) is over-confident (the Jacobians are taken far from the truth while ``P`` is
still large).  The filters here use (i) an iterated (Gauss-Newton) update of all the ranges of
one step at once; (ii) batch MAP re-solves of the whole history at ``batch_times_s`` after the
start (:func:`batch_map`), after which the covariance is recursed along the MAP trajectory;
(iii) after the last of them, first-estimate Jacobians (F and H along the open-loop
propagation of the last MAP state), so that directions the motion leaves unobservable stay
unobservable.  The history is released only when the MAP covariance is "linear enough"
(``batch_release_curvature``), else re-solved every 2 s up to 60 s; and the decentralized
filter reports the second-order moments of the posterior its linearized ``(x, P)`` stands for
(:func:`leader_orbit_moments`, :func:`range_curvature_moments`: the arc of the rotation about
the leader and the range sphere, which matter with a single range neighbour).  The batch
problem is evaluated in closed form in x(t0) (:class:`BatchHistory`).  The decentralized
filter fuses the ranges to other followers by covariance
intersection (:func:`ci_weight`, ``neighbor_fusion="ci"``); the lead's plain "consider"
scheme (``neighbor_fusion="consider"``) is kept and measured over-confident.  The measured
NEES is in ``docs/estimation.md`` and pinned by ``tests/unit/test_estimation.py``.

Robustness.  Every measurement gets an :class:`UpdateStatus`; rejected ones leave the filter
unchanged and are counted.  Non-finite, negative and beyond-``Du`` ranges are rejected;
innovations whose squared Mahalanobis distance exceeds ``gate_sigma**2`` are gated; a
measurement stamped older than the filter time (by more than ``time_tolerance_s``) is *stale*
and dropped (no retrodiction: ``P`` is never touched by it); one stamped in the future is
dropped as well (predict first).  ``P`` is updated in Joseph form, symmetrized, and an update
that would leave it non-finite or not positive definite is refused.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy.stats import chi2

from planner.model import D_UP_M, KAPPA, leader_frame_step, rot_z, wrap_angle, zoh_body_displacement

__all__ = [
    "EstimationConfig",
    "UpdateStatus",
    "UpdateResult",
    "RangeMeasurement",
    "predict",
    "predict_robot",
    "predict_group",
    "range_jacobians",
    "ZohGroupStep",
    "group_step",
    "pair_selection",
    "group_ranges",
    "innovation_gate",
    "joseph_update",
    "iterated_update",
    "is_spd",
    "BatchHistory",
    "batch_map",
    "ci_weight",
    "nees",
    "range_curvature_moments",
    "leader_orbit_moments",
    "DecentralizedEKF",
    "CentralizedEKF",
]

_MIN_RANGE_M = 1e-6  # predicted ranges below this give no usable Jacobian


# --------------------------------------------------------------------------------------
# configuration and results
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EstimationConfig:
    """Parameters of both EKFs (defaults: the paper's Section VI values where it gives them).

    Attributes
    ----------
    ts_s : sampling period Ts of the EKF, s (the paper does not give it; 0.05 s = 20 Hz).
    range_var_m2 : discrete variance r of one range sample, m^2; ``None`` = the paper's
        ``0.3 * Ts`` (use ``0.1 * Ts`` for its 8-robot case).  The Gramian's continuous
        intensity is :attr:`range_intensity_m2_s` = ``r * Ts``.
    p0_diag : initial covariance per follower (x, y, z in m^2, yaw in rad^2), the paper's
        ``diag(0.4, 0.4, 0.4, 0.3)``.
    d_up_m : maximum sensing range Du, m; a measured range above it is rejected.
    gate_sigma : Mahalanobis gate on each scalar innovation, in standard deviations
        (``nu^2 / S > gate_sigma^2`` is gated; 4 sigma = chi-square 1 dof at 99.994 %);
        ``None`` disables gating.
    n_iterations : Gauss-Newton iterations of the iterated update (1 = plain EKF update).
    initial_inflation : factor on r at the filter's start time, decaying linearly to 1 over
        ``inflation_time_s`` (default 1.0 = off: with the batch solves it changed nothing
        measurable).
    inflation_time_s : duration of the inflation, s.
    q_vel_m2_s : intensity of the relative-velocity process noise per position axis, m^2/s.
    q_yaw_rad2_s : intensity of the relative yaw-rate process noise, rad^2/s.
    neighbor_cov_scale : factor on the neighbour covariance ``P_j`` considered by the
        decentralized filter (>= 1; > 1 accounts for the neglected cross-correlations).
    time_tolerance_s : a measurement stamped within this of the filter time is applied at the
        filter time; older ones are stale, newer ones are "future"; ``None`` = ``Ts / 2``.
    max_neighbor_age_s : a neighbour estimate stamped more than this before the filter time is
        stale; ``None`` = ``Ts / 2`` (the neighbour must broadcast its estimate of the same
        step).
    batch_times_s : times after the filter start (s) at which the filter re-solves the whole
        history since its start as one maximum-a-posteriori problem (:func:`batch_map`,
        Gauss-Newton / Levenberg-Marquardt on x(t0) through the exact dynamics) and restarts
        from the MAP trajectory's end with the covariance recursed along that trajectory; the
        history is dropped after the last one.  ``()`` disables it (plain iterated EKF).
    batch_max_iterations : Levenberg-Marquardt iterations of one batch solve.
    neighbor_fusion : decentralized filter only: ``"ci"`` (default) fuses the ranges to other
        followers by covariance intersection with the prior; ``"consider"`` is the plain
        update with the considered neighbour covariance (over-confident, see the docs).
    first_estimate_jacobians : after the last batch solve, evaluate F and H along the
        open-loop propagation of the last MAP state (one update iteration), not at the moving
        estimate; keeps unobservable directions unobservable.
    fej_reset_m, fej_reset_rad : the linearization point moves to the estimate when they
        differ by more than these (any follower, position in m / yaw in rad).
    batch_release_curvature : the history is dropped after the last of ``batch_times_s`` only
        if the MAP covariance is "linear enough": the curvature ratio ``c`` of
        :func:`range_curvature_moments` (squared second-order range error over the radial
        variance; 0.1: an expected NEES excess of 2.5 %) at most this for every follower;
        otherwise another batch solve is scheduled
        ``batch_extension_period_s`` later, up to ``batch_max_history_s`` (between them the
        filter uses first-estimate Jacobians along the last MAP trajectory).  ``None``: the
        fixed schedule.
    batch_max_history_s : the longest history kept for batch solves, s (from the start).
    batch_extension_period_s : period of those extra solves, s.
    curvature_correction : decentralized filter: :attr:`DecentralizedEKF.x_hat_i`,
        :attr:`~DecentralizedEKF.P_i` and :meth:`~DecentralizedEKF.info_z` report the
        second-order moments of the range-constrained posterior
        (:func:`range_curvature_moments`) rather than the linearization point and its
        covariance (``x``, ``P``, which the filter keeps).
    """

    ts_s: float = 0.05
    range_var_m2: float | None = None
    p0_diag: tuple[float, float, float, float] = (0.4, 0.4, 0.4, 0.3)
    d_up_m: float = D_UP_M
    gate_sigma: float | None = 4.0
    n_iterations: int = 5
    initial_inflation: float = 1.0
    inflation_time_s: float = 2.0
    q_vel_m2_s: float = 1e-6
    q_yaw_rad2_s: float = 1e-7
    neighbor_cov_scale: float = 1.0
    time_tolerance_s: float | None = None
    max_neighbor_age_s: float | None = None
    batch_times_s: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0)
    batch_max_iterations: int = 20
    neighbor_fusion: str = "ci"
    first_estimate_jacobians: bool = True
    fej_reset_m: float = 0.2
    fej_reset_rad: float = 0.1
    batch_release_curvature: float | None = 0.1
    batch_max_history_s: float = 60.0
    batch_extension_period_s: float = 2.0
    curvature_correction: bool = True

    def __post_init__(self) -> None:
        def _pos(name, v, allow_zero=False):
            if not (isinstance(v, (int, float)) and math.isfinite(v)
                    and (v >= 0 if allow_zero else v > 0)):
                raise ValueError(f"EstimationConfig.{name}: must be finite and "
                                 f"{'>= 0' if allow_zero else '> 0'}, got {v!r}")
        _pos("ts_s", self.ts_s)
        if self.range_var_m2 is not None:
            _pos("range_var_m2", self.range_var_m2)
        if len(self.p0_diag) != KAPPA:
            raise ValueError(f"EstimationConfig.p0_diag: need {KAPPA} entries, got {self.p0_diag!r}")
        for v in self.p0_diag:
            _pos("p0_diag", v)
        if not (self.d_up_m > 0):  # inf allowed: "fully connected" runs
            raise ValueError(f"EstimationConfig.d_up_m: must be > 0, got {self.d_up_m!r}")
        if self.gate_sigma is not None:
            _pos("gate_sigma", self.gate_sigma)
        if not (isinstance(self.n_iterations, int) and self.n_iterations >= 1):
            raise ValueError(f"EstimationConfig.n_iterations: must be an int >= 1, got {self.n_iterations!r}")
        _pos("initial_inflation", self.initial_inflation)
        if self.initial_inflation < 1.0:
            raise ValueError("EstimationConfig.initial_inflation: must be >= 1")
        _pos("inflation_time_s", self.inflation_time_s, allow_zero=True)
        _pos("q_vel_m2_s", self.q_vel_m2_s, allow_zero=True)
        _pos("q_yaw_rad2_s", self.q_yaw_rad2_s, allow_zero=True)
        _pos("neighbor_cov_scale", self.neighbor_cov_scale)
        if self.neighbor_cov_scale < 1.0:
            raise ValueError("EstimationConfig.neighbor_cov_scale: must be >= 1")
        if self.time_tolerance_s is not None:
            _pos("time_tolerance_s", self.time_tolerance_s, allow_zero=True)
        if self.max_neighbor_age_s is not None:
            _pos("max_neighbor_age_s", self.max_neighbor_age_s, allow_zero=True)
        times = tuple(self.batch_times_s)
        for v in times:
            _pos("batch_times_s", v)
        if list(times) != sorted(set(times)):
            raise ValueError("EstimationConfig.batch_times_s: must be strictly increasing")
        _pos("fej_reset_m", self.fej_reset_m)
        if self.batch_release_curvature is not None:
            _pos("batch_release_curvature", self.batch_release_curvature)
        _pos("batch_max_history_s", self.batch_max_history_s)
        _pos("batch_extension_period_s", self.batch_extension_period_s)
        _pos("fej_reset_rad", self.fej_reset_rad)
        if self.neighbor_fusion not in ("ci", "consider"):
            raise ValueError("EstimationConfig.neighbor_fusion: 'ci' or 'consider'")
        if not (isinstance(self.batch_max_iterations, int) and self.batch_max_iterations >= 1):
            raise ValueError("EstimationConfig.batch_max_iterations: must be an int >= 1")

    @property
    def r_m2(self) -> float:
        """Discrete variance r of one range sample, m^2."""
        return 0.3 * self.ts_s if self.range_var_m2 is None else float(self.range_var_m2)

    @property
    def range_intensity_m2_s(self) -> float:
        """Continuous intensity R = r * Ts (m^2 s) to give the Gramian (``noise_var``)."""
        return self.r_m2 * self.ts_s

    @property
    def tolerance_s(self) -> float:
        return 0.5 * self.ts_s if self.time_tolerance_s is None else float(self.time_tolerance_s)

    @property
    def neighbor_age_s(self) -> float:
        return 0.5 * self.ts_s if self.max_neighbor_age_s is None else float(self.max_neighbor_age_s)

    @property
    def gate_threshold(self) -> float:
        """Threshold on nu^2 / S (inf when gating is off)."""
        return math.inf if self.gate_sigma is None else float(self.gate_sigma) ** 2

    def p0(self) -> np.ndarray:
        """Initial covariance of one follower, (4, 4)."""
        return np.diag(np.asarray(self.p0_diag, dtype=float))

    def q_robot(self, dt_s: float | None = None) -> np.ndarray:
        """Process-noise covariance of one follower over one step, (4, 4)."""
        dt = self.ts_s if dt_s is None else dt_s
        return np.diag([self.q_vel_m2_s, self.q_vel_m2_s, self.q_vel_m2_s, self.q_yaw_rad2_s]) * dt

    def inflation(self, elapsed_s: float) -> float:
        """Factor on r after ``elapsed_s`` seconds of filtering."""
        if self.initial_inflation == 1.0 or self.inflation_time_s == 0.0:
            return 1.0
        frac = max(0.0, 1.0 - elapsed_s / self.inflation_time_s)
        return 1.0 + (self.initial_inflation - 1.0) * frac


class UpdateStatus(enum.Enum):
    """Fate of one range measurement."""

    ACCEPTED = "accepted"
    GATED = "gated"                                   # Mahalanobis gate
    REJECTED_NONFINITE = "rejected_nonfinite"         # NaN/inf range
    REJECTED_NEGATIVE = "rejected_negative"           # range < 0
    REJECTED_BEYOND_RANGE = "rejected_beyond_range"   # range > Du
    REJECTED_NEIGHBOR = "rejected_neighbor"           # neighbour estimate non-finite / not SPD / bad index
    REJECTED_DEGENERATE = "rejected_degenerate"       # predicted range ~ 0: no Jacobian
    REJECTED_NUMERICAL = "rejected_numerical"         # update refused: P would not stay SPD
    STALE = "stale"                                   # measurement or neighbour estimate too old
    FUTURE = "future"                                 # stamped after the filter time


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one update call (one entry per measurement, in the order given).

    ``innovation``, ``innovation_var`` and ``mahalanobis2`` are evaluated at the prior (before
    the iterations): ``nu = d - h(x_prior)``, ``S = H P H^T + R_eff`` (scalar, per
    measurement), ``nu^2 / S``; NaN where the measurement was rejected before gating.
    """

    statuses: tuple[UpdateStatus, ...]
    innovation: np.ndarray
    innovation_var: np.ndarray
    mahalanobis2: np.ndarray
    n_iterations: int = 0

    @property
    def n_accepted(self) -> int:
        return sum(s is UpdateStatus.ACCEPTED for s in self.statuses)

    @property
    def status(self) -> UpdateStatus | None:
        """The status of a single measurement; for several, ACCEPTED if any was, else the first."""
        if not self.statuses:
            return None
        if len(self.statuses) == 1 or self.n_accepted == 0:
            return self.statuses[0]
        return UpdateStatus.ACCEPTED


@dataclass(frozen=True)
class RangeMeasurement:
    """One range that involves the decentralized filter's robot.

    Attributes
    ----------
    range_m : measured distance, m (by the filter's robot or received from the other one).
    neighbor : array index of the other robot (0 = leader).
    x_neighbor : (4,) the neighbour's leader-frame estimate; ignored (may be None) for the leader.
    p_neighbor : (4, 4) the neighbour's covariance block; ignored for the leader.
    t_s : measurement time, s (None = the filter time).
    t_neighbor_s : time of the neighbour estimate, s (None = the filter time).
    """

    range_m: float
    neighbor: int
    x_neighbor: np.ndarray | None = None
    p_neighbor: np.ndarray | None = None
    t_s: float | None = None
    t_neighbor_s: float | None = None


# --------------------------------------------------------------------------------------
# pure functions
# --------------------------------------------------------------------------------------


def is_spd(P: np.ndarray) -> bool:
    """True if P is finite, symmetric (to 1e-9 relative) and positive definite."""
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.shape[0] != P.shape[1] or not np.all(np.isfinite(P)):
        return False
    scale = max(1.0, float(np.max(np.abs(P))))
    if np.max(np.abs(P - P.T)) > 1e-9 * scale:
        return False
    return _chol_ok(P)


def _gain(PHt: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Kalman gain ``K = P H^T S^-1`` (``PHt`` (n, m), S (m, m) symmetric positive definite);
    closed-form inverse for m = 1, 2 (the usual one or two ranges of a pair), else a solve.
    Raises numpy.linalg.LinAlgError if S is singular."""
    m = S.shape[0]
    if m == 1:
        s = float(S[0, 0])
        if not s > 0.0:
            raise np.linalg.LinAlgError("singular innovation covariance")
        return PHt / s
    if m == 2:
        a, b, c, d = S.ravel().tolist()
        det = a * d - b * c
        if not det > 0.0:
            raise np.linalg.LinAlgError("singular innovation covariance")
        return PHt @ (np.array([[d, -b], [-c, a]]) / det)
    return np.linalg.solve(S, PHt.T).T


def _chol_ok(P: np.ndarray) -> bool:
    """:func:`is_spd` for a matrix symmetric by construction: finite and Cholesky succeeds."""
    if not np.isfinite(P).all():
        return False
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return True


def predict(x: np.ndarray, P: np.ndarray, x_pred: np.ndarray, F: np.ndarray,
            Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Generic EKF prediction: returns ``(x_pred, F P F^T + Q)`` (symmetrized)."""
    P_new = F @ P @ F.T + Q
    return np.asarray(x_pred, dtype=float), 0.5 * (P_new + P_new.T)


def predict_robot(x_i, P_i, u_i, u_leader, dt_s: float, Q) -> tuple[np.ndarray, np.ndarray]:
    """Predict one follower over one ZOH step of eq. (2).

    x_i (4,), P_i (4, 4); u_i, u_leader (4,) body twists (vx, vy, vz, yaw_rate) of the robot and
    of the leader, held over ``dt_s``; Q (4, 4).  The yaw is wrapped to [-pi, pi).
    """
    x_next, F = leader_frame_step(x_i, u_i, u_leader, dt_s)
    x_next[3] = wrap_angle(x_next[3])
    return predict(x_i, P_i, x_next, F, Q)


def _zoh_displacement(vx: float, vy: float, vz: float, yaw_rate: float, dt_s: float):
    """Scalar :func:`planner.model.zoh_body_displacement` (same series below |w dt| = 1e-4)."""
    phi = yaw_rate * dt_s
    if abs(phi) < 1e-4:
        phi2 = phi * phi
        s, c = 1.0 - phi2 / 6.0, phi * (0.5 - phi2 / 24.0)
    else:
        s, c = math.sin(phi) / phi, (1.0 - math.cos(phi)) / phi
    return (dt_s * (s * vx - c * vy), dt_s * (c * vx + s * vy), dt_s * vz)


class ZohGroupStep:
    """Exact ZOH step of eq. (2) for all followers at once, for fixed inputs (callable).

    ``ZohGroupStep(inputs, dt_s)(x) -> (x_next, F)``: inputs (N, 4) (row 0 = leader), x
    ((N-1)*4,); x_next has wrapped yaws, F is the block-diagonal Jacobian.  The input-only
    parts (body displacements, leader turn) are computed once, so re-evaluating the step at
    other linearization points (iterations, batch solves) is cheap.  Equal to
    :func:`planner.model.leader_frame_step` robot by robot.
    """

    __slots__ = ("n_f", "d_i", "d_1", "rt", "turn", "dyaw", "_one")

    def __init__(self, inputs, dt_s: float):
        inputs = np.asarray(inputs, dtype=float)
        self.n_f = inputs.shape[0] - 1
        self._one = None
        if self.n_f == 1:
            # scalar arithmetic: the decentralized filter's hot path (same formulas)
            (v1x, v1y, v1z, w1), (vix, viy, viz, wi) = inputs.tolist()
            di, d1 = _zoh_displacement(vix, viy, viz, wi, dt_s), _zoh_displacement(v1x, v1y, v1z, w1, dt_s)
            self.turn = w1 * dt_s
            ca, sa = math.cos(self.turn), math.sin(self.turn)
            self.d_i = np.array([di])
            self.d_1 = np.array(d1)
            self.rt = np.array([[ca, sa, 0.0], [-sa, ca, 0.0], [0.0, 0.0, 1.0]])   # R_z(w1 dt)^T
            self.dyaw = np.array([(wi - w1) * dt_s])
            self._one = (*di, *d1, ca, sa, (wi - w1) * dt_s)
            return
        u_f, u_1 = inputs[1:], inputs[0]
        self.d_i = np.stack(zoh_body_displacement(u_f[:, 0], u_f[:, 1], u_f[:, 2], u_f[:, 3], dt_s), axis=1)
        self.d_1 = np.array(zoh_body_displacement(u_1[0], u_1[1], u_1[2], u_1[3], dt_s), dtype=float)
        self.turn = float(u_1[3] * dt_s)
        self.rt = rot_z(self.turn).T
        self.dyaw = (u_f[:, 3] - u_1[3]) * dt_s

    def __call__(self, x) -> tuple[np.ndarray, np.ndarray]:
        if self.n_f == 1:
            return self._call_one(x)
        xs = np.asarray(x, dtype=float).reshape(self.n_f, KAPPA)
        c, s = np.cos(xs[:, 3]), np.sin(xs[:, 3])
        d_i = self.d_i
        moved = xs[:, :3] - self.d_1
        moved[:, 0] += c * d_i[:, 0] - s * d_i[:, 1]
        moved[:, 1] += s * d_i[:, 0] + c * d_i[:, 1]
        moved[:, 2] += d_i[:, 2]
        rt = self.rt
        out = np.empty_like(xs)
        out[:, :3] = moved @ rt.T
        out[:, 3] = wrap_angle(xs[:, 3] + self.dyaw)
        dcol = np.zeros((self.n_f, 3))
        dcol[:, 0] = -s * d_i[:, 0] - c * d_i[:, 1]
        dcol[:, 1] = c * d_i[:, 0] - s * d_i[:, 1]
        n = KAPPA * self.n_f
        F = np.zeros((n, n))
        for k in range(self.n_f):
            o = KAPPA * k
            F[o:o + 3, o:o + 3] = rt
            F[o:o + 3, o + 3] = rt @ dcol[k]
            F[o + 3, o + 3] = 1.0
        return out.reshape(-1), F


    def _call_one(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Scalar fast path for one follower (the decentralized filter)."""
        px, py, pz, yaw = (x.tolist() if isinstance(x, np.ndarray) else [float(v) for v in x])
        dx, dy, dz, d1x, d1y, d1z, ca, sa, dyaw = self._one
        c, s = math.cos(yaw), math.sin(yaw)
        mx = px + c * dx - s * dy - d1x
        my = py + s * dx + c * dy - d1y
        mz = pz + dz - d1z
        cx, cy = -s * dx - c * dy, c * dx - s * dy
        yaw_n = (yaw + dyaw + math.pi) % (2.0 * math.pi) - math.pi
        x_next = np.array([ca * mx + sa * my, -sa * mx + ca * my, mz, yaw_n])
        F = np.array([[ca, sa, 0.0, ca * cx + sa * cy],
                      [-sa, ca, 0.0, -sa * cx + ca * cy],
                      [0.0, 0.0, 1.0, 0.0],
                      [0.0, 0.0, 0.0, 1.0]])
        return x_next, F


def group_step(x, inputs, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH step of eq. (2) for all followers: ``ZohGroupStep(inputs, dt_s)(x)``."""
    return ZohGroupStep(inputs, dt_s)(x)


def predict_group(x, P, inputs, dt_s: float, Q) -> tuple[np.ndarray, np.ndarray]:
    """Predict the whole group: x ((N-1)*4,), P square, inputs (N, 4) (row 0 = leader), Q square."""
    x_next, F = ZohGroupStep(inputs, dt_s)(x)
    return predict(x, P, x_next, F, Q)


def range_jacobians(p_i, p_j) -> tuple[float, np.ndarray, np.ndarray]:
    """Eq. (21): range h = ||p_j - p_i|| and its Jacobians w.r.t. x_i and x_j (each (4,)).

    ``H_i = [(p_i - p_j)^T / h, 0]``, ``H_j = -H_i``; positions in the leader frame (the
    leader is at the origin).  Raises ValueError if h < 1e-6 m (no direction).
    """
    diff = np.asarray(p_i, dtype=float)[:3] - np.asarray(p_j, dtype=float)[:3]
    h = float(np.linalg.norm(diff))
    if h < _MIN_RANGE_M:
        raise ValueError("range_jacobians: coincident positions")
    H_i = np.zeros(KAPPA)
    H_i[:3] = diff / h
    return h, H_i, -H_i


def pair_selection(pairs, n_robots: int) -> np.ndarray:
    """Signed incidence (M, N-1): +1 at the measuring follower, -1 at the measured one."""
    pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
    sel = np.zeros((pairs.shape[0], n_robots))
    rows = np.arange(pairs.shape[0])
    sel[rows, pairs[:, 0]] += 1.0
    sel[rows, pairs[:, 1]] -= 1.0
    return sel[:, 1:]


def group_ranges(x, pairs, selection: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Predicted ranges of ordered pairs and their Jacobian w.r.t. the whole x (eq. 18/21).

    x ((N-1)*4,); pairs (M, 2) int array of array robot indices (0 = leader); selection the
    cached :func:`pair_selection` (optional).  Returns h (M,) and H (M, (N-1)*4).
    """
    x = np.asarray(x, dtype=float)
    n_f = x.size // KAPPA
    if selection is None:
        selection = pair_selection(pairs, n_f + 1)
    pos = x.reshape(n_f, KAPPA)[:, :3]
    diff = selection @ pos                       # p_i - p_j (leader at the origin)
    h = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    unit = diff / np.maximum(h, _MIN_RANGE_M)[:, None]
    H = np.zeros((selection.shape[0], n_f, KAPPA))
    H[:, :, :3] = selection[:, :, None] * unit[:, None, :]
    return h, H.reshape(selection.shape[0], -1)


def innovation_gate(nu, S_diag, threshold: float) -> np.ndarray:
    """Squared Mahalanobis distances nu^2 / S and the mask of those within the gate."""
    nu = np.asarray(nu, dtype=float)
    S_diag = np.asarray(S_diag, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        m2 = nu * nu / S_diag
    return m2, np.isfinite(m2) & (m2 <= threshold)


def joseph_update(P, K, H, R) -> np.ndarray:
    """Joseph-form covariance update ``(I - K H) P (I - K H)^T + K R K^T`` (symmetrized)."""
    P = np.asarray(P, dtype=float)
    IKH = np.eye(P.shape[0]) - K @ H
    P_new = IKH @ P @ IKH.T + K @ np.atleast_2d(R) @ K.T
    return 0.5 * (P_new + P_new.T)


def iterated_update(x, P, z, h_fn: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], R, *,
                    n_iterations: int = 5, tol: float = 1e-7, wrap_yaw: bool = True,
                    first: tuple[np.ndarray, np.ndarray] | None = None):
    """Iterated EKF (Gauss-Newton) update of a vector of measurements.

    Iterates ``x_{k+1} = x_prior + K_k (z - h(x_k) - H_k (x_prior - x_k))`` with
    ``K_k = P H_k^T (H_k P H_k^T + R)^-1``, H_k the Jacobian at x_k; ``n_iterations = 1`` is
    the plain EKF update.  The covariance is the Joseph form with the last Jacobian.

    Parameters
    ----------
    x (n,), P (n, n) prior; z (m,) measurements; h_fn(x) -> (h (m,), H (m, n)); R (m, m).
    Yaw components (every 4th from index 3) are wrapped when ``wrap_yaw``.  ``first``: the
    caller's ``h_fn(x)`` if it has it (saves one evaluation).

    Returns
    -------
    x_post (n,), P_post (n, n), iterations done.  Raises numpy.linalg.LinAlgError if the
    innovation covariance is singular.
    """
    x_prior = np.asarray(x, dtype=float)
    P = np.asarray(P, dtype=float)
    z = np.asarray(z, dtype=float)
    R = np.atleast_2d(np.asarray(R, dtype=float))
    x_k = x_prior.copy()
    done = 0
    for done in range(1, n_iterations + 1):
        h, H = h_fn(x_k) if (done > 1 or first is None) else first
        PHt = P @ H.T
        S = H @ PHt + R
        K = _gain(PHt, S)                        # P H^T S^-1 (S symmetric positive definite)
        x_new = x_prior + K @ (z - h - H @ (x_prior - x_k))
        step = float(np.max(np.abs(x_new - x_k)))
        x_k = x_new
        if step < tol:
            break
    if n_iterations > 1:
        # covariance at the final linearization point
        h, H = h_fn(x_k)
        PHt = P @ H.T
        S = H @ PHt + R
        K = _gain(PHt, 0.5 * (S + S.T))
    P_post = joseph_update(P, K, H, R)
    if wrap_yaw:
        x_k[3::KAPPA] = wrap_angle(x_k[3::KAPPA])
    return x_k, P_post, done


class BatchHistory:
    """The filter's history since its start, as arrays, for :func:`batch_map`.

    Predictions are stored as the input-only parts of their ZOH steps (body displacements
    ``D_i`` of the followers and ``D_1`` of the leader, the leader's turn ``w_1 dt``, the
    relative yaw increments) and their ``Q``; each set of screened ranges as its rows
    ``d_r = || sum_f S[r, f] 1p_f(t_k) + c_r || + nu``, ``nu ~ N(0, R)`` (``S`` the signed
    follower incidence of :func:`pair_selection`, ``c`` a known offset: minus the neighbour's
    broadcast position for a decentralized neighbour range, zero otherwise), with ``k`` the
    number of predictions before it.
    """

    def __init__(self, n_followers: int):
        self.n_f = int(n_followers)
        self.d_i: list[np.ndarray] = []      # per step (n_f, 3)
        self.d_1: list[np.ndarray] = []      # per step (3,)
        self.turn: list[float] = []          # per step, leader turn w_1 dt, rad
        self.dyaw: list[np.ndarray] = []     # per step (n_f,), (w_i - w_1) dt, rad
        self.Q: list[np.ndarray] = []        # per step (n, n)
        self.events: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    @property
    def n_steps(self) -> int:
        return len(self.turn)

    def add_step(self, step: "ZohGroupStep", Q: np.ndarray) -> None:
        self.d_i.append(step.d_i)
        self.d_1.append(step.d_1)
        self.turn.append(step.turn)
        self.dyaw.append(step.dyaw)
        self.Q.append(Q)

    def add_ranges(self, S, c, z, R) -> None:
        """Ranges measured after the last prediction: S (m, n_f), c (m, 3), z (m,), R (m, m)."""
        self.events.append((self.n_steps, np.asarray(S, dtype=float), np.asarray(c, dtype=float),
                            np.asarray(z, dtype=float), np.asarray(R, dtype=float)))


class _BatchProblem:
    """:class:`BatchHistory` compiled for evaluation at any x(t0) in closed form.

    Closed form of the ZOH dynamics of eq. (2) (:func:`planner.model.leader_frame_step`,
    ``1p' = R_z(w_1 dt)^T (1p + R_z(1psi) D_i - D_1)``, ``1psi' = 1psi + (w_i - w_1) dt``): with
    the leader's accumulated turn ``theta_k = sum_{m<k} w_1 dt`` and ``c_k = sum_{m<k} dyaw_m``,

        1psi(t_k) = 1psi(t0) + c_k,
        1p(t_k) = R_z(theta_k)^T (1p(t0) + R_z(1psi(t0)) a_k - b_k),
        a_k = sum_{m<k} R_z(theta_m + c_m) D_i,m,   b_k = sum_{m<k} R_z(theta_m) D_1,m

    (``a_k``, ``b_k``: displacements of the follower and of the leader in the leader frame
    at t0, independent of x(t0)).  A range is invariant under the common rotation
    ``R_z(theta_k)^T``, so with ``q_f = 1p_f(t0) + R_z(1psi_f(t0)) a_k - b_k`` a row is
    ``|| sum_f S[r, f] q_f + R_z(theta_k) c_r ||``: linear in the positions and in
    (cos, sin) of the yaws at t0, for every row at once.
    """

    def __init__(self, hist: BatchHistory):
        n_f = hist.n_f
        self.n_f, self.n = n_f, KAPPA * n_f
        K = hist.n_steps
        self.K = K
        turn = np.asarray(hist.turn, dtype=float).reshape(K)
        dyaw = np.asarray(hist.dyaw, dtype=float).reshape(K, n_f)
        d_i = np.asarray(hist.d_i, dtype=float).reshape(K, n_f, 3)
        d_1 = np.asarray(hist.d_1, dtype=float).reshape(K, 3)
        theta = np.concatenate([[0.0], np.cumsum(turn)])                       # (K+1,)
        cyaw = np.concatenate([np.zeros((1, n_f)), np.cumsum(dyaw, axis=0)])    # (K+1, n_f)
        ang = theta[:-1, None] + cyaw[:-1]
        ca, sa = np.cos(ang), np.sin(ang)
        a = np.zeros((K + 1, n_f, 3))
        a[1:, :, 0] = np.cumsum(ca * d_i[..., 0] - sa * d_i[..., 1], axis=0)
        a[1:, :, 1] = np.cumsum(sa * d_i[..., 0] + ca * d_i[..., 1], axis=0)
        a[1:, :, 2] = np.cumsum(d_i[..., 2], axis=0)
        ct, st = np.cos(theta[:-1]), np.sin(theta[:-1])
        b = np.zeros((K + 1, 3))
        b[1:, 0] = np.cumsum(ct * d_1[:, 0] - st * d_1[:, 1])
        b[1:, 1] = np.cumsum(st * d_1[:, 0] + ct * d_1[:, 1])
        b[1:, 2] = np.cumsum(d_1[:, 2])
        self.theta, self.cyaw, self.a, self.b = theta, cyaw, a, b
        self.turn, self.d_i = turn, d_i
        self.Q = hist.Q
        ev = hist.events
        self.ev_k = [e[0] for e in ev]
        sizes = [e[3].size for e in ev]
        self.ev_slices = []
        o = 0
        for m in sizes:
            self.ev_slices.append(slice(o, o + m))
            o += m
        self.M = o
        if o:
            k_r = np.concatenate([np.full(e[3].size, e[0], dtype=int) for e in ev])
            S = np.concatenate([e[1] for e in ev]).reshape(o, n_f)
            c = np.concatenate([e[2] for e in ev]).reshape(o, 3)
            self.z = np.concatenate([e[3] for e in ev])
        else:
            k_r, S, c, self.z = np.zeros(0, int), np.zeros((0, n_f)), np.zeros((0, 3)), np.zeros(0)
        self.R_blocks = [e[4] for e in ev]
        self.k_r, self.S, self.c = k_r, S, c
        th = theta[k_r]
        cr, sr = np.cos(th), np.sin(th)
        c_rot = np.stack([cr * c[:, 0] - sr * c[:, 1], sr * c[:, 0] + cr * c[:, 1], c[:, 2]], axis=1)
        self.const = c_rot - S.sum(axis=1)[:, None] * b[k_r]        # R_z(theta) c - (sum_f S) b_k
        self.a_r = a[k_r]                                            # (M, n_f, 3)
        self.sd = np.sqrt(np.concatenate([np.diag(R) for R in self.R_blocks])) if o else np.zeros(0)
        self.diagonal = all(np.count_nonzero(R - np.diag(np.diag(R))) == 0 for R in self.R_blocks)

    def whitener(self, mask: np.ndarray):
        """W for the kept rows: a vector (diagonal R) or a sparse block-diagonal matrix."""
        if self.diagonal:
            return 1.0 / self.sd[mask]
        from scipy.sparse import block_diag
        blocks = []
        for sl, R in zip(self.ev_slices, self.R_blocks):
            m = mask[sl]
            if m.any():
                blocks.append(np.linalg.inv(np.linalg.cholesky(R[np.ix_(m, m)])))
        return block_diag(blocks, format="csr")

    def ranges(self, x0, rows=None, want_jac: bool = False):
        """Predicted ranges h (of ``rows``, default all) and dh/dx(t0) (``want_jac``), or, if
        not ``want_jac``, the intermediate terms that :meth:`jacobian` completes."""
        X = np.asarray(x0, dtype=float).reshape(self.n_f, KAPPA)
        S = self.S if rows is None else self.S[rows]
        a_r = self.a_r if rows is None else self.a_r[rows]
        const = self.const if rows is None else self.const[rows]
        cy, sy = np.cos(X[:, 3]), np.sin(X[:, 3])
        ra_x = cy * a_r[..., 0] - sy * a_r[..., 1]                   # R_z(1psi(t0)) a_k, (m, n_f)
        ra_y = sy * a_r[..., 0] + cy * a_r[..., 1]
        diff = S @ X[:, :3] + const
        diff[:, 0] += np.einsum("rf,rf->r", S, ra_x)
        diff[:, 1] += np.einsum("rf,rf->r", S, ra_y)
        diff[:, 2] += np.einsum("rf,rf->r", S, a_r[..., 2])
        h = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        parts = (S, diff, h, ra_x, ra_y)
        return (h, self.jacobian(parts)) if want_jac else (h, parts)

    def jacobian(self, parts) -> np.ndarray:
        """dh/dx(t0) (m, n) from the terms of :meth:`ranges` at the same x(t0)."""
        S, diff, h, ra_x, ra_y = parts
        u = diff / np.maximum(h, _MIN_RANGE_M)[:, None]
        H = np.empty((S.shape[0], self.n_f, KAPPA))
        H[:, :, :3] = S[:, :, None] * u[:, None, :]
        # d/dpsi R_z(psi) a = (-(R a)_y, (R a)_x, 0)
        H[:, :, 3] = S * (u[:, 1:2] * ra_x - u[:, 0:1] * ra_y)
        return H.reshape(S.shape[0], self.n)

    def states(self, x0) -> np.ndarray:
        """x(t_k), k = 0..K, along the deterministic trajectory from x0: (K+1, n_f, 4)."""
        X = np.asarray(x0, dtype=float).reshape(self.n_f, KAPPA)
        cy, sy = np.cos(X[:, 3]), np.sin(X[:, 3])
        q = np.empty((self.K + 1, self.n_f, 3))
        q[..., 0] = X[:, 0] + cy * self.a[..., 0] - sy * self.a[..., 1] - self.b[:, None, 0]
        q[..., 1] = X[:, 1] + sy * self.a[..., 0] + cy * self.a[..., 1] - self.b[:, None, 1]
        q[..., 2] = X[:, 2] + self.a[..., 2] - self.b[:, None, 2]
        ct, st = np.cos(self.theta)[:, None], np.sin(self.theta)[:, None]
        out = np.empty((self.K + 1, self.n_f, KAPPA))
        out[..., 0] = ct * q[..., 0] + st * q[..., 1]                # R_z(theta_k)^T q
        out[..., 1] = -st * q[..., 0] + ct * q[..., 1]
        out[..., 2] = q[..., 2]
        out[..., 3] = wrap_angle(X[:, 3] + self.cyaw)
        return out


def _prior_residual(x0, x_prior):
    d = np.asarray(x0, dtype=float) - x_prior
    d[3::KAPPA] = wrap_angle(d[3::KAPPA])
    return d


def _batch_eval(prob: _BatchProblem, x0, x_prior, L0inv, rows, W):
    """Whitened residuals of the batch problem (kept ``rows`` only) and a function giving
    their Jacobian w.r.t. x0 (only evaluated for accepted steps):
    ``r = [L0^-1 (x0 - x_prior); W (z - h(x(x0)))]``, ``J = [L0^-1; -W dh/dx0]``."""
    h, parts = prob.ranges(x0, rows)
    r = np.concatenate([L0inv @ _prior_residual(x0, x_prior), W * (prob.z[rows] - h)
                        if isinstance(W, np.ndarray) else W @ (prob.z[rows] - h)])

    def jac():
        H = prob.jacobian(parts)
        JH = W[:, None] * H if isinstance(W, np.ndarray) else W @ H
        return np.vstack([L0inv, -JH])
    return r, jac


def _lm_solve(prob: _BatchProblem, x0, x_prior, L0inv, mask, max_iterations, gate_sigma, tol):
    """Levenberg-Marquardt on the batch problem; ``mask`` (kept rows) is updated in place
    (outliers).  The Jacobian is evaluated only at accepted steps."""
    total_iter = 0
    n_out = 0
    cost = math.inf
    for attempt in range(2):
        lam = 1e-4
        rows = np.flatnonzero(mask)
        W = prob.whitener(mask)
        r, jac = _batch_eval(prob, x0, x_prior, L0inv, rows, W)
        J = jac()
        cost = float(r @ r)
        for _ in range(max_iterations):
            total_iter += 1
            g = J.T @ r
            A = J.T @ J
            try:
                delta = -np.linalg.solve(A + lam * np.diag(np.diag(A)), g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            x_try = x0 + delta
            x_try[3::KAPPA] = wrap_angle(x_try[3::KAPPA])
            r_try, jac = _batch_eval(prob, x_try, x_prior, L0inv, rows, W)
            c_try = float(r_try @ r_try)
            if c_try <= cost:
                small = cost - c_try < tol * max(1.0, cost) or np.max(np.abs(delta)) < 1e-9
                x0, cost = x_try, c_try
                lam = max(lam * 0.1, 1e-9)
                if small:
                    break
                r, J = r_try, jac()
            else:
                lam *= 10.0
                if lam > 1e8:
                    break
        if attempt == 1 or gate_sigma is None:
            break
        # outliers: whitened residual of each measurement at the MAP trajectory
        h, _ = prob.ranges(x0)
        bad = np.abs((prob.z - h) / prob.sd) > gate_sigma
        if not bad.any():
            break
        mask &= ~bad
        n_out += int(bad.sum())
    return x0, cost, total_iter, n_out


def batch_map(x_prior, P0, history: BatchHistory, *, x0_init=None, extra_starts=(),
              max_iterations: int = 20, gate_sigma: float | None = 4.0, tol: float = 1e-9):
    """Maximum-a-posteriori x(t0) from the prior N(x_prior, P0) and a :class:`BatchHistory`.

    Minimizes ``|x0 - x_prior|^2_{P0^-1} + sum_k |z_k - h_k(x_k(x0))|^2_{R_k^-1}`` through the
    exact (deterministic) dynamics, in closed form in x0 (:class:`_BatchProblem`), by
    Levenberg-Marquardt from ``x0_init`` (default the prior mean) and from each of
    ``extra_starts``, re-solving each once without the measurements whose whitened residual
    exceeds ``gate_sigma``, and keeps the start of lowest *truncated* cost: the kept
    residuals' squares plus ``gate_sigma^2`` for each measurement gated out.  (Comparing the
    kept residuals alone let a wrong basin that gated out 139 of a history's 152 ranges win
    with cost 24 against the right basin's 265: a follower of Table III was moved 5 m off
    at its 10 s solve, docs/estimation.md.)  The covariance is then recursed along the
    MAP trajectory (predictions with F P F^T + Q, Joseph updates with the Jacobians at the MAP
    states), so the result is the linearized filter about the best trajectory rather than
    about the running estimates.

    Returns (x_end, P_end, x0_map, n_iterations, n_outliers, cost, n_residuals): ``cost`` is
    the truncated cost above (prior included), ``n_residuals`` the number of scalar
    measurements in the history, gated or not; at the right minimum ``cost`` is about
    chi-square(n_residuals + n) distributed (truncation only lowers it), a far larger one
    flags a wrong basin.  The covariance uses the kept measurements only.
    """
    prob = history if isinstance(history, _BatchProblem) else _BatchProblem(history)
    x_prior = np.asarray(x_prior, dtype=float)
    L0inv = np.linalg.inv(np.linalg.cholesky(P0))
    starts = [x_prior] if x0_init is None else [np.asarray(x0_init, dtype=float)]
    starts += [np.asarray(v, dtype=float) for v in extra_starts]
    gate2 = 0.0 if gate_sigma is None else float(gate_sigma) ** 2
    best = None
    for start in starts:
        mask = np.ones(prob.M, dtype=bool)
        x0, cost, it, n_out = _lm_solve(prob, start.copy(), x_prior, L0inv, mask,
                                        max_iterations, gate_sigma, tol)
        truncated = cost + gate2 * n_out
        if best is None or truncated < best[1]:
            best = (x0, truncated, it, n_out, mask)
    x0, best_cost, total_iter, n_out, mask = best
    P_end = _covariance_along(prob, x0, np.asarray(P0, dtype=float), mask)
    x_end = prob.states(x0)[-1].reshape(-1)
    return x_end, P_end, x0, total_iter, n_out, best_cost, int(prob.M)


def _covariance_along(prob: _BatchProblem, x0, P0, mask) -> np.ndarray:
    """EKF covariance recursion along the trajectory from x0 (F and H at its states)."""
    xs = prob.states(x0)                                      # (K+1, n_f, 4)
    n_f, n = prob.n_f, prob.n
    # step Jacobians (leader_frame_step): [R_z(w1 dt)^T, R_z(w1 dt)^T dR_z(psi_k) D_i,k; 0, 1]
    ct, st = np.cos(prob.turn), np.sin(prob.turn)             # R_z(turn)^T = [[c, s], [-s, c]]
    cy, sy = np.cos(xs[:-1, :, 3]), np.sin(xs[:-1, :, 3])
    gx = -sy * prob.d_i[..., 0] - cy * prob.d_i[..., 1]
    gy = cy * prob.d_i[..., 0] - sy * prob.d_i[..., 1]
    F = np.zeros((prob.K, n_f, KAPPA, KAPPA))
    F[:, :, 0, 0] = ct[:, None]
    F[:, :, 0, 1] = st[:, None]
    F[:, :, 1, 0] = -st[:, None]
    F[:, :, 1, 1] = ct[:, None]
    F[:, :, 2, 2] = 1.0
    F[:, :, 3, 3] = 1.0
    F[:, :, 0, 3] = ct[:, None] * gx + st[:, None] * gy
    F[:, :, 1, 3] = -st[:, None] * gx + ct[:, None] * gy
    if n_f == 1:
        F_full = F[:, 0]
    else:
        F_full = np.zeros((prob.K, n, n))
        for f in range(n_f):
            o = KAPPA * f
            F_full[:, o:o + KAPPA, o:o + KAPPA] = F[:, f]
    # range Jacobians at the trajectory's states: S[r, f] (diff / |diff|) in the frame at t_k
    if prob.M:
        diff = np.einsum("rf,rfc->rc", prob.S, xs[prob.k_r, :, :3]) + prob.c
        u = diff / np.maximum(np.linalg.norm(diff, axis=1), _MIN_RANGE_M)[:, None]
        H_all = np.zeros((prob.M, n_f, KAPPA))
        H_all[:, :, :3] = prob.S[:, :, None] * u[:, None, :]
        H_all = H_all.reshape(prob.M, n)
    P = P0.copy()
    k_done = 0

    def advance(to):
        nonlocal P, k_done
        for k in range(k_done, to):
            Fk = F_full[k]
            P = Fk @ P @ Fk.T + prob.Q[k]
            P = 0.5 * (P + P.T)
        k_done = max(k_done, to)

    for k_e, sl, R in zip(prob.ev_k, prob.ev_slices, prob.R_blocks):
        advance(k_e)
        m = mask[sl]
        if not m.any():
            continue
        if m.all():
            H, Rm = H_all[sl], R
        else:
            H, Rm = H_all[sl][m], R[np.ix_(m, m)]
        PHt = P @ H.T
        K = _gain(PHt, H @ PHt + Rm)
        P = joseph_update(P, K, H, Rm)
    advance(prob.K)
    return P


def _first_estimate(h_fn, H_lin):
    """h at the argument, the Jacobian H_lin at the fixed linearization point (FEJ)."""

    def h_fej(x):
        return h_fn(x)[0], H_lin
    return h_fej


def _subset(h_fn, rows):
    def h_sub(x):
        h, H = h_fn(x)
        return h[rows], H[rows]
    return h_sub


def ci_weight(P, H, R, n_golden: int = 20) -> float:
    """Covariance-intersection weight omega in (0, 1) for fusing the prior (P) with the
    information H^T R^-1 H of measurements whose errors may be correlated with it.

    Minimizes trace((omega P^-1 + (1 - omega) H^T R^-1 H)^-1) by golden section; the fused
    update is the EKF update with prior covariance P / omega and measurement covariance
    R / (1 - omega), consistent for any correlation between the two.
    """
    # P = L L^T, L^T (H^T R^-1 H) L = V diag(lam) V^T:
    # trace((w P^-1 + (1-w) Im)^-1) = sum_k c_k / (w + (1-w) lam_k), c_k = |L v_k|^2
    L = np.linalg.cholesky(P)
    G = np.linalg.solve(np.linalg.cholesky(R), H @ L)
    lam, V = np.linalg.eigh(G.T @ G)
    c = np.einsum("ij,ij->j", L @ V, L @ V)
    terms = list(zip(c.tolist(), np.maximum(lam, 0.0).tolist()))

    def cost(w):
        return sum(ck / (w + (1.0 - w) * lk) for ck, lk in terms)

    lo, hi = 1e-3, 1.0 - 1e-3
    g = 0.5 * (math.sqrt(5.0) - 1.0)
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa, fb = cost(a), cost(b)
    for _ in range(n_golden):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = cost(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = cost(b)
    return 0.5 * (lo + hi)


def range_curvature_moments(x_i, P_i):
    """Moments of a follower's range-constrained posterior, to second order (curvature).

    A range to the leader (at the origin) constrains ``1p_i`` to a sphere of radius
    ``d = |1p_i|``; when the ranges fix the radial coordinate much better than the tangent ones
    (one range neighbour, little or no motion), the posterior lies on that sphere, not on its
    tangent plane, which is all the linearized ``(x, P)`` can represent.  With ``t`` the tangent
    error (covariance ``P_t = Pi P_pp Pi``, ``Pi = I - u u^T``, ``u = 1p_i / d``) a point of the
    sphere is ``x + t - |t|^2 / (2 d) u + O(|t|^3)``, so its mean is shifted by
    ``-tr(P_t) / (2 d) u`` and its radial variance grows by
    ``Var(|t|^2 / (2 d)) = tr(P_t^2) / (2 d^2)`` (Gaussian ``t``; no cross terms, the odd
    moments vanish).  The correction is weighted by
    ``beta = clip(1 - (u^T P_pp u) / (tr(P_t) / 2), 0, 1)``: 0 for a round covariance (the
    Gaussian prior P0: no sphere), 1 when the radial variance is negligible against the mean
    tangent one.

    Returns (x, P, c, beta): the corrected moments, ``c``, the squared curvature error over
    the radial variance of the linearized P, ``((tr P_t / 2d)^2 + tr(P_t^2) / 2d^2) / u^T P_pp u``
    (c >> 1: the linearized filter's radial confidence is not to be trusted), and ``beta``.
    """
    x = np.asarray(x_i, dtype=float)
    P = np.asarray(P_i, dtype=float)
    px, py, pz = x[:3].tolist()                # scalar arithmetic: called every step
    d = math.sqrt(px * px + py * py + pz * pz)
    if d < _MIN_RANGE_M:
        return x.copy(), P.copy(), 0.0, 0.0
    u = (px / d, py / d, pz / d)
    Pp = P[:3, :3].tolist()
    Pu = [Pp[i][0] * u[0] + Pp[i][1] * u[1] + Pp[i][2] * u[2] for i in range(3)]
    rad = Pu[0] * u[0] + Pu[1] * u[1] + Pu[2] * u[2]
    # tr(P_t) = tr(P_pp) - u^T P_pp u;  tr(P_t^2) = tr(P_pp^2) - 2 |P_pp u|^2 + (u^T P_pp u)^2
    tr_t = Pp[0][0] + Pp[1][1] + Pp[2][2] - rad
    tr_t2 = (sum(v * v for row in Pp for v in row) - 2.0 * (Pu[0] ** 2 + Pu[1] ** 2 + Pu[2] ** 2)
             + rad * rad)
    shift = tr_t / (2.0 * d)
    var = tr_t2 / (2.0 * d * d)
    c = (shift * shift + var) / rad if rad > 0.0 else math.inf
    beta = min(1.0, max(0.0, 1.0 - rad / (0.5 * tr_t))) if tr_t > 0.0 else 0.0
    if beta < 1e-9:              # round covariance (to roundoff): no sphere
        beta = 0.0
    x_out, P_out = x.copy(), P.copy()
    if beta > 0.0:
        u_arr = np.array(u)
        x_out[:3] -= (beta * shift) * u_arr
        P_out[:3, :3] += (beta * var) * np.outer(u_arr, u_arr)
    return x_out, P_out, c, beta


def leader_orbit_moments(x_i, P_i, weight: float = 1.0):
    """Moments of a follower's posterior spread along the leader-frame rotation, to second order.

    The rotation of the follower about the leader's z axis, ``G_a(x) = (R_z(a) 1p, 1psi + a)``,
    leaves every leader range unchanged and commutes with eq. (2) when the leader does not
    translate: it is unobservable then, and weakly observable when the leader moves slowly.
    The posterior along it is an arc, ``G_a(x) = x + a g + (a^2 / 2) g2 + O(a^3)`` with
    ``g = (-y, x, 0, 1)``, ``g2 = (-x, -y, 0, 0)``, not the tangent line the linearized P
    describes.  With ``a ~ N(0, s2)``, ``s2 = 1 / (g^T P^-1 g)`` (the variance along ``g``
    given the other directions), the mean shifts by ``(s2 / 2) g2`` and the covariance grows
    by ``Var(a^2 / 2) g2 g2^T = (s2^2 / 2) g2 g2^T`` (odd moments vanish: no cross terms).
    Negligible when the rotation is observed (``s2`` small).  ``weight`` (0..1) scales the
    correction (the filter passes the ``beta`` of :func:`range_curvature_moments`: no arc
    before the ranges have pinned the radial direction).  Returns (x, P).
    """
    x = np.asarray(x_i, dtype=float)
    P = np.asarray(P_i, dtype=float)
    px, py = float(x[0]), float(x[1])
    g = np.array([-py, px, 0.0, 1.0])
    s2 = 1.0 / float(g @ np.linalg.solve(P, g))
    x_out, P_out = x.copy(), P.copy()
    w_mean, w_cov = 0.5 * weight * s2, 0.5 * weight * s2 * s2        # g2 = (-x, -y, 0, 0)
    x_out[0] -= w_mean * px
    x_out[1] -= w_mean * py
    P_out[:2, :2] += w_cov * np.array([[px * px, px * py], [px * py, py * py]])
    return x_out, P_out


def nees(x_true, x_hat, P) -> float:
    """Normalized estimation error squared e^T P^-1 e, with e = x_true - x_hat (yaw wrapped)."""
    e = np.asarray(x_true, dtype=float).ravel() - np.asarray(x_hat, dtype=float).ravel()
    e[3::KAPPA] = wrap_angle(e[3::KAPPA])
    return float(e @ np.linalg.solve(P, e))


# --------------------------------------------------------------------------------------
# stateful filters
# --------------------------------------------------------------------------------------


def _screen_range(d: float, d_up: float) -> UpdateStatus | None:
    if not math.isfinite(d):
        return UpdateStatus.REJECTED_NONFINITE
    if d < 0.0:
        return UpdateStatus.REJECTED_NEGATIVE
    if d > d_up:
        return UpdateStatus.REJECTED_BEYOND_RANGE
    return None


def _time_status(t_meas: float | None, t_filter: float, tol: float) -> UpdateStatus | None:
    if t_meas is None:
        return None
    if not math.isfinite(t_meas):
        return UpdateStatus.REJECTED_NONFINITE
    if t_meas < t_filter - tol:
        return UpdateStatus.STALE
    if t_meas > t_filter + tol:
        return UpdateStatus.FUTURE
    return None


class _FilterBase:
    """Time, counters and the shared update machinery."""

    def __init__(self, x0: np.ndarray, P0: np.ndarray, config: EstimationConfig, t0_s: float):
        if not is_spd(P0):
            raise ValueError("P0: must be finite, symmetric, positive definite")
        if not np.all(np.isfinite(x0)):
            raise ValueError("x0: must be finite")
        if not math.isfinite(t0_s):
            raise ValueError("t0_s: must be finite")
        self.config = config
        self.x = x0.astype(float).copy()
        self.x[3::KAPPA] = wrap_angle(self.x[3::KAPPA])
        self.P = 0.5 * (P0 + P0.T)
        self.t_s = float(t0_s)
        self.t0_s = float(t0_s)
        self.counters: dict[UpdateStatus, int] = {s: 0 for s in UpdateStatus}
        self.n_predictions = 0
        self.n_batch_solves = 0
        # batch solves not made: the history held fewer ranges than the state has components
        # while the filter had fused more than that by covariance intersection (not in the
        # history), so the solve could only have returned the prior (docs/estimation.md)
        self.n_batch_skipped = 0
        self._ci_rows_fused = 0                  # CI-fused ranges since the filter's start
        self._x_start = self.x.copy()
        self._P_start = self.P.copy()
        self._x0_map: np.ndarray | None = None
        self._pending_batches = list(config.batch_times_s)
        self._history: BatchHistory | None = \
            BatchHistory(self.x.size // KAPPA) if self._pending_batches else None
        self._x_lin: np.ndarray | None = None   # FEJ linearization point (after the batches)
        self.n_linearization_resets = 0
        self.n_batch_restarts = 0
        self.n_batch_extensions = 0              # solves added beyond batch_times_s (curvature)
        self.batch_cost: float | None = None     # last batch solve: cost and its chi-square dof
        self.batch_dof: int | None = None
        self.batch_suspect = False               # last batch cost above chi2 99.9 %: wrong basin?

    def _count(self, statuses: Sequence[UpdateStatus]) -> None:
        for s in statuses:
            self.counters[s] += 1

    def _predict_step(self, step_fn: "ZohGroupStep", Q: np.ndarray, dt: float) -> bool:
        """Propagate x and P through one ZOH step (Jacobian at the first-estimate
        linearization point when there is one)."""
        x_next, F = step_fn(self.x)
        x_lin_next = None
        if self._x_lin is not None:
            x_lin_next, F = step_fn(self._x_lin)
        x_new, P_new = predict(self.x, self.P, x_next, F, Q)
        return self._predict_checked(x_new, P_new, dt, step_fn, Q, x_lin_next)

    def _predict_checked(self, x_new: np.ndarray, P_new: np.ndarray, dt: float,
                         step_fn, Q, x_lin_next=None) -> bool:
        if not (np.isfinite(x_new).all() and _chol_ok(P_new)):
            return False
        self.x, self.P = x_new, P_new
        if x_lin_next is not None:
            self._x_lin = x_lin_next
        self.t_s += dt
        self.n_predictions += 1
        if self._history is not None:
            self._history.add_step(step_fn, Q)
        return True

    def _maybe_batch(self) -> None:
        """Re-solve the history as one MAP problem when a batch time is reached."""
        if self._history is None:
            return
        elapsed = self.t_s - self.t0_s
        if elapsed < self._pending_batches[0] - 0.5 * self.config.ts_s:
            return
        while self._pending_batches and elapsed >= self._pending_batches[0] - 0.5 * self.config.ts_s:
            self._pending_batches.pop(0)
        n_exact = sum(e[3].size for e in self._history.events)
        if n_exact < self.x.size and self._ci_rows_fused > n_exact:
            # the history cannot determine the state beyond the prior, and the filter knows
            # more: a follower out of the leader's range holds only CI-fused neighbour
            # ranges, none of them in the history, and its batch solve returned the prior
            # (in an 8-robot run, 13 m off with the prior's 1.1 rad yaw error)
            self.n_batch_skipped += 1
        else:
            self._batch_solve()
        if not self._pending_batches:
            nxt = self._next_batch_time(elapsed)
            if nxt is not None:
                # keep the history; meanwhile first-estimate Jacobians along the MAP trajectory
                self._pending_batches.append(nxt)
                self.n_batch_extensions += 1
                if self.config.first_estimate_jacobians:
                    self._x_lin = self.x.copy()
                return
            self._history = None
            if self.config.first_estimate_jacobians:
                self._x_lin = self.x.copy()

    def _batch_solve(self) -> None:
        """One batch MAP solve of the history; x and P are replaced if it succeeded."""
        try:
            x_end, P_end, x0_map, _, _, cost, n_res = batch_map(
                self._x_start, self._P_start, self._history, x0_init=self._x0_map,
                extra_starts=self._batch_starts(),
                max_iterations=self.config.batch_max_iterations,
                gate_sigma=self.config.gate_sigma)
            dof = n_res + self.x.size
            if cost > chi2.ppf(0.999, dof):
                # wrong basin: restart from the prior shifted by +-2 sigma along each axis
                # and with each follower's yaw turned by pi, keep the best
                sd = np.sqrt(np.diag(self._P_start))
                starts = []
                for a in range(self.x.size):
                    for sign in (2.0, -2.0):
                        v = self._x_start.copy()
                        v[a] += sign * sd[a]
                        starts.append(v)
                for k in range(3, self.x.size, KAPPA):
                    v = self._x_start.copy()
                    v[k] = wrap_angle(v[k] + np.pi)
                    starts.append(v)
                alt = batch_map(self._x_start, self._P_start, self._history, x0_init=x0_map,
                                extra_starts=starts,
                                max_iterations=self.config.batch_max_iterations,
                                gate_sigma=self.config.gate_sigma)
                self.n_batch_restarts += 1
                if alt[5] < cost:
                    x_end, P_end, x0_map, _, _, cost, n_res = alt
                    dof = n_res + self.x.size
            self.batch_cost, self.batch_dof = float(cost), int(dof)
            self.batch_suspect = bool(cost > chi2.ppf(0.999, dof))
            good = np.all(np.isfinite(x_end)) and is_spd(P_end)
        except (np.linalg.LinAlgError, ValueError):
            good = False
        if good:
            x_end = x_end.copy()
            x_end[3::KAPPA] = wrap_angle(x_end[3::KAPPA])
            self.x, self.P, self._x0_map = x_end, P_end, x0_map
            self.n_batch_solves += 1

    def curvature_ratio(self) -> float:
        """Largest curvature ratio ``c`` (:func:`range_curvature_moments`) over the followers."""
        n_f = self.x.size // KAPPA
        return max(range_curvature_moments(self.x[KAPPA * f:KAPPA * (f + 1)],
                                           self.P[KAPPA * f:KAPPA * (f + 1), KAPPA * f:KAPPA * (f + 1)])[2]
                   for f in range(n_f))

    def _next_batch_time(self, elapsed: float) -> float | None:
        """After the last scheduled solve: another one ``batch_extension_period_s`` later (up to
        ``batch_max_history_s``) while the MAP covariance is still too curved to hand over to
        the linearized filter (see ``EstimationConfig.batch_release_curvature``)."""
        cfg = self.config
        if cfg.batch_release_curvature is None or self.curvature_ratio() <= cfg.batch_release_curvature:
            return None
        nxt = min(elapsed + cfg.batch_extension_period_s, cfg.batch_max_history_s)
        return nxt if nxt > elapsed + 0.5 * cfg.ts_s else None

    def _batch_starts(self) -> list[np.ndarray]:
        """Extra starting points of the batch solve (none by default)."""
        return []

    def _check_linearization_point(self) -> None:
        """Move the FEJ linearization point to the estimate when they drift apart."""
        if self._x_lin is None:
            return
        d = (self.x - self._x_lin).reshape(-1, KAPPA)
        d[:, 3] = wrap_angle(d[:, 3])
        cfg = self.config
        if np.max(np.abs(d[:, :3])) > cfg.fej_reset_m or np.max(np.abs(d[:, 3])) > cfg.fej_reset_rad:
            self._x_lin = self.x.copy()
            self.n_linearization_resets += 1

    def _apply(self, z, h_fn, R_eff, statuses: list[UpdateStatus], idx: list[int],
               ci_mask: np.ndarray | None = None, geometry=None, prior_eval=None):
        """Gate the screened measurements ``idx`` at the prior, then update with the rest.

        ``ci_mask`` (per screened measurement) marks those fused by covariance intersection
        (decentralized neighbour ranges); the others get the iterated EKF update first.
        ``geometry = (S, c)`` describes them for the history (:class:`BatchHistory`);
        ``prior_eval`` is ``h_fn(self.x)`` if the caller has it.
        """
        m = len(statuses)
        nu_all = np.full(m, np.nan)
        s_all = np.full(m, np.nan)
        m2_all = np.full(m, np.nan)
        if not idx:
            self._count(statuses)
            self._maybe_batch()
            return UpdateResult(tuple(statuses), nu_all, s_all, m2_all, 0)
        z = np.asarray(z, dtype=float)
        if ci_mask is None:
            ci_mask = np.zeros(len(idx), dtype=bool)
        n_iter = self.config.n_iterations
        h0, H0 = h_fn(self.x) if prior_eval is None else prior_eval
        if self._x_lin is not None:
            H_lin = h_fn(self._x_lin)[1]
            h_fn = _first_estimate(h_fn, H_lin)
            H0 = H_lin
            n_iter = 1
        S0 = np.einsum("ij,jk,ik->i", H0, self.P, H0) + np.diag(R_eff)
        nu0 = z - h0
        m2, ok = innovation_gate(nu0, S0, self.config.gate_threshold)
        for k, i in enumerate(idx):
            nu_all[i], s_all[i], m2_all[i] = nu0[k], S0[k], m2[k]
            if not ok[k]:
                statuses[i] = UpdateStatus.GATED
        exact = np.flatnonzero(~ci_mask)
        if self._history is not None and exact.size:
            S, c = geometry
            self._history.add_ranges(S[exact], c[exact], z[exact].copy(),
                                     np.array(R_eff[np.ix_(exact, exact)], dtype=float))
        iters = 0
        x_eval = self.x             # h0, H0 are h_fn at x_eval
        for group, use_ci in ((np.flatnonzero(ok & ~ci_mask), False), (np.flatnonzero(ok & ci_mask), True)):
            if not group.size:
                continue
            h_sub = _subset(h_fn, group)
            R_sub = R_eff[np.ix_(group, group)]
            try:
                first = (h0[group], H0[group]) if self.x is x_eval else h_sub(self.x)
                P_use, R_use = self.P, R_sub
                if use_ci:
                    omega = ci_weight(self.P, first[1], R_sub)
                    P_use, R_use = self.P / omega, R_sub / (1.0 - omega)
                x_new, P_new, it = iterated_update(
                    self.x, P_use, z[group], h_sub, R_use, n_iterations=n_iter, first=first)
                iters = max(iters, it)
                good = np.isfinite(x_new).all() and _chol_ok(P_new)
            except (np.linalg.LinAlgError, ValueError):
                good = False
            if good:
                self.x, self.P = x_new, P_new
                if use_ci:
                    self._ci_rows_fused += group.size
            for k in group:
                statuses[idx[k]] = UpdateStatus.ACCEPTED if good else UpdateStatus.REJECTED_NUMERICAL
        self._count(statuses)
        self._check_linearization_point()
        self._maybe_batch()
        return UpdateResult(tuple(statuses), nu_all, s_all, m2_all, iters)

    def _r_now(self) -> float:
        return self.config.r_m2 * self.config.inflation(self.t_s - self.t0_s)


class DecentralizedEKF(_FilterBase):
    """EKF of one follower over its leader-frame state x_i (4,) (the decentralized scheme).

    Use per step: :meth:`predict` with the robot's own twist and the leader's current twist
    (Remark 1), then :meth:`update` with every range that involves the robot at that time:
    its own ranges and those received from the others (leader included), each with the other
    robot's broadcast estimate and covariance block (not needed for the leader, which is at
    the origin).  The neighbour estimate is treated as independent of x_i and its covariance is
    considered: the measurements of one step get the covariance
    ``r I + s * Hn Pn Hn^T`` (``s = neighbor_cov_scale``), correlated between two ranges with the
    same neighbour (d_ij and d_ji).

    Parameters
    ----------
    robot : array index of the follower (>= 1).
    x0 : (4,) initial estimate; P0 : (4, 4), default ``config.p0()``; t0_s : start time, s.
    """

    def __init__(self, robot: int, x0, P0=None, config: EstimationConfig | None = None,
                 t0_s: float = 0.0):
        if int(robot) < 1:
            raise ValueError("DecentralizedEKF: robot must be a follower index >= 1 (0 is the leader)")
        config = EstimationConfig() if config is None else config
        x0 = np.asarray(x0, dtype=float).reshape(KAPPA)
        P0 = config.p0() if P0 is None else np.asarray(P0, dtype=float).reshape(KAPPA, KAPPA)
        super().__init__(x0, P0, config, t0_s)
        self.robot = int(robot)
        self._moments_cache = None

    def _batch_starts(self) -> list[np.ndarray]:
        """Extra starts of the batch solve: the prior mean with the yaw turned by +-pi/2 and pi
        for the first two (short, cheap) solves, so that a wrong basin of the range-only
        problem is left early; later solves start from the previous MAP and the prior mean."""
        out = []
        if self.n_batch_solves < 2:
            for dyaw in (0.5 * np.pi, np.pi, -0.5 * np.pi):
                x = self._x_start.copy()
                x[3] = wrap_angle(x[3] + dyaw)
                out.append(x)
            if self._x0_map is not None:
                out.append(self._x0_map + 0.0)
                for dyaw in (0.5 * np.pi, np.pi, -0.5 * np.pi):
                    x = self._x0_map.copy()
                    x[3] = wrap_angle(x[3] + dyaw)
                    out.append(x)
        if self._x0_map is not None:
            out.append(self._x_start.copy())
        return out

    # accessors the planner needs -------------------------------------------------------
    @property
    def x_hat_i(self) -> np.ndarray:
        """Current estimate x_i = (1p_i [m], 1psi_i [rad]), (4,) (a copy): the posterior mean
        with the curvature correction (``config.curvature_correction``), else ``x``."""
        return self.moments()[0]

    @property
    def P_i(self) -> np.ndarray:
        """Current covariance block P_i, (4, 4) (a copy), curvature-corrected like x_hat_i."""
        return self.moments()[1]

    def moments(self) -> tuple[np.ndarray, np.ndarray]:
        """(x_hat_i, P_i): the second-order moments of the posterior that the linearized (x, P)
        approximates, :func:`leader_orbit_moments` then :func:`range_curvature_moments`
        (``config.curvature_correction``), or copies of (x, P)."""
        if not self.config.curvature_correction:
            return self.x.copy(), self.P.copy()
        cache = self._moments_cache       # (x, P, x_hat, P_hat): x and P are replaced, not edited
        if cache is None or cache[0] is not self.x or cache[1] is not self.P:
            # the arc of the rotation about the leader, then the sphere of the leader range (the
            # first adds mostly radial variance, which lowers the second's weight beta)
            x, P = self.x, self.P
            beta = range_curvature_moments(x, P)[3]
            if beta > 0.0:
                x, P = leader_orbit_moments(x, P, beta)
                x, P, _, _ = range_curvature_moments(x, P)
            cache = self._moments_cache = (self.x, self.P, x, P)
        return cache[2].copy(), cache[3].copy()

    def info_z(self) -> np.ndarray:
        """P~_i^-1 = T_i^T P_i^-1 T_i, the prior information of robot i in z coordinates (eq. 31
        with its transposition corrected; see :func:`planner.gramian.prior_info_z`)."""
        from planner.gramian import prior_info_z
        return prior_info_z(self.P_i, float(self.x[3]))

    # filter steps ------------------------------------------------------------------------
    def predict(self, u_i, u_leader, dt_s: float | None = None, q_extra=None) -> bool:
        """Advance by one ZOH step (default Ts) with the robot's and the leader's body twists.

        ``q_extra`` (4, 4), symmetric positive semi-definite: process noise added to this
        step's (an input that was not measured, e.g. the own velocity while the process was
        stopped).  Returns False (and changes nothing) if an input is non-finite, ``q_extra``
        is not a finite symmetric PSD 4 x 4 matrix, or the result is not usable.
        """
        dt = self.config.ts_s if dt_s is None else float(dt_s)
        u_i = np.asarray(u_i, dtype=float)
        u_leader = np.asarray(u_leader, dtype=float)
        if not (dt > 0 and math.isfinite(dt) and np.all(np.isfinite(u_i)) and np.all(np.isfinite(u_leader))):
            return False
        Q = self.config.q_robot(dt)
        if q_extra is not None:
            q = np.asarray(q_extra, dtype=float)
            if q.shape != (KAPPA, KAPPA) or not np.all(np.isfinite(q)) or \
                    not np.allclose(q, q.T) or np.linalg.eigvalsh(0.5 * (q + q.T)).min() < -1e-12:
                return False
            Q = Q + 0.5 * (q + q.T)
        return self._predict_step(ZohGroupStep(np.stack([u_leader, u_i]), dt), Q, dt)

    def update(self, measurements: Sequence[RangeMeasurement]) -> UpdateResult:
        """Iterated update with the ranges of one time step (see the class docstring)."""
        cfg = self.config
        tol, max_age = cfg.tolerance_s, cfg.neighbor_age_s
        statuses: list[UpdateStatus] = []
        idx: list[int] = []
        z, nbr_pos, nbr_P, nbr_id = [], [], [], []
        screened: dict[tuple[int, int], UpdateStatus | None] = {}
        for k, meas in enumerate(measurements):
            st = _screen_range(float(meas.range_m), cfg.d_up_m)
            if st is None:
                st = _time_status(meas.t_s, self.t_s, tol)
            j = int(meas.neighbor)
            if st is None and (j == self.robot or j < 0):
                st = UpdateStatus.REJECTED_NEIGHBOR
            if st is None and j > 0:
                key = (id(meas.x_neighbor), id(meas.p_neighbor))
                if key not in screened or meas.t_neighbor_s is not None:
                    screened[key] = self._screen_neighbor(meas, max_age)
                st = screened[key]
            statuses.append(st if st is not None else UpdateStatus.ACCEPTED)
            if st is not None:
                continue
            idx.append(k)
            z.append(float(meas.range_m))
            if j == 0:
                nbr_pos.append(np.zeros(3))
                nbr_P.append(None)
            else:
                nbr_pos.append(np.asarray(meas.x_neighbor, dtype=float)[:3])
                nbr_P.append(np.asarray(meas.p_neighbor, dtype=float)[:3, :3])
            nbr_id.append(j)
        if not idx:
            return self._apply(z, None, None, statuses, idx)
        pos_n = np.asarray(nbr_pos)
        m = len(idx)

        def h_fn(x):
            diff = x[:3] - pos_n
            h = np.sqrt(np.einsum("ij,ij->i", diff, diff))
            H = np.zeros((m, KAPPA))
            H[:, :3] = diff / np.maximum(h, _MIN_RANGE_M)[:, None]
            return h, H

        # considered neighbour covariance, at the prior linearization (H_j = -H_i)
        h0, H0 = h_fn(self.x)
        R_eff = np.eye(m) * self._r_now()
        ids = np.asarray(nbr_id)
        for j in set(nbr_id):
            if j == 0:
                continue
            rows = np.flatnonzero(ids == j)
            Pj = nbr_P[rows[0]]
            Hj = -H0[rows, :3]
            R_eff[np.ix_(rows, rows)] += cfg.neighbor_cov_scale * (Hj @ Pj @ Hj.T)
        # a range at ~0 gives no direction
        for k in np.flatnonzero(h0 < _MIN_RANGE_M):
            statuses[idx[k]] = UpdateStatus.REJECTED_DEGENERATE
        good = [k for k in range(m) if statuses[idx[k]] is UpdateStatus.ACCEPTED]
        if len(good) < m:
            sel = np.asarray(good, dtype=int)
            z = [z[k] for k in good]
            pos_n = pos_n[sel]
            R_eff = R_eff[np.ix_(sel, sel)]
            h0, H0 = h0[sel], H0[sel]
            idx = [idx[k] for k in good]
            m = len(good)
        ci_mask = (np.asarray(nbr_id) > 0) if cfg.neighbor_fusion == "ci" else None
        if ci_mask is not None and len(good) < len(nbr_id):
            ci_mask = ci_mask[np.asarray(good, dtype=int)]
        geometry = (np.ones((m, 1)), -pos_n)
        return self._apply(np.asarray(z), h_fn, R_eff, statuses, idx, ci_mask, geometry,
                           prior_eval=(h0, H0) if m else None)

    def update_range(self, range_m: float, neighbor: int, x_neighbor=None, p_neighbor=None,
                     t_s: float | None = None, t_neighbor_s: float | None = None) -> UpdateResult:
        """Convenience: :meth:`update` with a single range."""
        return self.update([RangeMeasurement(range_m, neighbor, x_neighbor, p_neighbor, t_s, t_neighbor_s)])

    def _screen_neighbor(self, meas: RangeMeasurement, max_age: float) -> UpdateStatus | None:
        if meas.x_neighbor is None or meas.p_neighbor is None:
            return UpdateStatus.REJECTED_NEIGHBOR
        xj = np.asarray(meas.x_neighbor, dtype=float)
        Pj = np.asarray(meas.p_neighbor, dtype=float)
        if xj.shape != (KAPPA,) or Pj.shape != (KAPPA, KAPPA):
            return UpdateStatus.REJECTED_NEIGHBOR
        if not (np.all(np.isfinite(xj)) and np.all(np.isfinite(Pj))):
            return UpdateStatus.REJECTED_NEIGHBOR
        if np.any(np.diag(Pj) < 0.0):   # the considered term must not reduce the variance
            return UpdateStatus.REJECTED_NEIGHBOR
        if meas.t_neighbor_s is not None:
            if not math.isfinite(meas.t_neighbor_s):
                return UpdateStatus.REJECTED_NEIGHBOR
            if meas.t_neighbor_s < self.t_s - max_age:
                return UpdateStatus.STALE
            if meas.t_neighbor_s > self.t_s + self.config.tolerance_s:
                return UpdateStatus.FUTURE
        return None


class CentralizedEKF(_FilterBase):
    """EKF over the whole leader-frame state x = (x_2, ..., x_N), ((N-1)*4,).

    Parameters
    ----------
    n_robots : N (leader included, >= 2).
    x0 : (N-1, 4) or ((N-1)*4,) initial estimate; P0 : square, default blkdiag(config.p0()).
    """

    def __init__(self, n_robots: int, x0, P0=None, config: EstimationConfig | None = None,
                 t0_s: float = 0.0):
        if int(n_robots) < 2:
            raise ValueError("CentralizedEKF: need at least 2 robots")
        config = EstimationConfig() if config is None else config
        self.n_robots = int(n_robots)
        n = KAPPA * (self.n_robots - 1)
        x0 = np.asarray(x0, dtype=float).reshape(n)
        P0 = np.kron(np.eye(self.n_robots - 1), config.p0()) if P0 is None else \
            np.asarray(P0, dtype=float).reshape(n, n)
        super().__init__(x0, P0, config, t0_s)
        q = config.q_robot()
        self._Q = np.kron(np.eye(self.n_robots - 1), q)

    @property
    def x_hat(self) -> np.ndarray:
        """Current estimate, (N-1, 4) (row k = array robot k+1), a copy."""
        return self.x.reshape(-1, KAPPA).copy()

    def x_hat_i(self, robot: int) -> np.ndarray:
        """Estimate of array robot ``robot`` (>= 1), (4,)."""
        return self.x[self._sl(robot)].copy()

    def P_i(self, robot: int) -> np.ndarray:
        """Covariance block of array robot ``robot`` (>= 1), (4, 4)."""
        sl = self._sl(robot)
        return self.P[sl, sl].copy()

    def info_z(self, robot: int) -> np.ndarray:
        """P~_i^-1 = T_i^T P_i^-1 T_i of one robot (its diagonal block, eq. 17/31)."""
        from planner.gramian import prior_info_z
        return prior_info_z(self.P_i(robot), float(self.x[self._sl(robot)][3]))

    def _sl(self, robot: int) -> slice:
        robot = int(robot)
        if not 1 <= robot < self.n_robots:
            raise IndexError(f"robot {robot}: followers are 1..{self.n_robots - 1}")
        return slice(KAPPA * (robot - 1), KAPPA * robot)

    def predict(self, inputs, dt_s: float | None = None) -> bool:
        """Advance one ZOH step with inputs (N, 4) (row 0 = leader twist). False = unchanged."""
        dt = self.config.ts_s if dt_s is None else float(dt_s)
        inputs = np.asarray(inputs, dtype=float)
        if inputs.shape != (self.n_robots, KAPPA) or not np.all(np.isfinite(inputs)) \
                or not (dt > 0 and math.isfinite(dt)):
            return False
        Q = self._Q if dt_s is None else np.kron(np.eye(self.n_robots - 1), self.config.q_robot(dt))
        return self._predict_step(ZohGroupStep(inputs, dt), Q, dt)

    def update(self, pairs, ranges_m, t_s: float | None = None) -> UpdateResult:
        """Iterated update with the ranges of one step.

        pairs (M, 2) ordered (measuring robot, measured robot) array indices; ranges_m (M,).
        """
        cfg = self.config
        pairs = np.asarray(pairs, dtype=int).reshape(-1, 2)
        ranges = np.asarray(ranges_m, dtype=float).reshape(-1)
        if ranges.shape[0] != pairs.shape[0]:
            raise ValueError("CentralizedEKF.update: pairs and ranges_m differ in length")
        t_st = _time_status(t_s, self.t_s, cfg.tolerance_s)
        statuses: list[UpdateStatus] = []
        idx: list[int] = []
        for k in range(ranges.shape[0]):
            st = t_st or _screen_range(float(ranges[k]), cfg.d_up_m)
            i, j = int(pairs[k, 0]), int(pairs[k, 1])
            if st is None and (i == j or min(i, j) < 0 or max(i, j) >= self.n_robots):
                st = UpdateStatus.REJECTED_NEIGHBOR
            statuses.append(st if st is not None else UpdateStatus.ACCEPTED)
            if st is None:
                idx.append(k)
        sel_pairs = pairs[idx]
        if idx:
            h0, _ = group_ranges(self.x, sel_pairs)
            for k in np.flatnonzero(h0 < _MIN_RANGE_M):
                statuses[idx[k]] = UpdateStatus.REJECTED_DEGENERATE
            idx = [i for i in idx if statuses[i] is UpdateStatus.ACCEPTED]
            sel_pairs = pairs[idx]

        selection = pair_selection(sel_pairs, self.n_robots)

        def h_fn(x):
            return group_ranges(x, sel_pairs, selection)

        R_eff = np.eye(len(idx)) * self._r_now()
        geometry = (selection, np.zeros((len(idx), 3)))
        return self._apply(ranges[idx], h_fn, R_eff, statuses, idx, geometry=geometry)
