"""A follower's leader-frame pose from a short window of ranges (a daemon joining a flight).

A planner daemon restarted mid-flight has no estimate of its own leader-frame state
``x_i = (1p_i, 1psi_i)`` (the configuration's ``x0`` is the take-off prior, metres off by
then).  :func:`fix_from_ranges` estimates it from the ranges of a short window (the
vehicle's own ``d_ij`` and the received ``d_ji``, to the leader at the origin and to other
followers at their broadcast estimates), the vehicle's own body twist and the leader's
twist over the window (eq. 2 of the paper, exact ZOH steps), as a weighted nonlinear least
squares problem in the state at the window's start:

* unknowns: ``x_i(t_0)`` (4) and, for each follower anchor ``j``, the error ``b_j`` of its
  broadcast position, taken constant over each ``ANCHOR_SEGMENT_S`` (1 s) of the window and
  independent between such pieces, with the prior ``N(0, P_j)``: the neighbours'
  uncertainty is *considered* with its correlation over a piece (Schmidt), not treated as
  independent noise per range; one constant error over the whole window was wrong (a SITL
  neighbour's error moved 0.35 m in 5.5 s) and put the yaw 4-6 sigma off;
* priors: yaw ``N(yaw_guess, pi^2 / 3)`` (the variance of a uniform angle: "unknown"), the
  position ``N(0, pos_prior_sigma_m^2 I)`` (weak: it only regularises a direction the
  geometry leaves free);
* the dynamics are affine in ``1p_i(t_0)`` for a given yaw, and every rotation is about z,
  so ``1p_i(t_k) = M_k 1p_i(t_0) + R_z(1psi_i(t_0)) e_k - f_k`` with ``M_k, e_k, f_k``
  computed once from the inputs (:class:`WindowModel`);
* multi-start least squares (directions on the leader-range sphere x yaws) for the local
  minima, then the posterior's mean and covariance by adaptive importance sampling (the
  anchors' errors integrated out exactly for ranges linearised in them): the proposal is
  Student-t components at the minima *and* a shell over the whole range sphere of the
  first range *and* components along the ridge in the yaw (the least squares with the
  yaw held, followed around the circle from the heaviest minima: a leader-only window
  with a short probe pins the position for each yaw but hardly the yaw), then kernels at
  resampled points with their local Gauss-Newton covariance, the rounds pooled.  An ambiguity (a mirror image, a ring about the leader's path, a yaw
  the motion did not reveal) shows in ``P`` instead of being resolved by chance.  Why the
  shell: with the leader as the only anchor, moving in one horizontal plane, the problem is
  symmetric in z; its z = 0 plane is a critical point where the least squares stop (the
  gradient across it is zero) with a small Gauss-Newton covariance, and a sampler started
  there did not leave it (NEES up to 5700 in 3 dof, 40 % of weak windows above the 99 %
  point of chi2(3); ``tests/unit/test_rejoin.py``);
* the moments at the window's end are those of the samples mapped through the window's
  dynamics, plus the process noise of the window's steps.

While the vehicle hovers the ranges say nothing about its yaw (it enters only through the
own body velocity): the fix then reports ``P[3, 3] = pi^2 / 3`` (``yaw_observed`` False);
the daemon then flies a probe and fixes again from the whole window (docs/daemon.md).

numpy and scipy only (no I/O): the daemon (``planner.daemon``) collects the window.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares
from scipy.special import gammaln

from planner.estimation import ZohGroupStep
from planner.model import wrap_angle

_T_DOF = 4.0
#: importance sampling of the fix's posterior (fix_from_ranges): samples per round, rounds,
#: the effective sample size share that ends the rounds, the proposal's parts
_IS_ROUNDS = 5
_ESS_TARGET = 0.1
_CHUNK = 1000
_SHELL_SHARE = 0.5          # first round: half the samples on the range shell
_DEFENSIVE_SHARE = 0.1      # later rounds: the shell and the modes keep this share each
_MODE_INFLATION = 4.0       # the modes' Gauss-Newton covariances, widened (x4 in variance)
_KERNEL_INFLATION = 2.0     # each kernel's local covariance, widened
#: the shell's radial spread: this many standard deviations of the mean of the first ranges,
#: plus the slack of their spread in time (4 steps of up to ~1 m/s relative speed)
_SHELL_SIGMAS = 4.0
_SHELL_SLACK_M = 0.25
#: the ridge (fix_from_ranges): from each of the _RIDGE_BRANCHES heaviest minima, the
#: least squares in everything but the yaw are followed once around the yaw circle in
#: _RIDGE_STEPS steps (warm-started, at most _RIDGE_NFEV evaluations per unknown); each
#: step is a proposal component along the ridge's local tangent.  The ridge's share of the
#: first round's samples is _RIDGE_SHARE (taken from the modes'), later _DEFENSIVE_SHARE;
#: a step's share is its Laplace mass, floored at _RIDGE_FLOOR of the largest
_RIDGE_BRANCHES = 4
_RIDGE_STEPS = 36
_RIDGE_NFEV = 20
_RIDGE_SHARE = 0.3
_RIDGE_FLOOR = 0.01
#: fix_yaw_from_probe: extra least-squares starts at +-_PROBE_START_SIGMAS along each axis of
#: the position prior wider than _PROBE_WIDE_SIGMA_M; minima closer than _PROBE_SAME_MODE_M
#: are one
_PROBE_START_SIGMAS = 1.5
_PROBE_WIDE_SIGMA_M = 0.3
_PROBE_SAME_MODE_M = 0.1


@dataclass(frozen=True)
class _TComp:
    """A multivariate Student-t (dof _T_DOF) component of a proposal over x(t_0) (its first
    3 or all 4 coordinates), with its share; its density on the circle of the yaw (index 3)
    is the sum over the windings -1, 0, 1 (:func:`_log_mixture`)."""

    mu: np.ndarray
    C: np.ndarray
    share: float

    def chol(self):
        d = len(self.mu)
        return np.linalg.cholesky(0.5 * (self.C + self.C.T) + 1e-10 * np.eye(d))

    def sample(self, rng, n):
        z = rng.standard_normal((n, len(self.mu))) @ self.chol().T
        g = rng.chisquare(_T_DOF, size=n) / _T_DOF
        return self.mu + z / np.sqrt(g)[:, None]


@dataclass(frozen=True)
class _Shell:
    """A proposal over x(t_0) covering the whole range sphere at grid index ``k0``: the
    yaw uniform on the circle about ``yaw_guess``, the direction from ``centre`` uniform, the
    radius N(``radius``, ``sigma_m``^2); positions at k0 are mapped to t_0 by the window's
    dynamics (a rotation: unit Jacobian)."""

    model: "WindowModel"
    centre: np.ndarray
    radius: float
    sigma_m: float
    k0: int
    yaw_guess: float
    dims: int = 4          # 3: the yaw is held at yaw_guess (a hovering vehicle: it moves nothing)
    share: float = 1.0

    def weighted(self, share):
        return _Shell(self.model, self.centre, self.radius, self.sigma_m, self.k0,
                      self.yaw_guess, self.dims, share)

    def _shift(self, yaw):
        m = self.model
        e, f = m.e[self.k0], m.f[self.k0]
        c, s = np.cos(yaw), np.sin(yaw)
        return np.stack([c * e[0] - s * e[1], s * e[0] + c * e[1],
                         np.full(len(yaw), e[2])], axis=1) - f

    def sample(self, rng, n):
        yaw = self.yaw_guess + (rng.uniform(-math.pi, math.pi, n) if self.dims == 4
                                else np.zeros(n))
        u = rng.standard_normal((n, 3))
        u /= np.linalg.norm(u, axis=1)[:, None]
        rad = np.abs(self.radius + self.sigma_m * rng.standard_normal(n))
        p_k0 = self.centre + rad[:, None] * u
        p0 = (p_k0 - self._shift(yaw)) @ self.model.M[self.k0]     # M^T (p - shift)
        return np.column_stack([p0, yaw])[:, :self.dims]

    def log_pdf(self, x):
        yaw = x[:, 3] if self.dims == 4 else np.full(len(x), self.yaw_guess)
        p_k0 = x[:, :3] @ self.model.M[self.k0].T + self._shift(yaw)
        rad = np.maximum(np.linalg.norm(p_k0 - self.centre, axis=1), 1e-6)
        # the radius folded at 0 (|N|): negligible for a radius well above sigma
        lr = -0.5 * ((rad - self.radius) / self.sigma_m) ** 2 - \
            math.log(self.sigma_m * math.sqrt(2 * math.pi))
        return lr - np.log(4 * math.pi * rad ** 2) - (math.log(2 * math.pi) if self.dims == 4
                                                      else 0.0)


def _sample_mixture(rng, comps, n):
    """n samples of the mixture ``comps`` (each with ``share``, ``sample``)."""
    shares = np.array([c.share for c in comps], float)
    counts = rng.multinomial(n, shares / shares.sum())
    return np.concatenate([c.sample(rng, k) for c, k in zip(comps, counts) if k > 0])


def _log_mixture(comps, x):
    """Log density of the mixture at each row of ``x`` (all components: the deterministic
    mixture weights of multiple importance sampling)."""
    shares = np.array([c.share for c in comps], float)
    shares = shares / shares.sum()
    logs = [math.log(s) + c.log_pdf(x) for c, s in zip(comps, shares)
            if s > 0 and not isinstance(c, _TComp)]
    ts = [(c, s) for c, s in zip(comps, shares) if s > 0 and isinstance(c, _TComp)]
    if ts:      # the Student-t components at once: (M, S) quadratic forms
        d = x.shape[1]
        mus = np.array([c.mu for c, _ in ts])
        chols = np.array([c.chol() for c, _ in ts])
        linv = np.linalg.inv(chols)
        const = gammaln(0.5 * (_T_DOF + d)) - gammaln(0.5 * _T_DOF) - \
            0.5 * d * math.log(_T_DOF * math.pi)
        logdet = np.sum(np.log(np.diagonal(chols, axis1=1, axis2=2)), axis=1)
        dx = x[None, :, :] - mus[:, None, :]
        if d == 4:
            dx[..., 3] = wrap_angle(dx[..., 3])
        parts = []
        for wind in ((-1, 0, 1) if d == 4 else (0,)):
            dxw = dx.copy()
            if wind:
                dxw[..., 3] += 2 * math.pi * wind
            y = np.matmul(dxw, np.transpose(linv, (0, 2, 1)))
            parts.append(-0.5 * (_T_DOF + d) * np.log1p(np.sum(y * y, axis=2) / _T_DOF))
        parts = np.array(parts)
        mxp = parts.max(axis=0)
        lt = (np.log([s for _, s in ts]) + const - logdet)[:, None] + \
            mxp + np.log(np.sum(np.exp(parts - mxp), axis=0))
        logs.extend(lt)
    logs = np.array(logs)
    mx = logs.max(axis=0)
    return mx + np.log(np.sum(np.exp(logs - mx), axis=0))


def _tempered(w, n_eff):
    """``w ** beta`` normalised, with the largest beta in [0, 1] whose effective sample size
    (1 / sum w^2) is at least ``n_eff`` (bisection; beta = 0 is uniform)."""
    lw = np.log(np.maximum(w, 1e-300))

    def at(beta):
        v = np.exp(beta * (lw - lw.max()))
        return v / v.sum()
    if 1.0 / np.sum(w ** 2) >= n_eff:
        return w
    lo, hi = 0.0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if 1.0 / np.sum(at(mid) ** 2) >= n_eff:
            lo = mid
        else:
            hi = mid
    return at(lo)


def _wcov(w, xs, mean):
    d = xs - mean
    C = (w[:, None] * d).T @ d
    return 0.5 * (C + C.T)


__all__ = ["YAW_UNINFORMED_VAR", "WindowRange", "RangeFix", "WindowModel", "fix_from_ranges",
           "fix_yaw_from_probe"]

#: variance of an angle uniform on the circle, rad^2: what "yaw unknown" means here
YAW_UNINFORMED_VAR = math.pi ** 2 / 3.0
#: a follower anchor's broadcast error is taken as constant over this much of a window, and
#: independent between such pieces (:func:`_segmented`)
ANCHOR_SEGMENT_S = 1.0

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


def _segmented(rs, dt_s: float, segment_s: float | None) -> list:
    """The ranges with each follower anchor's error split into independent pieces of
    ``segment_s`` of the window (key ``(anchor, piece)``): a neighbour's EKF error is not
    constant over a window of seconds (it moved 0.35 m over a 5.5 s SITL window, against a
    sigma of 0.17 m per axis), and a single constant error made the fix over-confident in
    its yaw (6 sigma, docs/daemon.md).  None: one error per anchor over the whole window."""
    if segment_s is None:
        return list(rs)
    steps = max(1, int(round(segment_s / dt_s)))
    return [r if r.anchor == 0 else replace(r, anchor=(r.anchor, r.k // steps)) for r in rs]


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


def _ridge(residuals, jacobian, starts, n_par: int) -> list:
    """Proposal components along the posterior's ridge in the yaw (:func:`fix_from_ranges`).

    With the leader as the only anchor and a short probe, the ranges pin the position for
    each yaw but hardly the yaw: the posterior is a thin curve through the 4-d state, a
    yaw-dependent position, that the minima's components and the range shell rarely hit
    (position NEES up to 370 in 3 dof in such windows, where a yaw quadrature gave 0.7-2.3).
    From each start (a minimum, 4 or more unknowns) the least squares with the yaw held are
    followed once around the circle; each step is a Student-t component with the position's
    Gauss-Newton covariance and the ridge's tangent over one step of yaw.  Returns
    components over x(t_0) (4-d), shares their floored Laplace masses (summing to 1)."""
    step = 2 * math.pi / _RIDGE_STEPS
    idx = [i for i in range(n_par) if i != 3]
    out = []           # (x (4,), position covariance (3, 3), tangent (3,), log mass)
    for th_start in starts:
        chain = []
        th = np.asarray(th_start, float).copy()
        for j in range(_RIDGE_STEPS):
            yaw = float(th_start[3]) + j * step

            def res(v, yaw=yaw):
                full = np.insert(v, 3, yaw)
                return residuals(full)[:-1]        # the yaw prior's row: constant here

            def jac(v, yaw=yaw):
                return np.delete(jacobian(np.insert(v, 3, yaw))[:-1], 3, axis=1)
            try:
                sol = least_squares(res, th[idx], jac=jac, method="lm",
                                    max_nfev=_RIDGE_NFEV * (n_par - 1))
                C = np.linalg.inv(sol.jac.T @ sol.jac)[:3, :3]
            except (ValueError, np.linalg.LinAlgError):
                continue
            sign, logdet = np.linalg.slogdet(C)
            if not (np.all(np.isfinite(sol.x)) and sign > 0):
                continue
            th = np.insert(sol.x, 3, yaw)
            chain.append((th[:4].copy(), 0.5 * (C + C.T), -sol.cost + 0.5 * logdet))
        for i, (x, C, lm) in enumerate(chain):
            # the tangent dp/dyaw: central differences (one-sided at the chain's ends)
            lo, hi = chain[max(i - 1, 0)][0], chain[min(i + 1, len(chain) - 1)][0]
            dyaw = float(hi[3] - lo[3])
            t = (hi[:3] - lo[:3]) / dyaw if dyaw > 0 else np.zeros(3)
            out.append((x, C, t, lm))
    if not out:
        return []
    lm = np.array([o[3] for o in out])
    share = np.maximum(np.exp(lm - lm.max()), _RIDGE_FLOOR)
    share /= share.sum()
    comps = []
    for (x, C, t, _), sh in zip(out, share):
        P = np.zeros((4, 4))
        P[:3, :3] = _MODE_INFLATION * C + np.outer(t, t) * step ** 2
        P[:3, 3] = P[3, :3] = t * step ** 2
        P[3, 3] = step ** 2
        comps.append(_TComp(x, P, float(sh)))
    return comps


def fix_from_ranges(inputs, dt_s: float, ranges, *, Q_step=None, yaw_guess: float = 0.0,
                    pos_prior_sigma_m: float = 14.0, max_nfev: int = 60,
                    n_samples: int = 3000, n_kernels: int = 100,
                    seed: int = 0,
                    anchor_segment_s: float | None = ANCHOR_SEGMENT_S) -> RangeFix | None:
    """The leader-frame state at the end of the window from its ranges (module docstring).

    ``inputs`` (K, 2, 4): leader and own body twists per step; ``ranges``: a sequence of
    :class:`WindowRange` (grid index 0..K).  ``Q_step`` (4, 4): process noise of one step
    (default none).  A follower anchor's error is one unknown per ``anchor_segment_s`` of
    the window (:func:`_segmented`).  Returns None if there is no usable range.
    """
    model = WindowModel(inputs, dt_s)
    rs = _segmented(_usable_ranges(ranges, model.K), dt_s, anchor_segment_s)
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

    def _weights(samples, logq, ref_yaw, lp_fn):
        lw = lp_fn(samples) - logq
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
    # the posterior's moments by adaptive importance sampling.  The Gauss-Newton covariance
    # at a local minimum is over-confident where the posterior is flat or curved, and a
    # sampler started at the minima found stays near them: with the leader as the only
    # anchor over a short window the posterior is a ring about the leader's path, exactly
    # symmetric in z when everyone flies at one height, and the least squares stop on its
    # z = 0 critical point (the gradient across it is zero) with a small covariance
    # (docs/daemon.md, "Restart and rejoin").  So the proposal is defensive: Student-t
    # components at the modes found *and* a shell over the whole range sphere of the first
    # range (every direction: any ring, any mirror image), then rounds of Student-t kernels
    # at points resampled from the last round, each with its local Gauss-Newton covariance
    # capped by the last round's spread, until the effective sample size is reached.
    rng = np.random.default_rng(seed)
    full = []
    for cost, th, _ in kept:
        J = next(j for c, t_, j in sols if c == cost)
        try:
            full.append((th[:4].copy(), np.linalg.inv(J.T @ J)[:4, :4]))
        except np.linalg.LinAlgError:
            pass
    # the modes' masses: the Laplace approximation (reported as ``ess``, the effective
    # number of modes; the moments come from the sampling below)
    lap = np.array([-0.5 * c + 0.5 * np.linalg.slogdet(C)[1]
                    for (c, _, _), (_, C) in zip(kept, full)])
    masses = np.exp(lap - lap.max())
    masses /= masses.sum()
    ess = float(1.0 / np.sum(masses ** 2))
    # hovering, the yaw moves nothing: sampled in the position only (its moments below are
    # the prior's)
    d = 3 if yaw_free else 4
    near = [r for r in (lead if lead else rs) if r.k <= k0 + 4]
    shell = _Shell(model, centre, radius,
                   _SHELL_SIGMAS * math.sqrt(float(np.mean([r.var_m2 for r in near])) / len(near))
                   + _SHELL_SLACK_M, k0, yaw_guess, d)
    mode_comps = [_TComp(mu[:d], _MODE_INFLATION * C[:d, :d], m_)
                  for (mu, C), m_ in zip(full, masses)]

    def with_share(cs, share):
        return [_TComp(c.mu, c.C, share * c.share) for c in cs]
    ridge = _ridge(residuals, jacobian, [th for _, th, _ in kept[:_RIDGE_BRANCHES]],
                   n_par) if d == 4 else []
    ridge_share = _RIDGE_SHARE if ridge else 0.0
    comps = with_share(mode_comps, 1.0 - _SHELL_SHARE - ridge_share) + \
        [shell.weighted(_SHELL_SHARE)] + with_share(ridge, ridge_share)

    def theta(s):
        return s if d == 4 else np.column_stack([s, np.full(len(s), yaw_guess)])

    def log_post_chunked(th):
        return np.concatenate([log_post(th[i:i + _CHUNK]) for i in range(0, len(th), _CHUNK)])

    ref_yaw = kept[0][1][3]
    pool = []            # every round's samples: each round an unbiased estimate, pooled
    for rnd in range(_IS_ROUNDS):          # with weights proportional to its effective size
        s_d = _sample_mixture(rng, comps, n_samples)
        logq = _log_mixture(comps, s_d)
        samples = theta(s_d)
        w_is, x_end_s, x0_s = _weights(samples, logq, ref_yaw, log_post_chunked)
        ess_r = float(1.0 / np.sum(w_is ** 2))
        pool.append((ess_r * w_is, x_end_s, x0_s))
        w_all = np.concatenate([p_[0] for p_ in pool])
        ess_samples = float(np.sum(w_all) ** 2 / np.sum(w_all ** 2))
        if ess_samples >= _ESS_TARGET * n_samples or rnd == _IS_ROUNDS - 1:
            break
        # the next proposal: kernels at resampled points (systematic resampling), each with
        # its local Gauss-Newton information plus the round's spread as a prior
        # the weights tempered (w^beta, beta by bisection) until their effective size is the
        # kernel count: a few heavy samples must not shrink the next proposal onto them
        w_t = _tempered(w_is, n_kernels)
        G = _wcov(w_t, x0_s[:, :d], w_t @ x0_s[:, :d]) + 1e-4 * np.eye(d)
        G_inv = np.linalg.inv(G)
        u0 = (rng.random() + np.arange(n_kernels)) / n_kernels
        idx = np.unique(np.minimum(np.searchsorted(np.cumsum(w_t), u0), len(w_t) - 1))
        kern = []
        for i in idx:
            th_full = np.zeros(n_par)
            th_full[:4] = samples[i]
            Jc = jacobian(th_full)
            try:
                H = np.linalg.inv(np.linalg.inv(Jc.T @ Jc)[:d, :d])
                C = np.linalg.inv(H + G_inv)
            except np.linalg.LinAlgError:
                C = G
            kern.append(_TComp(s_d[i], _KERNEL_INFLATION * 0.5 * (C + C.T),
                               (1.0 - (3 if ridge else 2) * _DEFENSIVE_SHARE) / len(idx)))
        comps = kern + with_share(mode_comps, _DEFENSIVE_SHARE) + \
            [shell.weighted(_DEFENSIVE_SHARE)] + with_share(ridge, _DEFENSIVE_SHARE)
    w_is = np.concatenate([p_[0] for p_ in pool])
    w_is /= w_is.sum()
    x_end_s = np.concatenate([p_[1] for p_ in pool])
    x0_s = np.concatenate([p_[2] for p_ in pool])
    # the yaw unwrapped about the samples' circular mean (not the best minimum's yaw: the
    # posterior's mass can sit pi from it, and unwrapping about it would split that mass
    # between +pi and -pi, a variance near pi^2 measured in SITL)
    mu_yaw = math.atan2(float(w_is @ np.sin(x0_s[:, 3])), float(w_is @ np.cos(x0_s[:, 3])))
    x0_s[:, 3] = mu_yaw + wrap_angle(x0_s[:, 3] - mu_yaw)
    mean0 = w_is @ x0_s
    P0 = _wcov(w_is, x0_s, mean0)
    x_end_s[:, 3] = x0_s[:, 3] + model.g[-1]     # the same unwrapping at the window's end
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
                       n_yaw: int = 72, max_nfev: int = 40,
                       anchor_segment_s: float | None = ANCHOR_SEGMENT_S) -> RangeFix | None:
    """Position and yaw from a window in which the vehicle moved (a probe), given a prior on
    its position at the window's start (``p_prior`` (3,), ``P_prior`` (3, 3): a hover fix of
    :func:`fix_from_ranges`).

    The yaw's posterior is computed on a grid of ``n_yaw`` values over the circle (a
    quadrature: every basin is seen, none is chosen by a local search); for each yaw the
    position and the anchors' errors are the weighted least squares solution (the problem is
    nearly linear in them given the yaw and the prior), with its Gauss-Newton covariance.
    The result is the mixture's moments (yaw unwrapped about its circular mean), at the
    window's end.  For each yaw the least squares start at the prior's mean and at +-1.5
    sigma along each prior axis wider than 0.3 m: a prior spanning a mirror pair has a
    minimum on each side.  (The daemon now fixes the whole window, hover and probe, with
    :func:`fix_from_ranges` instead.)
    """
    model = WindowModel(inputs, dt_s)
    rs = _segmented(_usable_ranges(ranges, model.K), dt_s, anchor_segment_s)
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
    # starts: the prior's mean, and +-1.5 sigma along each of its wide axes: a prior that
    # spans a mirror pair (an honest hover fix at one height: z = 0 +- |z|) has a local
    # minimum on each side, and one start would find only the side it began on
    lam, vec = np.linalg.eigh(P_prior)
    starts = [p_prior] + [p_prior + sgn * _PROBE_START_SIGMAS * math.sqrt(l_) * v_
                          for l_, v_ in zip(lam, vec.T) if math.sqrt(l_) > _PROBE_WIDE_SIGMA_M
                          for sgn in (-1.0, 1.0)]
    for yaw in yaws:
        res, jac = make(float(yaw))
        found = []
        for p_start in starts:
            th0 = np.zeros(n_par)
            th0[:3] = p_start
            try:
                sol = least_squares(res, th0, jac=jac, method="lm", max_nfev=max_nfev * n_par)
            except (ValueError, np.linalg.LinAlgError):
                continue
            if not np.all(np.isfinite(sol.x)) or \
                    any(np.linalg.norm(sol.x[:3] - f_) < _PROBE_SAME_MODE_M for f_ in found):
                continue
            J = sol.jac
            try:
                C = np.linalg.inv(J.T @ J)[:3, :3]
            except np.linalg.LinAlgError:
                continue
            sign, logdet = np.linalg.slogdet(C)
            if sign <= 0:
                continue
            found.append(sol.x[:3].copy())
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
