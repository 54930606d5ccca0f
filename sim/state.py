"""Ground-truth vehicle state, shared by the world (which produces it) and the controller
and autopilot (which consume it).  Plain numpy: importing it does not import MuJoCo."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["VehicleState"]


@dataclass(frozen=True)
class VehicleState:
    """State of one vehicle at ``time_s``; world frame ENU, body frame FLU."""

    time_s: float
    position_enu_m: np.ndarray
    """Centre of mass in the world frame, shape (3,)."""
    quaternion_wxyz: np.ndarray
    """Rotation body FLU -> world ENU as (w, x, y, z), shape (4,)."""
    rotation_enu_flu: np.ndarray
    """Same rotation as a matrix; its columns are the body axes in world coordinates, (3, 3)."""
    velocity_enu_m_s: np.ndarray
    """Velocity of the centre of mass in the world frame, shape (3,)."""
    body_rates_flu_rad_s: np.ndarray
    """Angular velocity in the body frame, shape (3,)."""

    @property
    def yaw_rad(self) -> float:
        """Heading of the body x axis, counter-clockwise from world +x, in [-pi, pi]."""
        r = self.rotation_enu_flu
        return math.atan2(r[1, 0], r[0, 0])

    @property
    def velocity_body_flu_m_s(self) -> np.ndarray:
        """Velocity expressed in the body frame, shape (3,)."""
        return self.rotation_enu_flu.T @ self.velocity_enu_m_s

    @property
    def velocity_heading_flu_m_s(self) -> np.ndarray:
        """Velocity in the heading frame (world rotated by yaw only; x forward, y left, z
        up): the frame of MAV_FRAME_BODY_NED setpoints, expressed FLU."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        v = self.velocity_enu_m_s
        return np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])
