"""Range guard (a collision check on the raw ranges, independent of the estimates) and the
altitude floor.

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

The altitude floor (:class:`AltitudeFloor`) is the vertical counterpart at the command
layer: no descent command below a floor above home, braking from the vehicle's own height.
The slew limiter (:class:`SlewLimiter`) bounds the change of the command after a join or a
re-engagement.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["RangeGuard", "GuardAction", "RangeGuardMonitor", "AltitudeFloor", "FloorClip",
           "SlewLimiter", "SlewStep"]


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
        """Margin of the threshold over yl (m); planners keep their plans out of it with
        the range noise to spare (:attr:`plan_margin_m`)."""
        return self.n_sigma * self.range_sigma_m + self.max_closing_speed_m_s * self.latency_s

    @property
    def plan_margin_m(self) -> float:
        """Clearance over yl that planners keep besides their estimates' (m): the band plus
        another ``n_sigma sigma_r``.  A plan at the band's edge alone puts the true distance
        at the threshold, where the range noise trips the guard at about every other sample
        (and a pair parked at the plan's optimum brakes for good); with the extra noise
        margin a directed range at the plan's closest approach falls below the threshold
        with probability Phi(-n_sigma) (1.3e-3 for 3 sigma), so again only a surprise
        (an estimate wrong by more than its clearance) trips the guard."""
        return self.band_m + self.n_sigma * self.range_sigma_m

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
    does not promise progress.  The daemon lets a plan that leaves every tripping neighbour
    fly while braked (``planner.daemon.Daemon._separating``).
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


# --------------------------------------------------------------------------- altitude floor
@dataclass(frozen=True)
class FloorClip:
    """The floor's verdict on one vertical velocity command."""

    vz_up_m_s: float               # the command to fly (m/s, world z up)
    clipped: bool                  # the floor reduced a descent (else the input unchanged)
    max_descent_m_s: float         # the fastest descent allowed at this altitude (>= 0)


@dataclass(frozen=True)
class AltitudeFloor:
    """A floor under a vehicle: no descent command takes it below ``floor_m`` above home.

    The planner plans in the leader's frame and leaves the vertical input free within its
    box, so nothing else keeps a vehicle off the ground (an 8-vehicle soak came within
    0.07 m of it).  The floor acts on the velocity command, from the vehicle's own
    altitude above home (its autopilot's local position, origin at home).

    Rule: at a height ``d = alt - floor_m`` above the floor the descent speed is at most
    the speed ``v`` from which the vehicle stops within ``d``, reacting ``latency_s`` late
    and then braking at ``decel_m_s2``::

        v L + v^2 / (2 a) = d   ->   v = sqrt((a L)^2 + 2 a d) - a L     (0 for d <= 0)

    Near the floor this is ``v ~ d / L``: a proportional approach.  With the autopilot's
    vertical velocity loop a first-order lag ``tau``, the approach ``tau d'' + d' + d / L = 0``
    does not overshoot the floor if it is at least critically damped, ``L >= 4 tau``; far
    above, ``a`` is the braking the vehicle is assumed to deliver (to be chosen below what
    its velocity loop and thrust margin can do).  Climbing is never clipped (take-off), and
    a vehicle below the floor is not pushed up, it only may not descend.  An altitude that
    is unknown (None or not finite) allows no descent.

    Attributes
    ----------
    floor_m : the floor's height above home (m), > 0.
    decel_m_s2 : braking deceleration assumed (m/s^2), > 0.
    latency_s : reaction time (s) until the braking takes effect, >= 0.
    """

    floor_m: float
    decel_m_s2: float
    latency_s: float

    def __post_init__(self) -> None:
        for name in ("floor_m", "decel_m_s2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"AltitudeFloor.{name}: must be finite and > 0, got {value!r}")
        if not (isinstance(self.latency_s, (int, float)) and math.isfinite(self.latency_s)
                and self.latency_s >= 0):
            raise ValueError(f"AltitudeFloor.latency_s: must be finite and >= 0, "
                             f"got {self.latency_s!r}")

    def max_descent_m_s(self, alt_above_home_m: float | None) -> float:
        """The fastest descent (m/s, >= 0) allowed at ``alt_above_home_m`` (0 if unknown)."""
        if alt_above_home_m is None or not math.isfinite(alt_above_home_m):
            return 0.0
        d = float(alt_above_home_m) - self.floor_m
        if d <= 0.0:
            return 0.0
        al = self.decel_m_s2 * self.latency_s
        return math.sqrt(al * al + 2.0 * self.decel_m_s2 * d) - al

    def stopping_distance_m(self, descent_m_s: float) -> float:
        """Height (m) the vehicle needs above the floor to stop from ``descent_m_s``."""
        v = max(0.0, float(descent_m_s))
        return v * self.latency_s + v * v / (2.0 * self.decel_m_s2)

    def clip(self, vz_up_m_s: float, alt_above_home_m: float | None) -> FloorClip:
        """The vertical command (world z up, m/s) to fly at ``alt_above_home_m``.

        Raises ValueError for a non-finite command (it must never reach the vehicle)."""
        vz = float(vz_up_m_s)
        if not math.isfinite(vz):
            raise ValueError(f"AltitudeFloor.clip: vertical command must be finite, got {vz!r}")
        vmax = self.max_descent_m_s(alt_above_home_m)
        if vz < -vmax:
            return FloorClip(-vmax, True, vmax)
        return FloorClip(vz, False, vmax)


@dataclass(frozen=True)
class SlewStep:
    """One command through the :class:`SlewLimiter`: the command to send (vx, vy, vz m/s,
    yaw rate rad/s), whether the limiter changed it, and whether it released (caught up)."""

    u: np.ndarray
    limited: bool
    released: bool


class SlewLimiter:
    """Rate limit on a velocity / yaw-rate command after a join or a re-engagement.

    At most ``accel_m_s2`` of change of the linear command (as a vector) and
    ``yaw_accel_rad_s2`` of the yaw rate per second of the caller's clock, and never more
    than ``max_step_s`` worth in one step: after a stalled tick (a loaded machine) the
    command moves one tick's step, not the stall's.  Engaged from the vehicle's measured
    twist (:meth:`engage`); released once it is within one step of the target it was given
    with ``release=True`` and no hold is on (:meth:`engage` with ``hold``, cleared by
    :meth:`clear_hold`).  A brake is never delayed: :meth:`follow` sets the limiter to it.

    The target given is the command that will be flown (after the altitude floor's clip):
    chasing a descent the floor holds back, it would never catch up.
    """

    def __init__(self, accel_m_s2: float, yaw_accel_rad_s2: float, max_step_s: float) -> None:
        for name, value in (("accel_m_s2", accel_m_s2), ("yaw_accel_rad_s2", yaw_accel_rad_s2),
                            ("max_step_s", max_step_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SlewLimiter.{name}: must be finite and > 0, got {value!r}")
        self.accel_m_s2 = float(accel_m_s2)
        self.yaw_accel_rad_s2 = float(yaw_accel_rad_s2)
        self.max_step_s = float(max_step_s)
        self._u: np.ndarray | None = None
        self._t: float | None = None
        self._hold = False

    @property
    def active(self) -> bool:
        return self._u is not None

    def engage(self, u_from: np.ndarray, now_s: float, hold: bool = False) -> None:
        """Start limiting from ``u_from`` (the vehicle's measured twist); with ``hold`` it
        does not release until :meth:`clear_hold`."""
        u = np.asarray(u_from, dtype=float).copy()
        if u.shape != (4,) or not np.all(np.isfinite(u)):
            raise ValueError(f"SlewLimiter.engage: need 4 finite values, got {u_from!r}")
        self._u, self._t, self._hold = u, float(now_s), bool(hold)

    def clear_hold(self) -> None:
        self._hold = False

    def hold(self) -> None:
        """Do not release until :meth:`clear_hold` (the command continues where it is)."""
        self._hold = True

    def disengage(self) -> None:
        """Stop limiting now: the next command goes out as given."""
        self._u, self._t, self._hold = None, None, False

    def follow(self, u: np.ndarray, now_s: float) -> None:
        """A command sent unlimited (a brake, a clipped axis): the limiter continues from it."""
        if self._u is not None:
            self._u, self._t = np.asarray(u, dtype=float).copy(), float(now_s)

    def step(self, target: np.ndarray, now_s: float, release: bool) -> SlewStep:
        """The command towards ``target`` at ``now_s`` (``target`` itself if not active)."""
        target = np.asarray(target, dtype=float)
        if self._u is None:
            return SlewStep(target, False, False)
        ts = self.max_step_s if self._t is None else min(max(0.0, now_s - self._t),
                                                         self.max_step_s)
        self._t = float(now_s)
        d = target - self._u
        lim = self.accel_m_s2 * ts
        lim_yaw = self.yaw_accel_rad_s2 * ts
        n = float(np.linalg.norm(d[:3]))
        within = n <= lim + 1e-12 and abs(float(d[3])) <= lim_yaw + 1e-12   # one step away
        if n > lim:
            d[:3] *= lim / n
        d[3] = float(np.clip(d[3], -lim_yaw, lim_yaw))
        self._u = self._u + d
        out = self._u.copy()
        if release and not self._hold and within:
            self._u = None
            return SlewStep(out, False, True)
        return SlewStep(out, True, False)
