"""Wire schema of what vehicles exchange: frozen message dataclasses and their binary codec.

Pure numpy + struct: no zenoh, no I/O, testable in memory (the pymavlink pack/parse split).

Encoding (version 1, all little-endian, no padding)::

    header  : magic b"CG" (2 B) | version u8 | kind u8                      4 B
    plan    : vehicle_id u16 | degree u8 | n u8 | seq u64 | t_start_s f64 |
              duration_s f64 | control_points 4*n f64 (row-major, rows vx, vy, vz, wz) |
              x_hat 4 f64 | P 16 f64 (row-major)                           192 + 32 n B
    state   : vehicle_id u16 | t_s f64 | x_hat 4 f64 | P 16 f64            174 B
    twist   : vehicle_id u16 | t_s f64 | v_body_flu 3 f64 | yaw_rate f64    46 B
    range   : measurer_id u16 | peer_id u16 | t_s f64 | distance_m f64 |
              variance_m2 f64                                               32 B
    status  : vehicle_id u16 | mode u8 | health u32 | t_s f64 |
              last_solve_duration_s f64 | n_neighbours u8 | neighbours n*u16 |
              n_counters u8 | n_counters * (len u8 | name ascii | value u64)  <= 2893 B
    clock   : step u64 | t_s f64                                            20 B
    tick    : vehicle_id u16 | step u64 | t_s f64 | state_t_s f64 |
              twist_t_s f64 | plan_seq u64                                  46 B

Every payload is at most :data:`MAX_PAYLOAD_BYTES`; fixed-layout kinds must have exactly
their size (longer is ``trailing_bytes``, shorter ``truncated``).

Validation happens in two layers:

* structural invariants, checked by every constructor (so an invalid message cannot exist
  in memory): field types, shapes, finiteness, ids, ranges of wire integers, P symmetric
  and positive semi-definite, mode and flags from their fixed sets, counters well formed;
* magnitude bounds, configurable per receiver with :class:`Limits` and checked by
  :func:`decode` (and by the transport before publishing).

Every failure raises :class:`WireError` (a ``ValueError``) carrying a :class:`Reason`.
"""

from __future__ import annotations

import enum
import math
import re
import struct
import types
from dataclasses import dataclass, field, fields
from typing import ClassVar, Mapping, Union

import numpy as np

__all__ = [
    "SCHEMA_VERSION", "MAGIC", "MAX_PAYLOAD_BYTES", "MAX_CONTROL_POINTS", "MAX_DEGREE",
    "MAX_VEHICLE_ID", "MAX_NEIGHBOURS", "MAX_COUNTERS", "MAX_COUNTER_NAME_LEN",
    "Kind", "Reason", "WireError", "Limits", "DEFAULT_LIMITS", "Mode", "Health",
    "Plan", "State", "LeaderTwist", "Range", "Status", "Clock", "TickAck", "Message",
    "decode", "peek_kind", "message_time_s", "is_fresh", "plan_size_bytes",
]

SCHEMA_VERSION = 1
MAGIC = b"CG"
MAX_PAYLOAD_BYTES = 4096
MAX_DEGREE = 7
MAX_CONTROL_POINTS = 64
MAX_VEHICLE_ID = 0xFFFF
MAX_NEIGHBOURS = 64
MAX_COUNTERS = 48
MAX_COUNTER_NAME_LEN = 48
_U64_MAX = 2**64 - 1
_U32_MAX = 2**32 - 1

# Structural tolerances for P (not configurable: a covariance that fails them is not one).
P_SYMMETRY_TOL = 1e-9   # |P - P^T| <= tol * max(1, max|P|)
P_PSD_TOL = 1e-9        # lambda_min(P) >= -tol * max(1, max|P|)
_P_MAX_ABS = 1e100      # beyond this, eigvalsh may overflow: not a covariance of this system

_HEADER = struct.Struct("<2sBB")
_PLAN_HEAD = struct.Struct("<HBBQdd")
_STATE_HEAD = struct.Struct("<Hd")
_TWIST = struct.Struct("<Hddddd")
_RANGE = struct.Struct("<HHddd")
_STATUS_HEAD = struct.Struct("<HBIddB")
_CLOCK = struct.Struct("<Qd")
_TICK = struct.Struct("<HQdddQ")
_U8 = struct.Struct("<B")
_U16 = struct.Struct("<H")
_U64 = struct.Struct("<Q")
_F8 = np.dtype("<f8")
_COUNTER_NAME_RE = re.compile(r"[a-z0-9_.\-]{1,%d}" % MAX_COUNTER_NAME_LEN)


class Kind(str, enum.Enum):
    """Message kinds; the value is the key chunk (``cg/<swarm>/<kind>/...``)."""

    PLAN = "plan"
    STATE = "state"
    TWIST = "twist"
    RANGE = "range"
    STATUS = "status"
    CLOCK = "clock"
    TICK = "tick"


_KIND_CODE = {Kind.PLAN: 1, Kind.STATE: 2, Kind.TWIST: 3, Kind.RANGE: 4, Kind.STATUS: 5,
              Kind.CLOCK: 6, Kind.TICK: 7}
