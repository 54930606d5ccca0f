"""planner.safety.AltitudeFloor: the descent limit against an independent computation, and
a vertical velocity loop flown with it does not go below the floor.

The closed-loop check integrates a first-order vertical velocity loop (time constant tau,
the SITL autopilot's vertical velocity gain: sim/control.py vel_p_z_1_s = 4/s, tau = 0.25
s) at 1 ms, with the command recomputed every Ts = 50 ms from an altitude one Ts old (the
daemon's tick and its telemetry age).  Its tolerance is argued below, not fitted."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from planner.config import SafetySection, SwarmConfigError, parse_swarm_config
from planner.safety import AltitudeFloor

TS = 0.05
DEFAULT = SafetySection()


def floor_default() -> AltitudeFloor:
    f = DEFAULT.altitude_floor()
    assert f is not None
    return f


def test_the_default_floor_is_on_and_documented_values():
    f = floor_default()
    assert (f.floor_m, f.decel_m_s2, f.latency_s) == (0.5, 1.0, 1.0)
    assert SafetySection(floor_m=0.0).altitude_floor() is None


@pytest.mark.parametrize("key,value,message", [
    ("floor_m", -0.5, "safety.floor_m: must be >= 0.0"),
    ("floor_m", math.nan, "safety.floor_m: must be finite"),
    ("floor_m", "low", "safety.floor_m: must be a number"),
    ("floor_decel_m_s2", 0.0, "safety.floor_decel_m_s2: must be > 0.0"),
    ("floor_latency_s", -1.0, "safety.floor_latency_s: must be >= 0.0"),
    ("floor_latency_s", math.inf, "safety.floor_latency_s: must be finite"),
])
def test_bad_floor_config_names_the_key(key, value, message):
    with pytest.raises(SwarmConfigError, match=message):
        parse_swarm_config({"safety": {key: value}})
    c = parse_swarm_config({"safety": {"floor_m": 1.25, "floor_decel_m_s2": 2.0,
                                       "floor_latency_s": 0.5}})
    assert c.safety.altitude_floor() == AltitudeFloor(1.25, 2.0, 0.5)


@pytest.mark.parametrize("alt", [0.51, 0.6, 1.0, 2.0, 3.7, 10.0])
def test_the_descent_limit_is_the_speed_that_stops_within_the_height_left(alt):
    f = floor_default()
    d = alt - f.floor_m
    # independent: the root of v L + v^2 / (2 a) = d
    v_ref = brentq(lambda v: v * f.latency_s + v * v / (2 * f.decel_m_s2) - d, 0.0, 100.0,
                   xtol=1e-14)
    assert f.max_descent_m_s(alt) == pytest.approx(v_ref, rel=1e-10)
    assert f.stopping_distance_m(f.max_descent_m_s(alt)) == pytest.approx(d, rel=1e-10)


def test_above_the_braking_height_a_descent_is_untouched():
    f = floor_default()
    u = 1.0                                       # planner.u_up / -u_low
    h = f.floor_m + f.stopping_distance_m(u)      # 2.0 m with the defaults
    assert h == pytest.approx(2.0)
    for alt in (h + 1e-9, h + 0.5, 50.0):
        r = f.clip(-u, alt)
        assert (r.vz_up_m_s, r.clipped) == (-u, False)
    r = f.clip(-u, h - 0.1)
    assert r.clipped and -u < r.vz_up_m_s < 0


@pytest.mark.parametrize("alt", [None, math.nan, math.inf, -math.inf, -3.0, 0.0, 0.5])
def test_at_or_below_the_floor_or_without_an_altitude_no_descent_but_climbing_is_free(alt):
    f = floor_default()
    r = f.clip(-0.3, alt)
    assert (r.vz_up_m_s, r.clipped, r.max_descent_m_s) == (0.0, True, 0.0)
    for vz in (0.0, 0.4, 1.0):                    # take-off and hover: never clipped
        r = f.clip(vz, alt)
        assert (r.vz_up_m_s, r.clipped) == (vz, False)


def test_bad_input_is_a_clear_error():
    f = floor_default()
    for vz in (math.nan, math.inf):
        with pytest.raises(ValueError, match="finite"):
            f.clip(vz, 3.0)
    for kw in ({"floor_m": 0.0}, {"floor_m": -1.0}, {"decel_m_s2": 0.0},
               {"decel_m_s2": math.nan}, {"latency_s": -0.1}, {"latency_s": math.inf}):
        args = {"floor_m": 0.5, "decel_m_s2": 1.0, "latency_s": 1.0, **kw}
        with pytest.raises(ValueError, match="AltitudeFloor"):
            AltitudeFloor(**args)


def fly_down(f: AltitudeFloor, tau_s: float, u_m_s: float = -1.0, h0_m: float = 5.0,
             t_end_s: float = 20.0, dt_s: float = 1e-3) -> tuple[float, float]:
    """Min and final height of a first-order vertical loop commanded ``u`` down through the
    floor (command every TS from the height one TS old)."""
    h, v, cmd, meas = h0_m, 0.0, 0.0, h0_m
    n_tick = round(TS / dt_s)
    h_min = h
    for k in range(round(t_end_s / dt_s)):
        if k % n_tick == 0:
            cmd = f.clip(u_m_s, meas).vz_up_m_s
            meas = h
        v += (cmd - v) / tau_s * dt_s
        h += v * dt_s
        h_min = min(h_min, h)
    return h_min, h


def tolerance_m(f: AltitudeFloor, u_m_s: float) -> float:
    """What the two-tick delay (command held one Ts, altitude one Ts old) can add: the
    vehicle moves at most at the speed allowed 2 Ts earlier, and 2 Ts earlier it was at
    most 2 Ts |u| above where it is; at the floor that is 2 Ts v(floor + 2 Ts |u|)."""
    return 2 * TS * f.max_descent_m_s(f.floor_m + 2 * TS * abs(u_m_s))


@pytest.mark.parametrize("u", [-0.5, -1.0, -1.5])
@pytest.mark.parametrize("tau", [0.1, 0.25])
def test_a_commanded_descent_stops_at_the_floor(u, tau):
    """With tau <= L / 4 (critical damping near the floor) the vehicle settles on the floor
    from above; the delay of the daemon's tick adds at most tolerance_m (9.5 mm)."""
    f = floor_default()
    assert tau <= f.latency_s / 4
    h_min, h_end = fly_down(f, tau, u)
    tol = tolerance_m(f, u)
    assert tol < 0.015
    assert h_min >= f.floor_m - tol, (h_min, tol)
    assert h_end == pytest.approx(f.floor_m, abs=0.02)   # it does come down to the floor


def test_a_loop_slower_than_the_latency_allows_goes_below_it():
    """The check can fail: a vertical loop with tau = L / 2 (under-damped near the floor)
    undershoots by several centimetres; so the latency must cover 4 tau."""
    f = floor_default()
    h_min, _ = fly_down(f, f.latency_s / 2, -1.0)
    assert h_min < f.floor_m - 5 * tolerance_m(f, -1.0), h_min
    np.testing.assert_array_less(0.0, h_min)
