"""Cascaded multicopter controller: position -> velocity -> attitude -> body rate -> motors.

Pure numpy (no MuJoCo, no sockets): the autopilot feeds it the vehicle state and a
setpoint at a fixed period and writes the returned motor thrusts to the world.

Loops (world frame ENU, body frame FLU):

1. position (optional): ``v_sp = K_pos (p_sp - p) + v_ff``, limited in horizontal speed
   and in climb/descent rate.
2. velocity: ``a_cmd = a_ff + K_vel (v_sp - v) + integral``; the thrust vector
   ``f = m (a_cmd + g e_z)`` is tilt limited and gives the desired body z axis; the
   collective thrust is ``f`` projected on the current body z axis.
3. attitude: geometric error ``e_R = 1/2 vee(R_d^T R - R^T R_d)`` (Lee, Leok, McClamroch
   2010) on SO(3); ``w_sp = -K_att e_R + yaw-rate feed-forward``.
4. body rate: ``tau = J K_rate (w_sp - w) + w x J w``.
5. mixer: inverse of the airframe's allocation matrix with saturation handling that keeps
   roll/pitch authority first (shifting the collective thrust if needed) and gives yaw
   whatever margin remains, as PX4's mixer prioritises.

The yaw setpoint is integrated from the commanded yaw rate (with a bounded lead over the
actual yaw, so a saturated yaw never winds up), or given absolutely.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.airframe import DEFAULT_AIRFRAME, GRAVITY_M_S2, QuadrotorAirframe
from sim.state import VehicleState

__all__ = ["ControllerGains", "ControlOutput", "CascadedController", "mix_with_saturation"]

_INTEGRATE_BELOW_M_S = 0.3
"""Velocity errors above this are left to the proportional path (conditional integration)."""


@dataclass(frozen=True)
class ControllerGains:
    """Gains and limits.  Bandwidths are chosen for the default airframe so that each loop
    is 2.5-3x slower than the one inside it: rate 18 1/s (with the 30 ms motor lag the
    rate loop's damping is 1 / (2 sqrt(18 * 0.03)) ~ 0.68), attitude 7 1/s, horizontal
    velocity 2 1/s (PX4's MPC_XY_VEL_P_ACC default is 1.8), position 1 1/s."""

    pos_p_xy_1_s: float = 1.0
    pos_p_z_1_s: float = 1.2
    vel_p_xy_1_s: float = 2.0
    vel_p_z_1_s: float = 4.0
    vel_i_xy_1_s2: float = 0.4
    vel_i_z_1_s2: float = 1.5
    vel_i_limit_m_s2: float = 3.0
    att_p_1_s: tuple[float, float, float] = (7.0, 7.0, 3.0)
    rate_p_1_s: tuple[float, float, float] = (18.0, 18.0, 8.0)
    max_rate_rad_s: tuple[float, float, float] = (3.5, 3.5, 1.5)
    """Roll/pitch 200 deg/s, yaw 86 deg/s (PX4 MC_ROLLRATE_MAX 220, MC_YAWRATE_MAX 200;
    we keep yaw lower because the yaw torque authority of a quad is small)."""
    max_tilt_rad: float = math.radians(35.0)
    """PX4 MPC_TILTMAX_AIR is 45 deg; 35 deg keeps thrust margin for attitude control."""
    max_speed_xy_m_s: float = 5.0
    max_climb_m_s: float = 3.0
    """PX4 MPC_Z_VEL_MAX_UP default."""
    max_descent_m_s: float = 1.5
    """PX4 MPC_Z_VEL_MAX_DN default."""
    max_yaw_lead_rad: float = 0.5
    """How far the integrated yaw setpoint may run ahead of the actual yaw."""

    def __post_init__(self) -> None:
        for name in ("pos_p_xy_1_s", "pos_p_z_1_s", "vel_p_xy_1_s", "vel_p_z_1_s",
                     "max_tilt_rad", "max_speed_xy_m_s", "max_climb_m_s", "max_descent_m_s",
                     "max_yaw_lead_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        for name in ("vel_i_xy_1_s2", "vel_i_z_1_s2", "vel_i_limit_m_s2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        for name in ("att_p_1_s", "rate_p_1_s", "max_rate_rad_s"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(x) and x > 0 for x in v):
                raise ValueError(f"{name} must be 3 positive numbers, got {v!r}")
        if self.max_tilt_rad >= math.pi / 2:
            raise ValueError("max_tilt_rad must be below 90 degrees")


@dataclass(frozen=True)
class ControlOutput:
    """One controller update."""

    motor_thrusts_n: list[float]
    """Commanded thrust of motors 1-4 (PX4 quad-X order), N (4 floats)."""
    collective_thrust_n: float
    """Sum of the commanded thrusts after saturation handling, N."""
    saturated: bool
    """True when the mixer had to reduce a demanded torque or shift the collective."""
    velocity_sp_enu_m_s: tuple[float, float, float] = field(repr=False, default=(0.0, 0.0, 0.0))
    yaw_sp_rad: float = 0.0


def mix_with_saturation(collective_n: float, torque_flu_nm, alloc_inv_rows,
                        lo_n: float, hi_n: float) -> tuple[list[float], bool]:
    """Motor thrusts realising a collective thrust and body torques within [lo_n, hi_n].

    ``alloc_inv_rows`` is the inverse allocation matrix as 4 rows (one per motor) of
    (per-newton collective, per-N-m roll, pitch, yaw) coefficients.

    A wrench the motors can realise is realised exactly.  Otherwise the priority is
    roll/pitch torque, then collective thrust, then yaw torque:
    1. The collective is clamped to [4 lo, 4 hi].
    2. Roll/pitch are added; if a motor leaves the range the whole set is shifted (the
       collective gives way); if the spread itself exceeds hi - lo the roll/pitch part is
       scaled down to fit.
    3. Yaw is added scaled by the largest factor in [0, 1] that keeps every motor in range.

    Returns (thrusts as a list of 4 floats, saturated).
    """
    tx, ty, tz = torque_flu_nm
    exact = [r[0] * collective_n + r[1] * tx + r[2] * ty + r[3] * tz for r in alloc_inv_rows]
    if min(exact) >= lo_n and max(exact) <= hi_n:
        return exact, False
    saturated = False
    total = min(max(collective_n, 4.0 * lo_n), 4.0 * hi_n)
    if total != collective_n:
        saturated = True
    d_rp = [r[1] * tx + r[2] * ty for r in alloc_inv_rows]
    spread = max(d_rp) - min(d_rp)
    span = hi_n - lo_n
    if spread > span:
        d_rp = [d * (span / spread) for d in d_rp]
        saturated = True
    u = [r[0] * total + d for r, d in zip(alloc_inv_rows, d_rp)]
    top, bottom = max(u), min(u)
    shift = 0.0
    if top > hi_n:
        shift = hi_n - top
    elif bottom < lo_n:
        shift = lo_n - bottom
    if shift != 0.0:
        u = [x + shift for x in u]
        saturated = True
    d_y = [r[3] * tz for r in alloc_inv_rows]
    scale = 1.0
    for x, d in zip(u, d_y):
        if d > 1e-12:
            scale = min(scale, (hi_n - x) / d)
        elif d < -1e-12:
            scale = min(scale, (lo_n - x) / d)
    scale = max(scale, 0.0)
    if scale < 1.0:
        saturated = True
    return [min(max(x + scale * d, lo_n), hi_n) for x, d in zip(u, d_y)], saturated


def _wrap(a: float) -> float:
    """Scalar twin of flight.frames.wrap_angle (same convention, [-pi, pi)), for the hot loop."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class CascadedController:
    """Stateful cascade (integrators, yaw setpoint).  Call :meth:`reset` when the vehicle
    lands or disarms, and one of the ``update_*`` methods every ``period_s``."""

    def __init__(self, airframe: QuadrotorAirframe = DEFAULT_AIRFRAME,
                 gains: ControllerGains | None = None) -> None:
        self.airframe = airframe
        self.gains = gains or ControllerGains()
        self._alloc_inv_rows = [tuple(row) for row in
                                np.linalg.inv(airframe.allocation_matrix()).tolist()]
        self._tan_tilt = math.tan(self.gains.max_tilt_rad)
        self._vel_integral = (0.0, 0.0, 0.0)
        self._yaw_sp: float | None = None

    def reset(self, yaw_rad: float | None = None) -> None:
        """Clear the integrators; the yaw setpoint restarts from ``yaw_rad`` (or the next
        state's yaw)."""
        self._vel_integral = (0.0, 0.0, 0.0)
        self._yaw_sp = None if yaw_rad is None else float(yaw_rad)

    @property
    def yaw_sp_rad(self) -> float | None:
        return self._yaw_sp

    # -------------------------------------------------------------------------- loops
    def position_to_velocity(self, state: VehicleState, position_sp_enu_m: np.ndarray,
                             velocity_ff_enu_m_s: np.ndarray | None = None,
                             max_speed_xy_m_s: float | None = None,
                             max_climb_m_s: float | None = None,
                             max_descent_m_s: float | None = None) -> np.ndarray:
        """Velocity setpoint (ENU, m/s) of the position loop, speed limited."""
        g = self.gains
        err = np.asarray(position_sp_enu_m, dtype=float) - state.position_enu_m
        v = np.array([g.pos_p_xy_1_s * err[0], g.pos_p_xy_1_s * err[1], g.pos_p_z_1_s * err[2]])
        if velocity_ff_enu_m_s is not None:
            v = v + velocity_ff_enu_m_s
        vmax = g.max_speed_xy_m_s if max_speed_xy_m_s is None else max_speed_xy_m_s
        h = math.hypot(v[0], v[1])
        if h > vmax:
            v[0] *= vmax / h
            v[1] *= vmax / h
        up = g.max_climb_m_s if max_climb_m_s is None else max_climb_m_s
        down = g.max_descent_m_s if max_descent_m_s is None else max_descent_m_s
        v[2] = min(max(v[2], -down), up)
        return v

    def update_velocity(self, state: VehicleState, velocity_sp_enu_m_s, dt_s: float,
                        yaw_rate_sp_rad_s: float = 0.0, yaw_sp_rad: float | None = None,
                        accel_ff_enu_m_s2=None) -> ControlOutput:
        """Track a world-frame velocity and a yaw rate (or an absolute yaw if ``yaw_sp_rad``).

        ``dt_s`` is the time since the previous update (the controller period).  The maths
        is written on Python floats: numpy's per-call overhead on 3-vectors would dominate.
        """
        if not (dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"dt_s must be positive, got {dt_s!r}")
        g = self.gains
        af = self.airframe
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = state.rotation_enu_flu.tolist()
        yaw = math.atan2(r10, r00)

        # --- yaw setpoint
        if yaw_sp_rad is not None:
            self._yaw_sp = _wrap(float(yaw_sp_rad))
            yaw_rate_ff = 0.0
        else:
            if self._yaw_sp is None:
                self._yaw_sp = yaw
            lead = _wrap(self._yaw_sp + yaw_rate_sp_rad_s * dt_s - yaw)
            lead = min(max(lead, -g.max_yaw_lead_rad), g.max_yaw_lead_rad)
            self._yaw_sp = _wrap(yaw + lead)
            yaw_rate_ff = yaw_rate_sp_rad_s if abs(lead) < g.max_yaw_lead_rad else 0.0

        # --- velocity loop -> desired thrust vector
        vsx, vsy, vsz = velocity_sp_enu_m_s
        vsx, vsy, vsz = float(vsx), float(vsy), float(vsz)
        vx, vy, vz = state.velocity_enu_m_s.tolist()
        ex, ey, ez = vsx - vx, vsy - vy, vsz - vz
        ix, iy, iz = self._vel_integral
        kxy, kz = g.vel_p_xy_1_s, g.vel_p_z_1_s
        ax, ay, az = kxy * ex + ix, kxy * ey + iy, kz * ez + iz
        if accel_ff_enu_m_s2 is not None:
            fx_, fy_, fz_ = accel_ff_enu_m_s2
            ax, ay, az = ax + float(fx_), ay + float(fy_), az + float(fz_)
        az = max(az, -0.8 * GRAVITY_M_S2)   # never command a free fall or an inversion
        m = af.mass_kg
        fx, fy, fz = m * ax, m * ay, m * (az + GRAVITY_M_S2)
        f_xy = math.hypot(fx, fy)
        f_xy_max = fz * self._tan_tilt
        tilt_limited = f_xy > f_xy_max
        if tilt_limited:
            fx, fy = fx * f_xy_max / f_xy, fy * f_xy_max / f_xy
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        b3x, b3y, b3z = fx / fn, fy / fn, fz / fn
        collective = fx * r02 + fy * r12 + fz * r22

        # --- attitude loop (geometric error on SO(3))
        c, s = math.cos(self._yaw_sp), math.sin(self._yaw_sp)
        # b2 = b3 x (c, s, 0), normalised; b1 = b2 x b3
        b2x, b2y, b2z = -b3z * s, b3z * c, b3x * s - b3y * c
        n2 = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
        b2x, b2y, b2z = b2x / n2, b2y / n2, b2z / n2
        b1x, b1y, b1z = b2y * b3z - b2z * b3y, b2z * b3x - b2x * b3z, b2x * b3y - b2y * b3x
        # M = R_d^T R: M[a][b] = (desired axis a) . (current axis b)
        m01 = b1x * r01 + b1y * r11 + b1z * r21
        m02 = b1x * r02 + b1y * r12 + b1z * r22
        m10 = b2x * r00 + b2y * r10 + b2z * r20
        m12 = b2x * r02 + b2y * r12 + b2z * r22
        m20 = b3x * r00 + b3y * r10 + b3z * r20
        m21 = b3x * r01 + b3y * r11 + b3z * r21
        # e_R = 1/2 vee(M - M^T)
        erx, ery, erz = 0.5 * (m21 - m12), 0.5 * (m02 - m20), 0.5 * (m10 - m01)
        kax, kay, kaz = g.att_p_1_s
        mrx, mry, mrz = g.max_rate_rad_s
        wsx = min(max(-kax * erx + yaw_rate_ff * r20, -mrx), mrx)
        wsy = min(max(-kay * ery + yaw_rate_ff * r21, -mry), mry)
        wsz = min(max(-kaz * erz + yaw_rate_ff * r22, -mrz), mrz)

        # --- rate loop -> torque  tau = J K (w_sp - w) + w x J w
        wx, wy, wz = state.body_rates_flu_rad_s.tolist()
        jx, jy, jz = af.inertia_kg_m2
        kx, ky, kz_ = g.rate_p_1_s
        hx, hy, hz = jx * wx, jy * wy, jz * wz
        tx = jx * kx * (wsx - wx) + (wy * hz - wz * hy)
        ty = jy * ky * (wsy - wy) + (wz * hx - wx * hz)
        tz = jz * kz_ * (wsz - wz) + (wx * hy - wy * hx)

        thrusts, saturated = mix_with_saturation(
            collective, (tx, ty, tz), self._alloc_inv_rows, af.motor_idle_thrust_n,
            af.motor_thrust_max_n)

        # --- integrator with anti-windup: integrate only small errors (the transient of a
        # step is the proportional path's job) and never while the output saturates.
        if not (saturated or tilt_limited):
            lim = g.vel_i_limit_m_s2
            gi_xy, gi_z = g.vel_i_xy_1_s2 * dt_s, g.vel_i_z_1_s2 * dt_s
            if ex * ex + ey * ey < _INTEGRATE_BELOW_M_S ** 2:
                ix = min(max(ix + gi_xy * ex, -lim), lim)
                iy = min(max(iy + gi_xy * ey, -lim), lim)
            if abs(ez) < _INTEGRATE_BELOW_M_S:
                iz = min(max(iz + gi_z * ez, -lim), lim)
            self._vel_integral = (ix, iy, iz)
        return ControlOutput(motor_thrusts_n=thrusts, collective_thrust_n=sum(thrusts),
                             saturated=saturated, velocity_sp_enu_m_s=(vsx, vsy, vsz),
                             yaw_sp_rad=self._yaw_sp)

    def update_position(self, state: VehicleState, position_sp_enu_m: np.ndarray, dt_s: float,
                        yaw_sp_rad: float | None = None, **limits) -> ControlOutput:
        """Hold or reach a position (ENU, m); ``limits`` as in :meth:`position_to_velocity`."""
        v_sp = self.position_to_velocity(state, position_sp_enu_m, **limits)
        return self.update_velocity(state, v_sp, dt_s, yaw_rate_sp_rad_s=0.0, yaw_sp_rad=yaw_sp_rad)