_CODE_KIND = {v: k for k, v in _KIND_CODE.items()}


class Reason(str, enum.Enum):
    """Why a message was rejected; the value is the counter suffix."""

    BAD_TYPE = "bad_type"                 # payload is not bytes-like
    TRUNCATED = "truncated"               # shorter than its layout
    OVERSIZED = "oversized"               # longer than MAX_PAYLOAD_BYTES
    TRAILING_BYTES = "trailing_bytes"     # longer than its layout
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"           # unknown schema version
    BAD_KIND = "bad_kind"                 # unknown kind code
    BAD_FIELD = "bad_field"               # wrong Python type for a field
    BAD_SHAPE = "bad_shape"               # wrong array shape, N or degree
    NON_FINITE = "non_finite"             # NaN or inf anywhere
    OUT_OF_BOUNDS = "out_of_bounds"       # magnitude beyond Limits or the wire range
    BAD_ID = "bad_id"                     # vehicle id 0 / > MAX_VEHICLE_ID, self-neighbour...
    NOT_SYMMETRIC = "not_symmetric"       # P not symmetric
    NOT_PSD = "not_psd"                   # P not positive semi-definite (incl. diagonal < 0)
    BAD_MODE = "bad_mode"
    BAD_FLAGS = "bad_flags"
    BAD_COUNTERS = "bad_counters"
    # Raised by the receiving side (transport), not by decode():
    BAD_KEY = "bad_key"                   # key does not parse to a sender id
    WRONG_KIND = "wrong_kind"             # payload kind differs from the key's kind
    WRONG_SENDER = "wrong_sender"         # payload id differs from the key's id
    NOT_LEADER = "not_leader"             # twist from a vehicle other than the leader
    STALE_REPLAYED = "stale_replayed"     # seq / time not newer than the last accepted


class WireError(ValueError):
    """A message failed to decode or validate.  ``reason`` says why, as a :class:`Reason`."""

    def __init__(self, reason: Reason, detail: str):
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class Limits:
    """Magnitude bounds checked on receipt (and before publishing).

    Defaults: control points |u| <= 10 (the brief; the paper's input limits are +-1), and
    generous physical bounds meant to catch garbage, not to constrain flight.
    """

    max_abs_control: float = 10.0          # m/s and rad/s, control-point entries
    max_abs_velocity_m_s: float = 10.0     # leader twist linear velocity components
    max_abs_yaw_rate_rad_s: float = 10.0   # leader twist yaw rate
    max_abs_position_m: float = 1.0e4      # x_hat[0:3]
    max_abs_yaw_rad: float = 1.0e3         # x_hat[3] (relative yaw, not necessarily wrapped)
    max_variance: float = 1.0e6            # any diagonal entry of P (m^2 or rad^2)
    max_time_s: float = 1.0e10             # t_s, t_start_s in [0, max_time_s]
    min_duration_s: float = 1.0e-3         # plan duration
    max_duration_s: float = 600.0
    max_distance_m: float = 1.0e3          # range distance in [0, max]
    max_range_variance_m2: float = 1.0e4   # range variance in (0, max]
    max_solve_duration_s: float = 3600.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"Limits.{f.name} must be a finite positive number, got {v!r}")
        if self.min_duration_s > self.max_duration_s:
            raise ValueError("Limits.min_duration_s must not exceed max_duration_s")


DEFAULT_LIMITS = Limits()


class Mode(str, enum.Enum):
    """Operating mode a daemon reports in its status (the fixed set of the wire schema)."""

    INIT = "init"            # starting: waiting for flight link, clock, first estimate
    WAITING = "waiting"      # ready, waiting for neighbours or ranges
    RUNNING = "running"      # planning and tracking a fresh plan
    DEGRADED = "degraded"    # a solve failed or was late: flying the last feasible plan
    BRAKING = "braking"      # plan past its validity: braking to zero velocity
    HOLDING = "holding"      # holding at zero velocity
    LANDING = "landing"
    STOPPED = "stopped"      # clean shutdown: zero velocity, stream stopped
    FAULT = "fault"


# Explicit, stable wire codes (never reorder; append only).
_MODE_CODE = {Mode.INIT: 1, Mode.WAITING: 2, Mode.RUNNING: 3, Mode.DEGRADED: 4,
              Mode.BRAKING: 5, Mode.HOLDING: 6, Mode.LANDING: 7, Mode.STOPPED: 8,
              Mode.FAULT: 9}
_CODE_MODE = {v: k for k, v in _MODE_CODE.items()}


class Health(enum.IntFlag):
    """Health flags a daemon reports; a set bit means the item is OK."""

    NONE = 0
    VEHICLE_LINK = 1      # heartbeat from the flight controller within its timeout
    RANGES = 2            # range measurements arriving
    NEIGHBOURS = 4        # at least one fresh neighbour plan/state
    SOLVER = 8            # last solve succeeded in time
    PLAN_VALID = 16       # the plan being flown is within its validity
    CLOCK = 32            # clock source alive (lockstep runs)
    ESTIMATE = 64         # EKF initialised and its covariance bounded


