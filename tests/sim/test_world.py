"""The MjSpec-built world: structure, physics conventions, the line-of-sight helper."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.airframe import DEFAULT_AIRFRAME, GRAVITY_M_S2, QuadrotorAirframe
from sim.world import BoxObstacle, World, WorldConfig, ground_poses


def _line(n: int, spacing: float = 2.0) -> np.ndarray:
    return ground_poses([[spacing * i, 0.0, 0.0] for i in range(n)])


def test_world_builds_with_eight_vehicles_and_airframe_parameters():
    world = World.build(8, _line(8), obstacles=[BoxObstacle((3.0, 3.0, 1.0), (0.5, 0.5, 1.0))])
    m = world.model
    assert world.n_vehicles == 8
    assert m.nu == 32                          # four thrust actuators per vehicle
    assert world.timestep_s <= 0.002           # >= 500 Hz
    af = DEFAULT_AIRFRAME
    for i in range(8):
        body = world._body_ids[i]
        assert m.body_mass[body] == pytest.approx(af.mass_kg)
        assert np.allclose(m.body_inertia[body], af.inertia_kg_m2)
    assert math.isclose(m.body_mass.sum(), 8 * af.mass_kg)   # geoms carry no extra mass
    # resting on the ground: centre of mass at the rest height, no motion
    world.step(250)
    pos = world.positions_enu_m()
    assert np.allclose(pos[:, 2], af.rest_height_m, atol=2e-3)
    assert np.allclose(pos[:, :2], _line(8)[:, :2], atol=1e-4)


def test_hover_thrust_balances_weight_and_motor_lag_is_first_order():
    af = DEFAULT_AIRFRAME
    world = World.build(1, ground_poses([[0.0, 0.0, 0.0]]) + [0, 0, 2.0, 0])
    world.data.act[:] = af.hover_thrust_per_motor_n           # motors already spun up
    world.set_motor_thrusts_n(0, [af.hover_thrust_per_motor_n] * 4)
    world.step(500)                                            # 1 s
    assert np.linalg.norm(world.velocity_enu_m_s(0)) < 1e-6
    # thrust step from 0: after one time constant the produced thrust is 1 - 1/e of it
    world2 = World.build(1, _line(1))
    world2.set_motor_thrusts_n(0, [4.0] * 4)
    n = int(round(af.motor_time_constant_s / world2.timestep_s))
    world2.step(n)
    assert np.allclose(world2.motor_thrusts_n(0), 4.0 * (1 - math.exp(-1)), rtol=1e-3)


def test_motor_geometry_matches_the_allocation_matrix():
    """MuJoCo's response to differential thrust has the sign and size the allocation matrix
    (which the mixer inverts) predicts: more thrust on the clockwise props 3, 4 yaws the body
    counter-clockwise (+z), on the left motors 2, 3 rolls it about +x, on the front motors
    1, 3 pitches it nose-up... about +y in FLU is nose-down, so pitch follows -x f."""
    af = DEFAULT_AIRFRAME
    alloc = af.allocation_matrix()
    hover = af.hover_thrust_per_motor_n
    for delta, axis in [((0, 0, 0.2, 0.2), 2), ((0, 0.2, 0.2, 0), 0), ((0.2, 0, 0.2, 0), 1)]:
        world = World.build(1, ground_poses([[0.0, 0.0, 0.0]]) + [0, 0, 2.0, 0])
        world.data.act[:] = hover
        thrusts = np.full(4, hover) + np.array(delta) - np.mean(delta)
        world.set_motor_thrusts_n(0, thrusts)
        world.data.act[:] = thrusts
        world.step(5)
        w = world.body_rates_flu_rad_s(0)
        expected = alloc[1:, :] @ thrusts
        assert np.sign(w[axis]) == np.sign(expected[axis]) != 0
        others = [k for k in range(3) if k != axis]
        assert np.all(np.abs(w[others]) < 1e-6 + 1e-3 * abs(w[axis]))
        # magnitude: w = tau / J * t (small angles, 5 steps)
        assert w[axis] == pytest.approx(expected[axis] / af.inertia_kg_m2[axis] * 5 * world.timestep_s,
                                        rel=0.02)


def test_line_of_sight_is_blocked_by_an_obstacle_only():
    box = BoxObstacle(center_enu_m=(2.0, 0.0, 1.0), half_extents_m=(0.2, 1.0, 1.0))
    poses = ground_poses([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 3.0, 0.0]])
    world = World.build(3, poses, obstacles=[box])
    assert not world.line_of_sight(0, 1)
    assert world.blocking_distance_m(0, 1) == pytest.approx(1.8, abs=1e-6)
    assert not world.line_of_sight(1, 0)
    assert world.line_of_sight(0, 2)
    assert world.line_of_sight(2, 2)
    open_world = World.build(3, poses)
    assert open_world.line_of_sight(0, 1)


def test_state_frames_yaw_and_body_velocity():
    world = World.build(1, ground_poses([[1.0, 2.0, math.pi / 2]]) + [0, 0, 1.0, 0])
    world.data.qvel[0:3] = [0.0, 1.0, 0.0]        # moving north = straight ahead at yaw 90 deg
    import mujoco
    mujoco.mj_forward(world.model, world.data)
    st = world.state(0)
    assert st.yaw_rad == pytest.approx(math.pi / 2)
    assert np.allclose(st.velocity_body_flu_m_s, [1.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(st.velocity_heading_flu_m_s, [1.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(st.position_enu_m, [1.0, 2.0, 1.0 + DEFAULT_AIRFRAME.rest_height_m])
    assert np.allclose(world.poses(), [[1.0, 2.0, 1.0 + DEFAULT_AIRFRAME.rest_height_m, math.pi / 2]])


@pytest.mark.parametrize("n, poses, message", [
    (0, np.zeros((0, 4)), "positive integer"),
    (2, np.zeros((3, 4)), "shape"),
    (1, [[0.0, 0.0, -1.0, 0.0]], "rest height"),
    (2, ground_poses([[0, 0, 0], [0.2, 0, 0]]), "overlap"),
    (1, [[0.0, math.nan, 1.0, 0.0]], "finite"),
])
def test_bad_input_is_a_clear_error(n, poses, message):
    with pytest.raises(ValueError, match=message):
        World.build(n, poses)


def test_configuration_is_validated():
    with pytest.raises(ValueError, match="500 Hz"):
        WorldConfig(timestep_s=0.005)
    with pytest.raises(ValueError, match="cannot lift"):
        QuadrotorAirframe(motor_thrust_max_n=3.0)
    with pytest.raises(ValueError):
        BoxObstacle((0, 0, 0), (1, -1, 1))
    world = World.build(1, _line(1))
    with pytest.raises(ValueError):
        world.set_motor_thrusts_n(0, [1.0, 2.0, math.nan, 1.0])
    with pytest.raises(ValueError):
        world.state(1)
    assert GRAVITY_M_S2 == pytest.approx(-world.model.opt.gravity[2])
