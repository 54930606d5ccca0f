"""Metrics of Section V-A: limits, decomposition, numpy/CasADi agreement, gradients."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import metrics


def spd(rng, n, cond=1e3, scale=1e3):
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    ev = scale * np.geomspace(1.0, 1.0 / cond, n)
    return (q * ev) @ q.T


def test_generalized_mean_tends_to_lambda_min_from_below():
    rng = np.random.default_rng(0)
    g = spd(rng, 8)
    lam = np.linalg.eigvalsh(g)
    prev_gap = np.inf
    for p in (-1, -2, -4, -8, -16, -32, -64):
        value = metrics.generalized_mean_min(g, p)
        exact = np.sum(lam ** p) ** (1.0 / p)          # independent: from eigenvalues
        assert value == pytest.approx(exact, rel=1e-9)
        assert lam[0] * 8 ** (1.0 / p) * (1 - 1e-12) <= value <= lam[0] * (1 + 1e-12)
        gap = lam[0] - value
        assert gap < prev_gap
        prev_gap = gap
    assert metrics.generalized_mean_min(g, -64) == pytest.approx(lam[0], rel=0.05)


def test_same_is_sum_of_block_terms_and_trace_is_trace():
    rng = np.random.default_rng(1)
    blocks = [spd(rng, 4) for _ in range(3)]
    total = metrics.same(blocks, p=-8)
    assert total == pytest.approx(sum(metrics.generalized_mean_min(b, -8) for b in blocks))
    g = spd(rng, 6)
    assert metrics.trace_metric(g) == pytest.approx(np.sum(np.linalg.eigvalsh(g)))
    assert metrics.lambda_min(g) == pytest.approx(np.linalg.eigvalsh(g)[0])


@pytest.mark.parametrize("n", [4, 8])
def test_casadi_and_numpy_agree_on_every_metric(n):
    rng = np.random.default_rng(n)
    g = spd(rng, n)
    x = ca.SX.sym("g", n, n)
    for fn in (metrics.trace_metric, lambda m: metrics.generalized_mean_min(m, -8),
               lambda m: metrics.same([m[:4, :4], m[-4:, -4:]], -6)):
        f = ca.Function("f", [x], [fn(x)])
        assert float(f(g)) == pytest.approx(float(fn(g)), rel=1e-10)


def test_casadi_gradient_of_generalized_mean_matches_eigenvector_formula():
    """d lambda_min / dG = v v^T; for p << 0 the mean's gradient approaches it."""
    rng = np.random.default_rng(3)
    g = spd(rng, 4, cond=50)
    x = ca.SX.sym("g", 4, 4)
    grad = ca.Function("g", [x], [ca.gradient(metrics.generalized_mean_min(x, -64), x)])
    lam, vec = np.linalg.eigh(g)
    expected = np.outer(vec[:, 0], vec[:, 0])
    assert np.allclose(np.array(grad(g)), expected, atol=0.02)


@settings(max_examples=40, deadline=None)
@given(p=st.integers(min_value=-40, max_value=-1), seed=st.integers(0, 10_000))
def test_generalized_mean_bounds_property(p, seed):
    g = spd(np.random.default_rng(seed), 4, cond=1e4, scale=1e5)
    lam = np.linalg.eigvalsh(g)
    value = metrics.generalized_mean_min(g, p)
    assert lam[0] * 4 ** (1.0 / p) * (1 - 1e-9) <= value <= lam[0] * (1 + 1e-9)


@pytest.mark.parametrize("p", [0, 2, -0.5, np.nan, True, "x"])
def test_bad_exponent_raises(p):
    with pytest.raises(ValueError, match="p"):
        metrics.generalized_mean_min(np.eye(4), p)


def test_non_square_or_non_finite_gramian_raises():
    with pytest.raises(ValueError, match="gramian"):
        metrics.generalized_mean_min(np.ones((3, 4)))
    with pytest.raises(ValueError, match="gramian"):
        metrics.lambda_min(np.full((4, 4), np.nan))