_HEALTH_ALL = int(Health.VEHICLE_LINK | Health.RANGES | Health.NEIGHBOURS | Health.SOLVER
                  | Health.PLAN_VALID | Health.CLOCK | Health.ESTIMATE)


# ---------------------------------------------------------------------------- helpers

def _fail(reason: Reason, detail: str) -> WireError:
    return WireError(reason, detail)


def _as_int(name: str, v: object, lo: int, hi: int, reason: Reason = Reason.OUT_OF_BOUNDS) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise _fail(Reason.BAD_FIELD, f"{name} must be an int, got {type(v).__name__}")
    iv = int(v)
    if not lo <= iv <= hi:
        raise _fail(reason, f"{name}={iv} outside [{lo}, {hi}]")
    return iv


def _as_id(name: str, v: object) -> int:
    return _as_int(name, v, 1, MAX_VEHICLE_ID, Reason.BAD_ID)


def _as_float(name: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise _fail(Reason.BAD_FIELD, f"{name} must be a float, got {type(v).__name__}")
    try:
        fv = float(v)
    except OverflowError:
        raise _fail(Reason.NON_FINITE, f"{name} overflows a float64") from None
    if not math.isfinite(fv):
        raise _fail(Reason.NON_FINITE, f"{name}={fv}")
    return fv


def _as_array(name: str, v: object, shape: tuple[int, ...] | None = None) -> np.ndarray:
    try:
        a = np.array(v, dtype=np.float64, copy=True)
    except OverflowError:
        raise _fail(Reason.NON_FINITE, f"{name} overflows a float64") from None
    except (TypeError, ValueError) as exc:
        raise _fail(Reason.BAD_FIELD, f"{name} is not a float array: {exc}") from None
    if shape is not None and a.shape != shape:
        raise _fail(Reason.BAD_SHAPE, f"{name} has shape {a.shape}, expected {shape}")
    if not np.isfinite(a).all():
        raise _fail(Reason.NON_FINITE, f"{name} has non-finite entries")
    a.setflags(write=False)
    return a


def _check_covariance(name: str, p: np.ndarray) -> None:
    # 4x4: plain Python floats are several times faster than numpy calls at this size.
    m = p.tolist()
    n = len(m)
    scale = 1.0
    for row in m:
        for x in row:
            if abs(x) > scale:
                scale = abs(x)
    if scale > _P_MAX_ABS:
        raise _fail(Reason.OUT_OF_BOUNDS, f"{name} entry magnitude {scale:.3g} > {_P_MAX_ABS:g}")
    tol = P_SYMMETRY_TOL * scale
    for i in range(n):
        if m[i][i] < 0.0:
            raise _fail(Reason.NOT_PSD, f"{name} has a negative diagonal entry")
        for j in range(i):
            if abs(m[i][j] - m[j][i]) > tol:
                raise _fail(Reason.NOT_SYMMETRIC,
                            f"{name}[{i},{j}]-{name}[{j},{i}] = {m[i][j] - m[j][i]:.3g}")
    # lambda_min(P) > -delta  <=>  P + delta I is positive definite  <=>  Cholesky succeeds.
    delta = P_PSD_TOL * scale
    low = [[0.0] * n for _ in range(n)]
    for j in range(n):
        lj = low[j]
        d = m[j][j] + delta
        for k in range(j):
            d -= lj[k] * lj[k]
        if not d > 0.0:  # also catches NaN
            raise _fail(Reason.NOT_PSD, f"{name} is not positive semi-definite")
        ljj = lj[j] = math.sqrt(d)
        for i in range(j + 1, n):
            li = low[i]
            acc = m[i][j]
            for k in range(j):
                acc -= li[k] * lj[k]
            li[j] = acc / ljj


def _check_time(name: str, t: float, limits: Limits) -> None:
    if not 0.0 <= t <= limits.max_time_s:
        raise _fail(Reason.OUT_OF_BOUNDS, f"{name}={t} outside [0, {limits.max_time_s}]")


def _check_estimate(x_hat: np.ndarray, p: np.ndarray, limits: Limits) -> None:
    x = x_hat.tolist()
    if max(abs(x[0]), abs(x[1]), abs(x[2])) > limits.max_abs_position_m:
        raise _fail(Reason.OUT_OF_BOUNDS, f"|x_hat position| > {limits.max_abs_position_m} m")
    if abs(x[3]) > limits.max_abs_yaw_rad:
        raise _fail(Reason.OUT_OF_BOUNDS, f"|x_hat yaw| > {limits.max_abs_yaw_rad} rad")
    if max(p.diagonal().tolist()) > limits.max_variance:
        raise _fail(Reason.OUT_OF_BOUNDS, f"P diagonal > {limits.max_variance}")


def _fields_equal(a: object, b: object) -> bool:
    if type(a) is not type(b):
        return NotImplemented  # type: ignore[return-value]
    for f in fields(a):  # type: ignore[arg-type]
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def _header(kind: Kind) -> bytes:
    return _HEADER.pack(MAGIC, SCHEMA_VERSION, _KIND_CODE[kind])


def _floats(data: memoryview, offset: int, count: int) -> np.ndarray:
    return np.frombuffer(data, dtype=_F8, count=count, offset=offset).astype(np.float64)


# ---------------------------------------------------------------------------- messages

class _Message:
    kind: ClassVar[Kind]
    __hash__ = None  # type: ignore[assignment]  # arrays inside: not hashable

    def __eq__(self, other: object) -> bool:
        return _fields_equal(self, other)

    def check_bounds(self, limits: Limits = DEFAULT_LIMITS) -> None:
        """Raise :class:`WireError` (``out_of_bounds``) if a magnitude exceeds ``limits``."""
        raise NotImplementedError

    def encode(self) -> bytes:
        raise NotImplementedError

    @classmethod
    def decode(cls, data: bytes, limits: Limits = DEFAULT_LIMITS):
        """Decode ``data`` and check it is a ``cls``; raise :class:`WireError` otherwise."""
        msg = decode(data, limits)
        if not isinstance(msg, cls):
            raise _fail(Reason.WRONG_KIND, f"expected {cls.kind.value}, got {msg.kind.value}")
        return msg


@dataclass(frozen=True, eq=False)
class Plan(_Message):
    """A vehicle's planned inputs: a clamped uniform B-spline over [t_start_s, t_start_s + duration_s].

    Attributes
    ----------
    vehicle_id : int, 1..65535 (1 is the leader by the project's convention)
    seq : int, uint64, increases with every new plan of this vehicle
    t_start_s : float, s, time (of the injected clock) at which the spline starts
    duration_s : float, s, length of the spline's support
    control_points : float64, shape (4, N), N in [degree + 1, 64]; rows vx, vy, vz in the
        body FLU frame (m/s) and yaw rate (rad/s)
    x_hat : float64, shape (4,), leader-frame position (m) and relative yaw (rad) the plan
        was computed from
    P : float64, shape (4, 4), covariance of x_hat, symmetric PSD
    degree : int, spline degree (default 3, cubic), 1..7
    """

    kind: ClassVar[Kind] = Kind.PLAN
    vehicle_id: int
    seq: int
    t_start_s: float
    duration_s: float
    control_points: np.ndarray
    x_hat: np.ndarray
    P: np.ndarray
    degree: int = 3

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "vehicle_id", _as_id("vehicle_id", self.vehicle_id))
        s(self, "seq", _as_int("seq", self.seq, 0, _U64_MAX))
        s(self, "degree", _as_int("degree", self.degree, 1, MAX_DEGREE, Reason.BAD_SHAPE))
        s(self, "t_start_s", _as_float("t_start_s", self.t_start_s))
        s(self, "duration_s", _as_float("duration_s", self.duration_s))
        if self.duration_s <= 0.0:
            raise _fail(Reason.OUT_OF_BOUNDS, f"duration_s={self.duration_s} must be > 0")
        cp = _as_array("control_points", self.control_points)
        if cp.ndim != 2 or cp.shape[0] != 4:
            raise _fail(Reason.BAD_SHAPE, f"control_points shape {cp.shape}, expected (4, N)")
        n = cp.shape[1]
        if not self.degree + 1 <= n <= MAX_CONTROL_POINTS:
            raise _fail(Reason.BAD_SHAPE,
                        f"N={n} control points outside [{self.degree + 1}, {MAX_CONTROL_POINTS}]")
        s(self, "control_points", cp)
        s(self, "x_hat", _as_array("x_hat", self.x_hat, (4,)))
        s(self, "P", _as_array("P", self.P, (4, 4)))
        _check_covariance("P", self.P)

    @property
    def n_control_points(self) -> int:
        return int(self.control_points.shape[1])

    @property
    def t_end_s(self) -> float:
        return self.t_start_s + self.duration_s

    def knots_s(self) -> np.ndarray:
        """Clamped uniform knot vector, s, length N + degree + 1."""
        p, n = self.degree, self.n_control_points
        interior = np.linspace(self.t_start_s, self.t_end_s, n - p + 1)
        return np.concatenate([np.full(p, self.t_start_s), interior, np.full(p, self.t_end_s)])

    def is_valid_at(self, t_s: float) -> bool:
        """True if ``t_s`` lies within the spline's support [t_start_s, t_end_s]."""
        return self.t_start_s <= t_s <= self.t_end_s

    def check_bounds(self, limits: Limits = DEFAULT_LIMITS) -> None:
        _check_time("t_start_s", self.t_start_s, limits)
        if not limits.min_duration_s <= self.duration_s <= limits.max_duration_s:
            raise _fail(Reason.OUT_OF_BOUNDS, f"duration_s={self.duration_s} outside "
                        f"[{limits.min_duration_s}, {limits.max_duration_s}]")
        if np.max(np.abs(self.control_points)) > limits.max_abs_control:
            raise _fail(Reason.OUT_OF_BOUNDS, f"|control point| > {limits.max_abs_control}")
        _check_estimate(self.x_hat, self.P, limits)

    def encode(self) -> bytes:
        return b"".join([
            _header(Kind.PLAN),
            _PLAN_HEAD.pack(self.vehicle_id, self.degree, self.n_control_points, self.seq,
                            self.t_start_s, self.duration_s),
            self.control_points.astype(_F8).tobytes(order="C"),
            self.x_hat.astype(_F8).tobytes(),
            self.P.astype(_F8).tobytes(order="C"),
        ])

    @classmethod
    def _parse(cls, body: memoryview) -> "Plan":
        if len(body) < _PLAN_HEAD.size:
            raise _fail(Reason.TRUNCATED, "plan header")
        vid, degree, n, seq, t0, dur = _PLAN_HEAD.unpack_from(body, 0)
        need = _PLAN_HEAD.size + 8 * (4 * n + 4 + 16)
        _exact(len(body), need, "plan")
        off = _PLAN_HEAD.size
        if n == 0:
            raise _fail(Reason.BAD_SHAPE, "plan with N=0 control points")
        cp = _floats(body, off, 4 * n).reshape(4, n)
        off += 32 * n
        x_hat = _floats(body, off, 4)
        p = _floats(body, off + 32, 16).reshape(4, 4)
        return cls(vehicle_id=vid, seq=seq, t_start_s=t0, duration_s=dur, control_points=cp,
                   x_hat=x_hat, P=p, degree=degree)


