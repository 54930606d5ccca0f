"""The vehicle link: one MAVLink connection to one flight controller (PX4 or ArduPilot).

Public API (what the planner daemon and the simulator use)
----------------------------------------------------------
``LinkConfig`` (frozen)
    Connection string, target system/component, our ids, timeouts, telemetry rates, .tlog
    path, signing.  ``LinkConfig.px4_sitl(k)`` gives PX4 SITL instance ``k``:
    ``udpin:127.0.0.1:14540+k``, target system ``k+1`` (robot 1 of the paper, the leader,
    is instance 0).
``VehicleLink(config, clock=time.monotonic)``
    ``connect()`` / ``close()`` (or ``with``); ``wait_heartbeat(timeout_s) -> VehicleInfo``;
    ``request_telemetry()``; ``arm()``, ``disarm()``, ``set_mode(name)``, ``takeoff(alt_m)``,
    ``land()``, ``engage_offboard(streamer)`` (each returns a ``CommandResult`` or raises
    ``CommandError``); ``telemetry() -> TelemetrySnapshot``; ``wait_telemetry(pred, t)``;
    ``stats() -> LinkStats``.
``SetpointStreamer(link, config=StreamerConfig(), source=None)``
    ``update(vel_body_flu_m_s, yaw_rate_flu_rad_s, stamp_s)``, ``start()``, ``stop()``,
    ``status``.  Sends SET_POSITION_TARGET_LOCAL_NED, frame 8 (BODY_NED), type_mask 1479.
``SetpointSource``
    The thread-safe holder the planner writes and the streamer reads.

Conventions
-----------
- "Body" velocity is the paper's body frame: yaw-aligned (heading) frame, FLU, which is
  exactly what MAV_FRAME_BODY_NED means for velocity (rotated by yaw only, z down) after the
  FLU -> FRD flip of :mod:`flight.frames`.  Telemetry velocity is reported in the same frame.
- Yaw rate is the rate of the yaw angle, counter-clockwise positive (FLU).
- ``clock`` (default :func:`time.monotonic`) stamps received data and measures ages and the
  setpoint deadline; it may be a simulator clock.  Waits and timeouts are wall time.
- No I/O happens before ``connect()``; ``close()`` joins every thread the link started.
- PX4 order: stream setpoints first, then switch to OFFBOARD, then arm.  ``set_mode`` refuses
  OFFBOARD unless a streamer of this link has been streaming for ``offboard_warmup_s``.
"""

from __future__ import annotations

import enum
import logging
import math
import select
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, TypeVar

import numpy as np

from flight import frames, protocol
from flight.protocol import Autopilot, LandedState, mavlink2
from flight.signing import SigningConfig, SigningStats, install_signing, load_key
from flight.tlog import TlogWriter
from flight.transport import Endpoint, Transport, open_transport, parse_connection_string

log = logging.getLogger(__name__)

__all__ = [
    "LinkConfig",
    "TelemetryLimits",
    "VehicleLink",
    "VehicleInfo",
    "CommandStatus",
    "CommandResult",
    "FlightError",
    "LinkTimeoutError",
    "CommandError",
    "OrderError",
    "Reading",
    "Attitude",
    "LandedState",
    "TelemetrySnapshot",
    "LinkStats",
    "RX_REJECT_REASONS",
    "StreamerConfig",
    "StreamStatus",
    "Setpoint",
    "SetpointSource",
    "SetpointStreamer",
    "LOCKSTEP_MARKER_NAME",
    "ReceiveMonitor",
    "TickedCommand",
    "TickedOffboardEngagement",
    "lockstep_marker",
    "parse_lockstep_marker",
    "velocity_setpoint_message",
]

T = TypeVar("T")

