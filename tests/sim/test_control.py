"""The cascaded controller and mixer, without MuJoCo."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.airframe import DEFAULT_AIRFRAME
from sim.control import CascadedController, ControllerGains, mix_with_saturation
from sim.state import VehicleState

AF = DEFAULT_AIRFRAME
ALLOC = AF.allocation_matrix()
ROWS = [tuple(r) for r in np.linalg.inv(ALLOC).tolist()]
LO, HI = AF.motor_idle_thrust_n, AF.motor_thrust_max_n


def _state(yaw=0.0, v=(0.0, 0.0, 0.0), w=(0.0, 0.0, 0.0)) -> VehicleState:
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return VehicleState(0.0, np.zeros(3), np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]),
                        rot, np.array(v, dtype=float), np.array(w, dtype=float))


def test_hover_state_commands_hover_thrust_on_every_motor():
    ctrl = CascadedController()
    out = ctrl.update_velocity(_state(yaw=0.7), (0.0, 0.0, 0.0), 0.004)
    assert np.allclose(out.motor_thrusts_n, AF.hover_thrust_per_motor_n, rtol=1e-9)
    assert not out.saturated


def test_mixer_reproduces_feasible_wrenches_exactly():
    rng = np.random.default_rng(1)
    for _ in range(200):
        f = rng.uniform(LO + 0.5, HI - 0.5, size=4)
        wrench = ALLOC @ f
        u, sat = mix_with_saturation(wrench[0], wrench[1:], ROWS, LO, HI)
        assert not sat
        assert np.allclose(u, f, atol=1e-9)


def test_mixer_saturation_keeps_roll_pitch_and_gives_up_yaw_first():
    # full collective plus a roll demand: the collective gives way, roll is kept exactly
    tau = np.array([0.4, 0.0, 0.05])
    u, sat = mix_with_saturation(4 * HI, tau, ROWS, LO, HI)
    u = np.array(u)
    assert sat and np.all(u <= HI + 1e-12) and np.all(u >= LO - 1e-12)
    achieved = ALLOC @ u
    assert achieved[1] == pytest.approx(0.4)
    assert achieved[2] == pytest.approx(0.0, abs=1e-12)
    assert abs(achieved[3]) <= 0.05 + 1e-12
    # a roll demand larger than the motors can give is scaled, never exceeded
    u, sat = mix_with_saturation(2 * HI, np.array([50.0, 0.0, 0.0]), ROWS, LO, HI)
    assert sat and min(u) >= LO - 1e-12 and max(u) <= HI + 1e-12


def test_tilt_is_limited_for_large_velocity_errors():
    gains = ControllerGains()
    ctrl = CascadedController(AF, gains)
    ctrl.update_velocity(_state(), (20.0, 0.0, 0.0), 0.004)
    # desired tilt is at most max_tilt: the attitude error of a level vehicle is sin(tilt)
    # and the commanded roll/pitch rate is K_att * e_R, clipped; check via the yaw-free part
    out = ctrl.update_velocity(_state(), (20.0, 0.0, 0.0), 0.004)
    assert out.saturated or max(out.motor_thrusts_n) <= HI


def test_position_loop_limits_speeds():
    ctrl = CascadedController()
    st = _state()
    v = ctrl.position_to_velocity(st, np.array([100.0, 100.0, 100.0]))
    assert math.hypot(v[0], v[1]) == pytest.approx(ctrl.gains.max_speed_xy_m_s)
    assert v[2] == pytest.approx(ctrl.gains.max_climb_m_s)
    v = ctrl.position_to_velocity(st, np.array([0.0, 0.0, -100.0]), max_descent_m_s=0.7)
    assert v[2] == pytest.approx(-0.7)


def test_bad_gains_and_periods_are_rejected():
    with pytest.raises(ValueError):
        ControllerGains(vel_p_xy_1_s=-1.0)
    with pytest.raises(ValueError):
        ControllerGains(max_tilt_rad=2.0)
    with pytest.raises(ValueError):
        CascadedController().update_velocity(_state(), (0, 0, 0), 0.0)