def plan_size_bytes(n_control_points: int) -> int:
    """Encoded size of a plan with ``n_control_points`` control points, bytes."""
    return _HEADER.size + _PLAN_HEAD.size + 8 * (4 * n_control_points + 20)


@dataclass(frozen=True, eq=False)
class State(_Message):
    """A vehicle's EKF estimate: x_hat (4,) [m, m, m, rad] leader frame, P (4, 4), at time t_s."""

    kind: ClassVar[Kind] = Kind.STATE
    vehicle_id: int
    t_s: float
    x_hat: np.ndarray
    P: np.ndarray

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "vehicle_id", _as_id("vehicle_id", self.vehicle_id))
        s(self, "t_s", _as_float("t_s", self.t_s))
        s(self, "x_hat", _as_array("x_hat", self.x_hat, (4,)))
        s(self, "P", _as_array("P", self.P, (4, 4)))
        _check_covariance("P", self.P)

    def check_bounds(self, limits: Limits = DEFAULT_LIMITS) -> None:
        _check_time("t_s", self.t_s, limits)
        _check_estimate(self.x_hat, self.P, limits)

    def encode(self) -> bytes:
        return b"".join([_header(Kind.STATE), _STATE_HEAD.pack(self.vehicle_id, self.t_s),
                         self.x_hat.astype(_F8).tobytes(), self.P.astype(_F8).tobytes(order="C")])

    @classmethod
    def _parse(cls, body: memoryview) -> "State":
        _exact(len(body), _STATE_HEAD.size + 8 * 20, "state")
        vid, t = _STATE_HEAD.unpack_from(body, 0)
        x_hat = _floats(body, _STATE_HEAD.size, 4)
        p = _floats(body, _STATE_HEAD.size + 32, 16).reshape(4, 4)
        return cls(vehicle_id=vid, t_s=t, x_hat=x_hat, P=p)


