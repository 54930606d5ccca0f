"""Robot and group models of the paper (Section II): eqs. (1)-(3), sensing weight, graph.

Frames and units (used everywhere in the planner):

* world/fixed frame: z up; robot pose ``q_i = (x, y, z, yaw)`` in m and rad, yaw about +z;
* body frame FLU (x forward, y left, z up); inputs ``u_i = (vx, vy, vz, yaw_rate)`` are the
  body-frame linear velocity in m/s and the yaw rate in rad/s (eq. 1);
* leader frame A_1: robot 1's body frame.  ``x_i = (1p_i, 1psi_i)`` with
  ``1p_i = R_1^T (p_i - p_1)`` (REFERENCE.md: the text's ``1R_i`` is a slip) and
  ``1psi_i = psi_i - psi_1``.

Inputs are held constant over each step of length ``dt`` (zero-order hold); the kinematics
is then integrated exactly (closed form), which is what makes the Gramian and the EKF
prediction exact for a given input sequence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.backend import ops_for

__all__ = [
    "KAPPA",
    "D_LOW_M",
    "D_UP_M",
    "SensingRange",
    "rot_z",
    "wrap_angle",
    "sensing_weight",
    "zoh_body_displacement",
    "propagate_columns",
    "propagate_global",
    "sample_columns",
    "step_columns",
    "interleave_samples",
    "global_rate",
    "leader_frame_state",
    "global_from_leader_frame",
    "leader_frame_rate",
    "leader_frame_step",
    "range_m",
    "sensing_graph",
    "is_connected",
    "rigidity_eigenvalue",
]

KAPPA = 4
"""State dimension of one robot in the leader frame: position (3) + relative yaw (1)."""

D_LOW_M = 5.0
"""Sensing weight is 1 below this distance (paper, Section VI: Dl = 5 m)."""

D_UP_M = 7.0
"""Maximum sensing range: weight 0 and no measurement from here (paper: Du = 7 m)."""

_SMALL_ANGLE = 1e-4  # below |w h| = 1e-4 rad the series of sin(x)/x is exact to 1e-17


@dataclass(frozen=True)
class SensingRange:
    """Thresholds of the sensing weight w(d) (Fig. 1), in m."""

    d_low_m: float = D_LOW_M
    d_up_m: float = D_UP_M

    def __post_init__(self) -> None:
        if not (np.isfinite(self.d_low_m) and np.isfinite(self.d_up_m)):
            raise ValueError("SensingRange: d_low_m and d_up_m must be finite")
        if not 0.0 < self.d_low_m < self.d_up_m:
            raise ValueError(
                f"SensingRange: need 0 < d_low_m < d_up_m, got {self.d_low_m}, {self.d_up_m}")


def rot_z(yaw_rad) -> np.ndarray:
    """Rotation matrices about +z, shape (..., 3, 3) for yaw of shape (...)."""
    yaw = np.asarray(yaw_rad, dtype=float)
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.zeros(yaw.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def wrap_angle(angle_rad):
    """Wrap to [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def sensing_weight(d_m, d_low_m: float = D_LOW_M, d_up_m: float = D_UP_M):
    """Edge weight w(d) of Fig. 1: 1 for d <= Dl, 0 for d >= Du, C2 in between.

    The transition is the quintic smoothstep s^3 (10 - 15 s + 6 s^2) of
    s = (Du - d) / (Du - Dl), whose first and second derivatives vanish at both ends, so the
    weight (and the Gramian built on it) is twice continuously differentiable, as an exact
    Hessian optimizer needs.  Works on numpy arrays and CasADi symbols.
    """
    ops = ops_for(d_m)
    s = (d_up_m - d_m) / (d_up_m - d_low_m)
    s = ops.fmin(ops.fmax(s, 0.0), 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def _sin_over(phi, ops):
    """sin(phi)/phi and (1 - cos(phi))/phi, smooth through phi = 0."""
    small = ops.fabs(phi) < _SMALL_ANGLE
    safe = ops.where(small, 1.0, phi)
    s_exact = ops.sin(safe) / safe
    c_exact = (1.0 - ops.cos(safe)) / safe
    phi2 = phi * phi
    s_series = 1.0 - phi2 / 6.0
    c_series = phi * (0.5 - phi2 / 24.0)
    return ops.where(small, s_series, s_exact), ops.where(small, c_series, c_exact)


def zoh_body_displacement(vx, vy, vz, yaw_rate, dt_s):
    """Displacement over ``dt_s`` of a constant body twist, in the body frame at the start.

    Integral over [0, dt] of R_z(w s) v ds (eq. 1 with constant inputs).  Elementwise on
    numpy arrays or CasADi columns.
    """
    ops = ops_for(vx, vy, vz, yaw_rate)
    s, c = _sin_over(yaw_rate * dt_s, ops)
    return (dt_s * (s * vx - c * vy), dt_s * (c * vx + s * vy), dt_s * vz)


def propagate_columns(pose0, vx, vy, vz, yaw_rate, dt_s):
    """Exact ZOH propagation of one robot (eq. 1) from ``pose0 = (x, y, z, yaw)``.

    ``vx .. yaw_rate`` are K-sample columns (inputs of steps 0..K-1).  Returns four columns of
    K+1 samples (x, y, z, yaw at t_0..t_K).  numpy or CasADi, decided by the arguments.
    """
    ops = ops_for(vx, vy, vz, yaw_rate, *pose0)
    x0, y0, z0, yaw0 = pose0
    yaw_end = yaw0 + dt_s * ops.cumsum(yaw_rate)
    yaw_start = ops.concat([yaw0, yaw_end[:-1]])
    dbx, dby, dbz = zoh_body_displacement(vx, vy, vz, yaw_rate, dt_s)
    c, s = ops.cos(yaw_start), ops.sin(yaw_start)
    xs = ops.concat([x0, x0 + ops.cumsum(c * dbx - s * dby)])
    ys = ops.concat([y0, y0 + ops.cumsum(s * dbx + c * dby)])
    zs = ops.concat([z0, z0 + ops.cumsum(dbz)])
    yaws = ops.concat([yaw0, yaw_end])
    return xs, ys, zs, yaws


def step_columns(pose, vx, vy, vz, yaw_rate, dt_s):
    """One exact ZOH step of eq. (1), elementwise: poses (x, y, z, yaw) -> poses after dt_s.

    Each argument may be a column of independent steps (numpy or CasADi).
    """
    ops = ops_for(vx, vy, vz, yaw_rate, *pose)
    x, y, z, yaw = pose
    dbx, dby, dbz = zoh_body_displacement(vx, vy, vz, yaw_rate, dt_s)
    c, s = ops.cos(yaw), ops.sin(yaw)
    return (x + c * dbx - s * dby, y + s * dbx + c * dby, z + dbz, yaw + yaw_rate * dt_s)


def interleave_samples(starts, mids, last):
    """Columns of step starts, step midpoints and the final pose -> 2K+1 samples in time order."""
    ops = ops_for(*starts, *mids, *last)
    return tuple(ops.concat([ops.interleave(a, b), e]) for a, b, e in zip(starts, mids, last))


def sample_columns(pose0, vx, vy, vz, yaw_rate, dt_s):
    """Poses at step ends and step midpoints (2K+1 samples, in time order), exact ZOH.

    The quadrature nodes of composite Simpson (see planner.gramian).  Same arguments and
    backends as :func:`propagate_columns`.
    """
    nodes = propagate_columns(pose0, vx, vy, vz, yaw_rate, dt_s)
    starts = tuple(node[:-1] for node in nodes)
    mids = step_columns(starts, vx, vy, vz, yaw_rate, dt_s / 2.0)
    return interleave_samples(starts, mids, tuple(node[-1] for node in nodes))


def _check_array(name: str, value, shape_tail: tuple[int, ...], ndim: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != ndim or arr.shape[ndim - len(shape_tail):] != shape_tail:
        raise ValueError(f"{name}: expected {ndim}-D array ending in {shape_tail}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def propagate_global(q0, inputs, dt_s: float) -> np.ndarray:
    """Global poses of all robots under ZOH inputs (eq. 1, exact).

    Parameters
    ----------
    q0 : (N, 4) array, global poses (x, y, z, yaw) in m, rad.
    inputs : (K, N, 4) array, body-frame (vx, vy, vz, yaw_rate) in m/s, rad/s, each held over
        its step.
    dt_s : step length in s (> 0).

    Returns
    -------
    (K+1, N, 4) array of poses at t_0 .. t_K; yaw is not wrapped (continuous).
    """
    q0 = _check_array("q0", q0, (4,), 2)
    inputs = _check_array("inputs", inputs, (q0.shape[0], 4), 3)
    if not (np.isfinite(dt_s) and dt_s > 0):
        raise ValueError(f"dt_s: must be finite and > 0, got {dt_s}")
    k_steps, n = inputs.shape[0], q0.shape[0]
    yaw_start = q0[:, 3] + dt_s * np.concatenate(
        [np.zeros((1, n)), np.cumsum(inputs[:, :, 3], axis=0)[:-1]], axis=0)
    dbx, dby, dbz = zoh_body_displacement(inputs[..., 0], inputs[..., 1], inputs[..., 2],
                                          inputs[..., 3], dt_s)
    c, s = np.cos(yaw_start), np.sin(yaw_start)
    out = np.empty((k_steps + 1, n, 4))
    out[0] = q0
    out[1:, :, 0] = q0[:, 0] + np.cumsum(c * dbx - s * dby, axis=0)
    out[1:, :, 1] = q0[:, 1] + np.cumsum(s * dbx + c * dby, axis=0)
    out[1:, :, 2] = q0[:, 2] + np.cumsum(dbz, axis=0)
    out[1:, :, 3] = q0[:, 3] + dt_s * np.cumsum(inputs[:, :, 3], axis=0)
    return out


def global_rate(q, u) -> np.ndarray:
    """Eq. (1): d/dt (p_i, psi_i) = (R_i v_i, w_i); q, u of shape (..., 4)."""
    q = np.asarray(q, dtype=float)
    u = np.asarray(u, dtype=float)
    out = np.empty(np.broadcast_shapes(q.shape, u.shape))
    c, s = np.cos(q[..., 3]), np.sin(q[..., 3])
    out[..., 0] = c * u[..., 0] - s * u[..., 1]
    out[..., 1] = s * u[..., 0] + c * u[..., 1]
    out[..., 2] = u[..., 2]
    out[..., 3] = u[..., 3]
    return out


def leader_frame_state(q) -> np.ndarray:
    """x = (x_2, ..., x_N) from global poses q (N, 4) (or (..., N, 4)): shape (..., N-1, 4)."""
    q = np.asarray(q, dtype=float)
    d = q[..., 1:, :3] - q[..., :1, :3]
    r1 = rot_z(q[..., 0, 3])                                   # (..., 3, 3)
    p_rel = np.einsum("...ji,...nj->...ni", r1, d)             # R_1^T (p_i - p_1)
    yaw_rel = wrap_angle(q[..., 1:, 3] - q[..., :1, 3])
    return np.concatenate([p_rel, yaw_rel[..., None]], axis=-1)


def global_from_leader_frame(x, leader_pose=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """Global poses (N, 4) from leader-frame states x (N-1, 4) and the leader's global pose.

    With the default leader pose this is Problem 1's ``q(t) = (0, x_hat(t))``.
    """
    x = np.asarray(x, dtype=float)
    lead = np.asarray(leader_pose, dtype=float)
    r1 = rot_z(lead[3])
    q = np.empty((x.shape[0] + 1, 4))
    q[0] = lead
    q[1:, :3] = lead[:3] + x[:, :3] @ r1.T
    q[1:, 3] = lead[3] + x[:, 3]
    return q


def leader_frame_rate(x_i, u_i, u_1) -> np.ndarray:
    """Eq. (2): d/dt x_i from robot i's inputs u_i and the leader's inputs u_1 (all (4,))."""
    x_i = np.asarray(x_i, dtype=float)
    u_i = np.asarray(u_i, dtype=float)
    u_1 = np.asarray(u_1, dtype=float)
    r = rot_z(x_i[3])
    w1 = u_1[3]
    # [e3]x 1p_i = (-y, x, 0)
    cross = np.array([-x_i[1], x_i[0], 0.0])
    dp = r @ u_i[:3] - u_1[:3] - w1 * cross
    return np.concatenate([dp, [u_i[3] - w1]])


def leader_frame_step(x_i, u_i, u_1, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH step of eq. (2) and its Jacobian with respect to x_i.

    Both robots hold their body twists over ``dt_s``.  In the leader frame at the start of
    the step robot i moves by R_z(1psi_i) D_i, the leader by D_1 (D = body displacement of
    :func:`zoh_body_displacement`), then the leader frame turns by w_1 dt:
    ``1p_i' = R_z(w_1 dt)^T (1p_i + R_z(1psi_i) D_i - D_1)``, ``1psi_i' = 1psi_i + (w_i - w_1) dt``.

    Returns
    -------
    x_next : (4,) and F = d x_next / d x_i : (4, 4).
    """
    x_i = np.asarray(x_i, dtype=float)
    u_i = np.asarray(u_i, dtype=float)
    u_1 = np.asarray(u_1, dtype=float)
    d_i = np.array(zoh_body_displacement(u_i[0], u_i[1], u_i[2], u_i[3], dt_s), dtype=float)
    d_1 = np.array(zoh_body_displacement(u_1[0], u_1[1], u_1[2], u_1[3], dt_s), dtype=float)
    r_i = rot_z(x_i[3])
    r_turn_t = rot_z(u_1[3] * dt_s).T
    x_next = np.empty(4)
    x_next[:3] = r_turn_t @ (x_i[:3] + r_i @ d_i - d_1)
    x_next[3] = x_i[3] + (u_i[3] - u_1[3]) * dt_s
    jac = np.eye(4)
    jac[:3, :3] = r_turn_t
    dr = np.array([[-np.sin(x_i[3]), -np.cos(x_i[3]), 0.0],
                   [np.cos(x_i[3]), -np.sin(x_i[3]), 0.0],
                   [0.0, 0.0, 0.0]])
    jac[:3, 3] = r_turn_t @ (dr @ d_i)
    return x_next, jac


def range_m(p_i, p_j) -> np.ndarray:
    """Eq. (3) without noise: ||p_j - p_i|| (positions (..., 3), in any common frame)."""
    return np.linalg.norm(np.asarray(p_j, float) - np.asarray(p_i, float), axis=-1)


def sensing_graph(positions_m, d_up_m: float = D_UP_M) -> np.ndarray:
    """Adjacency (N, N) bool: i senses j when ||p_j - p_i|| <= Du (Section II-B), no loops.

    The range model is symmetric, so the directed graph has both (i, j) and (j, i).
    """
    p = _check_array("positions_m", positions_m, (3,), 2)
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    adj = d <= d_up_m
    np.fill_diagonal(adj, False)
    return adj


def is_connected(adjacency) -> bool:
    """True if the undirected counterpart of the graph is connected."""
    adj = np.asarray(adjacency, dtype=bool)
    adj = adj | adj.T
    n = adj.shape[0]
    seen = np.zeros(n, dtype=bool)
    seen[0] = True
    frontier = [0]
    while frontier:
        k = frontier.pop()
        for j in np.flatnonzero(adj[k] & ~seen):
            seen[j] = True
            frontier.append(j)
    return bool(seen.all())


def rigidity_eigenvalue(positions_m, d_low_m: float = D_LOW_M, d_up_m: float = D_UP_M) -> float:
    """Weighted rigidity eigenvalue of a 3-D distance framework (the measure of Fig. 2a).

    The 7th smallest eigenvalue of R^T W R, R the distance rigidity matrix (one row per
    unordered pair, entries (p_i - p_j)^T and (p_j - p_i)^T), W the squared sensing
    weights: positive iff the weighted framework is infinitesimally rigid (6 trivial motions
    in 3-D).  Needs at least 3 robots; returns 0.0 when fewer than 7 degrees of freedom
    exist beyond the trivial ones.
    """
    p = _check_array("positions_m", positions_m, (3,), 2)
    n = p.shape[0]
    rows = []
    for i in range(n):
        for j in range(i + 1, n):
            diff = p[i] - p[j]
            w = float(sensing_weight(np.linalg.norm(diff), d_low_m, d_up_m))
            row = np.zeros(3 * n)
            row[3 * i:3 * i + 3] = w * diff
            row[3 * j:3 * j + 3] = -w * diff
            rows.append(row)
    rig = np.array(rows)
    eig = np.linalg.eigvalsh(rig.T @ rig)
    return float(eig[6]) if eig.size > 6 else 0.0
