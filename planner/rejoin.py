"""A follower's leader-frame pose from a short window of ranges (a daemon joining a flight).

A planner daemon restarted mid-flight has no estimate of its own leader-frame state
``x_i = (1p_i, 1psi_i)`` (the configuration's ``x0`` is the take-off prior, metres off by
then).  :func:`fix_from_ranges` estimates it from the ranges of a short window (the
vehicle's own ``d_ij`` and the received ``d_ji``, to the leader at the origin and to other
followers at their broadcast estimates), the vehicle's own body twist and the leader's
twist over the window (eq. 2 of the paper, exact ZOH steps), as a weighted nonlinear least
squares problem in the state at the window's start:

* unknowns: ``x_i(t_0)`` (4) and, for each follower anchor ``j``, the error ``b_j`` of its
  broadcast position, taken constant over the window (a converged EKF's error moves slowly)
  with the prior ``N(0, P_j)``: the neighbours' uncertainty is *considered* with its full
  correlation over the window (Schmidt), not treated as independent noise per range;
* priors: yaw ``N(yaw_guess, pi^2 / 3)`` (the variance of a uniform angle: "unknown"), the
  position ``N(0, pos_prior_sigma_m^2 I)`` (weak: it only regularises a direction the
  geometry leaves free);
* the dynamics are affine in ``1p_i(t_0)`` for a given yaw, and every rotation is about z,
  so ``1p_i(t_k) = M_k 1p_i(t_0) + R_z(1psi_i(t_0)) e_k - f_k`` with ``M_k, e_k, f_k``
  computed once from the inputs (:class:`WindowModel`);
* multi-start (directions on the leader-range sphere x yaws), every local minimum kept
  whose Laplace weight ``exp(-cost / 2) sqrt(det P)`` is not negligible, and the result is
  the moment-matched Gaussian of those modes (mean, covariance within + between), so an
  ambiguity (a mirror image, a yaw the motion did not reveal) shows in ``P`` instead of being
  resolved by chance;
* the covariance at the window's end is the Gauss-Newton one, mapped through the window's
  dynamics, plus the process noise of the window's steps.

While the vehicle hovers the ranges say nothing about its yaw (it enters only through the
own body velocity): the fix then reports ``P[3, 3] = pi^2 / 3`` (``yaw_observed`` False),
and the EKF's batch re-solves (with their yaw restarts) find the yaw once the vehicle moves.

numpy and scipy only (no I/O): the daemon (``planner.daemon``) collects the window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import least_squares

from planner.estimation import ZohGroupStep
from planner.model import wrap_angle

_T_DOF = 4.0
_STRETCH = 2.0


def _t_mixture(rng, comps, n):
    """n samples of an equal-weight mixture of multivariate Student-t (dof 4) with the
    given (mean, scale matrix) components, and the log density of the mixture at each."""
    d = len(comps[0][0])
    chols = [np.linalg.cholesky(0.5 * (C + C.T) + 1e-12 * np.eye(d)) for _, C in comps]
    which = rng.integers(len(comps), size=n)
    zs = rng.standard_normal((n, d))
    g = rng.chisquare(_T_DOF, size=n) / _T_DOF
    out = np.empty((n, d))
    for i, ((mu, _), L) in enumerate(zip(comps, chols)):
        m = which == i
        out[m] = mu + (zs[m] @ L.T) / np.sqrt(g[m])[:, None]
    logs = []
    from scipy.special import gammaln
    const = gammaln(0.5 * (_T_DOF + d)) - gammaln(0.5 * _T_DOF) - 0.5 * d * math.log(_T_DOF * math.pi)
    for (mu, _), L in zip(comps, chols):
        y = solve_triangular(L, (out - mu).T, lower=True)
        q = np.sum(y * y, axis=0)
        logs.append(const - np.sum(np.log(np.diag(L))) - 0.5 * (_T_DOF + d) * np.log1p(q / _T_DOF))
    logs = np.array(logs)
    mx = logs.max(axis=0)
    return out, mx + np.log(np.mean(np.exp(logs - mx), axis=0))


def _wcov(w, xs, mean):
    d = xs - mean
    C = (w[:, None] * d).T @ d
    return 0.5 * (C + C.T)


__all__ = ["YAW_UNINFORMED_VAR", "WindowRange", "RangeFix", "WindowModel", "fix_from_ranges",
           "fix_yaw_from_probe"]

#: variance of an angle uniform on the circle, rad^2: what "yaw unknown" means here
YAW_UNINFORMED_VAR = math.pi ** 2 / 3.0

_SPHERE = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
                    [1, 1, 1], [1, 1, -1], [1, -1, 1], [1, -1, -1], [-1, 1, 1], [-1, 1, -1],
                    [-1, -1, 1], [-1, -1, -1]], dtype=float)
_SPHERE /= np.linalg.norm(_SPHERE, axis=1)[:, None]
# turned off the axes: a start in a symmetry plane of the problem (all vehicles at one
# height: z -> -z) stays on the saddle there, the gradient across it being zero
_c, _s = math.cos(0.3), math.sin(0.3)
_SPHERE = _SPHERE @ np.array([[1, 0, 0], [0, _c, -_s], [0, _s, _c]]) @ \
    np.array([[_c, 0, _s], [0, 1, 0], [-_s, 0, _c]])


@dataclass(frozen=True)
class WindowRange:
    """One range of the window, at grid index ``k`` (time ``t_0 + k dt``).

    ``anchor``: the other vehicle's array index (0 = the leader, at the origin); for a
    follower, ``anchor_pos`` (3,) is its broadcast leader-frame position at that time and
    ``anchor_cov`` (3, 3) its covariance block.
    """

    k: int
    range_m: float
    var_m2: float
    anchor: int
    anchor_pos: np.ndarray | None = None
    anchor_cov: np.ndarray | None = None


@dataclass(frozen=True)
class RangeFix:
    """The estimate at the window's end (``x``, ``P``; time ``t_0 + K dt``) and at its
    start (``x_start``, ``P_start``)."""

    x: np.ndarray
    P: np.ndarray
    x_start: np.ndarray
    P_start: np.ndarray
    cost: float            # sum of squared whitened residuals of the best mode
    n_ranges: int
    n_modes: int           # local minima found (near-duplicates merged)
    yaw_observed: bool     # P_start[3, 3] well below YAW_UNINFORMED_VAR
    ess: float = 0.0       # effective number of modes (1 / sum of squared mode weights)
    x_map: np.ndarray | None = None   # the best local minimum, at the window's end

    @property
    def pos_sigma_max_m(self) -> float:
        """Largest position standard deviation (m) at the window's end."""
        return float(math.sqrt(max(np.linalg.eigvalsh(self.P[:3, :3]).max(), 0.0)))