@dataclass(frozen=True, eq=False)
class LeaderTwist(_Message):
    """The leader's current velocity input (Remark 1): body FLU velocity m/s and yaw rate rad/s."""

    kind: ClassVar[Kind] = Kind.TWIST
    vehicle_id: int
    t_s: float
    v_body_flu_m_s: np.ndarray
    yaw_rate_rad_s: float

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "vehicle_id", _as_id("vehicle_id", self.vehicle_id))
        s(self, "t_s", _as_float("t_s", self.t_s))
        s(self, "v_body_flu_m_s", _as_array("v_body_flu_m_s", self.v_body_flu_m_s, (3,)))
        s(self, "yaw_rate_rad_s", _as_float("yaw_rate_rad_s", self.yaw_rate_rad_s))

    def check_bounds(self, limits: Limits = DEFAULT_LIMITS) -> None:
        _check_time("t_s", self.t_s, limits)
        if np.max(np.abs(self.v_body_flu_m_s)) > limits.max_abs_velocity_m_s:
            raise _fail(Reason.OUT_OF_BOUNDS, f"|v| > {limits.max_abs_velocity_m_s} m/s")
        if abs(self.yaw_rate_rad_s) > limits.max_abs_yaw_rate_rad_s:
            raise _fail(Reason.OUT_OF_BOUNDS, f"|yaw rate| > {limits.max_abs_yaw_rate_rad_s}")

    def encode(self) -> bytes:
        v = self.v_body_flu_m_s
        return _header(Kind.TWIST) + _TWIST.pack(self.vehicle_id, self.t_s, float(v[0]),
                                                 float(v[1]), float(v[2]), self.yaw_rate_rad_s)

    @classmethod
    def _parse(cls, body: memoryview) -> "LeaderTwist":
        _exact(len(body), _TWIST.size, "twist")
        vid, t, vx, vy, vz, w = _TWIST.unpack_from(body, 0)
        return cls(vehicle_id=vid, t_s=t, v_body_flu_m_s=np.array([vx, vy, vz]), yaw_rate_rad_s=w)


