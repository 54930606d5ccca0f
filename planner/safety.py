"""Range guard: a collision check on the raw ranges, independent of the estimates.

The planner keeps yl between *estimated* positions (plus a clearance for their uncertainty,
:func:`planner.optimize.clearance_m`).  Early in a flight the estimates can be wrong by more
than any clearance that still allows motion: with the paper's P0 (0.3 rad^2 on the relative
yaw, sigma = 0.55 rad) a plan flown open loop for a few seconds drifts by metres from what
its maker predicted, and robots have come within 0.46 m of each other although every plan
kept yl + 1 m (docs/results.md).  The range radio measures the one quantity the collision
constraint is about, directly and with a known noise; the guard acts on it.

Rule (per robot, at every range epoch): if the range to some neighbour is below

    threshold = yl + n_sigma * sigma_r + v_close_max * latency

the robot brakes (zero velocity and yaw rate) and asks for a replan.  ``n_sigma * sigma_r``
covers the range noise (3 sigma: a closer pair is missed with probability 1.3e-3 per
directed range, and both ends of a pair measure it), ``v_close_max * latency`` the closing
the pair can do before the brake takes effect (the largest closing speed
``2 sqrt(3) u_max`` of two robots at full speed, for one range period).  Above the
threshold a pair cannot be within yl before the next epoch, so with both ends braking the
true distance stays above yl.

Pure functions and a frozen configuration; the callers (sim/kinematic.py, the daemon) own
the braking and the replanning.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["RangeGuard", "GuardAction", "RangeGuardMonitor"]


@dataclass(frozen=True)
class RangeGuard:
    """Configuration of the range guard.

    Attributes
    ----------
    collision_m : yl, the distance that must never be violated (m; the planner's
        ``PlannerConfig.collision_m``).
    range_sigma_m : standard deviation of one range sample (m), sqrt(r).
    max_closing_speed_m_s : largest closing speed of a pair (m/s), ``2 sqrt(3) u_max``.
    latency_s : time from a range to the brake taking effect (s): one range period.
    n_sigma : range-noise margin in standard deviations (3 by default).
    """

    collision_m: float
    range_sigma_m: float
    max_closing_speed_m_s: float
    latency_s: float
    n_sigma: float = 3.0

    def __post_init__(self) -> None:
        for name in ("collision_m", "max_closing_speed_m_s", "latency_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"RangeGuard.{name}: must be finite and > 0, got {value!r}")
        for name in ("range_sigma_m", "n_sigma"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"RangeGuard.{name}: must be finite and >= 0, got {value!r}")

    @property
    def band_m(self) -> float:
        """Margin of the threshold over yl (m); planners keep their plans out of it, so
        that only a surprise (an estimate wrong by more than the planner's clearance) trips
        the guard."""
        return self.n_sigma * self.range_sigma_m + self.max_closing_speed_m_s * self.latency_s

    @property
    def threshold_m(self) -> float:
        """Ranges below this trip the guard (m)."""
        return self.collision_m + self.band_m

    def tripped_by(self, ranges_m: Mapping[int, float]) -> tuple[int, ...]:
        """Neighbours whose range trips the guard, closest first.

        ``ranges_m``: the robot's latest range to each neighbour (m).  Non-finite ranges are
        ignored (they are rejected upstream and must not trip or clear anything here).
        """
        close = [(r, j) for j, r in ranges_m.items()
                 if math.isfinite(r) and r < self.threshold_m]
        return tuple(j for _, j in sorted(close))


@dataclass(frozen=True)
class GuardAction:
    """What the guard asks of its robot at one range epoch."""

    brake: bool                    # fly zero velocity and yaw rate now
    replan: bool                   # replan now (rate-limited), rather than at the next period
    tripped: tuple[int, ...]       # neighbours below the threshold, closest first


class RangeGuardMonitor:
    """The guard's state for one robot.

    At each range epoch: the robot brakes while any neighbour's latest range is below the
    threshold (not latched: one range back above it lets the plan fly again), and asks for
    a replan while braking, at most once per ``min_replan_interval_s`` (the new plan, made
    from the latest estimates with the planner's separation rule, is what gets the pair
    apart).  ``n_trips`` counts the neighbours that newly fell below the threshold.

    Known limit: a pair whose true distance is within ``n_sigma sigma_r`` below the
    threshold measures below it almost always, so both ends stay braked (safe, but stuck)
    until an estimate-based plan is allowed to fly; the guard keeps the pair above yl, it
    does not promise progress.
    """

    def __init__(self, guard: RangeGuard, min_replan_interval_s: float = 0.5) -> None:
        if not (math.isfinite(min_replan_interval_s) and min_replan_interval_s >= 0):
            raise ValueError("min_replan_interval_s: must be finite and >= 0")
        self.guard = guard
        self.min_replan_interval_s = float(min_replan_interval_s)
        self._below: set[int] = set()
        self._last_replan_s = -math.inf
        self.n_trips = 0

    def plan_replaced(self, t_s: float) -> None:
        """The robot made a new plan at ``t_s`` (periodic or guard-requested)."""
        self._last_replan_s = float(t_s)

    def step(self, t_s: float, ranges_m: Mapping[int, float]) -> GuardAction:
        """Decide at the epoch ``t_s`` from the robot's latest range to each neighbour."""
        tripped = self.guard.tripped_by(ranges_m)
        now = set(tripped)
        self.n_trips += len(now - self._below)
        self._below = now
        brake = bool(tripped)
        replan = brake and t_s - self._last_replan_s >= self.min_replan_interval_s
        return GuardAction(brake, replan, tripped)
