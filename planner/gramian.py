"""The Constructability Gramian (CG) in the paper's z coordinates (Sections III-IV).

Change of coordinates (eqs. 22-23): ``x = T(psi) z`` with ``T_i = blkdiag(R_z(1psi_i), 1)``.
In z coordinates (eqs. 27-28)

* ``A~_i`` depends on robot i's own inputs only, and its transition matrix has the closed form
  (integrate eq. 27 with the rotation by the integrated yaw rate)::

      Phi~_i(a, b) = [[R_i(a)^T R_i(b),  [e3]x R_i(a)^T (p_i(a) - p_i(b))],
                      [0,                1                                  ]]

  where R_i, p_i are robot i's rotation and position in any fixed frame (it only involves
  robot i's own motion between the instants a and b);
* ``H~_iji = -(1/d_ij) [ip_j^T, 0]``, ``H~_ijj = -(1/d_ij) [jp_i^T, 0]`` involve only the
  relative position of i and j.

Multiplying out, the row of one range (i, j) at time tau, referred to the state at a
reference instant ``ref`` (``ref = t`` for G~o of eq. 30, ``ref = tf`` for G~c), is, with
``e = (p_j - p_i)/d`` the unit vector in the fixed frame and ``a_i = p_i(tau) - p_i(ref)``::

    H~_iji Phi~_i(tau, ref) = -[ (R_i(ref)^T e)^T,  (a_i x e)_z ]
    H~_ijj Phi~_j(tau, ref) = +[ (R_j(ref)^T e)^T,  (a_j x e)_z ]

Both directed measurements of a pair (d_ij taken by i, d_ji taken by j) have the same rows,
so a pair contributes ``w(d)^2 (1/R_ij + 1/R_ji)`` times the outer products of those rows
(eqs. 19, 42; ``R_W^-1 = W_e R^-1 W_e``).  Robot i's block row needs its own trajectory and
its neighbours' positions only (1-hop data), and its diagonal block needs nothing of its
neighbours but their positions.

Quadrature: inputs are held over steps of length dt; the integrand is smooth inside a step,
so composite Simpson on step ends and midpoints (poses at midpoints exact) is fourth order.

Noise convention: ``noise_var`` is the continuous intensity R of eqs. (9)-(12) in m^2 s.  A
discrete range of variance r every Ts corresponds to ``R = r * Ts``.

Prior (eq. 31): the covariance of z = T^T x is ``T^T P T``, so the prior information in z
coordinates is ``T^T P^-1 T``; the paper prints ``T P^-1 T^T`` (a transposition, see
docs/math.md and tests/unit/test_gramian.py::test_prior_transform_form).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from planner.backend import NumpyOps, ops_for
from planner.model import (D_LOW_M, D_UP_M, KAPPA, SensingRange, propagate_global, rot_z,
                           sample_columns, sensing_weight, wrap_angle)

__all__ = [
    "coordinate_transform",
    "coordinate_transform_full",
    "prior_info_z",
    "prior_info_z_full",
    "a_tilde",
    "h_tilde_pair",
    "phi_tilde",
    "sample_trajectory",
    "simpson_weights",
    "pair_information",
    "diagonal_block",
    "observability_block_row",
    "constructability_block_row",
    "assemble_constructability",
    "constructability_gramian",
]

DISTANCE_EPS_M = 1e-9
"""Regularization of the distance inside sqrt, so that d is smooth at 0 (any backend)."""


# --------------------------------------------------------------------------- transforms
def coordinate_transform(rel_yaw_rad: float) -> np.ndarray:
    """T_i of eq. (23): blkdiag(R_z(1psi_i), 1), shape (4, 4); x_i = T_i z_i."""
    t = np.eye(KAPPA)
    t[:3, :3] = rot_z(float(rel_yaw_rad))
    return t


def coordinate_transform_full(rel_yaws_rad) -> np.ndarray:
    """T of eq. (22): block diagonal of T_i for robots 2..N, shape (4(N-1), 4(N-1))."""
    yaws = np.atleast_1d(np.asarray(rel_yaws_rad, dtype=float))
    return NumpyOps.block_diag([coordinate_transform(y) for y in yaws])


def prior_info_z(cov_x, rel_yaw_rad: float) -> np.ndarray:
    """P~_i^-1 = T_i^T P_i^-1 T_i: a robot's prior information in z coordinates (eq. 31, corrected)."""
    cov_x = _finite("cov_x", cov_x, (KAPPA, KAPPA))
    t = coordinate_transform(rel_yaw_rad)
    return t.T @ np.linalg.inv(cov_x) @ t


