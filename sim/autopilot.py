"""Per-vehicle SITL autopilot that speaks MAVLink 2 like PX4, stepped in lockstep with MuJoCo.

One :class:`Px4LikeAutopilot` flies one vehicle of a :class:`sim.world.World`.  It owns a UDP
socket and behaves, on the wire, like PX4 SITL's onboard/API link:

* instance ``k`` has system id ``k + 1`` and component id 1 (MAV_COMP_ID_AUTOPILOT1);
* it binds ``127.0.0.1:14580+k`` and sends to ``127.0.0.1:14540+k``, where an onboard
  computer or MAVSDK (``udp://:14540``) listens.  Like PX4, once a packet arrives it replies
  to that packet's source address (``follow_sender``); both ports can be overridden (0 = a
  free port, for tests);
* HEARTBEAT (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, PX4 custom mode
  ``main << 16 | sub << 24``, armed bit 128 of base_mode);
* COMMAND_LONG (and COMMAND_INT, legacy SET_MODE) -> COMMAND_ACK for ARM_DISARM (400),
  DO_SET_MODE (176), NAV_TAKEOFF (22), NAV_LAND (21), SET_MESSAGE_INTERVAL (511),
  REQUEST_MESSAGE (512) and REQUEST_AUTOPILOT_CAPABILITIES (520); any other command is
  answered UNSUPPORTED;
* PX4's offboard rules: switching to OFFBOARD is TEMPORARILY_REJECTED unless setpoints
  have streamed at > 2 Hz for the last ~1 s; in OFFBOARD a gap longer than COM_OF_LOSS_T
  (1 s) falls back to HOLD (AUTO_LOITER) at the current position;
* SET_POSITION_TARGET_LOCAL_NED accepted in MAV_FRAME_LOCAL_NED (1) and MAV_FRAME_BODY_NED
  (8) only; anything else (frame or type_mask we do not implement, non-finite values) is
  ignored and counted in :attr:`stats`;
* telemetry at rates in *simulation* time: HEARTBEAT, SYS_STATUS, ATTITUDE,
  LOCAL_POSITION_NED, ODOMETRY (#331: pose in local NED, velocity and rates in BODY_FRD),
  EXTENDED_SYS_STATE (landed state), GLOBAL_POSITION_INT, HOME_POSITION,
  POSITION_TARGET_LOCAL_NED (echo, in OFFBOARD).

Local frame: like PX4, LOCAL_POSITION_NED and ODOMETRY are in a NED frame whose origin is
the vehicle's position when the autopilot starts (its "home"), axes north-east-down
(world +y, +x, -z), not rotated by the start yaw.

Lockstep: nothing here reads a wall clock.  The caller advances the world and calls
:meth:`Px4LikeAutopilot.step` with the simulation time after every physics step; the
autopilot drains its socket without blocking, runs its state machine, runs the controller
every ``control_period_s`` and sends the telemetry that is due.  A run is therefore as fast
as the CPU allows and is reproducible for a given order of incoming packets.

Deviations from PX4 worth knowing (all documented in docs/sim.md):
* There is no GPS: GLOBAL_POSITION_INT and HOME_POSITION report the local position
  around a fixed geodetic home (PX4 SITL's default, 488 m AMSL).  NAV_TAKEOFF's param7 is
  AMSL as in PX4 (so home_amsl_m + 2 means 2 m above home; NaN means MIS_TAKEOFF_ALT);
  an altitude not above home is DENIED.
* Body-frame (frame 8) velocity setpoints are rotated into the world continuously by the
  integrated yaw setpoint, with the matching centripetal acceleration fed forward; PX4
  rotates once at reception by the current yaw.  Both agree at reception instants.
* State estimation is ground truth (no sensor noise); there is no parameter, mission or
  geofence protocol, and no RC modes (POSCTL, ALTCTL, MANUAL).
"""

from __future__ import annotations

import enum
import logging
import math
import select
import socket
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight import protocol
from flight.frames import (enu_to_ned, flu_to_frd, frd_to_flu, ned_to_enu, yaw_enu_to_ned,
                           yaw_ned_to_enu, yaw_rate_frd_to_flu)
# The MAVLink/PX4 facts (modes, masks, frames, ids, ports) live in flight.protocol; the names
# this module has always exported (Px4MainMode, LandedState, px4_custom_mode, ...) are
# re-exported from there.
from flight.protocol import (ARM_FORCE_MAGIC, AUTOPILOT_COMPONENT_ID, FRAME_BODY_FRD,
                             FRAME_BODY_NED, FRAME_LOCAL_NED, MASK_ACCELERATION, MASK_FORCE,
                             MASK_POSITION, MASK_VELOCITY, MASK_YAW, MASK_YAW_RATE, PX4_MODES,
                             LandedState, Px4AutoSubMode, Px4MainMode, decode_px4_custom_mode,
                             px4_custom_mode)
from sim.airframe import DEFAULT_AIRFRAME, GRAVITY_M_S2, QuadrotorAirframe
from sim.control import CascadedController, ControllerGains, ControlOutput
from sim.state import VehicleState

__all__ = [
    "PX4_SITL_LOCAL_PORT_BASE",
    "PX4_SITL_REMOTE_PORT_BASE",
    "Px4MainMode",
    "Px4AutoSubMode",
    "FlightMode",
    "LandedState",
    "px4_custom_mode",
    "decode_px4_custom_mode",
    "AutopilotConfig",
    "AutopilotStats",
    "Px4LikeAutopilot",
    "rotation_ned_frd",
]

_log = logging.getLogger(__name__)

PX4_SITL_LOCAL_PORT_BASE = protocol.PX4_SITL_AUTOPILOT_PORT_BASE
"""PX4 SITL instance k binds its onboard/API link on 14580 + k ..."""
PX4_SITL_REMOTE_PORT_BASE = protocol.PX4_SITL_ONBOARD_PORT_BASE
"""... and sends to 14540 + k, where the onboard computer / MAVSDK listens."""

