"""MuJoCo world of N quadrotors, built with ``mujoco.MjSpec`` (our own model, no XML files).

Frames: the world frame is ENU-like (x east, y north, z up); each vehicle's body frame is
FLU (x forward, y left, z up) with its origin at the centre of mass.  Yaw is the heading of
the body x axis, counter-clockwise from world +x.

Each vehicle is a free body with four site-based thrust actuators (one per motor).  An
actuator's control is the motor thrust in newtons, clamped to the airframe's range; it
pushes along the motor site's +z and, through the 6-D gear, applies the propeller's
reaction torque about the same axis.  With a non-zero motor time constant the actuator has
first-order dynamics (``mjDYN_FILTEREXACT``), so the produced thrust lags the command.

Geom groups: the ground and obstacles are in group 0, vehicle parts in group 1.  The
line-of-sight helper casts rays against group 0 only (static world), so a vehicle body
does not block another pair's radio path.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim.airframe import DEFAULT_AIRFRAME, GRAVITY_M_S2, QuadrotorAirframe
from sim.state import VehicleState

__all__ = ["BoxObstacle", "WorldConfig", "VehicleState", "World", "ground_poses"]

_log = logging.getLogger(__name__)

_GROUP_STATIC = 0
_GROUP_VEHICLE = 1
_STATIC_ONLY = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)


@dataclass(frozen=True)
class BoxObstacle:
    """A static box: centre (ENU, m), half extents (m) and yaw about +z (rad)."""

    center_enu_m: tuple[float, float, float]
    half_extents_m: tuple[float, float, float]
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        if len(self.center_enu_m) != 3 or not all(math.isfinite(v) for v in self.center_enu_m):
            raise ValueError(f"BoxObstacle.center_enu_m must be 3 finite numbers, got {self.center_enu_m!r}")
        if len(self.half_extents_m) != 3 or not all(
                math.isfinite(v) and v > 0 for v in self.half_extents_m):
            raise ValueError(
                f"BoxObstacle.half_extents_m must be 3 positive numbers, got {self.half_extents_m!r}")
        if not math.isfinite(self.yaw_rad):
            raise ValueError("BoxObstacle.yaw_rad must be finite")


@dataclass(frozen=True)
class WorldConfig:
    """Physics settings of the world."""

    timestep_s: float = 0.002
    """Physics step: 2 ms = 500 Hz, the slowest the issue allows.  The fastest dynamics are
    the motor lag (30 ms) and the closed rate loop (~15 rad/s): both are resolved with
    10+ steps per time constant."""

    airframe: QuadrotorAirframe = field(default_factory=lambda: DEFAULT_AIRFRAME)
    ground_friction: float = 0.8
    vehicle_collisions: bool = True
    """Whether vehicles collide with each other (they always collide with the ground and
    obstacles)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.timestep_s) and 0.0 < self.timestep_s <= 0.002):
            raise ValueError(f"timestep_s must be in (0, 0.002] (>= 500 Hz), got {self.timestep_s!r}")
        if not (math.isfinite(self.ground_friction) and self.ground_friction > 0):
            raise ValueError("ground_friction must be positive")


