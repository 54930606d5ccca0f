"""Frame conventions, in one place only.

The paper (and the whole planner) uses FLU body frames (x forward, y left, z up) with
yaw counter-clockwise about +z, and world frames that are ENU-like (z up).  MAVLink and
PX4/ArduPilot use FRD body frames (x forward, y right, z down), NED world frames and yaw
clockwise about +z_down.

The conversions are their own inverses (a rotation by pi about the x axis), but they are
kept as named pairs so a call site says which way it converts.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "flu_to_frd",
    "frd_to_flu",
    "enu_to_ned",
    "ned_to_enu",
    "yaw_rate_flu_to_frd",
    "yaw_rate_frd_to_flu",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "wrap_angle",
    "rotation_ned_from_frd",
    "rotation_from_quaternion",
    "ned_to_body_frd",
    "euler_yaw_rate",
    "ned_to_heading_frd",
    "heading_frd_to_ned",
]

_FLIP_YZ = np.array([1.0, -1.0, -1.0])


def flu_to_frd(vec_flu) -> np.ndarray:
    """Body vector FLU (forward, left, up) -> FRD (forward, right, down)."""
    v = np.asarray(vec_flu, dtype=float)
    if v.shape[-1] != 3:
        raise ValueError(f"vec_flu: last axis must have length 3, got shape {v.shape}")
    return v * _FLIP_YZ


def frd_to_flu(vec_frd) -> np.ndarray:
    """Body vector FRD -> FLU."""
    v = np.asarray(vec_frd, dtype=float)
    if v.shape[-1] != 3:
        raise ValueError(f"vec_frd: last axis must have length 3, got shape {v.shape}")
    return v * _FLIP_YZ


def enu_to_ned(vec_enu) -> np.ndarray:
    """World vector ENU (east, north, up) -> NED (north, east, down)."""
    v = np.asarray(vec_enu, dtype=float)
    if v.shape[-1] != 3:
        raise ValueError(f"vec_enu: last axis must have length 3, got shape {v.shape}")
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(vec_ned) -> np.ndarray:
    """World vector NED -> ENU."""
    v = np.asarray(vec_ned, dtype=float)
    if v.shape[-1] != 3:
        raise ValueError(f"vec_ned: last axis must have length 3, got shape {v.shape}")
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def yaw_rate_flu_to_frd(yaw_rate_flu_rad_s):
    """Yaw rate about +z_up (counter-clockwise) -> about +z_down (clockwise)."""
    return -np.asarray(yaw_rate_flu_rad_s, dtype=float)


def yaw_rate_frd_to_flu(yaw_rate_frd_rad_s):
    """Yaw rate about +z_down -> about +z_up."""
    return -np.asarray(yaw_rate_frd_rad_s, dtype=float)


def wrap_angle(angle_rad):
    """Wrap an angle (or array of angles) to [-pi, pi)."""
    a = np.asarray(angle_rad, dtype=float)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def yaw_enu_to_ned(yaw_enu_rad):
    """Heading measured from east, counter-clockwise -> from north, clockwise."""
    return wrap_angle(np.pi / 2.0 - np.asarray(yaw_enu_rad, dtype=float))


def yaw_ned_to_enu(yaw_ned_rad):
    """Heading from north, clockwise -> from east, counter-clockwise."""
    return wrap_angle(np.pi / 2.0 - np.asarray(yaw_ned_rad, dtype=float))


def rotation_ned_from_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Rotation matrix taking FRD body vectors to NED world vectors, ``v_ned = R @ v_frd``.

    Uses the aerospace Z-Y-X (yaw, pitch, roll) convention of MAVLink's ATTITUDE message:
    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, yaw measured from north, clockwise.

    Returns
    -------
    numpy.ndarray
        Shape (3, 3), orthonormal with determinant +1.
    """
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def rotation_from_quaternion(q_wxyz) -> np.ndarray:
    """Rotation matrix of a unit quaternion ``(w, x, y, z)`` (MAVLink order, Hamilton).

    For MAVLink's ODOMETRY/ATTITUDE_QUATERNION the quaternion rotates FRD body vectors
    into the NED world frame, so the result is ``R`` with ``v_ned = R @ v_frd``.

    Raises
    ------
    ValueError
        If ``q_wxyz`` does not have 4 finite components of non-zero norm (it is normalized).
    """
    q = np.asarray(q_wxyz, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"q_wxyz: need 4 finite components, got {q!r}")
    n = np.linalg.norm(q)
    if n < 1e-9:
        raise ValueError("q_wxyz: zero-norm quaternion")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def ned_to_body_frd(vec_ned, rot_ned_from_frd) -> np.ndarray:
    """World NED vector -> body FRD vector, given ``R`` with ``v_ned = R @ v_frd``."""
    v = np.asarray(vec_ned, dtype=float)
    if v.shape != (3,):
        raise ValueError(f"vec_ned: need shape (3,), got {v.shape}")
    return np.asarray(rot_ned_from_frd, dtype=float).T @ v


def euler_yaw_rate(roll_rad: float, pitch_rad: float, q_rad_s: float, r_rad_s: float) -> float:
    """Rate of the Z-Y-X Euler yaw angle from body rates (FRD: q about y, r about z).

    ``d(yaw)/dt = (q sin(roll) + r cos(roll)) / cos(pitch)``; equals ``r`` when level.
    The result is clockwise-positive (NED); negate for the paper's counter-clockwise yaw.
    """
    return float((q_rad_s * np.sin(roll_rad) + r_rad_s * np.cos(roll_rad)) / np.cos(pitch_rad))


def ned_to_heading_frd(vec_ned, yaw_ned_rad: float) -> np.ndarray:
    """World NED vector -> the yaw-aligned body frame (forward, right, down).

    This is the frame of MAV_FRAME_BODY_NED setpoints ("rotated by yaw only") and of the
    paper's kinematic model, where the body frame is the vehicle's heading frame.
    """
    v = np.asarray(vec_ned, dtype=float)
    if v.shape != (3,):
        raise ValueError(f"vec_ned: need shape (3,), got {v.shape}")
    c, s = np.cos(yaw_ned_rad), np.sin(yaw_ned_rad)
    return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])


def heading_frd_to_ned(vec_frd, yaw_ned_rad: float) -> np.ndarray:
    """Inverse of :func:`ned_to_heading_frd`."""
    v = np.asarray(vec_frd, dtype=float)
    if v.shape != (3,):
        raise ValueError(f"vec_frd: need shape (3,), got {v.shape}")
    c, s = np.cos(yaw_ned_rad), np.sin(yaw_ned_rad)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
