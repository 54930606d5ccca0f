"""planner.consistency.InnovationMonitor: its false-alarm probability against an
independent Monte Carlo, its robustness to outliers, and that it sees an over-confident
diverged filter (a linear filter run with a wrong, confident prior)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from planner.consistency import (ConsistencyConfig, InnovationMonitor,
                                 false_alarm_probability)


def test_the_false_alarm_probability_matches_a_monte_carlo_of_the_median():
    """n = 9, q = 0.7 (a large probability, so 200 000 draws measure it to ~1 %)."""
    rng = np.random.default_rng(1)
    n, q = 9, 0.7
    med = np.median(rng.chisquare(1, size=(200_000, n)), axis=1)
    p_mc = float(np.mean(med > chi2.ppf(q, 1)))
    p = false_alarm_probability(n, q)
    assert abs(p_mc - p) < 4 * math.sqrt(p * (1 - p) / 200_000) + 1e-12, (p_mc, p)


def test_a_consistent_stream_does_not_alarm_and_the_window_slides():
    rng = np.random.default_rng(2)
    mon = InnovationMonitor()                       # 5 s, 40 values, q = 0.9
    alarms = 0
    for k in range(20 * 600):                       # 10 min of 20 Hz epochs, 2 ranges each
        v = mon.add(0.05 * k, rng.chisquare(1, size=2))
        alarms += v.alarm
    assert alarms == 0
    assert 200 <= v.count <= 202                    # [t - 5 s, t] x 20 Hz x 2: older ones gone
    # the median of 200 chi2(1) values is near its 0.455 median (sd ~ 0.06)
    assert abs(v.median - chi2.ppf(0.5, 1)) < 0.3


def test_outliers_in_up_to_a_third_of_the_ranges_do_not_alarm():
    rng = np.random.default_rng(3)
    mon = InnovationMonitor()
    for k in range(2000):
        m = rng.chisquare(1, size=3)
        m[0] = 1e4                                  # one of three ranges always wild
        assert not mon.add(0.05 * k, m).alarm


def test_no_verdict_below_the_minimum_count_and_nonfinite_values_are_ignored():
    mon = InnovationMonitor(ConsistencyConfig(min_count=10))
    for k in range(9):
        v = mon.add(0.05 * k, [100.0, math.nan])
        assert not v.alarm and v.count == k + 1
    assert mon.add(0.5, [100.0]).alarm
    mon.reset()
    assert mon.add(0.55, [math.inf]).count == 0


def test_a_filter_with_a_wrong_confident_prior_alarms_and_a_right_one_does_not():
    """A 1-D position filter from ranges to a fixed anchor along the axis (h = x, r = 0.015
    m^2, the paper's 0.3 Ts), prior sigma 0.2 m; the 4-sigma gate as in the EKF.  A prior
    3 m off gates every range and stays wrong: the window's median is ~ 9 / 0.055 = 164;
    a prior drawn from its own covariance does not alarm in 10 s."""
    def run(x0_err_m: float, seed: int) -> tuple[bool, float]:
        rng = np.random.default_rng(seed)
        r, P, x_err = 0.015, 0.04, x0_err_m
        mon = InnovationMonitor()
        alarm = False
        for k in range(200):
            P += 1e-3 * 0.05                          # process noise of the EKF's q_vel
            nu = -x_err + rng.normal(0.0, math.sqrt(r))
            S = P + r
            m = nu * nu / S
            if m <= 16.0:
                K = P / S
                x_err += K * nu
                P *= 1 - K
            alarm |= mon.add(0.05 * k, [m]).alarm
        return alarm, x_err

    alarm, err = run(3.0, 4)
    assert alarm and abs(err) > 2.9
    false = [run(np.random.default_rng(100 + s).normal(0.0, 0.2), s)[0] for s in range(20)]
    assert not any(false)


def test_bad_configuration_is_refused():
    for kw in ({"window_s": 0.0}, {"window_s": math.nan}, {"min_count": 0},
               {"median_quantile": 0.5}, {"median_quantile": 1.0}):
        with pytest.raises(ValueError):
            ConsistencyConfig(**kw)