@dataclass(frozen=True, eq=False)
class Range(_Message):
    """A range measurement taken by ``measurer_id`` to ``peer_id``: distance m, variance m^2."""

    kind: ClassVar[Kind] = Kind.RANGE
    measurer_id: int
    peer_id: int
    t_s: float
    distance_m: float
    variance_m2: float

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "measurer_id", _as_id("measurer_id", self.measurer_id))
        s(self, "peer_id", _as_id("peer_id", self.peer_id))
        if self.peer_id == self.measurer_id:
            raise _fail(Reason.BAD_ID, f"range from vehicle {self.peer_id} to itself")
        s(self, "t_s", _as_float("t_s", self.t_s))
        s(self, "distance_m", _as_float("distance_m", self.distance_m))
        s(self, "variance_m2", _as_float("variance_m2", self.variance_m2))
        if self.distance_m < 0.0:
            raise _fail(Reason.OUT_OF_BOUNDS, f"distance_m={self.distance_m} < 0")
        if self.variance_m2 <= 0.0:
            raise _fail(Reason.OUT_OF_BOUNDS, f"variance_m2={self.variance_m2} <= 0")

    @property
    def vehicle_id(self) -> int:
        """The sender: the measuring vehicle."""
        return self.measurer_id

    def check_bounds(self, limits: Limits = DEFAULT_LIMITS) -> None:
        _check_time("t_s", self.t_s, limits)
        if self.distance_m > limits.max_distance_m:
            raise _fail(Reason.OUT_OF_BOUNDS, f"distance_m > {limits.max_distance_m}")
        if self.variance_m2 > limits.max_range_variance_m2:
            raise _fail(Reason.OUT_OF_BOUNDS, f"variance_m2 > {limits.max_range_variance_m2}")

    def encode(self) -> bytes:
        return _header(Kind.RANGE) + _RANGE.pack(self.measurer_id, self.peer_id, self.t_s,
                                                 self.distance_m, self.variance_m2)

    @classmethod
    def _parse(cls, body: memoryview) -> "Range":
        _exact(len(body), _RANGE.size, "range")
        m, p, t, d, var = _RANGE.unpack_from(body, 0)
        return cls(measurer_id=m, peer_id=p, t_s=t, distance_m=d, variance_m2=var)