class WindowModel:
    """The window's dynamics in closed form: ``p_k = M_k p_0 + R_z(yaw_0) e_k - f_k``,
    ``yaw_k = yaw_0 + g_k``, from the inputs ``(K, 2, 4)`` (row 0 the leader's body twist,
    row 1 the own one, each held over one step of ``dt_s``)."""

    def __init__(self, inputs, dt_s: float) -> None:
        inputs = np.asarray(inputs, dtype=float).reshape(-1, 2, 4)
        if not (np.all(np.isfinite(inputs)) and math.isfinite(dt_s) and dt_s > 0):
            raise ValueError("window inputs and dt must be finite (dt > 0)")
        self.dt_s = float(dt_s)
        self.inputs = inputs
        K = inputs.shape[0]
        self.K = K
        M = np.empty((K + 1, 3, 3))
        e = np.zeros((K + 1, 3))
        f = np.zeros((K + 1, 3))
        g = np.zeros(K + 1)
        M[0] = np.eye(3)
        for k in range(K):
            st = ZohGroupStep(inputs[k], dt_s)
            rt, d_i, d_1 = st.rt, st.d_i[0], st.d_1
            c, s = math.cos(g[k]), math.sin(g[k])
            rd = np.array([c * d_i[0] - s * d_i[1], s * d_i[0] + c * d_i[1], d_i[2]])
            # p' = RT (p + R(yaw_0 + g_k) d_i - d_1); R(yaw_0) commutes with RT (both about z)
            M[k + 1] = rt @ M[k]
            e[k + 1] = rt @ (e[k] + rd)
            f[k + 1] = rt @ (f[k] + d_1)
            g[k + 1] = g[k] + float(st.dyaw[0])
        self.M, self.e, self.f, self.g = M, e, f, g
        self.own_path_m = float(np.sum(np.linalg.norm(inputs[:, 1, :3], axis=1)) * dt_s)

    def positions(self, x0) -> np.ndarray:
        """(K+1, 3) leader-frame positions from ``x0 = (p_0, yaw_0)``."""
        c, s = math.cos(x0[3]), math.sin(x0[3])
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return self.M @ np.asarray(x0[:3], dtype=float) + self.e @ R.T - self.f

    def state(self, x0, k: int) -> np.ndarray:
        p = self.positions(x0)[k]
        return np.array([*p, float(wrap_angle(x0[3] + self.g[k]))])

    def end_jacobian(self, x0) -> np.ndarray:
        """d x(t_K) / d x(t_0), (4, 4)."""
        c, s = math.cos(x0[3]), math.sin(x0[3])
        dR = np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])
        J = np.zeros((4, 4))
        J[:3, :3] = self.M[-1]
        J[:3, 3] = dR @ self.e[-1]
        J[3, 3] = 1.0
        return J

    def process_noise_at_end(self, x0, Q_step: np.ndarray) -> np.ndarray:
        """Sum over the steps of the step noise mapped to the window's end (linearised
        along the trajectory from ``x0``)."""
        x = np.asarray(x0, dtype=float).copy()
        P = np.zeros((4, 4))
        for k in range(self.K):
            x, F = ZohGroupStep(self.inputs[k], self.dt_s)(x)
            P = F @ P @ F.T + Q_step
        return P


