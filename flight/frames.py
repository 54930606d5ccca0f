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
