"""Array operations shared by the numpy and CasADi evaluations of the same formula.

Every formula of the planner core (sensing weight, kinematics, Gramian blocks, metrics) is
written once, against the few operations below, and evaluated either on numpy arrays (for
estimation, reporting and tests) or on CasADi SX/MX symbols (inside the optimizer, where
CasADi differentiates it).  Column vectors carry time samples: a quantity sampled at S
instants is an (S,) numpy array or an (S, 1) CasADi matrix.

``ops_for(*values)`` picks the backend from the arguments: CasADi as soon as one of them is
a CasADi type, numpy otherwise.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

__all__ = ["NumpyOps", "CasadiOps", "ops_for", "is_symbolic"]

_CASADI_TYPES = (ca.SX, ca.MX, ca.DM)


def is_symbolic(value: Any) -> bool:
    """True for CasADi SX/MX/DM values."""
    return isinstance(value, _CASADI_TYPES)


class NumpyOps:
    """numpy implementation; vectors are 1-D arrays."""

    name = "numpy"
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)
    sqrt = staticmethod(np.sqrt)
    fabs = staticmethod(np.abs)
    fmin = staticmethod(np.minimum)
    fmax = staticmethod(np.maximum)
    exp = staticmethod(np.exp)
    log = staticmethod(np.log)

    @staticmethod
    def where(cond, a, b):
        return np.where(cond, a, b)

    @staticmethod
    def sum(v):
        """Sum of all samples of a column."""
        return np.sum(v)

    @staticmethod
    def cumsum(v):
        return np.cumsum(v)

    @staticmethod
    def concat(parts):
        """Stack columns end to end."""
        return np.concatenate([np.atleast_1d(p) for p in parts])

    @staticmethod
    def interleave(a, b):
        """a0, b0, a1, b1, ... for two columns of equal length."""
        out = np.empty(a.size + b.size)
        out[0::2], out[1::2] = a, b
        return out

    @staticmethod
    def matrix(rows):
        """A dense matrix from a nested list of scalars."""
        return np.array([[np.asarray(e, dtype=float).item() for e in r] for r in rows])

    @staticmethod
    def zeros(n, m):
        return np.zeros((n, m))

    @staticmethod
    def eye(n):
        return np.eye(n)

    @staticmethod
    def inv(a):
        return np.linalg.inv(a)

    @staticmethod
    def trace(a):
        return np.trace(a)

    @staticmethod
    def transpose(a):
        return np.transpose(a)

    @staticmethod
    def block_diag(blocks):
        n = sum(b.shape[0] for b in blocks)
        out = np.zeros((n, n))
        k = 0
        for b in blocks:
            m = b.shape[0]
            out[k:k + m, k:k + m] = b
            k += m
        return out


class CasadiOps:
    """CasADi implementation; vectors are (S, 1) matrices."""

    name = "casadi"
    sin = staticmethod(ca.sin)
    cos = staticmethod(ca.cos)
    sqrt = staticmethod(ca.sqrt)
    fabs = staticmethod(ca.fabs)
    fmin = staticmethod(ca.fmin)
    fmax = staticmethod(ca.fmax)
    exp = staticmethod(ca.exp)
    log = staticmethod(ca.log)

    @staticmethod
    def where(cond, a, b):
        return ca.if_else(cond, a, b)

    @staticmethod
    def sum(v):
        return ca.sum1(v)

    @staticmethod
    def cumsum(v):
        return ca.cumsum(v)

    @staticmethod
    def concat(parts):
        return ca.vertcat(*parts)

    @staticmethod
    def interleave(a, b):
        return ca.reshape(ca.horzcat(a, b).T, 2 * a.shape[0], 1)

    @staticmethod
    def matrix(rows):
        return ca.vertcat(*[ca.horzcat(*r) for r in rows])

    @staticmethod
    def zeros(n, m):
        return ca.SX.zeros(n, m)

    @staticmethod
    def eye(n):
        return ca.SX.eye(n)

    @staticmethod
    def inv(a):
        # Symbolic inverse by solving against the identity; small (4x4 .. 8x8) blocks only.
        return ca.solve(a, ca.SX.eye(a.shape[0]) if isinstance(a, ca.SX) else ca.DM.eye(a.shape[0]))

    @staticmethod
    def trace(a):
        return ca.trace(a)

    @staticmethod
    def transpose(a):
        return ca.transpose(a)

    @staticmethod
    def block_diag(blocks):
        return ca.diagcat(*blocks)


def ops_for(*values: Any):
    """The backend for these arguments: CasADi if any is a CasADi type, else numpy."""
    return CasadiOps if any(is_symbolic(v) for v in values) else NumpyOps