_EARTH_RADIUS_M = 6_371_000.0


class FlightMode(enum.Enum):
    """The modes this autopilot implements, with their PX4 (main, sub) encoding."""

    HOLD = PX4_MODES["HOLD"]            # AUTO.LOITER
    TAKEOFF = PX4_MODES["TAKEOFF"]
    LAND = PX4_MODES["LAND"]
    OFFBOARD = PX4_MODES["OFFBOARD"]

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(*self.value)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> FlightMode | None:
        for mode in cls:
            m, s = mode.value
            if main == m and (main != Px4MainMode.AUTO or sub == s):
                return mode
        return None


@dataclass(frozen=True)
class AutopilotConfig:
    """Behaviour of one autopilot instance.  Defaults are PX4's where PX4 has one."""

    instance: int = 0
    """SITL instance k: system id k + 1, ports 14580 + k -> 14540 + k."""
    bind_host: str = "127.0.0.1"
    bind_port: int | None = None
    """Local UDP port; None = 14580 + instance, 0 = any free port."""
    remote_host: str = "127.0.0.1"
    remote_port: int | None = None
    """Where telemetry goes until a packet arrives; None = 14540 + instance."""
    follow_sender: bool = True
    """Reply to the source address of the last packet received (PX4's UDP behaviour)."""

    control_period_s: float = 0.004
    """Controller update period (250 Hz, PX4's default multicopter position/attitude rate
    class; the world steps at 500 Hz)."""
    offboard_loss_timeout_s: float = 1.0
    """COM_OF_LOSS_T (default 1 s in current PX4)."""
    offboard_min_rate_hz: float = 2.0
    """Setpoints must arrive at more than this rate to count as a stream."""
    offboard_stream_required_s: float = 1.0
    """How long the stream must have run before OFFBOARD is accepted."""
    takeoff_altitude_m: float = 2.5
    """MIS_TAKEOFF_ALT: used when NAV_TAKEOFF's param7 is NaN or a mode switch to takeoff."""
    takeoff_speed_m_s: float = 1.5
    """MPC_TKO_SPEED."""
    land_speed_m_s: float = 0.7
    """MPC_LAND_SPEED."""
    disarm_after_land_s: float = 2.0
    """COM_DISARM_LAND: auto-disarm this long after touchdown."""
    in_air_height_m: float = 0.3
    """Height above home at which a take-off counts as airborne."""
    land_detect_speed_m_s: float = 0.15
    land_detect_thrust_fraction: float = 0.85
    """Landed: speed below land_detect_speed and collective thrust below this fraction of
    the weight, for land_detect_time_s (a thrust/velocity land detector like PX4's).  In
    steady flight the collective is ~1.0 weight; resting on the ground while commanding
    the landing descent it is 1 - K_vel_z * land_speed / g ~ 0.71 weight."""
    land_detect_time_s: float = 0.3

    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_amsl_m: float = 488.0
    """Geodetic home reported in GLOBAL_POSITION_INT / HOME_POSITION (PX4 SITL's default
    home); the local NED origin maps to it by a flat-earth approximation."""

    heartbeat_hz: float = 1.0
    sys_status_hz: float = 1.0
    global_position_hz: float = 5.0
    home_position_hz: float = 0.5
    attitude_hz: float = 50.0
    local_position_hz: float = 30.0
    odometry_hz: float = 50.0
    extended_sys_state_hz: float = 5.0
    position_target_hz: float = 10.0

    airframe: QuadrotorAirframe = field(default_factory=lambda: DEFAULT_AIRFRAME)
    gains: ControllerGains = field(default_factory=ControllerGains)

    def __post_init__(self) -> None:
        if not (isinstance(self.instance, int) and 0 <= self.instance < 254):
            raise ValueError(f"instance must be an integer in [0, 254), got {self.instance!r}")
        for name in ("bind_port", "remote_port"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int) and 0 <= v <= 65535):
                raise ValueError(f"{name} must be None or a port number in [0, 65535], got {v!r}")
        if self.remote_port == 0:
            raise ValueError("remote_port cannot be 0")
        if not (math.isfinite(self.home_lat_deg) and abs(self.home_lat_deg) < 89.0
                and math.isfinite(self.home_lon_deg) and abs(self.home_lon_deg) <= 180.0
                and math.isfinite(self.home_amsl_m)):
            raise ValueError("home_lat_deg / home_lon_deg / home_amsl_m out of range")
        positive = ("control_period_s", "offboard_loss_timeout_s", "offboard_min_rate_hz",
                    "takeoff_altitude_m", "takeoff_speed_m_s", "land_speed_m_s",
                    "in_air_height_m", "land_detect_speed_m_s", "land_detect_thrust_fraction",
                    "land_detect_time_s")
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        for name in ("offboard_stream_required_s", "disarm_after_land_s", "heartbeat_hz",
                     "sys_status_hz", "attitude_hz", "local_position_hz", "odometry_hz",
                     "extended_sys_state_hz", "position_target_hz", "global_position_hz",
                     "home_position_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0 (0 disables a stream), got {v!r}")

    @property
    def system_id(self) -> int:
        return protocol.px4_sitl_system_id(self.instance)

    @property
    def resolved_bind_port(self) -> int:
        return PX4_SITL_LOCAL_PORT_BASE + self.instance if self.bind_port is None else self.bind_port

    @property
    def resolved_remote_port(self) -> int:
        return PX4_SITL_REMOTE_PORT_BASE + self.instance if self.remote_port is None else self.remote_port


@dataclass
class AutopilotStats:
    """Counters, for tests and diagnostics."""

    packets_received: int = 0
    messages_received: int = 0
    bad_data: int = 0
    messages_sent: int = 0
    send_errors: int = 0
    setpoints_accepted: int = 0
    setpoints_rejected: int = 0
    commands_received: int = 0
    commands_rejected: int = 0
    offboard_losses: int = 0


