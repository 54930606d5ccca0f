"""The range guard (planner.safety): threshold, decisions, and the closed-loop promise that a
pair flown by a worst-case planner stays above yl."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.safety import RangeGuard, RangeGuardMonitor

TS = 0.05
SIGMA = math.sqrt(0.3 * TS)            # the paper's r = 0.3 Ts m^2
GUARD = RangeGuard(collision_m=1.0, range_sigma_m=SIGMA,
                   max_closing_speed_m_s=2.0 * math.sqrt(3.0), latency_s=TS)


def test_threshold_is_yl_plus_noise_margin_plus_one_period_of_closing():
    assert GUARD.band_m == pytest.approx(3.0 * SIGMA + 2.0 * math.sqrt(3.0) * TS)
    assert GUARD.threshold_m == pytest.approx(1.0 + GUARD.band_m)


def test_a_pair_at_the_plans_closest_approach_rarely_trips_the_guard():
    """Plans keep yl + plan_margin_m: a pair exactly there measures below the threshold
    with probability Phi(-3) = 1.35e-3 per range; with the band alone it would be 1/2."""
    assert GUARD.plan_margin_m == pytest.approx(GUARD.band_m + 3.0 * SIGMA)
    rng = np.random.default_rng(0)
    n = 200_000
    at_margin = 1.0 + GUARD.plan_margin_m + rng.normal(0.0, SIGMA, n)
    at_band = 1.0 + GUARD.band_m + rng.normal(0.0, SIGMA, n)
    p_margin = np.mean(at_margin < GUARD.threshold_m)
    # binomial standard error at p = 1.35e-3 and n = 2e5: 8e-5; four of them
    assert abs(p_margin - 1.35e-3) < 3.3e-4
    assert np.mean(at_band < GUARD.threshold_m) == pytest.approx(0.5, abs=0.005)


@pytest.mark.parametrize("field, value", [("collision_m", 0.0), ("range_sigma_m", -0.1),
                                          ("latency_s", float("nan")),
                                          ("max_closing_speed_m_s", float("inf"))])
def test_bad_configuration_is_rejected(field, value):
    kwargs = dict(collision_m=1.0, range_sigma_m=0.1, max_closing_speed_m_s=3.0, latency_s=0.05)
    kwargs[field] = value
    with pytest.raises(ValueError, match=field):
        RangeGuard(**kwargs)


def test_tripped_by_lists_close_neighbours_closest_first_and_ignores_non_finite():
    t = GUARD.threshold_m
    ranges = {1: t - 0.1, 2: t + 0.1, 3: t - 0.3, 4: float("nan"), 5: float("-inf")}
    assert GUARD.tripped_by(ranges) == (3, 1)


def test_monitor_brakes_while_below_and_rate_limits_replans():
    mon = RangeGuardMonitor(GUARD, min_replan_interval_s=0.5)
    low, high = GUARD.threshold_m - 0.05, GUARD.threshold_m + 0.05
    a = mon.step(0.0, {1: low})
    assert a.brake and a.replan and a.tripped == (1,)
    mon.plan_replaced(0.0)
    a = mon.step(0.05, {1: low})
    assert a.brake and not a.replan                 # within 0.5 s of the last replan
    a = mon.step(0.10, {1: high})
    assert not a.brake and not a.replan             # not latched
    a = mon.step(0.55, {1: low})
    assert a.brake and a.replan
    assert mon.n_trips == 2                         # two separate falls below the threshold


def _worst_case_pair(seed: int, steps: int = 200) -> float:
    """Two first-order robots, each commanded straight at the other's TRUE position at the
    largest speed of the input box (|u| <= 1 per axis: sqrt(3) m/s), braking when the guard
    says so.  Returns the smallest true distance."""
    rng = np.random.default_rng(seed)
    p = np.array([[0.0, 0.0, 0.0], [rng.uniform(3.0, 6.0), rng.uniform(-1, 1), rng.uniform(-1, 1)]])
    mons = [RangeGuardMonitor(GUARD), RangeGuardMonitor(GUARD)]
    ranges = [math.inf, math.inf]
    d_min = math.inf
    for k in range(steps):
        v = np.zeros((2, 3))
        for i in range(2):
            if mons[i].step(k * TS, {1 - i: ranges[i]}).brake:
                continue
            d = p[1 - i] - p[i]
            v[i] = d / np.max(np.abs(d))          # a corner of the box: |v| up to sqrt(3)
        p = p + v * TS
        dist = float(np.linalg.norm(p[1] - p[0]))
        d_min = min(d_min, dist)
        ranges = [dist + rng.normal(0.0, SIGMA) for _ in range(2)]
    return d_min


def test_worst_case_planner_never_brings_a_guarded_pair_within_yl():
    # A miss needs both directed ranges of the pair more than 3 sigma high in one period
    # (probability 1.8e-6 per period); 300 runs spend a few periods each near the threshold.
    d_min = [_worst_case_pair(seed) for seed in range(300)]
    assert min(d_min) >= GUARD.collision_m
    # and the guard is what stops them: they do get inside the threshold's noise band
    assert min(d_min) < GUARD.threshold_m
