"""Divergence monitor: is the EKF's own covariance still consistent with its range
innovations?

A filter that has diverged while believing itself precise (a wrong yaw mode, a take-off
prior metres off with the paper's P0, a fix that went wrong) gates most ranges (the
4-sigma innovation gate) and then never corrects itself: the ranges that would say so
are thrown away as outliers.  Nothing in its covariance shows it; the innovations do.

Statistic: the squared Mahalanobis distance ``m = nu^2 / S`` of every range the filter
gated or accepted (evaluated at the prior, :class:`planner.estimation.UpdateResult`),
over a sliding window of ``window_s``.  For a consistent filter each ``m`` is chi-square
with one degree of freedom and the innovations are white; the **median** of the window
is compared with the chi-square(1) quantile ``median_quantile`` (0.9: 2.71).  A median is
robust to outliers (up to half the window may be wild: the radio's outliers, a fault
injecting them, are what the gate is for).  With ``n`` independent values the false
alarm probability is ``P(Binomial(n, 1 - q) >= n / 2)``: with n = 40 and q = 0.9 it is
1.9e-10 (:func:`false_alarm_probability`).  An alarm needs at least ``min_count`` values in
the window.

What it does not see: an estimate that is wrong and honest about it (large P: the
innovations are small against S), and drift slower than the ranges can show.

Pure (numpy, scipy); the daemon feeds it and acts on an alarm (re-join from ranges).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import binom, chi2

__all__ = ["ConsistencyConfig", "InnovationMonitor", "MonitorVerdict",
           "false_alarm_probability"]


@dataclass(frozen=True)
class ConsistencyConfig:
    """Parameters of :class:`InnovationMonitor`.

    Attributes
    ----------
    window_s : length of the sliding window, s (5 s: 100 ranges per neighbour at 20 Hz).
    min_count : fewest values in the window for a verdict.
    median_quantile : the chi-square(1) quantile the window's median is compared with.
    """

    window_s: float = 5.0
    min_count: int = 40
    median_quantile: float = 0.9

    def __post_init__(self) -> None:
        if not (isinstance(self.window_s, (int, float)) and math.isfinite(self.window_s)
                and self.window_s > 0):
            raise ValueError(f"ConsistencyConfig.window_s: must be finite and > 0, "
                             f"got {self.window_s!r}")
        if not (isinstance(self.min_count, int) and self.min_count >= 1):
            raise ValueError(f"ConsistencyConfig.min_count: must be an integer >= 1, "
                             f"got {self.min_count!r}")
        if not (isinstance(self.median_quantile, (int, float))
                and 0.5 < self.median_quantile < 1.0):
            raise ValueError(f"ConsistencyConfig.median_quantile: must be in (0.5, 1), "
                             f"got {self.median_quantile!r}")

    @property
    def median_limit(self) -> float:
        """The chi-square(1) value a consistent window's median exceeds only rarely."""
        return float(chi2.ppf(self.median_quantile, 1))


def false_alarm_probability(n: int, median_quantile: float) -> float:
    """P(median of n independent chi-square(1) values > its ``median_quantile`` point):
    at least ceil(n / 2) of them above it, each with probability 1 - q."""
    k = (n + 1) // 2
    return float(binom.sf(k - 1, n, 1.0 - median_quantile))


@dataclass(frozen=True)
class MonitorVerdict:
    """The window after an update: its count, its median of nu^2 / S, and the alarm."""

    count: int
    median: float
    alarm: bool


class InnovationMonitor:
    """Sliding window of squared Mahalanobis distances with a median test."""

    def __init__(self, config: ConsistencyConfig = ConsistencyConfig()) -> None:
        self.config = config
        self._limit = config.median_limit
        self._window: collections.deque[tuple[float, float]] = collections.deque()

    def reset(self) -> None:
        """Forget the window (a new estimate: after a re-join)."""
        self._window.clear()

    def add(self, t_s: float, mahalanobis2) -> MonitorVerdict:
        """Add the values of one update at filter time ``t_s``; non-finite values (ranges
        rejected before gating) are ignored.  Returns the window's verdict."""
        m = np.asarray(mahalanobis2, dtype=float).ravel()
        for v in m[np.isfinite(m)]:
            self._window.append((float(t_s), float(v)))
        t_old = float(t_s) - self.config.window_s
        while self._window and self._window[0][0] < t_old:
            self._window.popleft()
        n = len(self._window)
        if n == 0:
            return MonitorVerdict(0, math.nan, False)
        med = float(np.median([v for _, v in self._window]))
        return MonitorVerdict(n, med, n >= self.config.min_count and med > self._limit)
