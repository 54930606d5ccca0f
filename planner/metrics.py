"""Norms of the Constructability Gramian (Section V-A), smooth and backend-agnostic.

* :func:`trace_metric` - eq. (35);
* :func:`generalized_mean_min` - eq. (36), the generalized mean (no normalization) of the
  eigenvalues with exponent p << 0, a smooth approximation of lambda_min from below;
* :func:`same` - eq. (37), the Sum of Approximated Minimum Eigenvalues of the diagonal blocks;
* :func:`lambda_min` - the exact smallest eigenvalue, for reporting only (not smooth).

No eigendecomposition is used inside the smooth metrics: for a negative integer p,
``sum_k lambda_k^p = trace((G^-1)^|p|)`` (REFERENCE.md), computed by repeated squaring.  To
keep the powers in floating-point range the matrix is scaled first by ``s = trace(G)/n``
(a smooth scalar): ``(sum lambda^p)^(1/p) = s (trace((s G^-1)^|p|))^(1/p)``.

Every smooth metric accepts a numpy array or a CasADi SX/MX matrix and returns the same
kind.  Units: the Gramian mixes m^-2 (position) and rad^-2 (yaw) entries; metrics are
evaluated in SI units as they come, like the paper.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from planner.backend import ops_for

__all__ = ["DEFAULT_P", "trace_metric", "generalized_mean_min", "same", "lambda_min",
           "check_exponent"]

DEFAULT_P = -8
"""Default exponent of eqs. (36)-(37).  With kappa = 4 eigenvalues the generalized mean lies
within a factor 4^(1/8) = 1.19 below lambda_min; the paper only says p << 0."""


def check_exponent(p) -> int:
    """Validate p: a negative integer (as int or integral float); returns it as int."""
    if isinstance(p, bool) or not isinstance(p, (int, float, np.integer, np.floating)) \
            or not np.isfinite(p) or float(p) != int(p):
        raise ValueError(f"p: must be a negative integer, got {p!r}")
    if int(p) >= 0 or int(p) < -256:
        raise ValueError(f"p: must be a negative integer in [-256, -1], got {p!r}")
    return int(p)


def _square_shape(g):
    shape = g.shape
    if len(shape) != 2 or shape[0] != shape[1] or shape[0] == 0:
        raise ValueError(f"gramian: expected a non-empty square matrix, got shape {shape}")
    return shape[0]


def trace_metric(gramian):
    """Eq. (35): trace of the Gramian (numpy or CasADi)."""
    ops = ops_for(gramian)
    _square_shape(gramian)
    return ops.trace(gramian)


def _inverse(g, ops):
    if ops.name == "numpy":
        return np.linalg.inv(g)
    n = g.shape[0]
    return ca.inv_minor(g) if n <= 4 else ca.solve(g, ca.DM.eye(n))


def _matrix_power(m, k: int):
    result = None
    base = m
    while k:
        if k & 1:
            result = base if result is None else result @ base
        k >>= 1
        if k:
            base = base @ base
    return result


def generalized_mean_min(gramian, p: int = DEFAULT_P):
    """Eq. (36): ``(sum_k lambda_k^p)^(1/p)`` for a symmetric positive definite Gramian.

    Tends to lambda_min from below as p -> -inf: ``lambda_min n^(1/p) <= value <= lambda_min``.
    numpy or CasADi; smooth in the Gramian's entries wherever it is positive definite.
    """
    ops = ops_for(gramian)
    n = _square_shape(gramian)
    k = -check_exponent(p)
    if ops.name == "numpy":
        gramian = np.asarray(gramian, dtype=float)
        if not np.all(np.isfinite(gramian)):
            raise ValueError("gramian: contains non-finite values")
    scale = ops.trace(gramian) / n
    scaled_inv = scale * _inverse(gramian, ops)
    total = ops.trace(_matrix_power(scaled_inv, k))
    return scale * total ** (-1.0 / k)


def same(blocks: Sequence, p: int = DEFAULT_P):
    """Eq. (37): the sum over robots of the generalized-mean lambda_min of each diagonal block."""
    if len(blocks) == 0:
        raise ValueError("blocks: need at least one diagonal block")
    total = 0.0
    for b in blocks:
        total = total + generalized_mean_min(b, p)
    return total


def lambda_min(gramian) -> float:
    """Exact smallest eigenvalue of a symmetric matrix (numpy; for reporting, not smooth)."""
    g = np.asarray(gramian, dtype=float)
    _square_shape(g)
    if not np.all(np.isfinite(g)):
        raise ValueError("gramian: contains non-finite values")
    return float(np.linalg.eigvalsh(0.5 * (g + g.T))[0])
