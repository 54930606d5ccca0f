"""Clamped uniform B-splines for the robots' inputs (Remark 2 of the paper).

Each input channel (vx, vy, vz, yaw_rate) of a robot is a clamped uniform B-spline of
degree p (3 by default) with N control points over [t_start, t_start + duration].  A
robot's plan is then the (4, N) array of control points; its rows are the channels.

Convex hull: a B-spline lies in the convex hull of its control points, so the box
``u_low <= c <= u_up`` on the control points bounds the inputs at every instant (the
paper's ``ul <= u(tau) <= uu`` becomes a simple bound on the decision variables).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import BSpline

__all__ = [
    "DEFAULT_DEGREE",
    "PlanSequence",
    "clamped_uniform_knots",
    "basis_matrix",
    "InputSpline",
    "control_point_bounds",
    "fit_control_points",
]

DEFAULT_DEGREE = 3
N_CHANNELS = 4
_TIME_TOL = 1e-9


def _check_layout(n_ctrl: int, degree: int, duration_s: float) -> None:
    if isinstance(degree, bool) or int(degree) != degree or degree < 1:
        raise ValueError(f"degree: must be an integer >= 1, got {degree!r}")
    if isinstance(n_ctrl, bool) or int(n_ctrl) != n_ctrl or n_ctrl < degree + 1:
        raise ValueError(f"n_ctrl: must be an integer >= degree + 1 = {degree + 1}, got {n_ctrl!r}")
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"duration_s: must be finite and > 0, got {duration_s!r}")


def clamped_uniform_knots(n_ctrl: int, degree: int = DEFAULT_DEGREE,
                          duration_s: float = 1.0) -> np.ndarray:
    """Knot vector of length n_ctrl + degree + 1: degree+1 repeated ends, uniform inside."""
    _check_layout(n_ctrl, degree, duration_s)
    n_inner = n_ctrl - degree - 1
    inner = np.linspace(0.0, duration_s, n_inner + 2)[1:-1]
    return np.concatenate([np.zeros(degree + 1), inner, np.full(degree + 1, duration_s)])


def _check_times(times_s, duration_s: float) -> np.ndarray:
    t = np.atleast_1d(np.asarray(times_s, dtype=float))
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise ValueError("times_s: expected a finite 1-D array of times")
    if t.size and (t.min() < -_TIME_TOL or t.max() > duration_s + _TIME_TOL):
        raise ValueError(f"times_s: outside the spline's domain [0, {duration_s}] s")
    return np.clip(t, 0.0, duration_s)


def basis_matrix(times_s, n_ctrl: int, degree: int = DEFAULT_DEGREE,
                 duration_s: float = 1.0) -> np.ndarray:
    """B (S, N) such that u(times) = B @ c for one channel's control points c (N,).

    ``times_s`` are relative to the spline's start, inside [0, duration_s].  Rows sum to 1
    and are non-negative (partition of unity: the convex-hull property).
    """
    knots = clamped_uniform_knots(n_ctrl, degree, duration_s)
    t = _check_times(times_s, duration_s)
    return BSpline.design_matrix(t, knots, degree, extrapolate=False).toarray()


def control_point_bounds(n_ctrl: int, u_low=-1.0, u_up=1.0) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds (4, N) on the control points from per-channel input limits.

    ``u_low``/``u_up``: scalars or 4-vectors (vx, vy, vz in m/s, yaw_rate in rad/s); the
    paper uses ul = -1, uu = 1 on every channel.
    """
    lo = np.broadcast_to(np.asarray(u_low, dtype=float), (N_CHANNELS,)) if np.ndim(u_low) == 0 \
        else np.asarray(u_low, dtype=float)
    hi = np.broadcast_to(np.asarray(u_up, dtype=float), (N_CHANNELS,)) if np.ndim(u_up) == 0 \
        else np.asarray(u_up, dtype=float)
    if lo.shape != (N_CHANNELS,) or hi.shape != (N_CHANNELS,):
        raise ValueError("u_low, u_up: expected scalars or 4-vectors")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
        raise ValueError("u_low, u_up: must be finite with u_low < u_up on every channel")
    return np.repeat(lo[:, None], n_ctrl, axis=1), np.repeat(hi[:, None], n_ctrl, axis=1)


def fit_control_points(times_s, values, n_ctrl: int, degree: int = DEFAULT_DEGREE,
                       duration_s: float = 1.0) -> np.ndarray:
    """Least-squares control points (4, N) of a spline through samples ``values`` (S, 4)."""
    b = basis_matrix(times_s, n_ctrl, degree, duration_s)
    v = np.asarray(values, dtype=float)
    if v.shape != (b.shape[0], N_CHANNELS):
        raise ValueError(f"values: expected shape ({b.shape[0]}, 4), got {v.shape}")
    ctrl, *_ = np.linalg.lstsq(b, v, rcond=None)
    return ctrl.T