#: Telemetry requested by default with SET_MESSAGE_INTERVAL: (message id, rate Hz).
DEFAULT_TELEMETRY_RATES_HZ: tuple[tuple[int, float], ...] = (
    (mavlink2.MAVLINK_MSG_ID_ATTITUDE, 50.0),
    (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50.0),
    (mavlink2.MAVLINK_MSG_ID_ODOMETRY, 50.0),
    (mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
    (mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0),
)


# --- errors and results --------------------------------------------------------------------
class FlightError(RuntimeError):
    """Base of the link's run-time failures (no vehicle, refused command, wrong order)."""


class LinkTimeoutError(FlightError):
    """Nothing (or not the awaited thing) arrived from the vehicle in time."""


class OrderError(FlightError):
    """A command issued in an order the autopilot would refuse (e.g. OFFBOARD before stream)."""


class CommandStatus(enum.Enum):
    """Outcome of a COMMAND_LONG (MAV_RESULT names, plus NO_ACK)."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    NO_ACK = -1

    @classmethod
    def from_result(cls, result: int) -> "CommandStatus":
        try:
            return cls(int(result))
        except ValueError:
            return cls.FAILED


@dataclass(frozen=True)
class CommandResult:
    """What happened to one command.

    Attributes
    ----------
    command : int
        MAV_CMD number.
    name : str
        What we asked for, in words (e.g. ``"set mode OFFBOARD"``).
    status : CommandStatus
    attempts : int
        How many times it was sent.
    elapsed_s : float
        Wall time from first send to the final answer (or giving up).
    """

    command: int
    name: str
    status: CommandStatus
    attempts: int
    elapsed_s: float

    @property
    def ok(self) -> bool:
        """True if the vehicle accepted the command."""
        return self.status is CommandStatus.ACCEPTED


class CommandError(FlightError):
    """A command was refused or never acknowledged; ``result`` tells which and how often."""

    def __init__(self, result: CommandResult, detail: str = "") -> None:
        self.result = result
        if result.status is CommandStatus.NO_ACK:
            text = (f"{result.name}: no COMMAND_ACK after {result.attempts} attempt(s) "
                    f"in {result.elapsed_s:.1f} s")
        else:
            text = (f"{result.name}: refused by the vehicle ({result.status.name}) after "
                    f"{result.attempts} attempt(s)")
        super().__init__(text + (f"; {detail}" if detail else ""))


# --- configuration -------------------------------------------------------------------------
@dataclass(frozen=True)
class TelemetryLimits:
    """What a multirotor's telemetry can physically say; a finite value outside is refused
    and counted (``implausible``) like a non-finite one, and never reaches the estimator.

    These are bounds of physics and of the sensors, not of any flight envelope: a CRC-valid
    frame on an unsigned link can carry any float, and 1e38 m/s is not a measurement.

    Attributes
    ----------
    max_speed_m_s : float
        Largest velocity norm accepted (100 m/s: beyond the fastest racing multirotors).
    max_angular_rate_rad_s : float
        Largest body or yaw-angle rate accepted (35 rad/s: the 2000 deg/s full scale of the
        usual MEMS gyros; the derived yaw-angle rate, which grows without bound near pitch
        +-90 deg, is held to the same bound).
    home_amsl_m : (low, high)
        Accepted home altitude above mean sea level (GLOBAL_POSITION_INT alt - relative_alt):
        from below the Dead Sea shore to far above any airfield.
    angle_slack_rad : float
        ATTITUDE angles may exceed their MAVLink ranges (roll, yaw in [-pi, pi], pitch in
        [-pi/2, pi/2]) by this much: float32 rounding of pi.
    """

    max_speed_m_s: float = 100.0
    max_angular_rate_rad_s: float = 35.0
    home_amsl_m: tuple[float, float] = (-1000.0, 10000.0)
    angle_slack_rad: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("max_speed_m_s", "max_angular_rate_rad_s", "angle_slack_rad"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        lo, hi = self.home_amsl_m
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"home_amsl_m must be finite with low < high, got {self.home_amsl_m}")

    def attitude_ok(self, roll_rad: float, pitch_rad: float, yaw_rad: float) -> bool:
        e = self.angle_slack_rad
        return (abs(roll_rad) <= math.pi + e and abs(pitch_rad) <= math.pi / 2 + e
                and abs(yaw_rad) <= math.pi + e)

    def rate_ok(self, *rates_rad_s: float) -> bool:
        return all(abs(r) <= self.max_angular_rate_rad_s for r in rates_rad_s)

    def speed_ok(self, v_m_s) -> bool:
        return math.sqrt(sum(float(x) * float(x) for x in v_m_s)) <= self.max_speed_m_s

    def home_ok(self, amsl_m: float) -> bool:
        return self.home_amsl_m[0] <= amsl_m <= self.home_amsl_m[1]


@dataclass(frozen=True)
class LinkConfig:
    """How to reach one vehicle.

    Attributes
    ----------
    connection : str
        pymavlink-style connection string (see :mod:`flight.transport`).
    target_system : int
        The vehicle's MAVLink system id (PX4 SITL instance k: k + 1).
    target_component : int or None
        The autopilot's component id; None learns it from the first vehicle heartbeat.
    source_system : int or None
        Our system id; None uses ``target_system`` (an onboard computer is part of the
        vehicle's system).
    source_component : int
        Our component id: 191, MAV_COMP_ID_ONBOARD_COMPUTER.
    heartbeat_hz : float
        Our heartbeat rate (1 Hz, the MAVLink convention).
    link_timeout_s : float
        The link counts as alive while the vehicle's last heartbeat is younger than this
        (3 missed 1 Hz heartbeats).
    ack_timeout_s : float
        Wait for COMMAND_ACK per attempt.
    command_retries : int
        Resends after the first attempt when no ACK (or TEMPORARILY_REJECTED) comes back.
    offboard_warmup_s : float
        PX4 wants setpoints streaming for about 1 s before it accepts OFFBOARD.
    telemetry_rates_hz : tuple of (message id, Hz)
        What :meth:`VehicleLink.request_telemetry` asks for.
    tlog_path : pathlib.Path or None
        Record everything sent and received to this .tlog.
    signing : SigningConfig or None
        MAVLink 2 signing; None (default) sends and accepts unsigned packets.
    limits : TelemetryLimits
        Plausibility bounds of received telemetry.
    """

    connection: str = f"udpin:127.0.0.1:{protocol.PX4_SITL_ONBOARD_PORT_BASE}"
    target_system: int = 1
    target_component: int | None = None
    source_system: int | None = None
    source_component: int = protocol.ONBOARD_COMPONENT_ID
    heartbeat_hz: float = 1.0
    link_timeout_s: float = 3.0
    ack_timeout_s: float = 1.0
    command_retries: int = 2
    offboard_warmup_s: float = 1.0
    telemetry_rates_hz: tuple[tuple[int, float], ...] = DEFAULT_TELEMETRY_RATES_HZ
    tlog_path: Path | None = None
    signing: SigningConfig | None = None
    limits: TelemetryLimits = TelemetryLimits()

    def __post_init__(self) -> None:
        parse_connection_string(self.connection)
        if not isinstance(self.limits, TelemetryLimits):
            raise ValueError(f"limits must be a TelemetryLimits, got {type(self.limits).__name__}")
        for name in ("target_system", "source_component"):
            v = getattr(self, name)
            if not 1 <= int(v) <= 255:
                raise ValueError(f"{name} must be in 1..255, got {v}")
        for name in ("target_component", "source_system"):
            v = getattr(self, name)
            if v is not None and not 1 <= int(v) <= 255:
                raise ValueError(f"{name} must be in 1..255 or None, got {v}")
        for name in ("heartbeat_hz", "link_timeout_s", "ack_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v}")
        if self.command_retries < 0:
            raise ValueError(f"command_retries must be >= 0, got {self.command_retries}")
        if not (math.isfinite(self.offboard_warmup_s) and self.offboard_warmup_s >= 0):
            raise ValueError(f"offboard_warmup_s must be >= 0, got {self.offboard_warmup_s}")
        for msg_id, rate in self.telemetry_rates_hz:
            if not (math.isfinite(rate) and rate > 0):
                raise ValueError(f"telemetry rate for message {msg_id} must be > 0, got {rate}")
        if self.tlog_path is not None:
            object.__setattr__(self, "tlog_path", Path(self.tlog_path))

    @classmethod
    def px4_sitl(cls, instance: int = 0, **overrides) -> "LinkConfig":
        """PX4 SITL defaults for instance ``k``: ``udpin:127.0.0.1:14540+k``, system ``k+1``."""
        if not 0 <= int(instance) <= 254:
            raise ValueError(f"PX4 SITL instance must be in 0..254, got {instance}")
        k = int(instance)
        params = dict(connection=f"udpin:127.0.0.1:{protocol.PX4_SITL_ONBOARD_PORT_BASE + k}",
                      target_system=protocol.px4_sitl_system_id(k))
        params.update(overrides)
        return cls(**params)

    @property
    def endpoint(self) -> Endpoint:
        """The parsed connection string."""
        return parse_connection_string(self.connection)


# --- telemetry -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Reading(Generic[T]):
    """A telemetry value and how old it is (``age_s`` is ``inf`` if never received)."""

    value: T | None
    age_s: float

    def fresh(self, max_age_s: float) -> bool:
        """True if a value exists and is younger than ``max_age_s``."""
        return self.value is not None and self.age_s <= max_age_s


@dataclass(frozen=True)
class Attitude:
    """Attitude as MAVLink reports it (Z-Y-X Euler, FRD body in NED world), radians."""

    roll_rad: float
    pitch_rad: float
    yaw_ned_rad: float

    @property
    def yaw_enu_rad(self) -> float:
        """Heading in the paper's convention (from east, counter-clockwise)."""
        return float(frames.yaw_ned_to_enu(self.yaw_ned_rad))


@dataclass(frozen=True)
class TelemetrySnapshot:
    """The vehicle state the planner uses, each value with its age at ``stamp_s``.

    Attributes
    ----------
    stamp_s : float
        Link clock time of the snapshot.
    vel_body_flu_m_s : Reading of tuple(3)
        Own velocity in the yaw-aligned body frame, FLU, m/s.
    yaw_rate_flu_rad_s : Reading of float
        Yaw-angle rate, counter-clockwise positive, rad/s.
    attitude : Reading of Attitude
    armed : Reading of bool
    mode : Reading of str
        Mode name for the flavour (e.g. ``"OFFBOARD"``, ``"GUIDED"``).
    landed_state : Reading of LandedState
    link_alive : bool
        A vehicle heartbeat arrived within ``link_timeout_s``.
    heartbeat_age_s : float
    """

    stamp_s: float
    vel_body_flu_m_s: Reading[tuple[float, float, float]]
    yaw_rate_flu_rad_s: Reading[float]
    attitude: Reading[Attitude]
    armed: Reading[bool]
    mode: Reading[str]
    landed_state: Reading[LandedState]
    link_alive: bool
    heartbeat_age_s: float
    #: LOCAL_POSITION_NED x, y, z (m, NED, origin at the autopilot's home: z = -height)
    pos_local_ned_m: Reading[tuple[float, float, float]] = Reading(None, math.inf)


@dataclass(frozen=True)
class VehicleInfo:
    """Who answered: from the vehicle's heartbeat."""

    system_id: int
    component_id: int
    autopilot: Autopilot
    vehicle_type: int
    mavlink_version: int


#: Why the receive path refused a decoded packet or bytes (keys of ``LinkStats.rejected``).
RX_REJECT_REASONS = (
    "unknown_message",        # a message id the dialect lacks: pymavlink checks neither its
                              # CRC nor its signature, so it is never handled nor recorded
    "non_finite",             # NaN/inf in a telemetry field we use, or in a value derived from it
    "implausible",            # a finite value outside TelemetryLimits (1e38 m/s, a 90 rad/s yaw rate)
    "bad_value",              # ODOMETRY with an unusable quaternion or an unsupported frame
    "other_component",        # from the vehicle's system but not its autopilot component
    "not_vehicle_heartbeat",  # a heartbeat of the vehicle's system that is not an autopilot's
    "truncated_datagram",     # a datagram ending in a partial frame (its bytes are dropped)
    "ack_overflow",           # more unclaimed COMMAND_ACKs than ACK_QUEUE_SIZE: oldest dropped
    "parser_error",           # the MAVLink codec raised (never seen; guarded all the same)
    "handler_error",          # a message handler raised (a bug; logged with its traceback)
)

#: Unclaimed COMMAND_ACKs kept for a command in flight; beyond this the oldest is dropped.
ACK_QUEUE_SIZE = 32


@dataclass(frozen=True)
class LinkStats:
    """Traffic counters.

    ``bad_packets`` counts what the codec could not decode (bad CRC, bad prefix, unknown
    message, failed or missing signature: ``signing`` says which); ``ignored_other_system``
    traffic of other system ids; ``rejected`` the decoded packets (or datagram bytes) the
    receive path refused, per reason of :data:`RX_REJECT_REASONS` (absent reasons are 0).
    """

    packets_sent: int
    packets_received: int
    bad_packets: int
    ignored_other_system: int
    signing: SigningStats | None
    rejected: dict[str, int] = field(default_factory=dict)


def _finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


class _Slot:
    __slots__ = ("value", "stamp")

    def __init__(self) -> None:
        self.value = None
        self.stamp = -math.inf

    def set(self, value, stamp: float) -> None:
        self.value, self.stamp = value, stamp

    def reading(self, now: float) -> Reading:
        if self.value is None:
            return Reading(None, math.inf)
        return Reading(self.value, max(now - self.stamp, 0.0))


def velocity_setpoint_message(time_boot_ms: int, target_system: int, target_component: int,
                              vel_body_flu_m_s, yaw_rate_flu_rad_s: float):
    """Build the body-velocity setpoint (pure; no I/O).

    SET_POSITION_TARGET_LOCAL_NED with frame 8 (BODY_NED: velocity rotated by yaw only, z
    down) and type_mask 1479 (velocity + yaw rate only): accepted by PX4 and ArduCopter
    alike, and what MAVSDK's VelocityBodyYawspeed sends.  FLU inputs are flipped to FRD and
    the counter-clockwise yaw rate to clockwise here, and nowhere else.
    """
    v_frd = frames.flu_to_frd(vel_body_flu_m_s)
    if v_frd.shape != (3,):
        raise ValueError(f"vel_body_flu_m_s: need shape (3,), got {v_frd.shape}")
    w_frd = float(frames.yaw_rate_flu_to_frd(yaw_rate_flu_rad_s))
    return mavlink2.MAVLink_set_position_target_local_ned_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component,
        protocol.FRAME_BODY_NED, protocol.MASK_VELOCITY_YAW_RATE,
        0.0, 0.0, 0.0, float(v_frd[0]), float(v_frd[1]), float(v_frd[2]),
        0.0, 0.0, 0.0, 0.0, w_frd)


# --- the link ------------------------------------------------------------------------------
class VehicleLink:
    """A MAVLink connection to one vehicle (see the module docstring for the API).

    Parameters
    ----------
    config : LinkConfig
    clock : callable
        Returns seconds; stamps telemetry and setpoints (default :func:`time.monotonic`).
    """

    def __init__(self, config: LinkConfig, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.clock = clock
        self._transport: Transport | None = None
        self._mav = None
        self._tlog: TlogWriter | None = None
        self._signing_stats: SigningStats | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._send_lock = threading.Lock()
        self._command_lock = threading.Lock()
        self._cond = threading.Condition()
        self._acks: list = []
        self._boot_monotonic = 0.0
        self._target_component = config.target_component
        self._vehicle: VehicleInfo | None = None
        self._heartbeat = _Slot()
        self._armed = _Slot()
        self._mode = _Slot()
        self._attitude = _Slot()
        self._attitude_rates = None
        self._vel = _Slot()
        self._yaw_rate = _Slot()
        self._landed = _Slot()
        self._pos_ned = _Slot()
        self._home_amsl_m = _Slot()
        self._streamers: list[SetpointStreamer] = []
        self._packets_sent = 0
        self._packets_received = 0
        self._bad_packets = 0
        self._ignored_other = 0
        #: called with the transport in :meth:`connect`, before the receive thread starts
        #: (a lockstep harness's :class:`ReceiveMonitor` installs itself there)
        self.on_transport: Callable[[Transport], None] | None = None
        self._rejected: dict[str, int] = {}

    # -- lifecycle --
    @property
    def connected(self) -> bool:
        """True between :meth:`connect` and :meth:`close`."""
        return self._transport is not None

    @property
    def local_address(self) -> tuple[str, int] | None:
        """Where our socket is bound (useful with port 0)."""
        return None if self._transport is None else self._transport.local_address

    def connect(self) -> "VehicleLink":
        """Open the transport, the .tlog and signing; start the receive and heartbeat threads.

        Raises
        ------
        ValueError
            Bad configuration (connection string, key file, tlog path).
        OSError
            The socket or device cannot be opened.
        """
        if self._transport is not None:
            return self
        cfg = self.config
        key = load_key(cfg.signing.key_path) if cfg.signing is not None else None
        src_sys = cfg.source_system if cfg.source_system is not None else cfg.target_system
        mav = mavlink2.MAVLink(None, srcSystem=src_sys, srcComponent=cfg.source_component)
        mav.robust_parsing = True
        if key is not None:
            self._signing_stats = install_signing(
                mav, key, link_id=cfg.signing.link_id,
                accept_unsigned_msgids=cfg.signing.accept_unsigned_msgids)
        tlog = TlogWriter(cfg.tlog_path).open() if cfg.tlog_path is not None else None
        try:
            transport = open_transport(cfg.endpoint)
        except BaseException:
            if tlog is not None:
                tlog.close()
            raise
        self._mav, self._tlog, self._transport = mav, tlog, transport
        if self.on_transport is not None:   # before the receive thread starts
            self.on_transport(transport)
        self._boot_monotonic = time.monotonic()
        self._stop.clear()
        self._threads = [
            threading.Thread(target=self._receive_loop, name="mavlink-rx", daemon=True),
            threading.Thread(target=self._heartbeat_loop, name="mavlink-hb", daemon=True),
        ]
        for t in self._threads:
            t.start()
        log.info("link %s up (we are %d/%d, vehicle %d)", cfg.connection, src_sys,
                 cfg.source_component, cfg.target_system)
        return self

    def close(self) -> None:
        """Stop streamers and threads, close socket and .tlog.  Idempotent."""
        for s in list(self._streamers):
            s.stop()
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads = []
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None
        with self._cond:
            self._cond.notify_all()

    def __enter__(self) -> "VehicleLink":
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- sending --
    def _require_connected(self) -> None:
        if self._transport is None:
            raise FlightError("link is not connected: call connect() first")

    def send_message(self, msg) -> None:
        """Pack (and sign, if enabled) one pymavlink message and send it; it is recorded."""
        self._require_connected()
        with self._send_lock:
            buf = msg.pack(self._mav)
            self._mav.seq = (self._mav.seq + 1) % 256
            self._packets_sent += 1
            self._transport.send(buf)
            if self._tlog is not None:
                self._tlog.write(buf)

    def time_boot_ms(self) -> int:
        """Milliseconds since :meth:`connect` (uint32), for ``time_boot_ms`` fields."""
        return int((time.monotonic() - self._boot_monotonic) * 1000) & 0xFFFFFFFF

    def send_velocity_setpoint(self, vel_body_flu_m_s, yaw_rate_flu_rad_s: float) -> None:
        """Send one SET_POSITION_TARGET_LOCAL_NED: frame 8 (BODY_NED), type_mask 1479.

        Parameters
        ----------
        vel_body_flu_m_s : array-like, shape (3,)
            Velocity in the yaw-aligned body frame, FLU, m/s.
        yaw_rate_flu_rad_s : float
            Yaw rate, counter-clockwise positive, rad/s.
        """
        self.send_message(velocity_setpoint_message(
            self.time_boot_ms(), self.config.target_system, self._target_component or 1,
            vel_body_flu_m_s, yaw_rate_flu_rad_s))

    def _heartbeat_loop(self) -> None:
        period = 1.0 / self.config.heartbeat_hz
        msg = mavlink2.MAVLink_heartbeat_message(
            protocol.MAV_TYPE_ONBOARD_CONTROLLER, protocol.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink2.MAV_STATE_ACTIVE, 3)
        while not self._stop.is_set():
            try:
                self.send_message(msg)
            except FlightError:
                return
            except OSError as exc:
                log.warning("heartbeat send failed: %s", exc)
            self._stop.wait(period)

    # -- receiving --
    def _reject(self, reason: str, detail: str = "") -> None:
        with self._cond:  # an RLock: also taken by _handle and stats()
            n = self._rejected.get(reason, 0)
            self._rejected[reason] = n + 1
        # the first of each reason at WARNING, the rest at DEBUG: a flood cannot flood the log
        log.log(logging.WARNING if n == 0 else logging.DEBUG,
                "vehicle %d: rejected (%s) %s", self.config.target_system, reason, detail)

    def _receive_loop(self) -> None:
        transport, mav = self._transport, self._mav
        datagrams = transport.datagram
        while not self._stop.is_set():
            try:
                data = transport.recv(0.05)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                continue
            if not data:
                continue
            try:
                for m in protocol.parse_datagram(mav, data):
                    if m.get_type() == "BAD_DATA":
                        self._bad_packets += 1
                        continue
                    if isinstance(m, mavlink2.MAVLink_unknown):
                        # pymavlink returns an unknown message id before checking its CRC
                        # or its signature: nothing about it is verified
                        self._reject("unknown_message", m.get_type())
                        continue
                    try:
                        self._handle(m)
                    except Exception:  # a handler bug must not kill the link
                        self._reject("handler_error", m.get_type())
                        log.exception("error handling %s", m.get_type())
            except Exception:  # nor may a codec bug
                self._reject("parser_error", f"{len(data)} B datagram")
                log.exception("MAVLink codec failed on a %d B datagram", len(data))
                protocol.discard_partial_frame(mav)
                continue
            # A frame never spans UDP datagrams: a partial frame left at the end of one would
            # otherwise swallow the genuine packets at the start of the next.
            if datagrams:
                left = protocol.discard_partial_frame(mav)
                if left:
                    self._reject("truncated_datagram", f"{left} B of a partial frame dropped")
            else:
                protocol.compact_parser(mav)

    def _handle(self, msg) -> None:
        now = self.clock()
        self._packets_received += 1
        if self._tlog is not None:
            self._tlog.write(msg.get_msgbuf())
        if msg.get_srcSystem() != self.config.target_system:
            self._ignored_other += 1
            return
        # Only the vehicle's system (signed, when signing is on: else the codec gave BAD_DATA)
        # may choose where a udpin link replies.
        transport = self._transport
        if transport is not None:
            transport.accept_peer()
        mtype = msg.get_type()
        comp = msg.get_srcComponent()
        with self._cond:
            if mtype == "HEARTBEAT":
                self._on_heartbeat(msg, comp, now)
            elif self._target_component is not None and comp != self._target_component:
                self._reject("other_component", f"{mtype} from component {comp}")
            elif mtype == "COMMAND_ACK":
                if len(self._acks) >= ACK_QUEUE_SIZE:
                    del self._acks[0]
                    self._reject("ack_overflow", f"ACK of command {msg.command}")
                self._acks.append(msg)
            elif mtype == "ATTITUDE":
                self._on_attitude(msg, now)
            elif mtype == "LOCAL_POSITION_NED":
                att = self._attitude.value
                if not _finite(msg.vx, msg.vy, msg.vz):
                    self._reject("non_finite", "LOCAL_POSITION_NED velocity")
                elif att is not None:
                    v = frames.ned_to_heading_frd([msg.vx, msg.vy, msg.vz], att.yaw_ned_rad)
                    self._set_velocity(frames.frd_to_flu(v), now, mtype)
                if _finite(msg.x, msg.y, msg.z):
                    self._pos_ned.set((float(msg.x), float(msg.y), float(msg.z)), now)
                else:
                    self._reject("non_finite", "LOCAL_POSITION_NED position")
            elif mtype == "ODOMETRY":
                self._on_odometry(msg, now)
            elif mtype == "EXTENDED_SYS_STATE":
                try:
                    self._landed.set(LandedState(msg.landed_state), now)
                except ValueError:
                    self._landed.set(LandedState.UNDEFINED, now)
            elif mtype == "GLOBAL_POSITION_INT":
                home_amsl_m = (msg.alt - msg.relative_alt) / 1000.0
                if self.config.limits.home_ok(home_amsl_m):
                    self._home_amsl_m.set(home_amsl_m, now)
                else:
                    self._reject("implausible", f"GLOBAL_POSITION_INT home {home_amsl_m:.1f} m AMSL")
            self._cond.notify_all()

    def _on_heartbeat(self, msg, comp: int, now: float) -> None:
        if not protocol.is_vehicle_heartbeat(msg):
            self._reject("not_vehicle_heartbeat", f"type {msg.type} autopilot {msg.autopilot}")
            return
        if self._target_component is None:
            self._target_component = comp
            log.info("vehicle %d: autopilot component %d", msg.get_srcSystem(), comp)
        elif comp != self._target_component:
            self._reject("other_component", f"HEARTBEAT from component {comp}")
            return
        flavour = protocol.autopilot_from_heartbeat(msg.autopilot)
        if self._vehicle is None or self._vehicle.autopilot is not flavour:
            self._vehicle = VehicleInfo(msg.get_srcSystem(), comp, flavour, msg.type,
                                        msg.mavlink_version)
        self._heartbeat.set(True, now)
        self._armed.set(bool(msg.base_mode & protocol.MAV_MODE_FLAG_SAFETY_ARMED), now)
        self._mode.set(protocol.mode_name(flavour, msg.custom_mode), now)

    def _on_attitude(self, msg, now: float) -> None:
        if not _finite(msg.roll, msg.pitch, msg.yaw, msg.pitchspeed, msg.yawspeed):
            self._reject("non_finite", "ATTITUDE")
            return
        limits = self.config.limits
        if not (limits.attitude_ok(msg.roll, msg.pitch, msg.yaw)
                and limits.rate_ok(msg.pitchspeed, msg.yawspeed)):
            self._reject("implausible", f"ATTITUDE angles ({msg.roll:.3g}, {msg.pitch:.3g}, "
                         f"{msg.yaw:.3g}) rad, rates ({msg.pitchspeed:.3g}, {msg.yawspeed:.3g}) rad/s")
            return
        psi_dot_ned = frames.euler_yaw_rate(msg.roll, msg.pitch, msg.pitchspeed, msg.yawspeed)
        if not math.isfinite(psi_dot_ned):
            self._reject("non_finite", "ATTITUDE: yaw-angle rate at pitch +-90 deg")
            return
        if not limits.rate_ok(psi_dot_ned):
            self._reject("implausible", f"ATTITUDE: yaw-angle rate {psi_dot_ned:.3g} rad/s")
            return
        self._attitude.set(Attitude(float(msg.roll), float(msg.pitch), float(msg.yaw)), now)
        self._yaw_rate.set(-psi_dot_ned, now)

    def _set_velocity(self, v_flu, now: float, source: str) -> None:
        v = tuple(float(x) for x in v_flu)
        if not _finite(*v):  # finite inputs can still overflow
            self._reject("non_finite", f"{source}: velocity overflows")
            return
        if not self.config.limits.speed_ok(v):
            self._reject("implausible", f"{source}: speed {math.hypot(*v):.3g} m/s")
            return
        self._vel.set(v, now)

    def _on_odometry(self, msg, now: float) -> None:
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if not np.all(np.isfinite(v)):
            self._reject("non_finite", "ODOMETRY velocity")
            return
        try:
            rot = frames.rotation_from_quaternion(msg.q)
        except ValueError as exc:
            reason = "non_finite" if "finite" in str(exc) else "bad_value"
            self._reject(reason, f"ODOMETRY quaternion: {exc}")
            return
        if msg.child_frame_id == protocol.FRAME_BODY_FRD:
            v_ned = rot @ v
        elif msg.child_frame_id == protocol.FRAME_LOCAL_NED:
            v_ned = v
        else:
            self._reject("bad_value", f"ODOMETRY child frame {msg.child_frame_id}")
            return
        yaw_ned = math.atan2(rot[1, 0], rot[0, 0])
        v_heading = frames.ned_to_heading_frd(v_ned, yaw_ned)
        self._set_velocity(frames.frd_to_flu(v_heading), now, "ODOMETRY")

    # -- queries --
    @property
    def vehicle(self) -> VehicleInfo | None:
        """The vehicle seen so far (None before its first heartbeat)."""
        return self._vehicle

    @property
    def autopilot(self) -> Autopilot:
        """Detected flavour (``UNKNOWN`` before the first vehicle heartbeat)."""
        return Autopilot.UNKNOWN if self._vehicle is None else self._vehicle.autopilot

    def telemetry(self) -> TelemetrySnapshot:
        """A consistent snapshot of the latest telemetry, with ages on the link clock."""
        now = self.clock()
        with self._cond:
            hb = self._heartbeat.reading(now)
            return TelemetrySnapshot(
                stamp_s=now,
                vel_body_flu_m_s=self._vel.reading(now),
                yaw_rate_flu_rad_s=self._yaw_rate.reading(now),
                attitude=self._attitude.reading(now),
                armed=self._armed.reading(now),
                mode=self._mode.reading(now),
                landed_state=self._landed.reading(now),
                link_alive=hb.age_s <= self.config.link_timeout_s,
                heartbeat_age_s=hb.age_s,
                pos_local_ned_m=self._pos_ned.reading(now),
            )

    def stats(self) -> LinkStats:
        """Traffic and signing counters (the signing stats object is live)."""
        with self._cond:
            rejected = dict(self._rejected)
        return LinkStats(self._packets_sent, self._packets_received, self._bad_packets,
                         self._ignored_other, self._signing_stats, rejected)

    def counters(self) -> dict[str, int]:
        """The receive path's counters as flat names that fit a Status message
        (``[a-z0-9_.-]``, <= 48 chars): ``mavlink.received``, ``mavlink.sent``,
        ``mavlink.bad_packets``, ``mavlink.ignored_other_system``,
        ``mavlink.rejected.<reason>`` (:data:`RX_REJECT_REASONS`) and, with signing,
        ``mavlink.signing.accepted``, ``mavlink.signing.accepted_unsigned`` and
        ``mavlink.signing.rejected.<bad_signature|replay|old_new_stream|unsigned>``."""
        s = self.stats()
        out = {"mavlink.received": s.packets_received, "mavlink.sent": s.packets_sent,
               "mavlink.bad_packets": s.bad_packets,
               "mavlink.ignored_other_system": s.ignored_other_system}
        out.update({f"mavlink.rejected.{r}": n for r, n in s.rejected.items()})
        if s.signing is not None:
            g = s.signing
            out.update({"mavlink.signing.accepted": g.accepted,
                        "mavlink.signing.accepted_unsigned": g.accepted_unsigned,
                        "mavlink.signing.rejected.bad_signature": g.rejected_bad_signature,
                        "mavlink.signing.rejected.replay": g.rejected_replay,
                        "mavlink.signing.rejected.old_new_stream": g.rejected_old_new_stream,
                        "mavlink.signing.rejected.unsigned": g.rejected_unsigned})
        return out

    def wait_telemetry(self, predicate: Callable[[TelemetrySnapshot], bool],
                       timeout_s: float) -> TelemetrySnapshot:
        """Block until ``predicate(snapshot)`` holds (re-checked on every received message).

        Raises
        ------
        LinkTimeoutError
            Not within ``timeout_s`` (wall time).
        """
        deadline = time.monotonic() + timeout_s
        while True:
            snap = self.telemetry()
            if predicate(snap):
                return snap
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self._transport is None:
                raise LinkTimeoutError(f"telemetry condition not met within {timeout_s:.2f} s")
            with self._cond:
                self._cond.wait(min(remaining, 0.1))

    def wait_heartbeat(self, timeout_s: float = 5.0) -> VehicleInfo:
        """Wait for a heartbeat of the target vehicle (learns component and flavour).

        Raises
        ------
        LinkTimeoutError
            No vehicle heartbeat from ``target_system`` within ``timeout_s``.
        """
        self._require_connected()
        try:
            self.wait_telemetry(lambda s: s.link_alive and self._vehicle is not None, timeout_s)
        except LinkTimeoutError:
            raise LinkTimeoutError(
                f"no heartbeat from vehicle system {self.config.target_system} on "
                f"{self.config.connection} within {timeout_s:.1f} s") from None
        return self._vehicle

    # -- commands --
    def _command_long(self, command: int, params: tuple[float, ...], name: str) -> CommandResult:
        self._require_connected()
        if self._target_component is None:
            raise FlightError(f"{name}: vehicle component unknown; call wait_heartbeat() "
                              "first or set LinkConfig.target_component")
        cfg = self.config
        p = tuple(params) + (0.0,) * (7 - len(params))
        our_sys, our_comp = self._mav.srcSystem, self._mav.srcComponent
        t0 = time.monotonic()
        attempts = 0
        status = CommandStatus.NO_ACK
        with self._command_lock:
            for attempt in range(cfg.command_retries + 1):
                attempts += 1
                with self._cond:
                    self._acks = [a for a in self._acks if a.command != command]
                self.send_message(mavlink2.MAVLink_command_long_message(
                    cfg.target_system, self._target_component, command, attempt, *p))
                deadline = time.monotonic() + cfg.ack_timeout_s
                status = CommandStatus.NO_ACK
                with self._cond:
                    while True:
                        ack = self._take_ack(command, our_sys, our_comp)
                        if ack is not None:
                            status = CommandStatus.from_result(ack.result)
                            if status is CommandStatus.IN_PROGRESS:
                                deadline = time.monotonic() + cfg.ack_timeout_s
                                continue
                            break
                        remaining = deadline - time.monotonic()
                        if remaining <= 0 or self._transport is None:
                            break
                        self._cond.wait(remaining)
                if status not in (CommandStatus.NO_ACK, CommandStatus.TEMPORARILY_REJECTED):
                    break
                log.info("%s: %s on attempt %d", name, status.name, attempts)
        result = CommandResult(command, name, status, attempts, time.monotonic() - t0)
        if not result.ok:
            raise CommandError(result)
        log.info("%s: accepted (%d attempt(s), %.3f s)", name, attempts, result.elapsed_s)
        return result

    def _take_ack(self, command: int, our_sys: int, our_comp: int):
        for i, ack in enumerate(self._acks):
            if ack.command != command:
                continue
            # MAVLink 2 ACKs name their addressee; skip ACKs meant for another client.
            tsys = getattr(ack, "target_system", 0) or 0
            tcomp = getattr(ack, "target_component", 0) or 0
            if (tsys and tsys != our_sys) or (tcomp and tcomp != our_comp):
                continue
            del self._acks[i]
            return ack
        return None

    def arm(self, force: bool = False) -> CommandResult:
        """Arm (MAV_CMD_COMPONENT_ARM_DISARM, p1 = 1; p2 = 21196 with ``force``).

        On PX4 arm after switching to OFFBOARD (see :meth:`engage_offboard`).
        """
        return self._command_long(protocol.MAV_CMD_COMPONENT_ARM_DISARM,
                                  (1.0, float(protocol.ARM_FORCE_MAGIC) if force else 0.0),
                                  "arm" + (" (forced)" if force else ""))

    def disarm(self, force: bool = False) -> CommandResult:
        """Disarm (p1 = 0; ``force`` disarms in flight, which drops the vehicle)."""
        return self._command_long(protocol.MAV_CMD_COMPONENT_ARM_DISARM,
                                  (0.0, float(protocol.ARM_FORCE_MAGIC) if force else 0.0),
                                  "disarm" + (" (forced)" if force else ""))

    def set_mode(self, mode: str) -> CommandResult:
        """Switch flight mode with MAV_CMD_DO_SET_MODE.

        Parameters
        ----------
        mode : str
            PX4: ``"OFFBOARD"``, ``"HOLD"``, ``"LAND"``; ArduPilot (Copter): ``"GUIDED"``,
            ``"LAND"``, ``"HOLD"`` (= LOITER).

        Raises
        ------
        ValueError
            Mode not available on the detected flavour (or flavour unknown).
        OrderError
            PX4 OFFBOARD requested without a setpoint stream running for
            ``offboard_warmup_s``.
        CommandError
            Refused or unanswered.
        """
        flavour = self.autopilot
        params = protocol.mode_command_params(flavour, mode)
        name = mode.upper()
        if flavour is Autopilot.PX4 and name == "OFFBOARD":
            streamed = max((s.streaming_for_s() for s in self._streamers), default=0.0)
            if streamed < self.config.offboard_warmup_s:
                raise OrderError(
                    f"set mode OFFBOARD: PX4 needs setpoints streaming for "
                    f"{self.config.offboard_warmup_s:.1f} s first (streaming for "
                    f"{streamed:.2f} s); start a SetpointStreamer, then switch, then arm")
        return self._command_long(protocol.MAV_CMD_DO_SET_MODE, params, f"set mode {name}")

    def engage_offboard(self, streamer: "SetpointStreamer") -> tuple[CommandResult, CommandResult]:
        """Hand control to the setpoint stream in the order the autopilot requires.

        PX4: the streamer must already stream (it is started here if idle and this call
        waits out ``offboard_warmup_s``), then OFFBOARD, then arm.  Until the planner's
        first fresh command, the stream sends zero velocity for the duration of the
        hand-over (:meth:`SetpointStreamer.hold_zero`), then brakes and stops if the planner
        never speaks.  ArduPilot: GUIDED, then
        arm (ArduCopter then needs :meth:`takeoff` before velocity setpoints move it).

        Returns
        -------
        (mode result, arm result)
        """
        flavour, mode = _external_control_mode(self, streamer, "engage_offboard")
        cfg = self.config
        # zero velocity while PX4 warms up and both commands are answered (worst case: every
        # attempt times out), plus one deadline for the planner to take over
        streamer.hold_zero(cfg.offboard_warmup_s
                           + 2 * (cfg.command_retries + 1) * cfg.ack_timeout_s
                           + streamer.config.deadline_s)
        if flavour is Autopilot.PX4:
            if not streamer.is_streaming:
                streamer.start()
            if streamer.config.tick_driven:
                # link-clock time: it passes only while the owner ticks (and pumps)
                while streamer.is_streaming and \
                        streamer.streaming_for_s() < self.config.offboard_warmup_s:
                    if self._stop.wait(0.01):
                        raise FlightError("link closed while waiting for the setpoint warm-up")
            else:
                remaining = self.config.offboard_warmup_s - streamer.streaming_for_s()
                if remaining > 0:
                    if self._stop.wait(remaining + 0.02):
                        raise FlightError("link closed while waiting for the setpoint warm-up")
            if not streamer.is_streaming:
                raise OrderError("setpoint stream stopped during warm-up (stale source?)")
        mode_result = self.set_mode(mode)
        arm_result = self.arm()
        return mode_result, arm_result

    def takeoff(self, altitude_m: float) -> CommandResult:
        """MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home.

        ArduPilot takes param7 relative to home.  PX4 takes it above mean sea level: when
        GLOBAL_POSITION_INT has given the home altitude it is added, otherwise the relative
        altitude is sent as is (a warning is logged).
        """
        return self._command_long(*self.takeoff_command(altitude_m))

    def takeoff_command(self, altitude_m: float) -> tuple[int, tuple[float, ...], str]:
        """(command, params, name) of :meth:`takeoff` (also for :class:`TickedCommand`)."""
        alt = float(altitude_m)
        if not (math.isfinite(alt) and 0.0 < alt <= 500.0):
            raise ValueError(f"takeoff altitude must be in (0, 500] m, got {altitude_m}")
        p7 = alt
        if self.autopilot is Autopilot.PX4:
            home = self._home_amsl_m.value
            if home is not None:
                p7 = home + alt
            else:
                log.warning("takeoff: PX4 home altitude unknown (no GLOBAL_POSITION_INT); "
                            "sending %.2f m as is", alt)
        return (protocol.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, p7),
                f"takeoff to {alt:.2f} m")

    def land(self) -> CommandResult:
        """Land where the vehicle is (LAND mode on both flavours)."""
        return self.set_mode("LAND")

    def request_telemetry(self, rates_hz: tuple[tuple[int, float], ...] | None = None
                          ) -> list[CommandResult]:
        """Ask for message rates with MAV_CMD_SET_MESSAGE_INTERVAL (511).

        A refused rate is logged and reported in the returned list, not raised: an
        autopilot may not offer every message (ArduPilot and ODOMETRY, say).
        """
        results = []
        for msg_id, rate in (self.config.telemetry_rates_hz if rates_hz is None else rates_hz):
            name = f"set interval of message {msg_id} to {rate:g} Hz"
            try:
                results.append(self._command_long(protocol.MAV_CMD_SET_MESSAGE_INTERVAL,
                                                  (float(msg_id), 1e6 / rate), name))
            except CommandError as exc:
                log.warning("%s", exc)
                results.append(exc.result)
        return results


# --- the setpoint stream -------------------------------------------------------------------
@dataclass(frozen=True)
class Setpoint:
    """One body-frame command from the planner.

    Attributes
    ----------
    vel_body_flu_m_s : tuple of 3 floats
        Yaw-aligned body-frame velocity, FLU, m/s.
    yaw_rate_flu_rad_s : float
        Counter-clockwise yaw rate, rad/s.
    stamp_s : float
        Time (on the link clock) at which the planner computed it.
    """

    vel_body_flu_m_s: tuple[float, float, float]
    yaw_rate_flu_rad_s: float
    stamp_s: float


ZERO_VELOCITY = (0.0, 0.0, 0.0)


class SetpointSource:
    """The latest planner command, shared between the planner thread and the streamer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._latest: Setpoint | None = None

    def update(self, vel_body_flu_m_s, yaw_rate_flu_rad_s: float, stamp_s: float) -> Setpoint:
        """Store a new command.

        Raises
        ------
        ValueError
            Velocity not 3 finite numbers, yaw rate or stamp not finite.
        """
        v = np.asarray(vel_body_flu_m_s, dtype=float)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"vel_body_flu_m_s: need 3 finite numbers, got {vel_body_flu_m_s!r}")
        w = float(yaw_rate_flu_rad_s)
        if not math.isfinite(w):
            raise ValueError(f"yaw_rate_flu_rad_s must be finite, got {yaw_rate_flu_rad_s!r}")
        stamp = float(stamp_s)
        if not math.isfinite(stamp):
            raise ValueError(f"stamp_s must be finite, got {stamp_s!r}")
        sp = Setpoint((float(v[0]), float(v[1]), float(v[2])), w, stamp)
        with self._lock:
            self._latest = sp
        return sp

    def latest(self) -> Setpoint | None:
        """The most recent command, or None if there has been none."""
        with self._lock:
            return self._latest


@dataclass(frozen=True)
class StreamerConfig:
    """Setpoint stream settings.

    Attributes
    ----------
    rate_hz : float
        Send rate; default 20 Hz, at least 5 Hz (PX4 needs > 2 Hz; margin for jitter and
        loss), at most 100 Hz.
    deadline_s : float
        A source older than this is stale: the stream brakes.  0.5 s = 10 periods at 20 Hz.
    brake_s : float
        How long zero velocity is sent before the stream stops, so the autopilot's own
        failsafe (PX4 COM_OF_LOSS_T, ArduCopter GUID_TIMEOUT) takes over.
    tick_driven : bool
        False (default, flights): the stream has its own thread sending at ``rate_hz`` of
        wall time.  True (lockstep simulation): no thread; the owner calls
        :meth:`SetpointStreamer.pump` once per tick and the rate, the streaming time
        (``streaming_for_s``, hence the OFFBOARD warm-up) and the brake are measured on the
        link clock, so the MAVLink traffic is a function of simulation time only.
    """

    rate_hz: float = 20.0
    deadline_s: float = 0.5
    brake_s: float = 0.5
    tick_driven: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and 5.0 <= self.rate_hz <= 100.0):
            raise ValueError(f"rate_hz must be in [5, 100] Hz, got {self.rate_hz}")
        if not (math.isfinite(self.deadline_s) and self.deadline_s > 0):
            raise ValueError(f"deadline_s must be > 0, got {self.deadline_s}")
        if not (math.isfinite(self.brake_s) and self.brake_s >= 0):
            raise ValueError(f"brake_s must be >= 0, got {self.brake_s}")


class StreamStatus(enum.Enum):
    """State of a :class:`SetpointStreamer`."""

    IDLE = "idle"                    # never started, or stopped by stop()
    STREAMING = "streaming"          # sending the source's command
    BRAKING = "braking"              # source stale: sending zero velocity
    STOPPED_STALE = "stopped_stale"  # braked, then stopped; autopilot failsafe engages


class SetpointStreamer:
    """Streams the source's body-velocity command to the vehicle at a fixed rate.

    Never resends a stale command: when the source is older than ``deadline_s`` it sends
    zero velocity for ``brake_s``, then stops (status ``STOPPED_STALE``) and stays stopped
    until :meth:`start` is called again, even if the source becomes fresh (re-engaging is the
    daemon's decision, not the streamer's).

    Parameters
    ----------
    link : VehicleLink
    config : StreamerConfig
    source : SetpointSource, optional
        Shared with the planner; a new one if omitted (then use :meth:`update`).
    """

    def __init__(self, link: VehicleLink, config: StreamerConfig = StreamerConfig(),
                 source: SetpointSource | None = None) -> None:
        self.link = link
        self.config = config
        self.source = source if source is not None else SetpointSource()
        self._status = StreamStatus.IDLE
        self._status_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._streaming_since: float | None = None
        self._brake_started: float | None = None
        self._hold_zero_until = -math.inf
        self._last_pump_s: float | None = None
        self.sent_count = 0
        self.zero_sent_count = 0

    @property
    def status(self) -> StreamStatus:
        """Current :class:`StreamStatus`."""
        with self._status_lock:
            return self._status

    def _set_status(self, status: StreamStatus) -> None:
        with self._status_lock:
            if status is not self._status:
                log.log(logging.WARNING if status in (StreamStatus.BRAKING,
                                                       StreamStatus.STOPPED_STALE)
                        else logging.INFO, "setpoint stream: %s -> %s", self._status.value,
                        status.value)
            self._status = status

    @property
    def is_streaming(self) -> bool:
        """True while setpoints go out (streaming or braking)."""
        return self.status in (StreamStatus.STREAMING, StreamStatus.BRAKING)

    def _since_clock(self) -> float:
        """The clock ``streaming_for_s`` is measured on: the link clock when tick-driven,
        the wall clock (monotonic) otherwise."""
        return self.link.clock() if self.config.tick_driven else time.monotonic()

    def streaming_for_s(self) -> float:
        """Time since this stream (re)started sending (wall time; link-clock time when
        tick-driven); 0 when not streaming."""
        since = self._streaming_since
        if since is None or not self.is_streaming:
            return 0.0
        return self._since_clock() - since

    def update(self, vel_body_flu_m_s, yaw_rate_flu_rad_s: float, stamp_s: float) -> Setpoint:
        """Give the stream a new command (see :meth:`SetpointSource.update`).

        Raises
        ------
        ValueError
            Non-finite values, or a stamp more than one deadline ahead of the link clock
            (a planner on a different clock would otherwise never go stale).
        """
        if float(stamp_s) > self.link.clock() + self.config.deadline_s:
            raise ValueError(f"stamp_s {stamp_s} is ahead of the link clock "
                             f"({self.link.clock():.3f}); planner and link clocks differ?")
        return self.source.update(vel_body_flu_m_s, yaw_rate_flu_rad_s, stamp_s)

    def hold_zero(self, duration_s: float) -> None:
        """Send zero velocity (not brake) while the source is stale for ``duration_s``.

        For the hand-over window only (PX4's warm-up before OFFBOARD, the mode and arm
        commands): the stream must flow before the planner has anything to say.  A fresh
        planner command always wins; when the window ends a stale source brakes and stops
        as usual.
        """
        d = float(duration_s)
        if not (math.isfinite(d) and d >= 0):
            raise ValueError(f"duration_s must be >= 0, got {duration_s}")
        self._hold_zero_until = self.link.clock() + d

    def start(self) -> None:
        """Start (or restart after a stale stop) streaming.

        With no fresh command in the source, a zero-velocity command stamped now is put in
        it, so a PX4 warm-up can stream; it goes stale after ``deadline_s`` like any other.
        """
        self.link._require_connected()
        if self._thread is not None and self._thread.is_alive():
            return
        if self.config.tick_driven and self.status is StreamStatus.STREAMING:
            return
        now = self.link.clock()
        sp = self.source.latest()
        if sp is None or now - sp.stamp_s > self.config.deadline_s:
            self.source.update(ZERO_VELOCITY, 0.0, now)
        self._stop.clear()
        self._brake_started = None
        self._last_pump_s = None
        self._streaming_since = self._since_clock()
        self._set_status(StreamStatus.STREAMING)
        if self not in self.link._streamers:
            self.link._streamers.append(self)
        if self.config.tick_driven:
            return   # the owner pumps
        self._thread = threading.Thread(target=self._run, name="setpoint-stream", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop streaming now (no braking) and join the thread.  Idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        if self.status is not StreamStatus.STOPPED_STALE:
            self._set_status(StreamStatus.IDLE)
        self._streaming_since = None
        if self in self.link._streamers:
            self.link._streamers.remove(self)

    def step(self, now: float) -> Setpoint | None:
        """Decide what to send at link-clock time ``now`` (one tick; used by the thread).

        Returns
        -------
        Setpoint or None
            The command to send, or None when the stream has stopped for staleness.
        """
        sp = self.source.latest()
        if sp is not None and now - sp.stamp_s <= self.config.deadline_s:
            if self._brake_started is not None:
                log.info("setpoint source fresh again; braking cancelled")
            self._brake_started = None
            self._set_status(StreamStatus.STREAMING)
            return sp
        if now < self._hold_zero_until and self._brake_started is None:
            self._set_status(StreamStatus.STREAMING)
            return Setpoint(ZERO_VELOCITY, 0.0, now)
        if self._brake_started is None:
            self._brake_started = now
            age = math.inf if sp is None else now - sp.stamp_s
            log.warning("setpoint source stale (%.3f s > %.3f s): braking", age,
                        self.config.deadline_s)
            self._set_status(StreamStatus.BRAKING)
        if now - self._brake_started < self.config.brake_s:
            return Setpoint(ZERO_VELOCITY, 0.0, now)
        self._set_status(StreamStatus.STOPPED_STALE)
        log.error("setpoint stream stopped: source stale; autopilot failsafe takes over")
        return None

    def pump(self) -> Setpoint | None:
        """Tick-driven streams: send the setpoint due at the link clock's now (at most one
        per ``1 / rate_hz`` of link-clock time; a tick of exactly that period sends one).

        Returns the setpoint sent, or None (not streaming, not due, or stopped stale).
        """
        if not self.config.tick_driven:
            raise RuntimeError("pump() is for tick-driven streams (StreamerConfig.tick_driven)")
        if self._stop.is_set() or not self.is_streaming:
            return None
        now = self.link.clock()
        period = 1.0 / self.config.rate_hz
        if self._last_pump_s is not None and now - self._last_pump_s < period - 1e-6:
            return None
        self._last_pump_s = now
        sp = self.step(now)
        if sp is None:
            self._streaming_since = None
            return None
        return sp if self._send(sp) else None

    def _send(self, sp: Setpoint) -> bool:
        """Send one setpoint; False if the link is gone (the stream ends)."""
        try:
            self.link.send_velocity_setpoint(sp.vel_body_flu_m_s, sp.yaw_rate_flu_rad_s)
            self.sent_count += 1
            if sp.vel_body_flu_m_s == ZERO_VELOCITY and self._brake_started is not None:
                self.zero_sent_count += 1
        except FlightError:
            return False
        except OSError as exc:
            log.warning("setpoint send failed: %s", exc)
        return True

    def _run(self) -> None:
        period = 1.0 / self.config.rate_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            sp = self.step(self.link.clock())
            if sp is None:
                self._streaming_since = None
                return
            if not self._send(sp):
                return
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -period:  # overran by more than a period: resynchronize, don't burst
                next_t = time.monotonic()
                delay = 0.0
            if self._stop.wait(max(delay, 0.0)):
                return


# --- tick-driven commands (lockstep simulation) ---------------------------------------------
#: Lockstep simulation: the marker a simulation harness and a daemon put in the MAVLink
#: stream after the datagrams of one clock step (NAMED_VALUE_INT named ``lockstep``:
#: ``value`` the step, ``time_boot_ms`` how many datagrams its sender had sent on that path
#: before it), so the receiver can tell it has every one of them even if the kernel
#: delivers loopback datagrams late (under load the softirq that does it is deferred).
LOCKSTEP_MARKER_NAME = b"lockstep"
#: the harness's markers come from this system id (no vehicle's: a link ignores them)
LOCKSTEP_MARKER_SYSTEM_ID = 255
LOCKSTEP_MARKER_COMPONENT_ID = 0


def lockstep_marker(mav, step: int, sent_before: int) -> bytes:
    """Encode a lockstep marker with codec ``mav`` (its source ids)."""
    return mavlink2.MAVLink_named_value_int_message(
        int(sent_before) & 0xFFFFFFFF, LOCKSTEP_MARKER_NAME, int(step)).pack(mav)


def parse_lockstep_marker(data: bytes) -> tuple[int, int] | None:
    """(step, sent_before) if ``data`` is one MAVLink 2 lockstep marker, else None."""
    if len(data) < 12 or data[0] != 0xFD or data[1] > 18:
        return None
    if int.from_bytes(data[7:10], "little") != mavlink2.MAVLINK_MSG_ID_NAMED_VALUE_INT:
        return None
    payload = bytes(data[10:10 + data[1]]).ljust(18, b"\0")
    sent_before, step, name = struct.unpack("<Ii10s", payload)
    if name.rstrip(b"\0") != LOCKSTEP_MARKER_NAME:
        return None
    return step, sent_before


class ReceiveMonitor:
    """Lockstep simulation: tells when a link's receive thread has handled every datagram
    sent to it before a lockstep marker (:func:`lockstep_marker`), or, without markers,
    every datagram waiting on its UDP socket.  The thread counts as busy from the moment a
    datagram is known to be there until it asks for the next one.  Wraps the transport's
    ``recv``; other transports than UDP: no-op.
    """

    def __init__(self, link: VehicleLink) -> None:
        if link.connected:
            raise ValueError("ReceiveMonitor: create it before the link connects (it must see "
                             "every datagram)")
        self._sock = None
        self._orig = None
        self._cond = threading.Condition()
        self._busy = False
        self.received = 0            # datagrams other than markers
        self.marker: tuple[int, int] | None = None   # the newest (step, sent_before)
        link.on_transport = self._install

    def _install(self, transport) -> None:
        sock = getattr(transport, "_sock", None)
        if sock is not None and getattr(transport, "datagram", False):
            self._sock, self._orig = sock, transport.recv
            transport.recv = self._recv

    def _readable(self) -> bool:
        try:
            return bool(select.select([self._sock], [], [], 0)[0])
        except (OSError, ValueError):
            return False

    def _recv(self, timeout_s: float) -> bytes:
        with self._cond:
            self._busy = False
            self._cond.notify_all()
        try:
            ready = select.select([self._sock], [], [], timeout_s)[0]
        except (OSError, ValueError):
            return self._orig(0.0)
        if not ready:
            return b""
        with self._cond:
            self._busy = True   # before the datagram leaves the socket
        data = self._orig(0.0)
        if data:
            mark = parse_lockstep_marker(data)
            with self._cond:
                if mark is None:
                    self.received += 1
                elif self.marker is None or mark[0] > self.marker[0]:
                    self.marker = mark
        return data

    def _idle(self, count: int = 0) -> bool:
        return not self._busy and self.received >= count and not self._readable()

    def drained(self, timeout_s: float, count: int = 0) -> bool:
        """Block until at least ``count`` datagrams have arrived, none waits and none is
        being handled (True), or timeout (False)."""
        if self._sock is None:
            return True
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._idle(count):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.002))
        return True

    def synced(self, step: int, timeout_s: float) -> bool:
        """Once a marker has ever arrived: block until the marker of ``step`` (or a later
        one) and every datagram sent before it have been handled.  Before the first
        marker: :meth:`drained`."""
        if self._sock is None:
            return True
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                m = self.marker
                if m is None:
                    break
                if m[0] >= step and self._idle(m[1]):
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.002))
        return self.drained(max(0.0, deadline - time.monotonic()))


class TickedCommand:
    """One COMMAND_LONG driven by its owner's ticks on the link clock.

    For lockstep simulation, where a blocking wait for the COMMAND_ACK would hold up the
    very simulation that produces it, and where a command sent from a thread of its own
    would reach the vehicle at a load-dependent simulation step.  :meth:`poll` sends the
    command on its first call; later calls take its COMMAND_ACK; without one within
    ``LinkConfig.ack_timeout_s`` of link-clock time, or on TEMPORARILY_REJECTED, it is sent
    again, up to ``LinkConfig.command_retries`` times (the blocking commands' rules).
    """

    def __init__(self, link: VehicleLink, command: int, params: tuple[float, ...],
                 name: str) -> None:
        link._require_connected()
        if link._target_component is None:
            raise FlightError(f"{name}: vehicle component unknown; call wait_heartbeat() "
                              "first or set LinkConfig.target_component")
        self.link = link
        self.command = int(command)
        self.params = tuple(params) + (0.0,) * (7 - len(params))
        self.name = name
        self.attempts = 0
        self._first_s: float | None = None
        self._sent_s: float | None = None

    def _send(self, now: float) -> None:
        link = self.link
        with link._cond:
            link._acks = [a for a in link._acks if a.command != self.command]
        link.send_message(mavlink2.MAVLink_command_long_message(
            link.config.target_system, link._target_component, self.command, self.attempts,
            *self.params))
        self.attempts += 1
        self._sent_s = now
        if self._first_s is None:
            self._first_s = now

    def poll(self) -> CommandResult | None:
        """Advance at the link clock's now: the result once accepted, None while pending.

        Raises
        ------
        CommandError
            Refused, or unanswered after every attempt.
        """
        link = self.link
        now = link.clock()
        if self._sent_s is None:
            self._send(now)
            return None
        with link._cond:
            ack = link._take_ack(self.command, link._mav.srcSystem, link._mav.srcComponent)
        if ack is not None:
            status = CommandStatus.from_result(ack.result)
            if status is CommandStatus.IN_PROGRESS:
                self._sent_s = now
                return None
        elif now - self._sent_s < link.config.ack_timeout_s:
            return None
        else:
            status = CommandStatus.NO_ACK
        result = CommandResult(self.command, self.name, status, self.attempts,
                               now - self._first_s)
        if status in (CommandStatus.NO_ACK, CommandStatus.TEMPORARILY_REJECTED):
            if self.attempts <= link.config.command_retries:
                log.info("%s: %s on attempt %d", self.name, status.name, self.attempts)
                self._send(now)
                return None
        if not result.ok:
            raise CommandError(result)
        log.info("%s: accepted (%d attempt(s), %.3f s of link time)", self.name,
                 self.attempts, result.elapsed_s)
        return result


def _external_control_mode(link: "VehicleLink", streamer: "SetpointStreamer",
                           who: str) -> tuple[Autopilot, str]:
    """(autopilot flavour, its external-control mode name) for an engagement; raises
    ValueError if the streamer is another link's or the flavour is not known yet."""
    if streamer.link is not link:
        raise ValueError(f"{who}: the streamer belongs to another link")
    flavour = link.autopilot
    mode = protocol.EXTERNAL_CONTROL_MODE.get(flavour)
    if mode is None:
        raise ValueError(f"{who}: autopilot flavour unknown; call wait_heartbeat()")
    return flavour, mode


class TickedOffboardEngagement:
    """:meth:`VehicleLink.engage_offboard` driven by ticks (see :class:`TickedCommand`): the
    PX4 order (stream for ``offboard_warmup_s`` of link-clock time, OFFBOARD, arm), one
    :meth:`poll` per tick; the streamer must be tick-driven (PX4) and pumped by the owner.
    """

    def __init__(self, link: VehicleLink, streamer: SetpointStreamer) -> None:
        flavour, mode = _external_control_mode(link, streamer, "engagement")
        if flavour is Autopilot.PX4 and not streamer.config.tick_driven:
            raise ValueError("engagement: PX4 needs a tick-driven streamer here")
        cfg = link.config
        self.link, self.streamer, self.mode = link, streamer, mode.upper()
        self._params = protocol.mode_command_params(flavour, mode)
        self._px4 = flavour is Autopilot.PX4
        streamer.hold_zero(cfg.offboard_warmup_s
                           + 2 * (cfg.command_retries + 1) * cfg.ack_timeout_s
                           + streamer.config.deadline_s)
        if self._px4 and not streamer.is_streaming:
            streamer.start()
        self._cmd: TickedCommand | None = None
        self._mode_result: CommandResult | None = None

    def poll(self) -> tuple[CommandResult, CommandResult] | None:
        """(mode result, arm result) once armed in the external-control mode; None while
        pending.  Raises CommandError / OrderError like ``engage_offboard``."""
        if self._cmd is None:
            if self._px4:
                if not self.streamer.is_streaming:
                    raise OrderError("setpoint stream stopped during warm-up (stale source?)")
                if self.streamer.streaming_for_s() < self.link.config.offboard_warmup_s - 1e-9:
                    return None
            self._cmd = TickedCommand(self.link, protocol.MAV_CMD_DO_SET_MODE, self._params,
                                      f"set mode {self.mode}")
        result = self._cmd.poll()
        if result is None:
            return None
        if self._mode_result is None:
            self._mode_result = result
            self._cmd = TickedCommand(self.link, protocol.MAV_CMD_COMPONENT_ARM_DISARM,
                                      (1.0, 0.0), "arm")
            self._cmd.poll()
            return None
        return self._mode_result, result