@dataclass(frozen=True, eq=False)
class Status(_Message):
    """A daemon's status for `cg-planner status`: mode, health, solve time, neighbours, counters.

    ``neighbour_ids`` is stored sorted; ``counters`` is a read-only mapping (names match
    ``[a-z0-9_.-]{1,48}``, values uint64, at most 48 entries).
    """

    kind: ClassVar[Kind] = Kind.STATUS
    vehicle_id: int
    t_s: float
    mode: Mode
    health: Health = Health.NONE
    last_solve_duration_s: float = 0.0
    neighbour_ids: tuple[int, ...] = ()
    counters: Mapping[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "vehicle_id", _as_id("vehicle_id", self.vehicle_id))
        s(self, "t_s", _as_float("t_s", self.t_s))
        try:
            s(self, "mode", Mode(self.mode))
        except ValueError:
            raise _fail(Reason.BAD_MODE, f"unknown mode {self.mode!r}") from None
        h = _as_int("health", self.health, 0, _U32_MAX, Reason.BAD_FLAGS)
        if h & ~_HEALTH_ALL:
            raise _fail(Reason.BAD_FLAGS, f"unknown health bits {h & ~_HEALTH_ALL:#x}")
        s(self, "health", Health(h))
        s(self, "last_solve_duration_s",
          _as_float("last_solve_duration_s", self.last_solve_duration_s))
        if self.last_solve_duration_s < 0.0:
            raise _fail(Reason.OUT_OF_BOUNDS, "last_solve_duration_s < 0")
        if isinstance(self.neighbour_ids, (str, bytes)):
            raise _fail(Reason.BAD_FIELD, "neighbour_ids must be a sequence of ints")
        try:
            ids = [_as_id("neighbour_id", i) for i in self.neighbour_ids]
        except TypeError:
            raise _fail(Reason.BAD_FIELD, "neighbour_ids must be a sequence of ints") from None
        if len(ids) > MAX_NEIGHBOURS:
            raise _fail(Reason.BAD_SHAPE, f"{len(ids)} neighbours > {MAX_NEIGHBOURS}")
        if len(set(ids)) != len(ids) or self.vehicle_id in ids:
            raise _fail(Reason.BAD_ID, "neighbour_ids has duplicates or the sender itself")
        s(self, "neighbour_ids", tuple(sorted(ids)))
        if not isinstance(self.counters, Mapping):
            raise _fail(Reason.BAD_COUNTERS, "counters must be a mapping str -> int")
        if len(self.counters) > MAX_COUNTERS:
            raise _fail(Reason.BAD_COUNTERS, f"{len(self.counters)} counters > {MAX_COUNTERS}")
        clean: dict[str, int] = {}
        for name, value in self.counters.items():
            if not isinstance(name, str) or not _COUNTER_NAME_RE.fullmatch(name):
                raise _fail(Reason.BAD_COUNTERS, f"bad counter name {name!r}")
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
                    or not 0 <= int(value) <= _U64_MAX:
                raise _fail(Reason.BAD_COUNTERS, f"counter {name} value {value!r} not a uint64")
            clean[name] = int(value)
        s(self, "counters", types.MappingProxyType(dict(sorted(clean.items()))))

    def check_bounds(self, limits: Limits = DEFAULT_LIMITS) -> None:
        _check_time("t_s", self.t_s, limits)
        if self.last_solve_duration_s > limits.max_solve_duration_s:
            raise _fail(Reason.OUT_OF_BOUNDS, f"last_solve_duration_s > {limits.max_solve_duration_s}")

    def encode(self) -> bytes:
        parts = [_header(Kind.STATUS),
                 _STATUS_HEAD.pack(self.vehicle_id, _MODE_CODE[self.mode], int(self.health),
                                   self.t_s, self.last_solve_duration_s, len(self.neighbour_ids))]
        parts += [_U16.pack(i) for i in self.neighbour_ids]
        parts.append(_U8.pack(len(self.counters)))
        for name, value in self.counters.items():
            raw = name.encode("ascii")
            parts += [_U8.pack(len(raw)), raw, _U64.pack(value)]
        return b"".join(parts)

    @classmethod
    def _parse(cls, body: memoryview) -> "Status":
        n_body = len(body)
        if n_body < _STATUS_HEAD.size + 1:
            raise _fail(Reason.TRUNCATED, "status header")
        vid, mode_code, health, t, solve, n_nb = _STATUS_HEAD.unpack_from(body, 0)
        if mode_code not in _CODE_MODE:
            raise _fail(Reason.BAD_MODE, f"unknown mode code {mode_code}")
        if n_nb > MAX_NEIGHBOURS:
            raise _fail(Reason.BAD_SHAPE, f"{n_nb} neighbours > {MAX_NEIGHBOURS}")
        off = _STATUS_HEAD.size
        if n_body < off + 2 * n_nb + 1:
            raise _fail(Reason.TRUNCATED, "status neighbours")
        nbs = struct.unpack_from(f"<{n_nb}H", body, off)
        off += 2 * n_nb
        (n_ct,) = _U8.unpack_from(body, off)
        off += 1
        if n_ct > MAX_COUNTERS:
            raise _fail(Reason.BAD_COUNTERS, f"{n_ct} counters > {MAX_COUNTERS}")
        counters: dict[str, int] = {}
        for _ in range(n_ct):
            if n_body < off + 1:
                raise _fail(Reason.TRUNCATED, "status counter name length")
            (ln,) = _U8.unpack_from(body, off)
            off += 1
            if n_body < off + ln + 8:
                raise _fail(Reason.TRUNCATED, "status counter")
            raw = bytes(body[off:off + ln])
            off += ln
            (value,) = _U64.unpack_from(body, off)
            off += 8
            try:
                name = raw.decode("ascii")
            except UnicodeDecodeError:
                raise _fail(Reason.BAD_COUNTERS, "counter name not ascii") from None
            if name in counters:
                raise _fail(Reason.BAD_COUNTERS, f"duplicate counter {name!r}")
            counters[name] = value
        if off != n_body:
            raise _fail(Reason.TRAILING_BYTES, f"status has {n_body - off} trailing bytes")
        return cls(vehicle_id=vid, t_s=t, mode=_CODE_MODE[mode_code], health=health,
                   last_solve_duration_s=solve, neighbour_ids=tuple(nbs), counters=counters)


@dataclass(frozen=True, eq=False)
class Clock(_Message):
    """Simulation time t_s of lockstep step number ``step`` (published by the simulator)."""

    kind: ClassVar[Kind] = Kind.CLOCK
    t_s: float
    step: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_s", _as_float("t_s", self.t_s))
        object.__setattr__(self, "step", _as_int("step", self.step, 0, _U64_MAX))

    def check_bounds(self, limits: Limits = DEFAULT_LIMITS) -> None:
        _check_time("t_s", self.t_s, limits)

    def encode(self) -> bytes:
        return _header(Kind.CLOCK) + _CLOCK.pack(self.step, self.t_s)

    @classmethod
    def _parse(cls, body: memoryview) -> "Clock":
        _exact(len(body), _CLOCK.size, "clock")
        step, t = _CLOCK.unpack_from(body, 0)
        return cls(t_s=t, step=step)