@dataclass(frozen=True)
class InputSpline:
    """A robot's planned inputs: body FLU velocity (m/s) and yaw rate (rad/s) as B-splines.

    Attributes
    ----------
    t_start_s : start of the spline's domain, in the clock of the plan.
    duration_s : length of the domain in s.
    control_points : (4, N) array; rows vx, vy, vz, yaw_rate.
    degree : spline degree (3 by default).
    """

    t_start_s: float
    duration_s: float
    control_points: np.ndarray
    degree: int = DEFAULT_DEGREE

    def __post_init__(self) -> None:
        c = np.array(self.control_points, dtype=float)
        if c.ndim != 2 or c.shape[0] != N_CHANNELS:
            raise ValueError(f"control_points: expected shape (4, N), got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise ValueError("control_points: contains non-finite values")
        if not np.isfinite(self.t_start_s):
            raise ValueError("t_start_s: must be finite")
        _check_layout(c.shape[1], self.degree, self.duration_s)
        c.setflags(write=False)
        object.__setattr__(self, "control_points", c)

    @property
    def n_ctrl(self) -> int:
        return self.control_points.shape[1]

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + self.duration_s

    def covers(self, t_s: float) -> bool:
        """True when t_s lies in the spline's domain."""
        return self.t_start_s - _TIME_TOL <= t_s <= self.t_end_s + _TIME_TOL

    def evaluate(self, times_s) -> np.ndarray:
        """Inputs (S, 4) at absolute times inside the domain (ValueError outside)."""
        rel = np.atleast_1d(np.asarray(times_s, dtype=float)) - self.t_start_s
        b = basis_matrix(rel, self.n_ctrl, self.degree, self.duration_s)
        return b @ self.control_points.T

    def evaluate_clamped(self, times_s) -> np.ndarray:
        """Inputs (S, 4) at absolute times; before the start / after the end the first / last
        control point holds (the clamped spline's end values)."""
        t = np.clip(np.atleast_1d(np.asarray(times_s, dtype=float)), self.t_start_s, self.t_end_s)
        return self.evaluate(t)

    def zoh_inputs(self, dt_s: float, n_steps: int, t0_s: float | None = None) -> np.ndarray:
        """Inputs (K, 4) held over K steps of dt from t0 (default: the start), sampled at the
        step midpoints (the ZOH discretization the Gramian and the optimizer use); clamped
        outside the domain."""
        t0 = self.t_start_s if t0_s is None else t0_s
        mids = t0 + (np.arange(n_steps) + 0.5) * dt_s
        return self.evaluate_clamped(mids)

    def resampled(self, t_start_s: float, duration_s: float, n_ctrl: int | None = None,
                  u_low=None, u_up=None) -> "InputSpline":
        """This plan re-expressed on another domain (warm start of a shifted horizon).

        Least-squares fit of the clamped evaluation at 4N instants, optionally clipped to the
        control-point box so the result stays feasible for the bounds.
        """
        n = self.n_ctrl if n_ctrl is None else n_ctrl
        rel = np.linspace(0.0, duration_s, 4 * n)
        ctrl = fit_control_points(rel, self.evaluate_clamped(t_start_s + rel), n, self.degree,
                                  duration_s)
        if u_low is not None or u_up is not None:
            ctrl = np.clip(ctrl, -np.inf if u_low is None else u_low,
                           np.inf if u_up is None else u_up)
        return InputSpline(t_start_s, duration_s, ctrl, self.degree)


@dataclass(frozen=True)
class PlanSequence:
    """Plans that take over from one another: each is in force from its own start until the
    next one's (before the first, the first clamped; after the last's end, its last value).

    A daemon publishes a plan before it starts (it starts when its solve is expected back,
    so that the plan was made from where the vehicle will be then), so a neighbour's motion
    up to that start is its previous plan's: predictions over such a span use both.
    ``plans``: ordered by start time, at least one.
    """

    plans: tuple

    def __post_init__(self) -> None:
        if not self.plans:
            raise ValueError("PlanSequence: at least one plan")
        starts = [p.t_start_s for p in self.plans]
        if any(b < a for a, b in zip(starts, starts[1:])):
            raise ValueError(f"PlanSequence: plans must be ordered by start time, got {starts}")

    @property
    def t_start_s(self) -> float:
        return self.plans[0].t_start_s

    @property
    def t_end_s(self) -> float:
        return self.plans[-1].t_end_s

    def evaluate_clamped(self, times_s) -> np.ndarray:
        """Inputs (S, 4) at absolute times, each from the plan in force then."""
        t = np.atleast_1d(np.asarray(times_s, dtype=float))
        starts = np.array([p.t_start_s for p in self.plans])
        which = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(self.plans) - 1)
        out = np.empty((t.size, self.plans[0].control_points.shape[0]))
        for k, plan in enumerate(self.plans):
            sel = which == k
            if np.any(sel):
                out[sel] = plan.evaluate_clamped(t[sel])
        return out

    def zoh_inputs(self, dt_s: float, n_steps: int, t0_s: float | None = None) -> np.ndarray:
        """As :meth:`InputSpline.zoh_inputs`, each step's midpoint from the plan in force."""
        t0 = self.t_start_s if t0_s is None else t0_s
        return self.evaluate_clamped(t0 + (np.arange(n_steps) + 0.5) * dt_s)
