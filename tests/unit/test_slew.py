"""planner.safety.SlewLimiter: the rate bound holds for any target sequence and clock,
a stalled step moves one step's worth, a hold keeps it on, and a target the altitude floor
clips is caught up with (the cause of the daemon rejoin test's 30 s slew timeout)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.safety import AltitudeFloor, SlewLimiter

TS = 0.05        # the daemon's tick (estimation.ts_s)
ACC = 1.0        # SLEW_ACCEL_M_S2 and SLEW_YAW_ACCEL_RAD_S2


def limiter() -> SlewLimiter:
    return SlewLimiter(ACC, ACC, TS)


finite = st.floats(-2.0, 2.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.5), finite, finite, finite, finite),
                min_size=1, max_size=60))
def test_no_step_exceeds_the_rate_times_the_clock_step_capped_at_one_tick(seq):
    sl = limiter()
    t = 0.0
    sl.engage(np.zeros(4), t)
    prev = np.zeros(4)
    for dt, *u in seq:
        t += dt
        if not sl.active:
            break
        out = sl.step(np.array(u), t, release=True).u
        h = min(dt, TS)
        assert np.linalg.norm(out[:3] - prev[:3]) <= ACC * h + 1e-9
        assert abs(out[3] - prev[3]) <= ACC * h + 1e-9
        prev = out


def test_a_stalled_step_moves_one_tick_not_the_stall():
    sl = limiter()
    sl.engage(np.zeros(4), 0.0)
    out = sl.step(np.array([1.0, 0.0, 0.0, 0.0]), 1.0, release=True)   # a 1 s stall
    assert out.limited and out.u[0] == pytest.approx(ACC * TS)


def test_it_releases_within_one_step_of_a_held_target_and_not_while_held():
    sl = limiter()
    sl.engage(np.zeros(4), 0.0, hold=True)
    target = np.array([0.3, -0.2, 0.1, 0.2])
    # the distance is 0.37 m/s: 8 ticks of 0.05 m/s; held, it reaches the target, stays on
    for k in range(1, 30):
        out = sl.step(target, k * TS, release=True)
    assert sl.active and np.allclose(out.u, target)
    sl.clear_hold()
    out = sl.step(target, 30 * TS, release=True)
    assert out.released and not sl.active and np.allclose(out.u, target)


def test_a_hold_set_mid_ramp_keeps_the_ramp_and_disengage_lets_the_next_command_through():
    sl = limiter()
    sl.engage(np.array([0.4, 0.0, 0.0, 0.0]), 0.0)       # not held
    out = sl.step(np.zeros(4), TS, release=True)
    assert np.allclose(out.u, [0.35, 0, 0, 0]) and sl.active
    sl.hold()                                            # the ramp goes on, from 0.35
    for k in range(2, 12):
        out = sl.step(np.zeros(4), k * TS, release=True)
    assert np.allclose(out.u, 0.0) and sl.active         # held: reached, not released
    sl.disengage()
    assert not sl.active
    out = sl.step(np.array([1.0, 0.0, 0.0, 0.0]), 12 * TS, release=False)
    assert not out.limited and np.allclose(out.u, [1.0, 0, 0, 0])


def test_a_brake_is_followed_not_delayed():
    sl = limiter()
    sl.engage(np.array([0.8, 0.0, 0.0, 0.0]), 0.0)
    sl.follow(np.zeros(4), TS)
    out = sl.step(np.zeros(4), 2 * TS, release=True)
    assert out.released and np.allclose(out.u, 0.0)


def test_a_descent_the_floor_holds_back_is_caught_up_once_the_target_is_the_clipped_one():
    """Altitude unknown: the floor allows no descent.  A plan asking 0.4 m/s down and 0.3 m/s
    forward.  Chasing the raw target the limiter never releases (the vertical gap stays
    0.4 m/s, the clipped axis being reset to 0 every tick, as the daemon does); chasing
    the clipped one it releases after 0.3 / (ACC TS) = 6 ticks."""
    floor = AltitudeFloor(0.5, 1.0, 1.0)
    plan = np.array([0.3, 0.0, -0.4, 0.0])

    def fly(clip_target: bool) -> int | None:
        sl = limiter()
        sl.engage(np.zeros(4), 0.0)
        for k in range(1, 200):
            target = plan.copy()
            if clip_target:
                target[2] = floor.clip(target[2], None).vz_up_m_s
            st_ = sl.step(target, k * TS, release=True)
            u = st_.u.copy()
            fc = floor.clip(u[2], None)
            if fc.clipped:
                u[2] = fc.vz_up_m_s
                sl.follow(u, k * TS)
            if st_.released:
                return k
        return None

    assert fly(clip_target=False) is None
    k = fly(clip_target=True)
    assert k is not None and 6 <= k <= 7


def test_bad_construction_and_engagement_are_refused():
    with pytest.raises(ValueError):
        SlewLimiter(0.0, 1.0, TS)
    with pytest.raises(ValueError):
        SlewLimiter(1.0, float("nan"), TS)
    with pytest.raises(ValueError):
        limiter().engage(np.array([0.0, np.nan, 0.0, 0.0]), 0.0)
