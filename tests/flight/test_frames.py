"""FLU/ENU <-> FRD/NED conversions and attitude helpers (pure math, known answers)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flight import frames

finite = st.floats(-1e3, 1e3, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


def test_known_body_and_world_conversions():
    # forward 1, left 2, up 3 -> forward 1, right -2, down -3
    assert np.array_equal(frames.flu_to_frd([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0])
    # east 1, north 2, up 3 -> north 2, east 1, down -3
    assert np.array_equal(frames.enu_to_ned([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    assert float(frames.yaw_rate_flu_to_frd(0.5)) == -0.5
    # facing east: ENU yaw 0, NED yaw +pi/2; facing north: ENU pi/2, NED 0
    assert float(frames.yaw_enu_to_ned(0.0)) == pytest.approx(math.pi / 2)
    assert float(frames.yaw_enu_to_ned(math.pi / 2)) == pytest.approx(0.0)


@given(vec3)
def test_conversions_are_involutions(v):
    assert np.allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    assert np.allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v)


@given(angle)
def test_yaw_round_trip(a):
    back = float(frames.yaw_ned_to_enu(frames.yaw_enu_to_ned(a)))
    assert abs(float(frames.wrap_angle(back - a))) < 1e-9


def test_wrong_shapes_are_value_errors():
    with pytest.raises(ValueError, match="length 3"):
        frames.flu_to_frd([1.0, 2.0])
    with pytest.raises(ValueError):
        frames.ned_to_heading_frd([1.0, 2.0], 0.0)
    with pytest.raises(ValueError, match="quaternion"):
        frames.rotation_from_quaternion([0, 0, 0, 0])


def test_wrap_angle_range():
    a = frames.wrap_angle(np.array([math.pi, -math.pi, 3 * math.pi, 0.1]))
    assert np.all(a >= -math.pi) and np.all(a < math.pi)
    assert a[3] == pytest.approx(0.1)


@settings(max_examples=50)
@given(angle, st.floats(-1.4, 1.4), angle)
def test_euler_and_quaternion_rotations_agree(roll, pitch, yaw):
    r = frames.rotation_ned_from_frd(roll, pitch, yaw)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    # quaternion of the same Z-Y-X rotation
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    q = [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
         cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]
    assert np.allclose(frames.rotation_from_quaternion(q), r, atol=1e-12)


def test_yawed_vehicle_forward_axis_points_along_heading():
    r = frames.rotation_ned_from_frd(0.0, 0.0, math.pi / 2)   # facing east
    assert np.allclose(r @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    assert np.allclose(frames.ned_to_body_frd([0.0, 1.0, 0.0], r), [1.0, 0.0, 0.0], atol=1e-12)


@given(vec3, angle)
def test_heading_frame_round_trip_and_vertical_untouched(v, yaw):
    h = frames.ned_to_heading_frd(v, yaw)
    assert h[2] == v[2]
    assert np.allclose(frames.heading_frd_to_ned(h, yaw), v, atol=1e-9)
    assert np.linalg.norm(h) == pytest.approx(np.linalg.norm(v), abs=1e-9)


def test_heading_frame_equals_full_body_frame_when_level():
    v = [0.3, -0.4, 0.2]
    r = frames.rotation_ned_from_frd(0.0, 0.0, 1.1)
    assert np.allclose(frames.ned_to_heading_frd(v, 1.1), frames.ned_to_body_frd(v, r))


def test_euler_yaw_rate():
    assert frames.euler_yaw_rate(0.0, 0.0, 0.7, 0.3) == pytest.approx(0.3)
    # rolled 90 deg: the body y rate q is what turns the heading
    assert frames.euler_yaw_rate(math.pi / 2, 0.0, 0.7, 0.3) == pytest.approx(0.7)
    # pitched 60 deg: 1/cos(60 deg) = 2
    assert frames.euler_yaw_rate(0.0, math.pi / 3, 0.0, 0.3) == pytest.approx(0.6)