@dataclass(frozen=True)
class _Setpoint:
    """An accepted SET_POSITION_TARGET_LOCAL_NED, converted to our frames."""

    frame: int
    velocity_m_s: tuple[float, float, float] | None
    """Heading frame FLU (frame 8) or world ENU (frame 1)."""
    position_enu_m: tuple[float, float, float] | None
    yaw_enu_rad: float | None
    yaw_rate_flu_rad_s: float | None

    @property
    def climbs(self) -> bool:
        return self.velocity_m_s is not None and self.velocity_m_s[2] > 0.1


# The frame changes as matrices, *derived from* flight.frames at import (column k is the
# converted basis vector k), so flight.frames stays the one definition of the conventions
# and the per-step telemetry is a few 3x3 products instead of many small function calls.
_M_ENU_TO_NED = enu_to_ned(np.eye(3)).T
_M_FLU_TO_FRD = flu_to_frd(np.eye(3)).T
_M_FRD_TO_FLU = frd_to_flu(np.eye(3)).T


class _SignedPermutation:
    """A frame change that is a signed permutation (all of flight.frames' are), applied on
    Python floats: out[k] = sign[k] * v[src[k]].  Built from the matrix, so it is exactly
    what flight.frames defines."""

    def __init__(self, matrix: np.ndarray) -> None:
        m = np.asarray(matrix)
        src, sign = [], []
        for row in m:
            nz = np.flatnonzero(row)
            if len(nz) != 1 or abs(row[nz[0]]) != 1.0:
                raise ValueError("not a signed permutation")
            src.append(int(nz[0]))
            sign.append(float(row[nz[0]]))
        self.src, self.sign = tuple(src), tuple(sign)

    def apply(self, v) -> tuple[float, float, float]:
        s, g = self.src, self.sign
        return (g[0] * v[s[0]], g[1] * v[s[1]], g[2] * v[s[2]])


_ENU_TO_NED = _SignedPermutation(_M_ENU_TO_NED)
_FLU_TO_FRD = _SignedPermutation(_M_FLU_TO_FRD)
_FRD_TO_FLU = _SignedPermutation(_M_FRD_TO_FLU)


def _rot_ned_frd_fast(rot: list) -> np.ndarray:
    """rotation_ned_frd on a nested list: R'[a][b] = s_a t_b R[p_a][q_b]."""
    p, s = _ENU_TO_NED.src, _ENU_TO_NED.sign
    q, t = _FRD_TO_FLU.src, _FRD_TO_FLU.sign
    return np.array([[s[a] * t[b] * rot[p[a]][q[b]] for b in range(3)] for a in range(3)])


def rotation_ned_frd(rotation_enu_flu: np.ndarray) -> np.ndarray:
    """Attitude FLU-in-ENU -> FRD-in-NED: ``v_ned = R_ned_frd v_frd`` with
    ``R_ned_frd = enu_to_ned o R_enu_flu o frd_to_flu`` (flight.frames conversions)."""
    return _M_ENU_TO_NED @ rotation_enu_flu @ _M_FRD_TO_FLU