def _usable_ranges(ranges, n_steps: int) -> list:
    """The window's ranges a fix can use: on the grid 0..K, finite with a positive variance,
    and with a finite anchor position (the leader, anchor 0, is the origin)."""
    return [r for r in ranges
            if 0 <= r.k <= n_steps and math.isfinite(r.range_m) and r.range_m >= 0
            and math.isfinite(r.var_m2) and r.var_m2 > 0
            and (r.anchor == 0 or (r.anchor_pos is not None
                                   and np.all(np.isfinite(r.anchor_pos))))]


def _range_rows(rs, n_state: int):
    """Arrays of the ranges ``rs`` for the least squares, the anchors' error parameters after
    ``n_state`` state parameters: (anchors, their columns, parameter count, grid indices,
    ranges, weights 1/sigma, anchor positions, each range's anchor column or -1)."""
    anchors = sorted({r.anchor for r in rs if r.anchor != 0})
    col = {a: n_state + 3 * n for n, a in enumerate(anchors)}
    a_pos = np.array([np.zeros(3) if r.anchor == 0 else np.asarray(r.anchor_pos, float)[:3]
                      for r in rs])
    return (anchors, col, n_state + 3 * len(anchors), np.array([r.k for r in rs]),
            np.array([r.range_m for r in rs]),
            1.0 / np.sqrt(np.array([r.var_m2 for r in rs])), a_pos,
            np.array([col.get(r.anchor, -1) for r in rs]))


