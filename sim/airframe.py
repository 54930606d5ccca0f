"""Airframe parameters of the simulated quadrotor, in one typed place with their sources.

The vehicle is a ~1.3 kg "F450 class" quadrotor in X configuration: 450 mm motor-to-motor
diagonal, 920 KV 22xx motors with 10x4.5 inch propellers on a 3S/4S battery.  Numbers are
round values of that class, not a measured individual vehicle; each field says where its
value comes from.  Everything downstream (the MuJoCo world, the controller gains, the
mixer) reads these fields, so changing the airframe is changing this file only.

Body frame is FLU (x forward, y left, z up).  Motor numbering and spin directions follow
PX4's "Quadrotor X" geometry:

=====  ==============  ===========  ======================================
motor  position (FLU)  prop spin    reaction torque on the body about +z
=====  ==============  ===========  ======================================
1      front right     CCW (top)    -k_torque * thrust
2      rear left       CCW          -k_torque * thrust
3      front left      CW           +k_torque * thrust
4      rear right      CW           +k_torque * thrust
=====  ==============  ===========  ======================================

A propeller turning counter-clockwise seen from above pushes air with an angular momentum
about +z; the reaction on the airframe is about -z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["QuadrotorAirframe", "DEFAULT_AIRFRAME", "GRAVITY_M_S2"]

GRAVITY_M_S2 = 9.81
"""Standard gravity, m/s^2 (the MuJoCo world uses the same value)."""


@dataclass(frozen=True)
class QuadrotorAirframe:
    """Physical parameters of one quadrotor (SI units, body frame FLU)."""

    mass_kg: float = 1.3
    """Take-off mass: F450 frame (~280 g) + 4 x 75 g at the arm ends (motor, ESC share,
    propeller: 300 g) + 3S 3300 mAh battery (~270 g) + flight controller, GPS, companion
    computer, UWB radio and wiring (~450 g).  The issue asks for ~1.3 kg."""

    inertia_kg_m2: tuple[float, float, float] = (0.011, 0.011, 0.020)
    """Principal moments (Ixx, Iyy, Izz) about the centre of mass.  Component estimate:
    4 point masses of 75 g at 0.225 m (Ixx = 4 m (r/sqrt 2)^2 = 0.0076, Izz = 0.0152),
    4 arms of 30 g as rods from the centre (Ixx 0.0010, Izz 0.0020), and the remaining
    0.88 kg as a 140 x 100 x 70 mm box (Ixx 0.0011, Iyy 0.0018, Izz 0.0022): total
    Ixx ~ 0.0097, Iyy ~ 0.0104, Izz ~ 0.0194, rounded up and made symmetric in roll/pitch.
    For comparison, PX4's Gazebo "Iris" model (1.5 kg, bigger body) lists roughly
    0.029 / 0.029 / 0.055 kg m^2; ours is lighter and smaller, hence more agile."""

    arm_length_m: float = 0.225
    """Centre to motor axis: half of the 450 mm motor-to-motor diagonal of an F450 frame."""

    motor_thrust_max_n: float = 8.0
    """Static thrust of a 920 KV 22xx motor with a 10x4.5 propeller at full throttle on 3S-4S
    (manufacturer tables give ~750-950 gf): 8 N.  Four motors give 32 N for a 12.75 N
    weight, a thrust-to-weight ratio of 2.5 (hover at ~40 % thrust)."""

    motor_thrust_min_n: float = 0.0
    """Propellers do not reverse; idle thrust is applied by the controller, not here."""

    motor_idle_thrust_n: float = 0.15
    """Thrust at the armed idle throttle (PX4 keeps armed motors spinning slowly, PWM_MIN
    ~ 5 % throttle; thrust scales with throttle squared, so a small fraction of maximum)."""

    torque_coefficient_m: float = 0.016
    """Propeller reaction torque per newton of thrust, k_torque = C_Q D / C_T.  For an APC
    10x4.5 static, C_T ~ 0.11 and C_P ~ 0.045 (UIUC propeller database class values), so
    C_Q = C_P / (2 pi) ~ 0.0072 and k_torque ~ 0.0072 * 0.254 / 0.11 ~ 0.017 m."""

    motor_time_constant_s: float = 0.03
    """First-order lag from commanded to produced thrust.  Brushless motors of this size
    with 10-inch props spin up in 20-50 ms (ESC + rotor inertia); 30 ms is the usual
    modelling value (RotorPy and Gazebo motor models use tens of milliseconds)."""

    body_half_extents_m: tuple[float, float, float] = (0.09, 0.07, 0.04)
    """Collision box of the central body (frame plate, battery, electronics)."""

    leg_height_m: float = 0.06
    """Height of the landing feet below the body's centre of mass; the resting height of the
    centre of mass above the ground is ``leg_height_m + foot radius``."""

    foot_radius_m: float = 0.015
    """Radius of the four collision spheres under the motors."""

    def __post_init__(self) -> None:
        positive = {
            "mass_kg": self.mass_kg,
            "arm_length_m": self.arm_length_m,
            "motor_thrust_max_n": self.motor_thrust_max_n,
            "torque_coefficient_m": self.torque_coefficient_m,
            "leg_height_m": self.leg_height_m,
            "foot_radius_m": self.foot_radius_m,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if len(self.inertia_kg_m2) != 3 or not all(
                math.isfinite(v) and v > 0.0 for v in self.inertia_kg_m2):
            raise ValueError(f"inertia_kg_m2 must be 3 positive moments, got {self.inertia_kg_m2!r}")
        if len(self.body_half_extents_m) != 3 or not all(v > 0.0 for v in self.body_half_extents_m):
            raise ValueError("body_half_extents_m must be 3 positive half-extents")
        if not (0.0 <= self.motor_thrust_min_n <= self.motor_idle_thrust_n < self.motor_thrust_max_n):
            raise ValueError("need 0 <= motor_thrust_min_n <= motor_idle_thrust_n < motor_thrust_max_n")
        if not (math.isfinite(self.motor_time_constant_s) and self.motor_time_constant_s >= 0.0):
            raise ValueError("motor_time_constant_s must be >= 0 (0 disables the motor lag)")
        if 4.0 * self.motor_thrust_max_n <= self.weight_n:
            raise ValueError("the motors cannot lift the airframe: 4 * motor_thrust_max_n <= weight")

    @property
    def weight_n(self) -> float:
        """Weight in newtons."""
        return self.mass_kg * GRAVITY_M_S2

    @property
    def hover_thrust_per_motor_n(self) -> float:
        """Thrust each motor gives in hover."""
        return self.weight_n / 4.0

    @property
    def rest_height_m(self) -> float:
        """Height of the centre of mass above flat ground when the vehicle stands on it."""
        return self.leg_height_m + self.foot_radius_m

    def motor_positions_flu_m(self) -> np.ndarray:
        """Motor axis positions in the body frame, shape (4, 3), PX4 quad-X order."""
        d = self.arm_length_m / math.sqrt(2.0)
        return np.array([
            [d, -d, 0.0],    # 1 front right
            [-d, d, 0.0],    # 2 rear left
            [d, d, 0.0],     # 3 front left
            [-d, -d, 0.0],   # 4 rear right
        ])

    def motor_spin_ccw(self) -> np.ndarray:
        """+1 for a counter-clockwise (seen from above) propeller, -1 for clockwise, shape (4,)."""
        return np.array([1.0, 1.0, -1.0, -1.0])

    def allocation_matrix(self) -> np.ndarray:
        """Map motor thrusts (4,) [N] to (collective thrust N, torque x, y, z N m), shape (4, 4).

        Torque of a thrust f along +z_body at position (x, y, 0): (y f, -x f, 0); the
        reaction torque of the propeller adds -spin * k_torque * f about z.
        """
        pos = self.motor_positions_flu_m()
        spin = self.motor_spin_ccw()
        return np.vstack([
            np.ones(4),
            pos[:, 1],
            -pos[:, 0],
            -spin * self.torque_coefficient_m,
        ])


DEFAULT_AIRFRAME = QuadrotorAirframe()
"""The one airframe every simulated vehicle uses unless told otherwise."""