def _quaternion_wxyz(r: np.ndarray) -> list[float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix (Shepperd's method)."""
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    if q[0] < 0.0:
        q = [-x for x in q]
    return [float(x) for x in q]


def _cm_s(v_m_s: float) -> int:
    """m/s -> cm/s clamped to int16, GLOBAL_POSITION_INT's velocity unit."""
    return max(-32768, min(32767, int(round(v_m_s * 100.0))))


def _euler_zyx(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of a rotation matrix, aerospace Z-Y-X convention."""
    roll = math.atan2(r[2, 1], r[2, 2])
    pitch = -math.asin(max(-1.0, min(1.0, r[2, 0])))
    yaw = math.atan2(r[1, 0], r[0, 0])
    return roll, pitch, yaw


@dataclass(frozen=True)
class _Telemetry:
    """One state in MAVLink's frames (NED world, FRD body), computed once per step."""

    position_ned: tuple[float, float, float]
    velocity_ned: tuple[float, float, float]
    velocity_body_frd: tuple[float, float, float]
    rates_frd: tuple[float, float, float]
    euler_rad: tuple[float, float, float]
    quaternion_ned_frd: list[float]

    @classmethod
    def of(cls, st: VehicleState, home_enu_m: np.ndarray) -> _Telemetry:
        rot = st.rotation_enu_flu.tolist()
        px, py, pz = (st.position_enu_m - home_enu_m).tolist()
        vx, vy, vz = st.velocity_enu_m_s.tolist()
        # body-frame velocity R^T v (FLU), then the frame changes as signed permutations
        bvx = rot[0][0] * vx + rot[1][0] * vy + rot[2][0] * vz
        bvy = rot[0][1] * vx + rot[1][1] * vy + rot[2][1] * vz
        bvz = rot[0][2] * vx + rot[1][2] * vy + rot[2][2] * vz
        r = _rot_ned_frd_fast(rot)
        return cls(_ENU_TO_NED.apply((px, py, pz)), _ENU_TO_NED.apply((vx, vy, vz)),
                   _FLU_TO_FRD.apply((bvx, bvy, bvz)),
                   _FLU_TO_FRD.apply(tuple(st.body_rates_flu_rad_s.tolist())),
                   _euler_zyx(r), _quaternion_wxyz(r))


@dataclass(frozen=True)
class _Command:
    """COMMAND_LONG, COMMAND_INT and the legacy SET_MODE, normalised to COMMAND_LONG's
    fields (params 5-7 of COMMAND_INT are x, y, z; a relative-altitude frame's z is made
    AMSL, as COMMAND_LONG's NAV_TAKEOFF carries it)."""

    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    param5: float
    param6: float
    param7: float
    target_system: int
    target_component: int
    src_system: int
    src_component: int

    @classmethod
    def from_long(cls, m) -> _Command:
        return cls(m.command, m.param1, m.param2, m.param3, m.param4, m.param5, m.param6,
                   m.param7, m.target_system, m.target_component, m.get_srcSystem(),
                   m.get_srcComponent())

    @classmethod
    def from_int(cls, m, home_amsl_m: float) -> _Command:
        z = float(m.z)
        if m.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            z += home_amsl_m
        return cls(m.command, m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), z,
                   m.target_system, m.target_component, m.get_srcSystem(), m.get_srcComponent())

    @classmethod
    def from_set_mode(cls, m) -> _Command:
        """SET_MODE (#11) is DO_SET_MODE with the custom mode packed; PX4 acks it as 176."""
        main, sub = decode_px4_custom_mode(m.custom_mode)
        return cls(mavlink.MAV_CMD_DO_SET_MODE, float(m.base_mode), float(main), float(sub),
                   0.0, 0.0, 0.0, 0.0, m.target_system, 0, m.get_srcSystem(), m.get_srcComponent())


class _DatagramWriter:
    """File-like object pymavlink's MAVLink.send() writes packets to."""

    def __init__(self, autopilot: Px4LikeAutopilot) -> None:
        self._ap = autopilot

    def write(self, buf: bytes) -> None:
        self._ap._send_datagram(buf)


class Px4LikeAutopilot:
    """A PX4-like autopilot for vehicle ``index`` of ``world``.

    ``world`` needs ``state(i) -> VehicleState`` and ``set_motor_thrusts_n(i, thrusts)``
    (a :class:`sim.world.World`).  Construction does no I/O: call :meth:`start` (or use
    it as a context manager) to bind the socket, :meth:`step` after every physics step and
    :meth:`close` at the end.
    """

    def __init__(self, world, index: int, config: AutopilotConfig | None = None) -> None:
        self.config = config or AutopilotConfig(instance=index)
        self._world = world
        self._index = int(index)
        self.stats = AutopilotStats()
        self._sock: socket.socket | None = None
        #: set by a lockstep harness before each step: the number of datagrams it has sent to
        #: this autopilot so far, all of which the step must have read (None: no waiting)
        self.expect_packets: int | None = None
        self._remote: tuple[str, int] = (self.config.remote_host, self.config.resolved_remote_port)
        self._mav = mavlink.MAVLink(_DatagramWriter(self), srcSystem=self.config.system_id,
                                    srcComponent=AUTOPILOT_COMPONENT_ID)
        self._mav.robust_parsing = True
        self._controller = CascadedController(self.config.airframe, self.config.gains)

        self._boot_time_s = 0.0
        self._now_s = 0.0
        self._home_enu_m = np.zeros(3)
        self._armed = False
        self._mode = FlightMode.HOLD
        self._landed = LandedState.ON_GROUND
        self._hold_enu_m: np.ndarray | None = None
        self._hold_yaw_rad = 0.0
        self._takeoff_target_enu_m = np.zeros(3)
        self._setpoint: _Setpoint | None = None
        self._last_setpoint_s: float | None = None
        self._stream_start_s: float | None = None
        self._next_control_s = 0.0
        self._last_control_s: float | None = None
        self._last_output: ControlOutput | None = None
        self._land_candidate_since_s: float | None = None
        self._landed_since_s: float | None = None
        self._gcs_seen = False
        self._next_telemetry_s = 0.0
        self._step_state: VehicleState | None = None
        self._step_telemetry: _Telemetry | None = None
        self._streams: dict[int, list] = {}
        for msg_id, hz in self._default_rates().items():
            self._streams[msg_id] = [1.0 / hz if hz > 0 else None, 0.0]

    # ------------------------------------------------------------------ lifecycle
    def start(self, sim_time_s: float | None = None) -> Px4LikeAutopilot:
        """Bind the UDP socket and take the current position as home.  Returns self."""
        if self._sock is not None:
            raise RuntimeError("autopilot already started")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.config.bind_host, self.config.resolved_bind_port))
        except OSError as exc:
            sock.close()
            raise OSError(f"autopilot {self.config.instance}: cannot bind UDP "
                          f"{self.config.bind_host}:{self.config.resolved_bind_port}: {exc}") from exc
        sock.setblocking(False)
        self._sock = sock
        st = self._world.state(self._index)
        self._boot_time_s = st.time_s if sim_time_s is None else float(sim_time_s)
        self._now_s = self._boot_time_s
        self._home_enu_m = st.position_enu_m.copy()
        self._hold_enu_m = None
        self._hold_yaw_rad = st.yaw_rad
        self._next_control_s = self._now_s
        for stream in self._streams.values():
            stream[1] = self._now_s
        self._next_telemetry_s = self._now_s
        _log.info("autopilot %d (sysid %d) on udp %s:%d -> %s:%d", self.config.instance,
                  self.config.system_id, self.config.bind_host, self.local_port, *self._remote)
        return self

    def close(self) -> None:
        """Close the socket (idempotent).  Motors are cut."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            try:
                self._world.set_motor_thrusts_n(self._index, [0.0] * 4)
            except Exception:  # noqa: BLE001 - the world may already be gone
                pass

    def __enter__(self) -> Px4LikeAutopilot:
        if self._sock is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ properties
    @property
    def local_port(self) -> int:
        """The UDP port actually bound (useful with bind_port=0)."""
        if self._sock is None:
            raise RuntimeError("autopilot not started")
        return self._sock.getsockname()[1]

    @property
    def remote_address(self) -> tuple[str, int]:
        return self._remote

    @property
    def system_id(self) -> int:
        return self.config.system_id

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> FlightMode:
        return self._mode

    @property
    def custom_mode(self) -> int:
        return self._mode.custom_mode

    @property
    def landed_state(self) -> LandedState:
        return self._landed

    @property
    def home_enu_m(self) -> np.ndarray:
        return self._home_enu_m.copy()

    # ------------------------------------------------------------------ step
    def step(self, sim_time_s: float) -> None:
        """Advance the autopilot to ``sim_time_s``: read packets, supervise, control, send."""
        if self._sock is None:
            raise RuntimeError("autopilot not started: call start() first")
        self._now_s = float(sim_time_s)
        self._step_state = None
        self._step_telemetry = None
        self._receive()
        want = self.expect_packets
        if want is not None and self.stats.packets_received < want:
            # lockstep harness: datagrams sent to us before this step and not delivered yet
            # (loopback delivery is late under load) are read in this step all the same
            deadline = time.monotonic() + 5.0
            while self.stats.packets_received < want and time.monotonic() < deadline:
                select.select([self._sock], [], [], 0.01)
                self._receive()
        self._supervise()
        if self._now_s + 1e-9 >= self._next_control_s:
            dt = (self.config.control_period_s if self._last_control_s is None
                  else max(self._now_s - self._last_control_s, 1e-6))
            self._control(dt)
            self._last_control_s = self._now_s
            self._next_control_s += self.config.control_period_s
            if self._next_control_s <= self._now_s:
                self._next_control_s = self._now_s + self.config.control_period_s
        self._send_due_telemetry()

    def _state(self) -> VehicleState:
        """The vehicle's state at this step (read once per step)."""
        if self._step_state is None:
            self._step_state = self._world.state(self._index)
        return self._step_state

    def _telemetry(self) -> _Telemetry:
        if self._step_telemetry is None:
            self._step_telemetry = _Telemetry.of(self._state(), self._home_enu_m)
        return self._step_telemetry

    # ------------------------------------------------------------------ receive
    def _receive(self) -> None:
        sock = self._sock
        while True:
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ICMP port unreachable reported on some systems
                _log.debug("autopilot %d: recv error %s", self.config.instance, exc)
                return
            self.stats.packets_received += 1
            if self.config.follow_sender and addr != self._remote:
                _log.info("autopilot %d: link partner now %s:%d", self.config.instance, *addr)
                self._remote = (addr[0], addr[1])
            try:
                msgs = self._mav.parse_buffer(data) or []
            except mavlink.MAVError as exc:
                self.stats.bad_data += 1
                _log.debug("autopilot %d: undecodable packet: %s", self.config.instance, exc)
                continue
            for msg in msgs:
                self._handle(msg)

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.stats.bad_data += 1
            return
        self.stats.messages_received += 1
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_setpoint(msg)
        elif mtype == "COMMAND_LONG":
            self._handle_command(_Command.from_long(msg))
        elif mtype == "COMMAND_INT":
            self._handle_command(_Command.from_int(msg, self.config.home_amsl_m))
        elif mtype == "SET_MODE":
            self._handle_command(_Command.from_set_mode(msg))
        elif mtype == "HEARTBEAT":
            if not self._gcs_seen:
                self._gcs_seen = True
                _log.info("autopilot %d: partner heartbeat from %d/%d", self.config.instance,
                          msg.get_srcSystem(), msg.get_srcComponent())

    def _for_us(self, target_system: int, target_component: int) -> bool:
        return (target_system in (0, self.config.system_id)
                and target_component in (0, AUTOPILOT_COMPONENT_ID))

    # ------------------------------------------------------------------ setpoints
    def _handle_setpoint(self, msg) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        sp = self._parse_setpoint(msg)
        if sp is None:
            self.stats.setpoints_rejected += 1
            return
        self.stats.setpoints_accepted += 1
        now = self._now_s
        gap = 1.0 / self.config.offboard_min_rate_hz
        if self._last_setpoint_s is None or now - self._last_setpoint_s > gap:
            self._stream_start_s = now
        self._last_setpoint_s = now
        self._setpoint = sp

    def _parse_setpoint(self, msg) -> _Setpoint | None:
        frame = msg.coordinate_frame
        mask = msg.type_mask
        if frame not in (FRAME_LOCAL_NED, FRAME_BODY_NED):
            _log.debug("setpoint rejected: frame %d (PX4 accepts 1 and 8)", frame)
            return None
        if (mask & MASK_ACCELERATION) != MASK_ACCELERATION or (mask & MASK_FORCE):
            _log.debug("setpoint rejected: acceleration/force setpoints not implemented (mask %d)", mask)
            return None
        pos_bits, vel_bits = mask & MASK_POSITION, mask & MASK_VELOCITY
        if pos_bits not in (0, MASK_POSITION) or vel_bits not in (0, MASK_VELOCITY):
            _log.debug("setpoint rejected: partial position/velocity masks (mask %d)", mask)
            return None
        use_pos, use_vel = pos_bits == 0, vel_bits == 0
        use_yaw, use_yaw_rate = not (mask & MASK_YAW), not (mask & MASK_YAW_RATE)
        if not (use_pos or use_vel):
            return None
        if use_pos and frame != FRAME_LOCAL_NED:
            return None
        if use_yaw and frame != FRAME_LOCAL_NED:
            return None
        used = []
        if use_pos:
            used += [msg.x, msg.y, msg.z]
        if use_vel:
            used += [msg.vx, msg.vy, msg.vz]
        if use_yaw:
            used.append(msg.yaw)
        if use_yaw_rate:
            used.append(msg.yaw_rate)
        if not all(math.isfinite(v) for v in used):
            return None
        velocity = None
        if use_vel:
            v = np.array([msg.vx, msg.vy, msg.vz])
            # frame 8: x forward, y right, z down in the heading frame -> FLU heading frame
            velocity = tuple(frd_to_flu(v).tolist()) if frame == FRAME_BODY_NED else tuple(
                ned_to_enu(v).tolist())
        position = None
        if use_pos:
            position = tuple((self._home_enu_m + ned_to_enu(np.array([msg.x, msg.y, msg.z]))).tolist())
        yaw = float(yaw_ned_to_enu(msg.yaw)) if use_yaw else None
        yaw_rate = float(yaw_rate_frd_to_flu(msg.yaw_rate)) if (use_yaw_rate and not use_yaw) else None
        return _Setpoint(frame, velocity, position, yaw, yaw_rate)

    def _offboard_stream_ok(self) -> bool:
        if self._last_setpoint_s is None or self._stream_start_s is None:
            return False
        now = self._now_s
        return (now - self._last_setpoint_s <= 1.0 / self.config.offboard_min_rate_hz
                and now - self._stream_start_s >= self.config.offboard_stream_required_s - 1e-9)

    # ------------------------------------------------------------------ commands
    def _handle_command(self, msg: _Command) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        self.stats.commands_received += 1
        cmd = msg.command
        handler = {
            mavlink.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            mavlink.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }.get(cmd)
        result = mavlink.MAV_RESULT_UNSUPPORTED if handler is None else handler(msg)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            self.stats.commands_rejected += 1
        _log.debug("autopilot %d: command %d -> result %d", self.config.instance, cmd, result)
        self._mav.command_ack_send(cmd, result, 0, 0, msg.src_system, msg.src_component)

    def _cmd_arm_disarm(self, msg) -> int:
        if msg.param1 == 1.0:
            if not self._armed:
                if self._landed != LandedState.ON_GROUND:
                    return mavlink.MAV_RESULT_DENIED
                self._arm()
            return mavlink.MAV_RESULT_ACCEPTED
        if msg.param1 == 0.0:
            # unused params are NaN from MAVSDK (MAVLink allows NaN or 0): int(NaN) raises
            force = math.isfinite(msg.param2) and int(msg.param2) == ARM_FORCE_MAGIC
            if self._armed and self._landed != LandedState.ON_GROUND and not force:
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                return mavlink.MAV_RESULT_DENIED
            self._disarm("command")
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    def _cmd_set_mode(self, msg) -> int:
        if not (math.isfinite(msg.param1)
                and int(msg.param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return mavlink.MAV_RESULT_UNSUPPORTED
        if not (math.isfinite(msg.param2) and math.isfinite(msg.param3)):
            return mavlink.MAV_RESULT_DENIED
        mode = FlightMode.from_px4(int(msg.param2), int(msg.param3))
        if mode is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        return self._request_mode(mode)

    def _cmd_takeoff(self, msg) -> int:
        """PX4 semantics: param7 is the altitude above mean sea level (home is at
        ``home_amsl_m``); NaN takes off to MIS_TAKEOFF_ALT above home."""
        alt_amsl = msg.param7
        if math.isnan(alt_amsl):
            rel = self.config.takeoff_altitude_m
        elif math.isfinite(alt_amsl):
            rel = alt_amsl - self.config.home_amsl_m
        else:
            return mavlink.MAV_RESULT_DENIED
        if rel < self.config.in_air_height_m:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL,
                             f"Takeoff denied: {alt_amsl:.1f} m AMSL is not above home")
            return mavlink.MAV_RESULT_DENIED
        if not self._armed:
            self._statustext(mavlink.MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed")
            return mavlink.MAV_RESULT_DENIED
        self._enter_takeoff(rel)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_land(self, msg) -> int:
        return self._request_mode(FlightMode.LAND)

    def _cmd_set_message_interval(self, msg) -> int:
        msg_id = int(msg.param1) if math.isfinite(msg.param1) else -1
        if msg_id not in self._streams:
            return mavlink.MAV_RESULT_DENIED
        interval_us = msg.param2
        if not math.isfinite(interval_us):
            return mavlink.MAV_RESULT_DENIED
        if interval_us == -1:
            self._streams[msg_id][0] = None
        elif interval_us == 0:
            hz = self._default_rates()[msg_id]
            self._streams[msg_id][0] = 1.0 / hz if hz > 0 else None
        elif interval_us > 0:
            self._streams[msg_id][0] = interval_us * 1e-6
        else:
            return mavlink.MAV_RESULT_DENIED
        self._streams[msg_id][1] = self._now_s
        self._next_telemetry_s = self._now_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, msg) -> int:
        msg_id = int(msg.param1) if math.isfinite(msg.param1) else -1
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send_autopilot_version()
            return mavlink.MAV_RESULT_ACCEPTED
        if msg_id not in self._streams:
            return mavlink.MAV_RESULT_UNSUPPORTED
        self._send_stream(msg_id)
        return mavlink.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, msg) -> int:
        self._send_autopilot_version()
        return mavlink.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ state machine
    def _arm(self) -> None:
        self._armed = True
        self._controller.reset()
        _log.info("autopilot %d: armed", self.config.instance)

    def _disarm(self, why: str) -> None:
        if self._armed:
            _log.info("autopilot %d: disarmed (%s)", self.config.instance, why)
        self._armed = False
        self._landed_since_s = None
        self._controller.reset()

    def _request_mode(self, mode: FlightMode) -> int:
        if mode == FlightMode.OFFBOARD:
            if not self._offboard_stream_ok():
                self._statustext(mavlink.MAV_SEVERITY_CRITICAL,
                                 "Switching to Offboard is currently not available")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_mode(FlightMode.OFFBOARD)
        elif mode == FlightMode.TAKEOFF:
            if not self._armed:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self._enter_takeoff(self.config.takeoff_altitude_m)
        else:
            self._set_mode(mode)
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_mode(self, mode: FlightMode) -> None:
        if mode != self._mode:
            _log.info("autopilot %d: mode %s -> %s", self.config.instance, self._mode.name, mode.name)
        st = self._state()
        if mode == FlightMode.HOLD or mode == FlightMode.LAND:
            self._hold_enu_m = st.position_enu_m.copy()
            self._hold_yaw_rad = st.yaw_rad
        if mode == FlightMode.OFFBOARD and self._mode != FlightMode.OFFBOARD:
            self._controller.reset(st.yaw_rad)
        self._mode = mode

    def _enter_takeoff(self, altitude_m: float) -> None:
        st = self._state()
        self._takeoff_target_enu_m = np.array(
            [st.position_enu_m[0], st.position_enu_m[1], self._home_enu_m[2] + altitude_m])
        self._hold_yaw_rad = st.yaw_rad
        if self._mode != FlightMode.TAKEOFF:
            _log.info("autopilot %d: mode %s -> TAKEOFF (%.2f m)", self.config.instance,
                      self._mode.name, altitude_m)
        self._mode = FlightMode.TAKEOFF

    def _supervise(self) -> None:
        now = self._now_s
        if (self._mode == FlightMode.OFFBOARD and self._last_setpoint_s is not None
                and now - self._last_setpoint_s > self.config.offboard_loss_timeout_s):
            self.stats.offboard_losses += 1
            _log.warning("autopilot %d: offboard setpoints lost for %.2f s -> HOLD",
                         self.config.instance, now - self._last_setpoint_s)
            self._statustext(mavlink.MAV_SEVERITY_WARNING, "Failsafe: offboard lost, holding")
            self._set_mode(FlightMode.HOLD)
        if (self._armed and self._landed == LandedState.ON_GROUND and self._landed_since_s is not None
                and now - self._landed_since_s >= self.config.disarm_after_land_s
                and not self._wants_takeoff()):
            self._disarm("auto-disarm after landing")

    def _wants_takeoff(self) -> bool:
        if self._mode == FlightMode.TAKEOFF:
            return True
        if self._mode == FlightMode.OFFBOARD and self._setpoint is not None:
            sp = self._setpoint
            if sp.position_enu_m is not None:
                return sp.position_enu_m[2] > self._home_enu_m[2] + self.config.in_air_height_m
            return sp.climbs
        return False

    # ------------------------------------------------------------------ control
    def _control(self, dt: float) -> None:
        world, i = self._world, self._index
        if not self._armed:
            world.set_motor_thrusts_n(i, [0.0] * 4)
            return
        st = self._state()
        if self._landed == LandedState.ON_GROUND:
            if not self._wants_takeoff():
                idle = self.config.airframe.motor_idle_thrust_n
                world.set_motor_thrusts_n(i, [idle] * 4)
                self._controller.reset(st.yaw_rad)
                self._last_output = None
                return
            self._landed = LandedState.TAKEOFF
            self._landed_since_s = None
        out = self._fly(st, dt)
        world.set_motor_thrusts_n(i, out.motor_thrusts_n)
        self._last_output = out
        self._update_landed_state(st, out)

    def _fly(self, st: VehicleState, dt: float) -> ControlOutput:
        ctrl = self._controller
        mode = self._mode
        if mode == FlightMode.TAKEOFF:
            return ctrl.update_position(st, self._takeoff_target_enu_m, dt, yaw_sp_rad=self._hold_yaw_rad,
                                        max_climb_m_s=self.config.takeoff_speed_m_s)
        if mode == FlightMode.LAND:
            hold = self._hold_enu_m if self._hold_enu_m is not None else st.position_enu_m
            v = ctrl.position_to_velocity(st, np.array([hold[0], hold[1], st.position_enu_m[2]]))
            v[2] = -self.config.land_speed_m_s
            return ctrl.update_velocity(st, v, dt, yaw_sp_rad=self._hold_yaw_rad)
        if mode == FlightMode.OFFBOARD and self._setpoint is not None:
            return self._fly_offboard(st, dt, self._setpoint)
        if self._hold_enu_m is None:
            self._hold_enu_m = st.position_enu_m.copy()
            self._hold_yaw_rad = st.yaw_rad
        return ctrl.update_position(st, self._hold_enu_m, dt, yaw_sp_rad=self._hold_yaw_rad)

    def _fly_offboard(self, st: VehicleState, dt: float, sp: _Setpoint) -> ControlOutput:
        ctrl = self._controller
        yaw_rate = sp.yaw_rate_flu_rad_s if sp.yaw_rate_flu_rad_s is not None else 0.0
        if sp.position_enu_m is not None:
            v = ctrl.position_to_velocity(st, np.array(sp.position_enu_m),
                                          velocity_ff_enu_m_s=None if sp.velocity_m_s is None
                                          else np.array(sp.velocity_m_s))
            return ctrl.update_velocity(st, v, dt, yaw_rate_sp_rad_s=yaw_rate, yaw_sp_rad=sp.yaw_enu_rad)
        vx, vy, vz = sp.velocity_m_s
        accel_ff = None
        if sp.frame == FRAME_BODY_NED:
            # heading frame -> world, rotated by the (integrated) yaw setpoint
            psi = ctrl.yaw_sp_rad if ctrl.yaw_sp_rad is not None else st.yaw_rad
            c, s = math.cos(psi), math.sin(psi)
            wx, wy = c * vx - s * vy, s * vx + c * vy
            v_world = (wx, wy, vz)
            # d/dt of a vector rotating with the heading at yaw_rate: yaw_rate * e_z x v
            accel_ff = (-yaw_rate * wy, yaw_rate * wx, 0.0)
        else:
            v_world = (vx, vy, vz)
        return ctrl.update_velocity(st, v_world, dt, yaw_rate_sp_rad_s=yaw_rate,
                                    yaw_sp_rad=sp.yaw_enu_rad, accel_ff_enu_m_s2=accel_ff)

    def _update_landed_state(self, st: VehicleState, out: ControlOutput) -> None:
        now = self._now_s
        height = float(st.position_enu_m[2] - self._home_enu_m[2])
        if self._landed == LandedState.TAKEOFF:
            if self._mode == FlightMode.TAKEOFF:
                target = self._takeoff_target_enu_m[2]
                if abs(st.position_enu_m[2] - target) < 0.1 and abs(st.velocity_enu_m_s[2]) < 0.2:
                    self._landed = LandedState.IN_AIR
                    _log.info("autopilot %d: takeoff complete at %.2f m", self.config.instance, height)
                    self._set_mode(FlightMode.HOLD)
                    self._hold_enu_m = self._takeoff_target_enu_m.copy()   # PX4 loiters at the target
            elif height > self.config.in_air_height_m:
                self._landed = LandedState.IN_AIR
            return
        if self._mode == FlightMode.LAND:
            self._landed = LandedState.LANDING
        elif self._landed == LandedState.LANDING:
            self._landed = LandedState.IN_AIR
        weight = self.config.airframe.mass_kg * GRAVITY_M_S2
        vx, vy, vz = st.velocity_enu_m_s.tolist()
        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        if (speed < self.config.land_detect_speed_m_s
                and out.collective_thrust_n < self.config.land_detect_thrust_fraction * weight):
            if self._land_candidate_since_s is None:
                self._land_candidate_since_s = now
            elif now - self._land_candidate_since_s >= self.config.land_detect_time_s:
                _log.info("autopilot %d: landed (height %.2f m above home)", self.config.instance, height)
                self._landed = LandedState.ON_GROUND
                self._landed_since_s = now
                self._land_candidate_since_s = None
                self._controller.reset(st.yaw_rad)
        else:
            self._land_candidate_since_s = None

    # ------------------------------------------------------------------ telemetry
    def _default_rates(self) -> dict[int, float]:
        c = self.config
        return {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: c.heartbeat_hz,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: c.sys_status_hz,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: c.attitude_hz,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: c.local_position_hz,
            mavlink.MAVLINK_MSG_ID_ODOMETRY: c.odometry_hz,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: c.extended_sys_state_hz,
            mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: c.position_target_hz,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: c.global_position_hz,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: c.home_position_hz,
        }

    def _send_due_telemetry(self) -> None:
        now = self._now_s
        if now + 1e-9 < self._next_telemetry_s:
            return
        next_any = math.inf
        for msg_id, stream in self._streams.items():
            interval, due = stream
            if interval is None:
                continue
            if now + 1e-9 >= due:
                self._send_stream(msg_id)
                due += interval
                due = stream[1] = due if due > now else now + interval
            next_any = min(next_any, due)
        self._next_telemetry_s = next_any

    def _time_boot_ms(self) -> int:
        return int(round((self._now_s - self._boot_time_s) * 1000.0)) & 0xFFFFFFFF

    def _send_stream(self, msg_id: int) -> None:
        mav = self._mav
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            base = (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
                    | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED)
            if self._armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if self._armed else mavlink.MAV_STATE_STANDBY
            mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                               self.custom_mode, status)
        elif msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            tm = self._telemetry()
            mav.attitude_send(self._time_boot_ms(), *tm.euler_rad, *tm.rates_frd)
        elif msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            tm = self._telemetry()
            mav.local_position_ned_send(self._time_boot_ms(), *tm.position_ned, *tm.velocity_ned)
        elif msg_id == mavlink.MAVLINK_MSG_ID_ODOMETRY:
            tm = self._telemetry()
            unknown = [math.nan] + [0.0] * 20   # MAVLink: NaN in the first element = unknown
            time_us = int(round((self._now_s - self._boot_time_s) * 1e6))
            mav.odometry_send(time_us, FRAME_LOCAL_NED, FRAME_BODY_FRD,
                              *tm.position_ned, tm.quaternion_ned_frd, *tm.velocity_body_frd,
                              *tm.rates_frd, unknown, unknown, 0,
                              mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)
        elif msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, int(self._landed))
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                       | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                       | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                       | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                       | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                       | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                       # PX4 reports its GNSS and the pre-arm checks here too; MAVSDK's
                       # health (is_global/local_position_ok, is_armable) reads these bits
                       # and its examples wait for them.  Position is ground truth and no
                       # pre-arm check can fail in the simulation: always present and healthy.
                       | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
            mav.sys_status_send(sensors, sensors, sensors, 0, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            self._send_global_position(self._telemetry())
        elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home_position()
        elif msg_id == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            out = self._last_output
            if self._mode != FlightMode.OFFBOARD or out is None:
                return
            vx, vy, vz = enu_to_ned(np.array(out.velocity_sp_enu_m_s)).tolist()
            mask = MASK_POSITION | MASK_ACCELERATION | MASK_YAW_RATE
            mav.position_target_local_ned_send(self._time_boot_ms(), FRAME_LOCAL_NED, mask,
                                               0.0, 0.0, 0.0, vx, vy, vz, 0.0, 0.0, 0.0,
                                               float(yaw_enu_to_ned(out.yaw_sp_rad)), 0.0)

    def _geodetic(self, north_m: float, east_m: float) -> tuple[int, int]:
        """lat, lon in degE7 of a local NED offset from home (flat earth, R = 6371 km:
        metre-level accuracy over a few km, all a SITL field needs)."""
        c = self.config
        lat = c.home_lat_deg + math.degrees(north_m / _EARTH_RADIUS_M)
        lon = c.home_lon_deg + math.degrees(east_m / (_EARTH_RADIUS_M * math.cos(math.radians(c.home_lat_deg))))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    def _send_global_position(self, tm: _Telemetry) -> None:
        n, e, d = tm.position_ned
        vn, ve, vd = tm.velocity_ned
        lat, lon = self._geodetic(n, e)
        amsl = self.config.home_amsl_m - d
        hdg = math.degrees(tm.euler_rad[2]) % 360.0
        self._mav.global_position_int_send(
            self._time_boot_ms(), lat, lon, int(round(amsl * 1000)), int(round(-d * 1000)),
            _cm_s(vn), _cm_s(ve), _cm_s(vd), int(hdg * 100) % 36000)

    def _send_home_position(self) -> None:
        lat, lon = self._geodetic(0.0, 0.0)
        self._mav.home_position_send(lat, lon, int(round(self.config.home_amsl_m * 1000)),
                                     0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                     int(round((self._now_s - self._boot_time_s) * 1e6)))

    def _send_autopilot_version(self) -> None:
        caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
        version = (1 << 24) | (14 << 16) | (0 << 8) | 0xFF   # "1.14.0 release", PX4's encoding
        self._mav.autopilot_version_send(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0,
                                         self.config.system_id)

    def _statustext(self, severity: int, text: str) -> None:
        self._mav.statustext_send(severity, text.encode("ascii", "replace")[:50])

    # ------------------------------------------------------------------ transport
    def _send_datagram(self, buf: bytes) -> None:
        if self._sock is None:
            return
        try:
            self._sock.sendto(buf, self._remote)
            self.stats.messages_sent += 1
        except OSError as exc:
            self.stats.send_errors += 1
            _log.debug("autopilot %d: send error %s", self.config.instance, exc)