def prior_info_z_full(info_x, rel_yaws_rad) -> np.ndarray:
    """T^T Y T for a full information matrix Y of x (eq. 31, corrected)."""
    t = coordinate_transform_full(rel_yaws_rad)
    return t.T @ np.asarray(info_x, dtype=float) @ t


def a_tilde(u_i) -> np.ndarray:
    """A~_i of eq. (27) from robot i's body twist u_i = (vx, vy, vz, w)."""
    vx, vy, _, w = np.asarray(u_i, dtype=float)
    return np.array([[0.0, w, 0.0, -vy],
                     [-w, 0.0, 0.0, vx],
                     [0.0, 0.0, 0.0, 0.0],
                     [0.0, 0.0, 0.0, 0.0]])


def h_tilde_pair(pose_i, pose_j) -> tuple[np.ndarray, np.ndarray]:
    """(H~_iji, H~_ijj) of eq. (28), each (4,), from global poses (x, y, z, yaw) of i and j."""
    pose_i = np.asarray(pose_i, dtype=float)
    pose_j = np.asarray(pose_j, dtype=float)
    diff = pose_j[:3] - pose_i[:3]
    d = np.linalg.norm(diff)
    i_p_j = rot_z(pose_i[3]).T @ diff
    j_p_i = rot_z(pose_j[3]).T @ (-diff)
    return -np.append(i_p_j, 0.0) / d, -np.append(j_p_i, 0.0) / d