def _quat_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Rotation matrix of a (not necessarily normalised) quaternion (w, x, y, z)."""
    n = w * w + x * x + y * y + z * z
    s = 2.0 / n
    xx, yy, zz = x * x * s, y * y * s, z * z * s
    xy, xz, yz = x * y * s, x * z * s, y * z * s
    wx, wy, wz = w * x * s, w * y * s, w * z * s
    return np.array([[1.0 - yy - zz, xy - wz, xz + wy],
                     [xy + wz, 1.0 - xx - zz, yz - wx],
                     [xz - wy, yz + wx, 1.0 - xx - yy]])


def _yaw_quat_wxyz(yaw_rad: float) -> list[float]:
    return [math.cos(yaw_rad / 2.0), 0.0, 0.0, math.sin(yaw_rad / 2.0)]


class World:
    """N quadrotors in a MuJoCo world.  Build with :meth:`build`; advance with :meth:`step`."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, n_vehicles: int,
                 config: WorldConfig, obstacles: tuple[BoxObstacle, ...]) -> None:
        self.model = model
        self.data = data
        self.config = config
        self.obstacles = obstacles
        self._n = n_vehicles
        self._body_ids = np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"quad{i}") for i in range(n_vehicles)])
        joint_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"quad{i}_free")
                     for i in range(n_vehicles)]
        self._qpos_adr = [int(model.jnt_qposadr[j]) for j in joint_ids]
        self._qvel_adr = [int(model.jnt_dofadr[j]) for j in joint_ids]
        self._ctrl_adr = [
            int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"quad{i}_motor1"))
            for i in range(n_vehicles)]
        self._act_adr = [int(model.actuator_actadr[a]) for a in self._ctrl_adr]
        self._geomid = np.zeros(1, dtype=np.int32)

    # ----------------------------------------------------------------------------- build
    @classmethod
    def build(cls, n: int, poses, obstacles: Sequence[BoxObstacle] = (),
              config: WorldConfig | None = None) -> World:
        """Build a world of ``n`` quadrotors.

        Parameters
        ----------
        n : number of vehicles, >= 1.
        poses : array-like, shape (n, 4): x, y, z (ENU, m, height of the centre of mass) and
            yaw (rad, counter-clockwise from +x) of each vehicle at t = 0.  A vehicle standing
            on the ground has z = ``airframe.rest_height_m`` (see :func:`ground_poses`).
        obstacles : static boxes.
        config : physics settings (timestep, airframe).

        Raises ``ValueError`` for a bad count, a bad pose array, a vehicle below the ground
        or two vehicles overlapping at start.
        """
        config = config or WorldConfig()
        if not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        poses = np.asarray(poses, dtype=float)
        if poses.shape != (n, 4):
            raise ValueError(f"poses must have shape ({n}, 4) (x, y, z, yaw), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("poses must be finite")
        af = config.airframe
        if np.any(poses[:, 2] < af.rest_height_m - 1e-9):
            raise ValueError(
                f"pose z is the height of the centre of mass and must be >= the rest height "
                f"{af.rest_height_m:.3f} m (vehicle standing on the ground); got {poses[:, 2].min():.3f}")
        clearance = 2.0 * (af.arm_length_m + af.foot_radius_m)
        for i in range(n):
            for j in range(i + 1, n):
                if np.linalg.norm(poses[i, :3] - poses[j, :3]) < clearance:
                    raise ValueError(
                        f"vehicles {i} and {j} overlap at start (closer than {clearance:.2f} m)")
        obstacles = tuple(obstacles)
        for ob in obstacles:
            if not isinstance(ob, BoxObstacle):
                raise ValueError(f"obstacles must be BoxObstacle instances, got {type(ob).__name__}")

        spec = _build_spec(n, poses, obstacles, config)
        model = spec.compile()
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        _log.debug("built world: %d vehicles, %d obstacles, nbody=%d, nu=%d, dt=%.4f s",
                   n, len(obstacles), model.nbody, model.nu, model.opt.timestep)
        return cls(model, data, n, config, obstacles)

    # ----------------------------------------------------------------------------- time
    @property
    def n_vehicles(self) -> int:
        return self._n

    @property
    def timestep_s(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def time_s(self) -> float:
        """Simulation time since the world was built, s."""
        return float(self.data.time)

    def step(self, n_steps: int = 1) -> None:
        """Advance the physics by ``n_steps`` timesteps (motor commands held constant)."""
        if n_steps == 1:
            mujoco.mj_step(self.model, self.data)
        elif n_steps > 1:
            mujoco.mj_step(self.model, self.data, nstep=int(n_steps))
        elif n_steps != 0:
            raise ValueError(f"n_steps must be >= 0, got {n_steps}")

    # ----------------------------------------------------------------------------- state
    def _check_index(self, i: int) -> None:
        if not (0 <= i < self._n):
            raise ValueError(f"vehicle index {i} out of range [0, {self._n})")

    def position_enu_m(self, i: int) -> np.ndarray:
        self._check_index(i)
        a = self._qpos_adr[i]
        return self.data.qpos[a:a + 3].copy()

    def positions_enu_m(self) -> np.ndarray:
        """Centres of mass of all vehicles, shape (n, 3)."""
        return np.array([self.data.qpos[a:a + 3] for a in self._qpos_adr])

    def poses(self) -> np.ndarray:
        """Ground truth of all vehicles as an (n, 4) array: x, y, z (ENU, m) and yaw (rad),
        the layout of :meth:`build`'s ``poses`` (for recording and for the radio)."""
        out = np.empty((self._n, 4))
        qpos = self.data.qpos
        for i, a in enumerate(self._qpos_adr):
            out[i, :3] = qpos[a:a + 3]
            w, x, y, z = qpos[a + 3:a + 7]
            out[i, 3] = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return out

    def quaternion_wxyz(self, i: int) -> np.ndarray:
        """Rotation body FLU -> world ENU as (w, x, y, z)."""
        self._check_index(i)
        a = self._qpos_adr[i]
        return self.data.qpos[a + 3:a + 7].copy()

    def rotation_enu_flu(self, i: int) -> np.ndarray:
        """Rotation body FLU -> world ENU (columns: body axes in world coordinates)."""
        self._check_index(i)
        a = self._qpos_adr[i]
        return _quat_to_matrix(*self.data.qpos[a + 3:a + 7].tolist())

    def yaw_rad(self, i: int) -> float:
        r = self.rotation_enu_flu(i)
        return math.atan2(r[1, 0], r[0, 0])

    def velocity_enu_m_s(self, i: int) -> np.ndarray:
        """World-frame velocity of the centre of mass (free-joint linear velocity)."""
        self._check_index(i)
        a = self._qvel_adr[i]
        return self.data.qvel[a:a + 3].copy()

    def velocity_body_flu_m_s(self, i: int) -> np.ndarray:
        return self.rotation_enu_flu(i).T @ self.velocity_enu_m_s(i)

    def body_rates_flu_rad_s(self, i: int) -> np.ndarray:
        """Angular velocity in the body frame (MuJoCo's free-joint angular velocity is local)."""
        self._check_index(i)
        a = self._qvel_adr[i]
        return self.data.qvel[a + 3:a + 6].copy()

    def state(self, i: int) -> VehicleState:
        """All of vehicle ``i``'s ground truth at the current time.

        The rotation is computed from the free joint's quaternion, so it refers to the same
        instant as the position (MuJoCo's ``xmat`` lags ``qpos`` by one step after
        ``mj_step``)."""
        self._check_index(i)
        qa, va = self._qpos_adr[i], self._qvel_adr[i]
        q = self.data.qpos[qa:qa + 7]
        qv = self.data.qvel[va:va + 6]
        return VehicleState(
            time_s=float(self.data.time),
            position_enu_m=q[0:3].copy(),
            quaternion_wxyz=q[3:7].copy(),
            rotation_enu_flu=_quat_to_matrix(*q[3:7].tolist()),
            velocity_enu_m_s=qv[0:3].copy(),
            body_rates_flu_rad_s=qv[3:6].copy(),
        )

    # ----------------------------------------------------------------------------- motors
    def set_motor_thrusts_n(self, i: int, thrusts_n) -> None:
        """Command the four motor thrusts of vehicle ``i`` (PX4 quad-X order), newtons.

        Values outside the airframe's range are clamped by MuJoCo (``ctrlrange``); a wrong
        length or a non-finite value is an error.
        """
        self._check_index(i)
        try:
            t0, t1, t2, t3 = (float(x) for x in thrusts_n)
        except (TypeError, ValueError):
            raise ValueError(f"thrusts_n must be 4 finite numbers, got {thrusts_n!r}") from None
        if not (math.isfinite(t0) and math.isfinite(t1) and math.isfinite(t2) and math.isfinite(t3)):
            raise ValueError(f"thrusts_n must be 4 finite numbers, got {thrusts_n!r}")
        a = self._ctrl_adr[i]
        self.data.ctrl[a:a + 4] = (t0, t1, t2, t3)

    def motor_thrusts_n(self, i: int) -> np.ndarray:
        """Thrust the motors of vehicle ``i`` currently produce (after the motor lag)."""
        self._check_index(i)
        if self.model.na == 0:
            a = self._ctrl_adr[i]
            lo, hi = self.config.airframe.motor_thrust_min_n, self.config.airframe.motor_thrust_max_n
            return np.clip(self.data.ctrl[a:a + 4], lo, hi)
        a = self._act_adr[i]
        return self.data.act[a:a + 4].copy()

    # ----------------------------------------------------------------------------- radio paths
    def blocking_distance_m(self, i: int, j: int) -> float | None:
        """Distance from vehicle ``i`` to the first static geom (ground, obstacle) on the
        straight path to vehicle ``j``, or None when the path is clear."""
        self._check_index(i)
        self._check_index(j)
        if i == j:
            return None
        pi = self.data.xpos[self._body_ids[i]]
        pj = self.data.xpos[self._body_ids[j]]
        vec = pj - pi
        length = float(np.linalg.norm(vec))
        if length == 0.0:
            return None
        dist = mujoco.mj_ray(self.model, self.data, pi.copy(), vec / length, _STATIC_ONLY,
                             1, -1, self._geomid)
        if dist < 0.0 or dist >= length:
            return None
        return float(dist)

    def line_of_sight(self, i: int, j: int) -> bool:
        """True when no ground or obstacle lies between the centres of vehicles i and j."""
        return self.blocking_distance_m(i, j) is None


def ground_poses(xy_yaw, airframe: QuadrotorAirframe = DEFAULT_AIRFRAME) -> np.ndarray:
    """(n, 3) array of x, y, yaw -> (n, 4) poses of vehicles standing on the ground."""
    a = np.asarray(xy_yaw, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"xy_yaw must have shape (n, 3), got {a.shape}")
    return np.column_stack([a[:, 0], a[:, 1], np.full(len(a), airframe.rest_height_m), a[:, 2]])



def _build_spec(n: int, poses: np.ndarray, obstacles: tuple[BoxObstacle, ...],
                config: WorldConfig) -> mujoco.MjSpec:
    af = config.airframe
    spec = mujoco.MjSpec()
    spec.modelname = f"cg_swarm_{n}_quadrotors"
    spec.option.timestep = config.timestep_s
    spec.option.gravity = [0.0, 0.0, -GRAVITY_M_S2]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST

    world = spec.worldbody
    world.add_geom(name="ground", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05],
                   friction=[config.ground_friction, 0.005, 0.0001], group=_GROUP_STATIC,
                   rgba=[0.5, 0.55, 0.5, 1.0])
    world.add_light(pos=[0.0, 0.0, 20.0], dir=[0.0, 0.0, -1.0])
    for k, ob in enumerate(obstacles):
        world.add_geom(name=f"obstacle{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
                       size=list(ob.half_extents_m), pos=list(ob.center_enu_m),
                       quat=_yaw_quat_wxyz(ob.yaw_rad), group=_GROUP_STATIC,
                       rgba=[0.6, 0.4, 0.3, 1.0])

    # Contact filtering (MuJoCo collides a pair when contype_a & conaffinity_b or the
    # reverse is non-zero): the static world is 1/1; a vehicle's body box is 1|2 / 2, so it
    # touches the ground, obstacles and other vehicles' boxes; the feet are 1 / 0 (static
    # world only); the arms are visual only.  Fewer contact pairs keep the step cheap.
    box_type, box_aff = (3, 2) if config.vehicle_collisions else (1, 0)
    motor_pos = af.motor_positions_flu_m()
    spin = af.motor_spin_ccw()
    hx, hy, hz = af.body_half_extents_m
    for i in range(n):
        x, y, z, yaw = poses[i]
        body = world.add_body(name=f"quad{i}", pos=[x, y, z], quat=_yaw_quat_wxyz(yaw))
        body.add_freejoint(name=f"quad{i}_free")
        body.explicitinertial = True
        body.mass = af.mass_kg
        body.ipos = [0.0, 0.0, 0.0]
        body.inertia = list(af.inertia_kg_m2)
        common = dict(group=_GROUP_VEHICLE, mass=0.0)
        body.add_geom(name=f"quad{i}_body", type=mujoco.mjtGeom.mjGEOM_BOX, size=[hx, hy, hz],
                      rgba=[0.2, 0.3, 0.8, 1.0], contype=box_type, conaffinity=box_aff, **common)
        for k in range(4):
            px, py, _ = motor_pos[k]
            # arm (visual + collision capsule from the body to the motor)
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.008, 0.0, 0.0],
                          fromto=[0.0, 0.0, 0.0, px, py, 0.0], rgba=[0.2, 0.2, 0.2, 1.0],
                          contype=0, conaffinity=0, **common)
            # foot under the motor
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[af.foot_radius_m, 0.0, 0.0],
                          pos=[px, py, -af.leg_height_m], rgba=[0.1, 0.1, 0.1, 1.0],
                          contype=1, conaffinity=0, **common)
            body.add_site(name=f"quad{i}_rotor{k + 1}", pos=[px, py, 0.0])
        for k in range(4):
            act = spec.add_actuator(name=f"quad{i}_motor{k + 1}", target=f"quad{i}_rotor{k + 1}",
                                    trntype=mujoco.mjtTrn.mjTRN_SITE)
            act.gear = [0.0, 0.0, 1.0, 0.0, 0.0, -spin[k] * af.torque_coefficient_m]
            act.ctrllimited = 1
            act.ctrlrange = [af.motor_thrust_min_n, af.motor_thrust_max_n]
            act.gainprm[0] = 1.0
            if af.motor_time_constant_s > 0.0:
                act.dyntype = mujoco.mjtDyn.mjDYN_FILTEREXACT
                act.dynprm[0] = af.motor_time_constant_s
    return spec
