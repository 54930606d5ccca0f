"""``cg-flight inspect SOURCE``: what setpoints are being sent, and what is wrong with them.

SOURCE is a .tlog file or a connection string (listened to passively: nothing is sent).
For each vehicle (the setpoints' target system id) the report gives the setpoint rate and
jitter, frames and type_masks in words, the commanded velocity and yaw rate in both the
MAVLink (FRD/NED) and the paper's (FLU/ENU) conventions, and flagged anomalies:

- a frame PX4 or ArduPilot would reject (PX4: only LOCAL_NED and BODY_NED; ArduCopter:
  LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED) or misread (LOCAL_NED velocity is
  world-frame, not body);
- a type_mask other than velocity + yaw rate (1479), with what the autopilot will do;
- a rate below ``--min-rate`` (2 Hz, PX4's offboard requirement) and gaps longer than
  ``--max-gap``;
- values beyond ``--max-speed`` (per axis, 1 m/s: the paper's input bound u in [-1, 1]) and
  ``--max-yaw-rate`` (1 rad/s), or non-finite values;
- setpoints while the vehicle is disarmed or not in OFFBOARD/GUIDED (from its heartbeats).
  Zero-velocity ones are the expected PX4 warm-up and are reported as INFO only.

Exit status: 0 report without error-level anomalies; 1 error-level anomalies found; 2 bad
input (malformed connection string, unreadable or corrupted .tlog).

Library use: :class:`SetpointInspector` (``feed(time_s, msg)``, ``report()``) and
:func:`inspect_tlog`.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import logging
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flight import frames, protocol
from flight.cli import positive_float
from flight.protocol import Autopilot, mavlink2
from flight.tlog import TlogError, iter_tlog_bytes, read_tlog
from flight.transport import open_transport, parse_connection_string

log = logging.getLogger(__name__)

__all__ = [
    "InspectLimits",
    "Severity",
    "Anomaly",
    "CommandSummary",
    "VehicleReport",
    "InspectStatus",
    "InspectReport",
    "SetpointInspector",
    "inspect_tlog",
    "register",
]

#: Values are sent as float32: a command exactly at the bound must not be flagged.
_LIMIT_EPS = 1e-6


@dataclass(frozen=True)
class InspectLimits:
    """Thresholds of the anomaly checks.

    Attributes
    ----------
    max_speed_m_s : float
        Bound on each velocity component (the paper's input bound, u in [-1, 1]).
    max_yaw_rate_rad_s : float
        Bound on the yaw rate (the paper's bound, 1 rad/s).
    min_rate_hz : float
        PX4 leaves offboard below about 2 Hz.
    max_gap_s : float
        Longest acceptable interval between setpoints (half of PX4's default 1 s loss time).
    """

    max_speed_m_s: float = 1.0
    max_yaw_rate_rad_s: float = 1.0
    min_rate_hz: float = 2.0
    max_gap_s: float = 0.5

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{f.name} must be a positive number, got {v}")


class Severity(enum.Enum):
    INFO = "info"
    WARNING = "warning"
    ERROR = "error"


@dataclass(frozen=True)
class Anomaly:
    """One kind of problem seen, with how often and when first (seconds from log start)."""

    kind: str
    severity: Severity
    count: int
    first_time_s: float
    detail: str


@dataclass(frozen=True)
class CommandSummary:
    """A commanded velocity and yaw rate in both conventions.

    For body frames (BODY_NED, BODY_OFFSET_NED, BODY_FRD) ``frame_kind`` is ``"body"`` and
    the vectors are FRD (as sent) and FLU (the paper's); for local frames it is ``"local"``
    and they are NED (as sent) and ENU.  Yaw rates: clockwise (as sent) and counter-clockwise.
    """

    frame_kind: str
    vel_sent_m_s: tuple[float, float, float]
    vel_paper_m_s: tuple[float, float, float]
    yaw_rate_sent_rad_s: float
    yaw_rate_paper_rad_s: float


@dataclass(frozen=True)
class VehicleReport:
    """Setpoint statistics and anomalies for one target system id."""

    system_id: int
    autopilot: str
    setpoint_count: int
    duration_s: float
    rate_hz: float | None
    jitter_ms: float | None
    max_gap_s: float | None
    frames: dict[str, int]
    type_masks: dict[str, int]
    last_command: CommandSummary | None
    max_abs_command: CommandSummary | None
    armed: bool | None
    mode: str | None
    anomalies: tuple[Anomaly, ...]


class InspectStatus(enum.Enum):
    OK = "ok"
    ANOMALIES = "anomalies"          # error-level anomalies flagged
    NO_SETPOINTS = "no_setpoints"


@dataclass(frozen=True)
class InspectReport:
    source: str
    messages: int
    duration_s: float
    vehicles: tuple[VehicleReport, ...]
    status: InspectStatus


@dataclass
class _AnomalyAcc:
    severity: Severity
    count: int
    first_time_s: float
    detail: str


@dataclass
class _VehicleState:
    system_id: int
    autopilot: Autopilot = Autopilot.UNKNOWN
    armed: bool | None = None
    mode: str | None = None
    times: list[float] = field(default_factory=list)
    frames: dict[str, int] = field(default_factory=dict)
    masks: dict[int, int] = field(default_factory=dict)
    last: tuple | None = None
    max_abs: np.ndarray = field(default_factory=lambda: np.zeros(4))
    max_abs_frame_body: bool = True
    anomalies: dict[str, _AnomalyAcc] = field(default_factory=dict)
    inactive_nonzero: dict[str, int] = field(default_factory=dict)


def _summary(frame: int, v: np.ndarray, w: float) -> CommandSummary:
    if frame in protocol.BODY_FRAMES:
        paper = frames.frd_to_flu(v)
        kind = "body"
    else:
        paper = frames.ned_to_enu(v)
        kind = "local"
    return CommandSummary(kind, tuple(float(x) for x in v), tuple(float(x) for x in paper),
                          float(w), float(frames.yaw_rate_frd_to_flu(w)))


class SetpointInspector:
    """Accumulates messages (from a .tlog or a live link) and builds an :class:`InspectReport`.

    Parameters
    ----------
    limits : InspectLimits
    source : str
        Name of the source, echoed in the report.
    """

    def __init__(self, limits: InspectLimits = InspectLimits(), source: str = "") -> None:
        self.limits = limits
        self.source = source
        self._vehicles: dict[int, _VehicleState] = {}
        self._t0: float | None = None
        self._t_last: float | None = None
        self.messages = 0
        self._pending: dict[tuple[int, int], object] = {}

    def _vehicle(self, sysid: int) -> _VehicleState:
        v = self._vehicles.get(sysid)
        if v is None:
            v = self._vehicles[sysid] = _VehicleState(sysid)
        return v

    def _flag(self, veh: _VehicleState, kind: str, severity: Severity, t_rel: float,
              detail: str) -> None:
        acc = veh.anomalies.get(kind)
        if acc is None:
            veh.anomalies[kind] = _AnomalyAcc(severity, 1, t_rel, detail)
        else:
            acc.count += 1
            if list(Severity).index(severity) >= list(Severity).index(acc.severity):
                acc.severity = severity
                acc.detail = detail

    def feed(self, time_s: float, msg) -> None:
        """Take one message seen at ``time_s`` (seconds, any epoch, increasing)."""
        self.messages += 1
        if self._t0 is None:
            self._t0 = time_s
        self._t_last = time_s
        t_rel = time_s - self._t0
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if protocol.is_vehicle_heartbeat(msg):
                veh = self._vehicle(msg.get_srcSystem())
                veh.autopilot = protocol.autopilot_from_heartbeat(msg.autopilot)
                veh.armed = bool(msg.base_mode & protocol.MAV_MODE_FLAG_SAFETY_ARMED)
                veh.mode = protocol.mode_name(veh.autopilot, msg.custom_mode)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(time_s, t_rel, msg)
        elif mtype == "COMMAND_LONG":
            self._pending[(msg.target_system, msg.command)] = msg
        elif mtype == "COMMAND_ACK":
            self._on_ack(msg)

    def _on_ack(self, ack) -> None:
        """Apply an accepted arm or mode command at once: heartbeats (1 Hz) lag behind it."""
        sysid = ack.get_srcSystem()
        cmd = self._pending.pop((sysid, ack.command), None)
        if cmd is None or ack.result != 0 or sysid not in self._vehicles:
            return
        veh = self._vehicles[sysid]
        if ack.command == protocol.MAV_CMD_COMPONENT_ARM_DISARM:
            veh.armed = cmd.param1 == 1.0
        elif ack.command == protocol.MAV_CMD_DO_SET_MODE:
            if veh.autopilot is Autopilot.PX4:
                custom = protocol.px4_custom_mode(cmd.param2, cmd.param3)
            elif veh.autopilot is Autopilot.ARDUPILOT:
                custom = int(cmd.param2)
            else:
                return
            veh.mode = protocol.mode_name(veh.autopilot, custom)

    def _on_setpoint(self, time_s: float, t_rel: float, msg) -> None:
        lim = self.limits
        veh = self._vehicle(msg.target_system)
        veh.times.append(time_s)
        frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
        fname = f"{protocol.frame_name(frame)} ({frame})"
        veh.frames[fname] = veh.frames.get(fname, 0) + 1
        veh.masks[mask] = veh.masks.get(mask, 0) + 1
        self._check_frame(veh, frame, t_rel)
        self._check_mask(veh, mask, t_rel)
        v = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        w = float(msg.yaw_rate)
        vel_used = not (mask & (protocol.MASK_BITS["vx"] | protocol.MASK_BITS["vy"]
                                | protocol.MASK_BITS["vz"]))
        rate_used = not (mask & protocol.MASK_BITS["yaw_rate"])
        veh.last = (frame, v, w)
        if (vel_used and not np.all(np.isfinite(v))) or (rate_used and not math.isfinite(w)):
            self._flag(veh, "NON_FINITE", Severity.ERROR, t_rel,
                       "NaN/inf in a used velocity or yaw-rate field (PX4 reads NaN as "
                       "'not set')")
        vals = np.array([*np.abs(v), abs(w)])
        vals[~np.isfinite(vals)] = 0.0
        veh.max_abs = np.maximum(veh.max_abs, vals)
        veh.max_abs_frame_body = frame in protocol.BODY_FRAMES
        if vel_used and np.any(np.abs(v[np.isfinite(v)]) > lim.max_speed_m_s + _LIMIT_EPS):
            self._flag(veh, "SPEED_LIMIT", Severity.ERROR, t_rel,
                       f"a velocity component beyond {lim.max_speed_m_s:g} m/s "
                       f"(max seen {np.max(np.abs(v[np.isfinite(v)])):.3f} m/s)")
        if rate_used and math.isfinite(w) and abs(w) > lim.max_yaw_rate_rad_s + _LIMIT_EPS:
            self._flag(veh, "YAW_RATE_LIMIT", Severity.ERROR, t_rel,
                       f"|yaw rate| beyond {lim.max_yaw_rate_rad_s:g} rad/s "
                       f"(seen {abs(w):.3f} rad/s)")
        nonzero = bool(np.any(np.nan_to_num(v) != 0.0) or (math.isfinite(w) and w != 0.0))
        if veh.armed is None:
            self._flag(veh, "STATE_UNKNOWN", Severity.INFO, t_rel,
                       f"no heartbeat from vehicle {veh.system_id} yet: armed state and "
                       "mode unknown")
            return
        external = protocol.EXTERNAL_CONTROL_MODE.get(veh.autopilot)
        checks = [("NOT_ARMED", not veh.armed, "vehicle disarmed")]
        if external is not None:
            checks.append(("NOT_EXTERNAL_MODE", veh.mode != external,
                           f"vehicle in {veh.mode}, not {external}"))
        for kind, bad, what in checks:
            if not bad:
                continue
            if nonzero:
                veh.inactive_nonzero[kind] = veh.inactive_nonzero.get(kind, 0) + 1
            n_nonzero = veh.inactive_nonzero.get(kind, 0)
            if n_nonzero:
                self._flag(veh, kind, Severity.WARNING, t_rel,
                           f"setpoints sent while {what}; {n_nonzero} of them non-zero "
                           "(the vehicle ignores them)")
            else:
                self._flag(veh, kind, Severity.INFO, t_rel,
                           f"setpoints sent while {what}; all zero (PX4 warm-up before "
                           "offboard/arming is expected)")

    def _check_frame(self, veh: _VehicleState, frame: int, t_rel: float) -> None:
        name = f"{protocol.frame_name(frame)} ({frame})"
        checks = []
        if veh.autopilot in (Autopilot.PX4, Autopilot.UNKNOWN):
            checks.append(("PX4", protocol.PX4_SETPOINT_FRAMES))
        if veh.autopilot in (Autopilot.ARDUPILOT, Autopilot.UNKNOWN):
            checks.append(("ArduPilot", protocol.ARDUPILOT_SETPOINT_FRAMES))
        for who, accepted in checks:
            if frame not in accepted:
                extra = " (ArduCopter stops the vehicle)" if (
                    who == "ArduPilot" and frame == protocol.FRAME_BODY_FRD) else ""
                self._flag(veh, f"FRAME_REJECTED_{who.upper()}", Severity.ERROR, t_rel,
                           f"{who} rejects frame {name}{extra}; use BODY_NED (8)")
        if frame in (protocol.FRAME_LOCAL_NED, protocol.FRAME_LOCAL_OFFSET_NED):
            self._flag(veh, "FRAME_WORLD_VELOCITY", Severity.WARNING, t_rel,
                       f"frame {name}: velocity is read in the world NED frame; a body-frame "
                       "command would be misread")

    def _check_mask(self, veh: _VehicleState, mask: int, t_rel: float) -> None:
        if mask == protocol.MASK_VELOCITY_YAW_RATE:
            return
        b = protocol.MASK_BITS
        words = protocol.describe_type_mask(mask)
        vel = b["vx"] | b["vy"] | b["vz"]
        if mask & vel:
            self._flag(veh, "MASK_VELOCITY_IGNORED", Severity.ERROR, t_rel,
                       f"type_mask {mask}: {words}; the commanded velocity is (partly) ignored")
        if (mask & (b["x"] | b["y"] | b["z"])) != (b["x"] | b["y"] | b["z"]):
            self._flag(veh, "MASK_POSITION_USED", Severity.WARNING, t_rel,
                       f"type_mask {mask}: {words}; the autopilot also tracks the position "
                       "fields (zeros mean 'go to the origin/stay here')")
        if (mask & (b["afx"] | b["afy"] | b["afz"])) != (b["afx"] | b["afy"] | b["afz"]):
            self._flag(veh, "MASK_ACCELERATION_USED", Severity.WARNING, t_rel,
                       f"type_mask {mask}: {words}; acceleration fields are used as feed-forward")
        if mask & b["force"]:
            self._flag(veh, "MASK_FORCE", Severity.WARNING, t_rel,
                       f"type_mask {mask}: FORCE bit set; ArduPilot ignores such setpoints")
        yaw_used = not (mask & b["yaw"])
        rate_used = not (mask & b["yaw_rate"])
        if yaw_used and rate_used:
            self._flag(veh, "MASK_YAW_AND_RATE", Severity.WARNING, t_rel,
                       f"type_mask {mask}: both yaw and yaw rate used; the autopilot follows "
                       "the yaw angle (0 = north unless set)")
        elif yaw_used:
            self._flag(veh, "MASK_YAW_ANGLE", Severity.WARNING, t_rel,
                       f"type_mask {mask}: a yaw angle is commanded instead of a yaw rate")
        elif not rate_used:
            self._flag(veh, "MASK_NO_YAW", Severity.WARNING, t_rel,
                       f"type_mask {mask}: yaw rate ignored; the planner's yaw command is lost")
        self._flag(veh, "MASK_UNEXPECTED", Severity.WARNING, t_rel,
                   f"type_mask {mask} ({words}) is not velocity + yaw rate (1479)")

    def report(self) -> InspectReport:
        """The report over everything fed so far."""
        vehicles = []
        any_error = False
        for sysid in sorted(self._vehicles):
            veh = self._vehicles[sysid]
            if not veh.times:
                continue
            rep = self._vehicle_report(veh)
            any_error |= any(a.severity is Severity.ERROR for a in rep.anomalies)
            vehicles.append(rep)
        duration = 0.0 if self._t0 is None else self._t_last - self._t0
        status = (InspectStatus.NO_SETPOINTS if not vehicles else
                  InspectStatus.ANOMALIES if any_error else InspectStatus.OK)
        return InspectReport(self.source, self.messages, duration, tuple(vehicles), status)

    def _vehicle_report(self, veh: _VehicleState) -> VehicleReport:
        lim = self.limits
        t = np.asarray(veh.times)
        n = len(t)
        duration = float(t[-1] - t[0]) if n > 1 else 0.0
        anomalies = dict(veh.anomalies)
        rate = jitter = max_gap = None
        t_first_rel = float(t[0] - self._t0)
        if n >= 2 and duration > 0:
            dt = np.diff(t)
            rate = (n - 1) / duration
            jitter = float(np.std(dt) * 1e3)
            max_gap = float(np.max(dt))
            n_gaps = int(np.sum(dt > lim.max_gap_s))
            if n_gaps:
                first = float(t[1:][dt > lim.max_gap_s][0] - self._t0)
                anomalies["GAP"] = _AnomalyAcc(
                    Severity.WARNING, n_gaps, first,
                    f"{n_gaps} interval(s) longer than {lim.max_gap_s:g} s "
                    f"(longest {max_gap:.3f} s); PX4 leaves offboard after COM_OF_LOSS_T")
        if rate is None or rate < lim.min_rate_hz:
            shown = "undefined (fewer than 2 setpoints)" if rate is None else f"{rate:.2f} Hz"
            anomalies["RATE_LOW"] = _AnomalyAcc(
                Severity.ERROR, 1, t_first_rel,
                f"setpoint rate {shown} below {lim.min_rate_hz:g} Hz: PX4 rejects or leaves "
                "offboard")
        frame, v, w = veh.last
        last = _summary(frame, v, w)
        mx = veh.max_abs
        max_frame = protocol.FRAME_BODY_NED if veh.max_abs_frame_body else protocol.FRAME_LOCAL_NED
        max_summary = _summary(max_frame, mx[:3], mx[3])
        # magnitudes: show the paper-convention vector as magnitudes too
        max_summary = dataclasses.replace(
            max_summary, vel_paper_m_s=tuple(abs(x) for x in max_summary.vel_paper_m_s),
            yaw_rate_paper_rad_s=abs(max_summary.yaw_rate_paper_rad_s))
        order = {Severity.ERROR: 0, Severity.WARNING: 1, Severity.INFO: 2}
        items = sorted(anomalies.items(), key=lambda kv: (order[kv[1].severity], kv[0]))
        return VehicleReport(
            system_id=veh.system_id,
            autopilot=veh.autopilot.value,
            setpoint_count=n,
            duration_s=duration,
            rate_hz=rate,
            jitter_ms=jitter,
            max_gap_s=max_gap,
            frames=dict(veh.frames),
            type_masks={f"{m}: {protocol.describe_type_mask(m)}": c
                        for m, c in sorted(veh.masks.items())},
            last_command=last,
            max_abs_command=max_summary,
            armed=veh.armed,
            mode=veh.mode,
            anomalies=tuple(Anomaly(k, a.severity, a.count, a.first_time_s, a.detail)
                            for k, a in items),
        )


def inspect_tlog(path: str | os.PathLike, limits: InspectLimits = InspectLimits()
                 ) -> InspectReport:
    """Inspect a whole .tlog.

    Raises
    ------
    TlogError
        Unreadable or corrupted file.
    """
    insp = SetpointInspector(limits, source=str(path))
    for rec in read_tlog(path):
        insp.feed(rec.time_s, rec.msg)
    return insp.report()


# --- output --------------------------------------------------------------------------------
def _jsonable(obj):
    if isinstance(obj, enum.Enum):
        return obj.value
    if dataclasses.is_dataclass(obj):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def report_to_json(report: InspectReport) -> str:
    """The report as a JSON document (non-finite numbers become null)."""
    return json.dumps(_jsonable(report), indent=2, allow_nan=False)


def _vec(v) -> str:
    return "(" + ", ".join(f"{x:+.3f}" for x in v) + ")"


def report_to_text(report: InspectReport) -> str:
    """The report for a terminal."""
    lines = [f"source: {report.source}  ({report.messages} messages over "
             f"{report.duration_s:.2f} s)"]
    if not report.vehicles:
        lines.append("no SET_POSITION_TARGET_LOCAL_NED setpoints seen")
    for v in report.vehicles:
        state = ("state unknown" if v.armed is None else
                 f"{'armed' if v.armed else 'disarmed'}, mode {v.mode}")
        lines.append(f"vehicle {v.system_id} ({v.autopilot}, {state}): {v.setpoint_count} "
                     f"setpoints over {v.duration_s:.2f} s")
        if v.rate_hz is not None:
            lines.append(f"  rate {v.rate_hz:.2f} Hz, jitter {v.jitter_ms:.2f} ms (std of "
                         f"intervals), longest interval {v.max_gap_s:.3f} s")
        for name, count in v.frames.items():
            lines.append(f"  frame {name}: {count}")
        for name, count in v.type_masks.items():
            lines.append(f"  type_mask {name}: {count}")
        c = v.last_command
        sent, paper = ("FRD", "FLU") if c.frame_kind == "body" else ("NED", "ENU")
        lines.append(f"  last command: velocity {sent} {_vec(c.vel_sent_m_s)} m/s = {paper} "
                     f"{_vec(c.vel_paper_m_s)} m/s; yaw rate {sent} "
                     f"{c.yaw_rate_sent_rad_s:+.3f} rad/s = {paper} "
                     f"{c.yaw_rate_paper_rad_s:+.3f} rad/s")
        m = v.max_abs_command
        lines.append(f"  largest |component|: velocity {_vec(m.vel_paper_m_s)} m/s, "
                     f"yaw rate {m.yaw_rate_paper_rad_s:.3f} rad/s")
        if v.anomalies:
            lines.append("  anomalies:")
            for a in v.anomalies:
                lines.append(f"    {a.severity.value.upper():7s} {a.kind} x{a.count} "
                             f"(first at +{a.first_time_s:.2f} s): {a.detail}")
        else:
            lines.append("  anomalies: none")
    return "\n".join(lines)


# --- CLI -----------------------------------------------------------------------------------
def register(sub) -> None:
    """Add the ``inspect`` subcommand to a ``cg-flight`` subparsers object."""
    p = sub.add_parser("inspect", help="inspect MAVLink setpoints from a .tlog or a live link",
                       description=__doc__.split("\n\n")[1],
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", metavar="SOURCE",
                   help="a .tlog file, or a connection string (udpin:HOST:PORT, "
                        "udpout:HOST:PORT, tcp:HOST:PORT, serial:DEV[:BAUD])")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--follow", action="store_true",
                   help="keep reading (live link, or a growing .tlog) and reprint the "
                        "report every --interval seconds until Ctrl-C or --duration")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="live/follow: stop after this many seconds (live default 5 s)")
    p.add_argument("--interval", type=positive_float, default=1.0,
                   help="--follow: seconds between reports (default 1)")
    d = InspectLimits()
    p.add_argument("--max-speed", type=positive_float, default=d.max_speed_m_s,
                   help="bound on each velocity component, m/s (default 1, the paper's)")
    p.add_argument("--max-yaw-rate", type=positive_float, default=d.max_yaw_rate_rad_s,
                   help="bound on |yaw rate|, rad/s (default 1, the paper's)")
    p.add_argument("--min-rate", type=positive_float, default=d.min_rate_hz,
                   help="lowest acceptable setpoint rate, Hz (default 2, PX4's)")
    p.add_argument("--max-gap", type=positive_float, default=d.max_gap_s,
                   help="longest acceptable interval between setpoints, s (default 0.5)")
    p.set_defaults(func=run)


def _is_connection_string(source: str) -> bool:
    head = source.split(":", 1)[0].lower()
    return (":" in source and head in ("udpin", "udp", "udpout", "tcp", "serial")) or \
        source.startswith("/dev/")


def _emit(report: InspectReport, as_json: bool, out) -> None:
    out.write((report_to_json(report) if as_json else report_to_text(report)) + "\n")
    out.flush()


def _exit_code(report: InspectReport) -> int:
    return 1 if report.status is InspectStatus.ANOMALIES else 0


def _run_tlog(path: Path, args, limits: InspectLimits, out) -> int:
    if not path.is_file():
        raise ValueError(f"SOURCE {str(path)!r} is neither an existing .tlog file nor a "
                         "connection string (udpin:HOST:PORT, udpout:HOST:PORT, "
                         "tcp:HOST:PORT, serial:DEVICE[:BAUD])")
    if not args.follow:
        report = inspect_tlog(path, limits)
        _emit(report, args.json, out)
        return _exit_code(report)
    insp = SetpointInspector(limits, source=str(path))
    consumed = 0
    t_end = None if args.duration is None else time.monotonic() + args.duration
    next_report = time.monotonic()
    report = insp.report()
    while True:
        with open(path, "rb") as f:
            f.seek(consumed)
            data = f.read()
        gen = iter_tlog_bytes(data, start_offset=consumed, partial_ok=True)
        try:
            while True:
                rec = next(gen)
                insp.feed(rec.time_s, rec.msg)
        except StopIteration as stop:
            consumed += stop.value or 0
        now = time.monotonic()
        if now >= next_report:
            report = insp.report()
            _emit(report, args.json, out)
            next_report = now + args.interval
        if t_end is not None and now >= t_end:
            return _exit_code(report)
        time.sleep(0.1)


def _run_live(source: str, args, limits: InspectLimits, out) -> int:
    endpoint = parse_connection_string(source)
    try:
        transport = open_transport(endpoint)
    except OSError as exc:
        print(f"cg-flight inspect: error: {exc}", file=sys.stderr)
        return 1
    codec = mavlink2.MAVLink(None)
    codec.robust_parsing = True
    insp = SetpointInspector(limits, source=source)
    duration = args.duration if args.duration is not None else (None if args.follow else 5.0)
    t_end = None if duration is None else time.monotonic() + duration
    next_report = time.monotonic() + args.interval
    try:
        while True:
            data = transport.recv(0.05)
            for m in protocol.parse_datagram(codec, data):
                if m.get_type() != "BAD_DATA":
                    insp.feed(time.time(), m)
            now = time.monotonic()
            if args.follow and now >= next_report:
                _emit(insp.report(), args.json, out)
                next_report = now + args.interval
            if t_end is not None and now >= t_end:
                break
    finally:
        transport.close()
    report = insp.report()
    _emit(report, args.json, out)
    return _exit_code(report)


def run(args, out=None) -> int:
    """Entry point of ``cg-flight inspect`` (returns the exit status)."""
    out = sys.stdout if out is None else out
    limits = InspectLimits(args.max_speed, args.max_yaw_rate, args.min_rate, args.max_gap)
    source = args.source
    try:
        if _is_connection_string(source):
            return _run_live(source, args, limits, out)
        return _run_tlog(Path(source), args, limits, out)
    except TlogError as exc:
        raise ValueError(str(exc)) from None
    except KeyboardInterrupt:
        return 130