def phi_tilde(pose_a, pose_b):
    """Closed-form Phi~_i(a, b) (transition of eq. 27 from instant b to instant a), 4x4.

    ``pose_a``, ``pose_b``: robot i's global poses (x, y, z, yaw) at the two instants, as
    sequences of scalars (numpy, or CasADi for the optimizer).
    """
    ops = ops_for(*pose_a, *pose_b)
    ca_, sa = ops.cos(pose_a[3]), ops.sin(pose_a[3])
    dyaw = pose_b[3] - pose_a[3]
    cd, sd = ops.cos(dyaw), ops.sin(dyaw)
    dx, dy = pose_a[0] - pose_b[0], pose_a[1] - pose_b[1]
    vx, vy = ca_ * dx + sa * dy, -sa * dx + ca_ * dy      # R_a^T (p_a - p_b), xy
    return ops.matrix([[cd, -sd, 0.0, -vy],
                       [sd, cd, 0.0, vx],
                       [0.0, 0.0, 1.0, 0.0],
                       [0.0, 0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- sampling
def sample_trajectory(q0, inputs, dt_s: float, quadrature: str = "simpson"):
    """Poses at the quadrature nodes of [0, K dt] and the quadrature weights.

    Returns
    -------
    poses : (S, N, 4), global poses; S = 2K+1 (simpson: step ends and midpoints) or K+1
        (trapezoid: step ends).
    weights_s : (S,), quadrature weights in s (they sum to K dt).
    """
    q0 = np.asarray(q0, dtype=float)
    inputs = np.asarray(inputs, dtype=float)
    if quadrature == "trapezoid":
        nodes = propagate_global(q0, inputs, dt_s)
        w = np.full(nodes.shape[0], dt_s)
        w[0] = w[-1] = dt_s / 2.0
        return nodes, w
    if quadrature != "simpson":
        raise ValueError(f"quadrature: expected 'simpson' or 'trapezoid', got {quadrature!r}")
    poses = np.stack([np.stack(sample_columns(tuple(q0[i]), *inputs[:, i].T, dt_s), axis=-1)
                      for i in range(q0.shape[0])], axis=1)
    return poses, simpson_weights(inputs.shape[0], dt_s)


def simpson_weights(k_steps: int, dt_s):
    """Composite Simpson weights (2K+1,) in s over K steps of dt_s (step ends and midpoints)."""
    w = np.empty(2 * k_steps + 1)
    w[0::2] = 2.0 / 6.0
    w[1::2] = 4.0 / 6.0
    w[0] = w[-1] = 1.0 / 6.0
    return w * dt_s


# --------------------------------------------------------------------------- kernels
def _rows(pos_i, pos_j, ref_i, ref_j, ops):
    """Unit vector, distance and the two 4-rows of a pair at every sample (see module doc).

    pos_*: (x, y, z) columns; ref_*: (x, y, z, yaw) of the reference instant (scalars).
    """
    ex, ey, ez = pos_j[0] - pos_i[0], pos_j[1] - pos_i[1], pos_j[2] - pos_i[2]
    d = ops.sqrt(ex * ex + ey * ey + ez * ez + DISTANCE_EPS_M ** 2)
    ex, ey, ez = ex / d, ey / d, ez / d

    def row(pos, ref, sign):
        c, s = ops.cos(ref[3]), ops.sin(ref[3])
        ax, ay = pos[0] - ref[0], pos[1] - ref[1]
        return (sign * (c * ex + s * ey), sign * (c * ey - s * ex), sign * ez,
                sign * (ax * ey - ay * ex))

    return d, row(pos_i, ref_i, -1.0), row(pos_j, ref_j, 1.0)


def _outer_sum(weight, row_a, row_b, ops):
    """Sum over samples of weight * row_a^T row_b, a 4x4 matrix."""
    return ops.matrix([[ops.sum(weight * ra * rb) for rb in row_b] for ra in row_a])


def pair_information(pos_i, pos_j, ref_i, ref_j, quad_w, inv_noise, d_low_m=D_LOW_M,
                     d_up_m=D_UP_M):
    """The (ii, ij, jj) 4x4 blocks contributed by the pair (i, j) (both directed ranges).

    ``inv_noise = 1/R_ij + 1/R_ji`` (1/(m^2 s)); ``quad_w``: quadrature weights in s.
    numpy (columns as 1-D arrays) or CasADi (columns as (S, 1) symbols).
    """
    ops = ops_for(*pos_i, *pos_j, *ref_i, *ref_j)
    d, gi, gj = _rows(pos_i, pos_j, ref_i, ref_j, ops)
    w = sensing_weight(d, d_low_m, d_up_m)
    weight = quad_w * w * w * inv_noise
    return (_outer_sum(weight, gi, gi, ops), _outer_sum(weight, gi, gj, ops),
            _outer_sum(weight, gj, gj, ops))


def diagonal_block(pos_i, ref_i, neighbour_positions: Sequence, quad_w, inv_noises: Sequence,
                   d_low_m=D_LOW_M, d_up_m=D_UP_M):
    """Robot i's own 4x4 block of the information gathered over the samples (eq. 19, T2ii).

    Needs only robot i's positions and reference pose and its neighbours' positions (the
    neighbours' own orientation does not enter the diagonal block).
    """
    ops = ops_for(*pos_i, *ref_i, *[c for p in neighbour_positions for c in p])
    total = ops.zeros(KAPPA, KAPPA)
    for pos_k, inv_noise in zip(neighbour_positions, inv_noises, strict=True):
        ex, ey, ez = pos_k[0] - pos_i[0], pos_k[1] - pos_i[1], pos_k[2] - pos_i[2]
        d = ops.sqrt(ex * ex + ey * ey + ez * ez + DISTANCE_EPS_M ** 2)
        ex, ey, ez = ex / d, ey / d, ez / d
        c, s = ops.cos(ref_i[3]), ops.sin(ref_i[3])
        ax, ay = pos_i[0] - ref_i[0], pos_i[1] - ref_i[1]
        g = (c * ex + s * ey, c * ey - s * ex, ez, ax * ey - ay * ex)  # sign irrelevant here
        w = sensing_weight(d, d_low_m, d_up_m)
        total = total + _outer_sum(quad_w * w * w * inv_noise, g, g, ops)
    return total


def _columns(poses):
    """(S, 4) numpy poses -> their (x, y, z) columns."""
    return tuple(poses[:, k] for k in range(3))


def observability_block_row(own_poses, neighbour_poses: dict, quad_w, inv_noise: dict,
                            d_low_m=D_LOW_M, d_up_m=D_UP_M):
    """Robot i's block row of G~o(t, tf) (eq. 30), from 1-hop data only (numpy).

    Parameters
    ----------
    own_poses : (S, 4) global poses of robot i at the quadrature nodes; sample 0 is t.
    neighbour_poses : {j: (S, 4)} poses of each neighbour j (any robot whose range to i can
        fall below Du on the horizon; non-neighbours contribute exactly zero).  The leader
        may be among them (key 0); it has no block of its own.
    quad_w : (S,) quadrature weights in s.
    inv_noise : {j: 1/R_ij + 1/R_ji} in 1/(m^2 s).

    Returns
    -------
    (diag, {j: G~o^{ij}}) with 4x4 blocks; the leader's key is absent from the dict.
    """
    own = np.asarray(own_poses, dtype=float)
    pos_i, ref_i = _columns(own), tuple(own[0])
    diag = np.zeros((KAPPA, KAPPA))
    off = {}
    for j, poses_j in neighbour_poses.items():
        pj = np.asarray(poses_j, dtype=float)
        ii, ij, _ = pair_information(pos_i, _columns(pj), ref_i, tuple(pj[0]), quad_w,
                                     inv_noise[j], d_low_m, d_up_m)
        diag += ii
        if j != 0:
            off[j] = ij
    return diag, off


def constructability_block_row(own_poses, neighbour_poses: dict, quad_w, inv_noise: dict,
                               prior_info_z_own=None, d_low_m=D_LOW_M, d_up_m=D_UP_M):
    """Robot i's block row of G~c(-inf, tf) = Phi~^T(t,tf) (P~^-1(t) + G~o(t,tf)) Phi~(t,tf).

    Eq. (29) with the block-diagonal prior of eq. (17); same arguments as
    :func:`observability_block_row`, plus robot i's prior information in z coordinates at t
    (:func:`prior_info_z`).  Uses robot i's and its neighbours' data only.
    """
    own = np.asarray(own_poses, dtype=float)
    diag_o, off_o = observability_block_row(own, neighbour_poses, quad_w, inv_noise,
                                            d_low_m, d_up_m)
    phi_i = phi_tilde(own[0], own[-1])                         # Phi~_i(t, tf)
    prior = np.zeros((KAPPA, KAPPA)) if prior_info_z_own is None else np.asarray(prior_info_z_own)
    diag = phi_i.T @ (prior + diag_o) @ phi_i
    off = {}
    for j, block in off_o.items():
        pj = np.asarray(neighbour_poses[j], dtype=float)
        off[j] = phi_i.T @ block @ phi_tilde(pj[0], pj[-1])
    return diag, off


def assemble_constructability(poses, quad_w, inv_noise_pairs, d_low_m=D_LOW_M, d_up_m=D_UP_M):
    """Centralized G~c(t0, tf) of all robots, vectorized over pairs and samples (numpy).

    Every row is referred directly to tf (Phi~(tau, tf)), a route independent of the block
    rows' eq. (29) shift.  ``poses``: (S, N, 4); ``inv_noise_pairs``: (N, N) symmetric with
    1/R_ij + 1/R_ji off the diagonal.  Returns (4(N-1), 4(N-1)).
    """
    poses = np.asarray(poses, dtype=float)
    n = poses.shape[1]
    iu, ju = np.triu_indices(n, k=1)
    diff = poses[:, ju, :3] - poses[:, iu, :3]                         # (S, P, 3)
    d = np.sqrt(np.sum(diff * diff, axis=-1) + DISTANCE_EPS_M ** 2)
    e = diff / d[..., None]
    w = sensing_weight(d, d_low_m, d_up_m)
    weight = quad_w[:, None] * w * w * inv_noise_pairs[iu, ju][None, :]   # (S, P)
    final = poses[-1]
    c, s = np.cos(final[:, 3]), np.sin(final[:, 3])

    def rows(idx, sign):
        a = poses[:, idx, :3] - final[idx, :3][None]
        return sign * np.stack([c[idx] * e[..., 0] + s[idx] * e[..., 1],
                                c[idx] * e[..., 1] - s[idx] * e[..., 0],
                                e[..., 2],
                                a[..., 0] * e[..., 1] - a[..., 1] * e[..., 0]], axis=-1)

    jac = np.zeros(poses.shape[:1] + (iu.size, KAPPA * n))             # leader columns dropped below
    gi, gj = rows(iu, -1.0), rows(ju, 1.0)
    for p, (i, j) in enumerate(zip(iu, ju)):
        jac[:, p, KAPPA * i:KAPPA * i + KAPPA] = gi[:, p]
        jac[:, p, KAPPA * j:KAPPA * j + KAPPA] = gj[:, p]
    jac = jac[..., KAPPA:]
    flat = jac.reshape(-1, jac.shape[-1])                               # (S P, m)
    return flat.T @ (weight.reshape(-1, 1) * flat)


# --------------------------------------------------------------------------- public API
def _finite(name, value, shape):
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def inverse_noise_pairs(noise_var, n: int) -> np.ndarray:
    """(N, N) array of 1/R_ij + 1/R_ji from a scalar or an (N, N) noise intensity.

    Off-diagonal entries must be > 0 (``inf`` means the pair never measures); the diagonal
    is ignored.  Raises ValueError naming ``noise_var`` otherwise.
    """
    r = np.asarray(noise_var, dtype=float)
    if r.ndim == 0:
        r = np.full((n, n), float(r))
    elif r.shape != (n, n):
        raise ValueError(f"noise_var: expected a scalar or shape ({n}, {n}), got {r.shape}")
    off = ~np.eye(n, dtype=bool)
    if np.any(np.isnan(r[off])) or np.any(r[off] <= 0):
        raise ValueError("noise_var: off-diagonal intensities must be > 0 (inf: no measurement)")
    with np.errstate(divide="ignore"):
        inv = np.where(off, 1.0 / np.where(off, r, 1.0), 0.0)
    return inv + inv.T


def constructability_gramian(q0, inputs, dt, *, noise_var, d_low=D_LOW_M, d_up=D_UP_M,
                             prior_info=None) -> np.ndarray:
    """The Constructability Gramian G~c over [0, K dt], in the paper's z coordinates at tf.

    Parameters
    ----------
    q0 : (N, 4) array
        Global poses (x, y, z, yaw) in m and rad of robots 1..N; robot 1 (row 0) is the leader.
    inputs : (K, N, 4) array
        Body-frame FLU (vx, vy, vz, yaw_rate) in m/s and rad/s, each held over its step.
    dt : float
        Step length in s.
    noise_var : float or (N, N) array, keyword-only
        Continuous range-noise intensity R (m^2 s) of eqs. (9)-(12); entry (i, j) is the
        range measured by i to j.  A discrete variance r every Ts is R = r * Ts.
    d_low, d_up : float
        Sensing-weight thresholds Dl < Du in m (paper: 5, 7).  Pairs beyond Du give nothing.
    prior_info : (4(N-1), 4(N-1)) array, optional
        Information matrix of the leader-frame state x at t0 (x coordinates, robots 2..N).
        When given, the shifted prior Phi~^T(t0, tf) T^T prior_info T Phi~(t0, tf) is added.

    Returns
    -------
    (4(N-1), 4(N-1)) array: G~c(t0, tf) (plus the shifted prior, i.e. G~c(-inf, tf)).  In x
    coordinates at tf it is ``T(psi(tf)) G~c T(psi(tf))^T`` (eq. 33), with the same eigenvalues.

    Raises
    ------
    ValueError naming the argument on wrong shapes, non-finite values, dt <= 0, a non-positive
    noise intensity, Dl >= Du or a non-symmetric prior.
    """
    q0 = np.asarray(q0, dtype=float)
    if q0.ndim != 2 or q0.shape[1] != 4 or q0.shape[0] < 2:
        raise ValueError(f"q0: expected shape (N, 4) with N >= 2, got {q0.shape}")
    if not np.all(np.isfinite(q0)):
        raise ValueError("q0: contains non-finite values")
    n = q0.shape[0]
    inputs = np.asarray(inputs, dtype=float)
    if inputs.ndim != 3 or inputs.shape[1:] != (n, 4) or inputs.shape[0] < 1:
        raise ValueError(f"inputs: expected shape (K, {n}, 4) with K >= 1, got {inputs.shape}")
    if not np.all(np.isfinite(inputs)):
        raise ValueError("inputs: contains non-finite values")
    if not (np.isscalar(dt) and np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be a finite scalar > 0, got {dt!r}")
    SensingRange(float(d_low), float(d_up))
    inv_noise = inverse_noise_pairs(noise_var, n)
    poses, quad_w = sample_trajectory(q0, inputs, float(dt))
    gram = assemble_constructability(poses, quad_w, inv_noise, float(d_low), float(d_up))
    if prior_info is not None:
        m = KAPPA * (n - 1)
        prior = _finite("prior_info", prior_info, (m, m))
        if not np.allclose(prior, prior.T, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(prior).max())):
            raise ValueError("prior_info: must be symmetric")
        rel_yaw0 = wrap_angle(q0[1:, 3] - q0[0, 3])
        prior_z = prior_info_z_full(prior, rel_yaw0)
        phi = NumpyOps.block_diag([phi_tilde(q0[i], poses[-1, i]) for i in range(1, n)])
        gram = gram + phi.T @ prior_z @ phi
    return 0.5 * (gram + gram.T)