@dataclass(frozen=True, eq=False)
class TickAck(_Message):
    """A daemon's acknowledgement of lockstep step ``step`` (clock time ``t_s``): its tick
    at that step is done and everything it published in it is on the wire.

    The fences name the newest State (``state_t_s``), leader twist (``twist_t_s``) and
    Plan (``plan_seq``) the sender has published up to and including this tick, so a
    receiver can wait for exactly those and ignore anything newer; a negative time or a
    zero seq means "none yet".
    """

    kind: ClassVar[Kind] = Kind.TICK
    vehicle_id: int
    step: int
    t_s: float
    state_t_s: float = -1.0
    twist_t_s: float = -1.0
    plan_seq: int = 0

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "vehicle_id", _as_id("vehicle_id", self.vehicle_id))
        s(self, "step", _as_int("step", self.step, 0, _U64_MAX))
        s(self, "t_s", _as_float("t_s", self.t_s))
        s(self, "state_t_s", _as_float("state_t_s", self.state_t_s))
        s(self, "twist_t_s", _as_float("twist_t_s", self.twist_t_s))
        s(self, "plan_seq", _as_int("plan_seq", self.plan_seq, 0, _U64_MAX))

    def check_bounds(self, limits: Limits = DEFAULT_LIMITS) -> None:
        _check_time("t_s", self.t_s, limits)
        for name in ("state_t_s", "twist_t_s"):
            v = getattr(self, name)
            if v >= 0.0:
                _check_time(name, v, limits)
            elif v != -1.0:
                raise _fail(Reason.OUT_OF_BOUNDS, f"{name}={v}: a time >= 0, or -1 for none")

    def encode(self) -> bytes:
        return _header(Kind.TICK) + _TICK.pack(self.vehicle_id, self.step, self.t_s,
                                               self.state_t_s, self.twist_t_s, self.plan_seq)

    @classmethod
    def _parse(cls, body: memoryview) -> "TickAck":
        _exact(len(body), _TICK.size, "tick")
        vid, step, t, ts, tw, seq = _TICK.unpack_from(body, 0)
        return cls(vehicle_id=vid, step=step, t_s=t, state_t_s=ts, twist_t_s=tw, plan_seq=seq)


Message = Union[Plan, State, LeaderTwist, Range, Status, Clock, TickAck]
_CLASSES: dict[Kind, type] = {Kind.PLAN: Plan, Kind.STATE: State, Kind.TWIST: LeaderTwist,
                              Kind.RANGE: Range, Kind.STATUS: Status, Kind.CLOCK: Clock,
                              Kind.TICK: TickAck}


def _exact(have: int, need: int, what: str) -> None:
    if have < need:
        raise _fail(Reason.TRUNCATED, f"{what} body {have} B < {need} B")
    if have > need:
        raise _fail(Reason.TRAILING_BYTES, f"{what} body {have} B > {need} B")


def _view(data: object) -> memoryview:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _fail(Reason.BAD_TYPE, f"payload must be bytes-like, got {type(data).__name__}")
    view = memoryview(data)
    if view.nbytes > MAX_PAYLOAD_BYTES:
        raise _fail(Reason.OVERSIZED, f"{view.nbytes} B > {MAX_PAYLOAD_BYTES} B")
    if not view.c_contiguous:
        view = memoryview(view.tobytes())
    elif view.ndim != 1 or view.format != "B":
        view = view.cast("B")
    if len(view) < _HEADER.size:
        raise _fail(Reason.TRUNCATED, f"{len(view)} B < {_HEADER.size} B header")
    magic, version, _ = _HEADER.unpack_from(view, 0)
    if magic != MAGIC:
        raise _fail(Reason.BAD_MAGIC, f"magic {magic!r}")
    if version != SCHEMA_VERSION:
        raise _fail(Reason.BAD_VERSION, f"schema version {version}, this build speaks "
                    f"{SCHEMA_VERSION}")
    return view


def _kind_of(view: memoryview) -> Kind:
    code = view[3]
    if code not in _CODE_KIND:
        raise _fail(Reason.BAD_KIND, f"unknown kind code {code}")
    return _CODE_KIND[code]


def peek_kind(data: bytes) -> Kind:
    """The kind of an encoded message after checking size, magic and version."""
    return _kind_of(_view(data))


def decode(data: bytes, limits: Limits = DEFAULT_LIMITS) -> Message:
    """Decode and validate one message (structure, then ``limits``).

    Raises
    ------
    WireError
        on any defect of ``data`` (and nothing else): see :class:`Reason` for the codes.
    TypeError
        if ``limits`` is not a :class:`Limits` (a programming error, not bad input).
    """
    if not isinstance(limits, Limits):
        raise TypeError("limits must be a Limits")
    view = _view(data)
    msg = _CLASSES[_kind_of(view)]._parse(view[_HEADER.size:])
    msg.check_bounds(limits)
    return msg


def message_time_s(msg: Message) -> float:
    """The time a message refers to, s: a plan's start time, otherwise its t_s."""
    return msg.t_start_s if isinstance(msg, Plan) else msg.t_s


def is_fresh(msg: Message, now_s: float, max_age_s: float, max_lead_s: float | None = None) -> bool:
    """True if ``msg`` refers to a time within [now_s - max_age_s, now_s + max_lead_s].

    ``now_s`` comes from the receiver's injected clock.  ``max_lead_s`` (default: equal to
    ``max_age_s``) tolerates clock offsets and plans that start slightly in the future.
    """
    if not (math.isfinite(now_s) and math.isfinite(max_age_s) and max_age_s >= 0):
        raise ValueError("now_s and max_age_s must be finite, max_age_s >= 0")
    lead = max_age_s if max_lead_s is None else max_lead_s
    if not (math.isfinite(lead) and lead >= 0):
        raise ValueError("max_lead_s must be finite and >= 0")
    t = message_time_s(msg)
    return now_s - max_age_s <= t <= now_s + lead