def _anchor_chol(rs, anchor: int) -> np.ndarray:
    """Cholesky factor of the prior of an anchor's position error: its mean broadcast
    covariance over the window (eigenvalues floored at 1e-9 if it is not positive)."""
    covs = [np.asarray(r.anchor_cov, float)[:3, :3] for r in rs
            if r.anchor == anchor and r.anchor_cov is not None
            and np.all(np.isfinite(r.anchor_cov))]
    C = np.mean(covs, axis=0) if covs else np.eye(3) * 1e-6
    C = 0.5 * (C + C.T) + np.eye(3) * 1e-9
    try:
        return np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        w_, v_ = np.linalg.eigh(C)
        return np.linalg.cholesky((v_ * np.maximum(w_, 1e-9)) @ v_.T)


def fix_from_ranges(inputs, dt_s: float, ranges, *, Q_step=None, yaw_guess: float = 0.0,
                    pos_prior_sigma_m: float = 14.0, max_nfev: int = 60,
                    n_samples: int = 2000, n_walkers: int = 48, n_steps: int = 120,
                    seed: int = 0) -> RangeFix | None:
    """The leader-frame state at the end of the window from its ranges (module docstring).

    ``inputs`` (K, 2, 4): leader and own body twists per step; ``ranges``: a sequence of
    :class:`WindowRange` (grid index 0..K).  ``Q_step`` (4, 4): process noise of one step
    (default none).  Returns None if there is no usable range.
    """
    model = WindowModel(inputs, dt_s)
    rs = _usable_ranges(ranges, model.K)
    if not rs:
        return None
    anchors, col, n_par, k_idx, z, w, a_pos, a_col = _range_rows(rs, 4)
    # the prior of each anchor's error: its mean broadcast covariance over the window
    chol = {a: _anchor_chol(rs, a) for a in anchors}
    linv = {a: np.linalg.inv(L) for a, L in chol.items()}   # 3 x 3: no LAPACK per call
    s_yaw = math.sqrt(YAW_UNINFORMED_VAR)
    s_pos = float(pos_prior_sigma_m)
    n_res = len(rs) + 3 * len(anchors) + 4

    def split(theta):
        b = np.zeros((len(rs), 3))
        for a in anchors:
            b[a_col == col[a]] = theta[col[a]:col[a] + 3]
        return b

    def residuals(theta):
        p = model.positions(theta)[k_idx]
        d = p - (a_pos + split(theta))
        h = np.linalg.norm(d, axis=1)
        out = np.empty(n_res)
        n = len(rs)
        out[:n] = (h - z) * w
        for i, a in enumerate(anchors):
            out[n + 3 * i:n + 3 * i + 3] = linv[a] @ theta[col[a]:col[a] + 3]
        out[n + 3 * len(anchors):n + 3 * len(anchors) + 3] = theta[:3] / s_pos
        out[-1] = float(wrap_angle(theta[3] - yaw_guess)) / s_yaw
        return out

    def jacobian(theta):
        c, s = math.cos(theta[3]), math.sin(theta[3])
        dR = np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])
        p = model.positions(theta)[k_idx]
        d = p - (a_pos + split(theta))
        h = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        u = d / h[:, None] * w[:, None]
        J = np.zeros((n_res, n_par))
        n = len(rs)
        J[:n, :3] = np.einsum("mi,mij->mj", u, model.M[k_idx])
        J[:n, 3] = np.einsum("mi,mi->m", u, model.e[k_idx] @ dR.T)
        for a in anchors:
            m = a_col == col[a]
            J[:n][m, col[a]:col[a] + 3] = -u[m]
        for i, a in enumerate(anchors):
            r0 = n + 3 * i
            J[r0:r0 + 3, col[a]:col[a] + 3] = linv[a]
        r0 = n + 3 * len(anchors)
        J[r0:r0 + 3, :3] = np.eye(3) / s_pos
        J[-1, 3] = 1.0 / s_yaw
        return J

    Pinv = {a: linv[a].T @ linv[a] for a in anchors}

    def log_post(th):
        """Vectorised log posterior of x(t_0) samples ``th`` (S, 4), the anchors' errors
        integrated out (exactly, for ranges linearised in them: a Gaussian integral)."""
        c, s_ = np.cos(th[:, 3]), np.sin(th[:, 3])
        e = model.e[k_idx]                                         # (m, 3)
        re = np.stack([c[:, None] * e[None, :, 0] - s_[:, None] * e[None, :, 1],
                       s_[:, None] * e[None, :, 0] + c[:, None] * e[None, :, 1],
                       np.broadcast_to(e[None, :, 2], (len(th), len(rs)))], axis=2)
        p = np.einsum("mij,sj->smi", model.M[k_idx], th[:, :3]) + re - model.f[k_idx][None]
        d0 = p - a_pos[None]
        h0 = np.maximum(np.linalg.norm(d0, axis=2), 1e-9)
        r0 = (h0 - z[None]) * w[None]
        out = -0.5 * np.sum(r0 ** 2, axis=1)
        for a in anchors:
            m = a_col == col[a]
            uw = d0[:, m] / h0[:, m, None] * w[None, m, None]     # d r / d b = -uw
            A = np.einsum("smi,smj->sij", uw, uw) + Pinv[a][None]
            g = np.einsum("sm,smi->si", r0[:, m], uw)
            out += 0.5 * np.einsum("si,si->s", g, np.linalg.solve(A, g[..., None])[..., 0])
            out -= 0.5 * np.linalg.slogdet(A)[1]
        out -= 0.5 * np.sum(th[:, :3] ** 2, axis=1) / s_pos ** 2
        out -= 0.5 * (wrap_angle(th[:, 3] - yaw_guess) / s_yaw) ** 2
        return out

    def _weights(samples, logq, ref_yaw):
        lw = log_post(samples) - logq
        lw = np.where(np.isfinite(lw), lw, -np.inf)
        wt = np.exp(lw - lw.max())
        wt /= wt.sum()
        x0_s = samples[:, :4].copy()
        x0_s[:, 3] = ref_yaw + wrap_angle(x0_s[:, 3] - ref_yaw)
        x_end = np.empty_like(x0_s)
        x_end[:, :3] = np.einsum("ij,sj->si", model.M[-1], x0_s[:, :3]) + np.stack(
            [np.cos(x0_s[:, 3]) * model.e[-1, 0] - np.sin(x0_s[:, 3]) * model.e[-1, 1],
             np.sin(x0_s[:, 3]) * model.e[-1, 0] + np.cos(x0_s[:, 3]) * model.e[-1, 1],
             np.full(len(x0_s), model.e[-1, 2])], axis=1) - model.f[-1]
        x_end[:, 3] = x0_s[:, 3] + model.g[-1]
        return wt, x_end, x0_s

    # starts: directions on the sphere of the first leader range (else around an anchor)
    lead = [r for r in rs if r.anchor == 0]
    if lead:
        k0 = min(r.k for r in lead)
        centre = np.zeros(3)
        radius = float(np.mean([r.range_m for r in lead if r.k <= k0 + 4]))
    else:
        k0 = min(r.k for r in rs)
        first = [r for r in rs if r.k <= k0 + 4]
        centre = np.mean([r.anchor_pos[:3] for r in first], axis=0)
        radius = float(np.mean([r.range_m for r in first]))
    yaw_starts = [yaw_guess] if model.own_path_m < 0.05 else \
        [yaw_guess + d for d in (0.0, 0.5 * math.pi, math.pi, -0.5 * math.pi)]
    sols = []
    for u in _SPHERE:
        for y0 in yaw_starts:
            th0 = np.zeros(n_par)
            th0[3] = y0
            # a start whose position at k0 is on the sphere: p_0 = M_k0^T (target - e - f)
            target = centre + max(radius, 0.1) * u
            xk = np.array([0.0, 0.0, 0.0, y0])
            shift = model.positions(xk)[k0]
            th0[:3] = model.M[k0].T @ (target - shift)
            try:
                res = least_squares(residuals, th0, jac=jacobian, method="lm",
                                    max_nfev=max_nfev * n_par)
            except (ValueError, np.linalg.LinAlgError):
                continue
            if not np.all(np.isfinite(res.x)):
                continue
            sols.append((2.0 * res.cost, res.x.copy(), res.jac))
    if not sols:
        return None
    # local minima -> modes (dedupe), each with its Gauss-Newton covariance of x(t_0)
    sols.sort(key=lambda s: s[0])
    modes = []
    for cost, th, J in sols:
        th = th.copy()
        th[3] = float(wrap_angle(th[3]))
        if any(np.linalg.norm(th[:3] - m[1][:3]) < 0.2 and
               abs(float(wrap_angle(th[3] - m[1][3]))) < 0.2 for m in modes):
            continue
        try:
            cov = np.linalg.inv(J.T @ J)[:4, :4]
        except np.linalg.LinAlgError:
            continue
        cov = 0.5 * (cov + cov.T)
        if not np.all(np.isfinite(cov)) or np.linalg.eigvalsh(cov).min() <= 0:
            continue
        modes.append((cost, th, cov))
    if not modes:
        return None
    best_cost = modes[0][0]
    logw = np.array([-0.5 * (c - best_cost) + 0.5 * math.log(np.linalg.det(P))
                     for c, _, P in modes])
    wts = np.exp(logw - logw.max())
    keep = wts > 1e-3
    kept = [m for m, k in zip(modes, keep) if k]
    yaw_free = model.own_path_m < 0.05
    # the posterior's moments by importance sampling (the Gauss-Newton covariance of a
    # range problem is over-confident where the posterior is curved: a weakly observed
    # height, a banana around an anchor): proposal a mixture of Student-t around the modes
    # (full parameter vector, anchor errors included), then one round around the result
    rng = np.random.default_rng(seed)
    full = []
    for cost, th, _ in kept:
        J = next(j for c, t_, j in sols if c == cost)
        try:
            full.append((th[:4].copy(), np.linalg.inv(J.T @ J)[:4, :4]))
        except np.linalg.LinAlgError:
            pass
    # the modes' masses: the Laplace approximation (an importance sampler's weights were
    # dominated by single tail samples: effective sample sizes of 1-6 measured)
    lap = np.array([-0.5 * c + 0.5 * np.linalg.slogdet(C)[1]
                    for (c, _, _), (_, C) in zip(kept, full)])
    masses = np.exp(lap - lap.max())
    masses /= masses.sum()
    ess = float(1.0 / np.sum(masses ** 2))
    parts, part_w = [], []
    for m in np.flatnonzero(masses > 1e-3 * masses.max()):
        th_m, C_m = full[m]
        walkers = th_m + rng.standard_normal((n_walkers, 4)) @ np.linalg.cholesky(C_m).T
        lp = log_post(walkers)
        half = n_walkers // 2
        chain = []
        for it in range(n_steps):
            for sl, other in ((slice(0, half), slice(half, None)),
                              (slice(half, None), slice(0, half))):
                x_s, x_o = walkers[sl], walkers[other]
                zz = ((_STRETCH - 1.0) * rng.random(len(x_s)) + 1.0) ** 2 / _STRETCH
                prop = x_o[rng.integers(len(x_o), size=len(x_s))]
                cand = prop + zz[:, None] * (x_s - prop)
                lp_c = log_post(cand)
                acc = np.log(rng.random(len(x_s))) < \
                    (walkers.shape[1] - 1) * np.log(zz) + lp_c - lp[sl]
                x_s[acc] = cand[acc]
                lp[sl][acc] = lp_c[acc]
            if it >= n_steps // 3:
                chain.append(walkers.copy())
        c = np.concatenate(chain)
        parts.append(c)
        part_w.append(np.full(len(c), masses[m] / len(c)))
    samples = np.concatenate(parts)
    wts = np.concatenate(part_w)
    wts /= wts.sum()
    lp_all = log_post(samples)
    w_is, x_end_s, x0_s = _weights(samples, lp_all - np.log(wts), ref_yaw=kept[0][1][3])
    mean0 = w_is @ x0_s
    P0 = _wcov(w_is, x0_s, mean0)
    ref = float(mean0[3])
    x_end_s[:, 3] = ref + wrap_angle(x_end_s[:, 3] - ref)
    mean_end = w_is @ x_end_s
    P_end = _wcov(w_is, x_end_s, mean_end)
    if yaw_free:   # the ranges say nothing about the yaw: the prior's moments, uncorrelated
        for P in (P0, P_end):
            P[3, :3] = P[:3, 3] = 0.0
            P[3, 3] = YAW_UNINFORMED_VAR
        mean0[3] = yaw_guess
        mean_end[3] = yaw_guess + model.g[-1]
    if Q_step is not None:
        P_end = P_end + model.process_noise_at_end(mean0, np.asarray(Q_step, float))
    P_end = 0.5 * (P_end + P_end.T)
    mean0[3] = float(wrap_angle(mean0[3]))
    mean_end[3] = float(wrap_angle(mean_end[3]))
    if not (np.all(np.isfinite(P_end)) and np.linalg.eigvalsh(P_end).min() > 0):
        return None
    return RangeFix(mean_end, P_end, mean0, P0, float(best_cost), len(rs), len(kept),
                    bool(P0[3, 3] < 0.5 * YAW_UNINFORMED_VAR), ess,
                    model.state(modes[0][1][:4], model.K))


def fix_yaw_from_probe(inputs, dt_s: float, ranges, p_prior, P_prior, *, Q_step=None,
                       n_yaw: int = 72, max_nfev: int = 40) -> RangeFix | None:
    """Position and yaw from a window in which the vehicle moved (a probe), given a prior on
    its position at the window's start (``p_prior`` (3,), ``P_prior`` (3, 3): a hover fix of
    :func:`fix_from_ranges`).

    The yaw's posterior is computed on a grid of ``n_yaw`` values over the circle (a
    quadrature: every basin is seen, none is chosen by a local search); for each yaw the
    position and the anchors' errors are the weighted least squares solution (the problem is
    nearly linear in them given the yaw and the prior), with its Gauss-Newton covariance.
    The result is the mixture's moments (yaw unwrapped about its circular mean), at the
    window's end.
    """
    model = WindowModel(inputs, dt_s)
    rs = _usable_ranges(ranges, model.K)
    p_prior = np.asarray(p_prior, float)
    P_prior = 0.5 * (np.asarray(P_prior, float) + np.asarray(P_prior, float).T)
    if not rs or not np.all(np.isfinite(p_prior)) or not is_spd_3(P_prior):
        return None
    anchors, col, n_par, k_idx, z, w, a_pos, a_col = _range_rows(rs, 3)
    linv = {a: np.linalg.inv(_anchor_chol(rs, a)) for a in anchors}
    lp_inv = np.linalg.inv(np.linalg.cholesky(P_prior))
    n = len(rs)
    n_res = n + 3 * len(anchors) + 3

    def make(yaw):
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        shift = model.e[k_idx] @ R.T - model.f[k_idx]
        Mk = model.M[k_idx]

        def res(th):
            p = np.einsum("mij,j->mi", Mk, th[:3]) + shift
            b = np.zeros((n, 3))
            for a in anchors:
                b[a_col == col[a]] = th[col[a]:col[a] + 3]
            h = np.linalg.norm(p - a_pos - b, axis=1)
            out = np.empty(n_res)
            out[:n] = (h - z) * w
            for i, a in enumerate(anchors):
                out[n + 3 * i:n + 3 * i + 3] = linv[a] @ th[col[a]:col[a] + 3]
            out[n_res - 3:] = lp_inv @ (th[:3] - p_prior)
            return out

        def jac(th):
            p = np.einsum("mij,j->mi", Mk, th[:3]) + shift
            b = np.zeros((n, 3))
            for a in anchors:
                b[a_col == col[a]] = th[col[a]:col[a] + 3]
            d = p - a_pos - b
            h = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
            u = d / h[:, None] * w[:, None]
            J = np.zeros((n_res, n_par))
            J[:n, :3] = np.einsum("mi,mij->mj", u, Mk)
            for i, a in enumerate(anchors):
                m = a_col == col[a]
                J[:n][m, col[a]:col[a] + 3] = -u[m]
                J[n + 3 * i:n + 3 * i + 3, col[a]:col[a] + 3] = linv[a]
            J[n_res - 3:, :3] = lp_inv
            return J
        return res, jac

    yaws = -math.pi + (np.arange(n_yaw) + 0.5) * (2 * math.pi / n_yaw)
    pts, covs, logw = [], [], []
    th0 = np.zeros(n_par)
    th0[:3] = p_prior
    for yaw in yaws:
        res, jac = make(float(yaw))
        try:
            sol = least_squares(res, th0, jac=jac, method="lm", max_nfev=max_nfev * n_par)
        except (ValueError, np.linalg.LinAlgError):
            continue
        J = sol.jac
        try:
            C = np.linalg.inv(J.T @ J)[:3, :3]
        except np.linalg.LinAlgError:
            continue
        sign, logdet = np.linalg.slogdet(C)
        if sign <= 0 or not np.all(np.isfinite(sol.x)):
            continue
        pts.append(np.array([*sol.x[:3], yaw]))
        covs.append(0.5 * (C + C.T))
        logw.append(-sol.cost + 0.5 * logdet)        # sol.cost = half the squared sum
    if not pts:
        return None
    logw = np.array(logw)
    wts = np.exp(logw - logw.max())
    wts /= wts.sum()
    pts = np.array(pts)
    mu_yaw = math.atan2(float(wts @ np.sin(pts[:, 3])), float(wts @ np.cos(pts[:, 3])))
    pts[:, 3] = mu_yaw + wrap_angle(pts[:, 3] - mu_yaw)
    q = (2 * math.pi / n_yaw) ** 2 / 12.0        # the grid's own quantisation variance

    def moments(xs, Cs):
        mean = wts @ xs
        P = np.zeros((4, 4))
        for wt, x, C in zip(wts, xs, Cs):
            P[:3, :3] += wt * C
            P += wt * np.outer(x - mean, x - mean)
        P[3, 3] += q
        return mean, 0.5 * (P + P.T)
    mean0, P0 = moments(pts, covs)
    ends, end_covs = [], []
    for x, C in zip(pts, covs):
        ends.append(np.array([*model.positions(x)[-1], x[3] + model.g[-1]]))
        end_covs.append(model.M[-1] @ C @ model.M[-1].T)
    mean_end, P_end = moments(np.array(ends), end_covs)
    P0[3, 3] = min(P0[3, 3], YAW_UNINFORMED_VAR)
    P_end[3, 3] = min(P_end[3, 3], YAW_UNINFORMED_VAR + q)
    if Q_step is not None:
        P_end = P_end + model.process_noise_at_end(mean0, np.asarray(Q_step, float))
    mean0[3] = float(wrap_angle(mean0[3]))
    mean_end[3] = float(wrap_angle(mean_end[3]))
    best = int(np.argmax(wts))
    x_map = np.array([*model.positions(pts[best])[-1], float(wrap_angle(pts[best][3] + model.g[-1]))])
    return RangeFix(mean_end, 0.5 * (P_end + P_end.T), mean0, P0, float(-2 * logw.max()), n,
                    int(np.sum(wts > 1e-3)), bool(P0[3, 3] < 0.5 * YAW_UNINFORMED_VAR),
                    float(1.0 / np.sum(wts ** 2)), x_map)


def is_spd_3(P) -> bool:
    try:
        np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        return False
    return bool(np.all(np.isfinite(P)))
