"""MAVLink facts the flight package relies on, as named constants and small pure functions.

Everything here is data from the MAVLink common message set, PX4 and ArduCopter (see
``/work/shared/REFERENCE.md``, MAVLink section), kept in one place so that the link, the
setpoint streamer and the inspector agree on them:

- ``SET_POSITION_TARGET_LOCAL_NED`` frames and ``type_mask`` bits, and their description
  in words (:func:`frame_name`, :func:`describe_type_mask`);
- the portable body-velocity setpoint (:data:`FRAME_BODY_NED`, :data:`MASK_VELOCITY_YAW_RATE`);
- autopilot flavours and their mode numbers (:class:`Autopilot`, :func:`mode_command_params`,
  :func:`mode_name`), PX4's custom-mode encoding (:class:`Px4MainMode`,
  :class:`Px4AutoSubMode`, :func:`px4_custom_mode`, :func:`decode_px4_custom_mode`);
- command and result codes, component ids, EXTENDED_SYS_STATE's :class:`LandedState`;
- PX4 SITL's UDP port bases and system ids (used by the link and by the simulator).

The module holds no state and does no I/O (:func:`parse_datagram` only advances the parser
it is given).
"""

from __future__ import annotations

import enum

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = [
    "mavlink2",
    "Autopilot",
    "FRAME_LOCAL_NED",
    "FRAME_LOCAL_OFFSET_NED",
    "FRAME_BODY_NED",
    "FRAME_BODY_OFFSET_NED",
    "FRAME_BODY_FRD",
    "FRAME_NAMES",
    "PX4_SETPOINT_FRAMES",
    "ARDUPILOT_SETPOINT_FRAMES",
    "BODY_FRAMES",
    "MASK_BITS",
    "MASK_POSITION",
    "MASK_VELOCITY",
    "MASK_ACCELERATION",
    "MASK_FORCE",
    "MASK_YAW",
    "MASK_YAW_RATE",
    "MASK_VELOCITY_YAW_RATE",
    "ONBOARD_COMPONENT_ID",
    "AUTOPILOT_COMPONENT_ID",
    "PX4_SITL_AUTOPILOT_PORT_BASE",
    "PX4_SITL_ONBOARD_PORT_BASE",
    "px4_sitl_system_id",
    "frame_name",
    "describe_type_mask",
    "autopilot_from_heartbeat",
    "mode_command_params",
    "mode_name",
    "PX4_MODES",
    "Px4MainMode",
    "Px4AutoSubMode",
    "px4_custom_mode",
    "decode_px4_custom_mode",
    "ARDUCOPTER_MODES",
    "ARM_FORCE_MAGIC",
    "command_result_name",
    "parse_datagram",
    "LandedState",
    "LANDED_STATE_NAMES",
]

# --- SET_POSITION_TARGET_LOCAL_NED (#84) ---------------------------------------------------
FRAME_LOCAL_NED = 1
FRAME_LOCAL_OFFSET_NED = 7
FRAME_BODY_NED = 8          # vx, vy rotated by yaw only; vz down.  PX4 and ArduCopter accept it.
FRAME_BODY_OFFSET_NED = 9
FRAME_BODY_FRD = 12

FRAME_NAMES: dict[int, str] = {
    0: "GLOBAL",
    1: "LOCAL_NED",
    3: "GLOBAL_RELATIVE_ALT",
    5: "GLOBAL_INT",
    6: "GLOBAL_RELATIVE_ALT_INT",
    7: "LOCAL_OFFSET_NED",
    8: "BODY_NED",
    9: "BODY_OFFSET_NED",
    10: "GLOBAL_TERRAIN_ALT",
    11: "GLOBAL_TERRAIN_ALT_INT",
    12: "BODY_FRD",
    20: "LOCAL_FRD",
    21: "LOCAL_FLU",
}

#: Frames PX4 accepts for SET_POSITION_TARGET_LOCAL_NED (others are rejected).
PX4_SETPOINT_FRAMES = frozenset({FRAME_LOCAL_NED, FRAME_BODY_NED})
#: Frames ArduCopter accepts (it stops the vehicle on BODY_FRD).
ARDUPILOT_SETPOINT_FRAMES = frozenset(
    {FRAME_LOCAL_NED, FRAME_LOCAL_OFFSET_NED, FRAME_BODY_NED, FRAME_BODY_OFFSET_NED})
#: Frames whose velocity is expressed in a vehicle-attached (body or yaw-aligned) frame.
BODY_FRAMES = frozenset({FRAME_BODY_NED, FRAME_BODY_OFFSET_NED, FRAME_BODY_FRD})

#: type_mask bits; a set bit means "ignore this field".
MASK_BITS: dict[str, int] = {
    "x": 1, "y": 2, "z": 4,
    "vx": 8, "vy": 16, "vz": 32,
    "afx": 64, "afy": 128, "afz": 256,
    "force": 512,
    "yaw": 1024, "yaw_rate": 2048,
}
#: The type_mask bits of each field group (set = ignore the group).
MASK_POSITION = MASK_BITS["x"] | MASK_BITS["y"] | MASK_BITS["z"]              # 7
MASK_VELOCITY = MASK_BITS["vx"] | MASK_BITS["vy"] | MASK_BITS["vz"]           # 56
MASK_ACCELERATION = MASK_BITS["afx"] | MASK_BITS["afy"] | MASK_BITS["afz"]    # 448
MASK_FORCE = MASK_BITS["force"]                                               # 512
MASK_YAW = MASK_BITS["yaw"]                                                   # 1024
MASK_YAW_RATE = MASK_BITS["yaw_rate"]                                         # 2048
#: Velocity and yaw rate used, everything else ignored: 1 + 2 + 4 + 64 + 128 + 256 + 1024.
MASK_VELOCITY_YAW_RATE = 1479
assert MASK_VELOCITY_YAW_RATE == MASK_POSITION | MASK_ACCELERATION | MASK_YAW

#: Component id of an onboard (companion) computer, MAV_COMP_ID_ONBOARD_COMPUTER.
ONBOARD_COMPONENT_ID = 191
#: Component id of the (first) autopilot, MAV_COMP_ID_AUTOPILOT1.
AUTOPILOT_COMPONENT_ID = 1

# --- PX4 SITL ------------------------------------------------------------------------------
#: PX4 SITL instance k binds its onboard/API link on UDP 14580 + k ...
PX4_SITL_AUTOPILOT_PORT_BASE = 14580
#: ... and sends to 14540 + k, where the onboard computer / MAVSDK (``udp://:14540``) listens.
PX4_SITL_ONBOARD_PORT_BASE = 14540


def px4_sitl_system_id(instance: int) -> int:
    """MAVLink system id of PX4 SITL instance ``k``: ``k + 1``."""
    return int(instance) + 1


def frame_name(frame: int) -> str:
    """``MAV_FRAME`` number -> its name, e.g. ``8 -> "BODY_NED"``; unknown -> ``"FRAME_<n>"``."""
    return FRAME_NAMES.get(int(frame), f"FRAME_{int(frame)}")


def _group_words(used: list[str], group: tuple[str, ...], word: str) -> str | None:
    present = [f for f in group if f in used]
    if not present:
        return None
    if len(present) == len(group):
        return word
    return f"{word} ({'/'.join(present)} only)"


def describe_type_mask(type_mask: int) -> str:
    """Describe a ``type_mask`` in words: which setpoint fields the autopilot will use.

    Parameters
    ----------
    type_mask : int
        The ``SET_POSITION_TARGET_*`` ``type_mask`` (a set bit means "ignore").

    Returns
    -------
    str
        E.g. ``"uses velocity + yaw rate (ignores position, acceleration, yaw)"`` for 1479.
    """
    mask = int(type_mask)
    used = [name for name, bit in MASK_BITS.items() if not (mask & bit) and name != "force"]
    groups = (
        (("x", "y", "z"), "position"),
        (("vx", "vy", "vz"), "velocity"),
        (("afx", "afy", "afz"), "acceleration"),
        (("yaw",), "yaw"),
        (("yaw_rate",), "yaw rate"),
    )
    uses, ignores = [], []
    for fields, word in groups:
        w = _group_words(used, fields, word)
        if w is None:
            ignores.append(word)
        else:
            uses.append(w)
    text = ("uses " + " + ".join(uses)) if uses else "uses nothing"
    if ignores:
        text += f" (ignores {', '.join(ignores)})"
    if mask & MASK_BITS["force"]:
        text += "; FORCE bit set (acceleration read as force)"
    unknown = mask & ~sum(MASK_BITS.values())
    if unknown:
        text += f"; unknown bits 0x{unknown:x}"
    return text


# --- autopilots and modes ------------------------------------------------------------------
class Autopilot(enum.Enum):
    """Autopilot flavour, detected from the vehicle's HEARTBEAT ``autopilot`` field."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"
    UNKNOWN = "unknown"


MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_INVALID = 8
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1


def autopilot_from_heartbeat(autopilot_field: int) -> Autopilot:
    """Map HEARTBEAT ``autopilot`` (MAV_AUTOPILOT) to :class:`Autopilot`."""
    if autopilot_field == MAV_AUTOPILOT_PX4:
        return Autopilot.PX4
    if autopilot_field == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return Autopilot.ARDUPILOT
    return Autopilot.UNKNOWN


def is_vehicle_heartbeat(msg) -> bool:
    """True for a HEARTBEAT from an autopilot (not a GCS, companion computer or our own)."""
    return (msg.autopilot != MAV_AUTOPILOT_INVALID
            and msg.type not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER))


class Px4MainMode(enum.IntEnum):
    """PX4 main modes (px4_custom_mode.h)."""

    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class Px4AutoSubMode(enum.IntEnum):
    """PX4 sub modes of AUTO."""

    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT custom_mode of a PX4 mode: ``main << 16 | sub << 24``."""
    return (int(main) << 16) | (int(sub) << 24)


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT custom_mode."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


_M, _S = Px4MainMode, Px4AutoSubMode
#: PX4 custom modes: name -> (main mode, sub mode).  HEARTBEAT custom_mode = main<<16 | sub<<24.
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (int(_M.MANUAL), 0),
    "ALTCTL": (int(_M.ALTCTL), 0),
    "POSCTL": (int(_M.POSCTL), 0),
    "AUTO_READY": (int(_M.AUTO), int(_S.READY)),
    "TAKEOFF": (int(_M.AUTO), int(_S.TAKEOFF)),
    "HOLD": (int(_M.AUTO), int(_S.LOITER)),          # AUTO.LOITER
    "MISSION": (int(_M.AUTO), int(_S.MISSION)),
    "RTL": (int(_M.AUTO), int(_S.RTL)),
    "LAND": (int(_M.AUTO), int(_S.LAND)),
    "ACRO": (int(_M.ACRO), 0),
    "OFFBOARD": (int(_M.OFFBOARD), 0),
    "STABILIZED": (int(_M.STABILIZED), 0),
}
del _M, _S
#: ArduCopter mode numbers (HEARTBEAT custom_mode and DO_SET_MODE param2).
ARDUCOPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5,
    "RTL": 6, "CIRCLE": 7, "LAND": 9, "DRIFT": 11, "SPORT": 13, "POSHOLD": 16,
    "BRAKE": 17, "SMART_RTL": 21,
}
#: Modes this package commands, per flavour (what :meth:`VehicleLink.set_mode` accepts).
#: ``HOLD`` on ArduCopter maps to LOITER, so the daemon's "hold" reaction is portable.
COMMANDABLE_MODES: dict[Autopilot, tuple[str, ...]] = {
    Autopilot.PX4: ("OFFBOARD", "HOLD", "LAND"),
    Autopilot.ARDUPILOT: ("GUIDED", "LAND", "HOLD"),
}
#: The mode in which each flavour follows external velocity setpoints.
EXTERNAL_CONTROL_MODE: dict[Autopilot, str] = {
    Autopilot.PX4: "OFFBOARD",
    Autopilot.ARDUPILOT: "GUIDED",
}

MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_SET_MESSAGE_INTERVAL = 511
ARM_FORCE_MAGIC = 21196
#: DO_SET_MODE param1 sent to PX4: CUSTOM_MODE_ENABLED | MANUAL_INPUT | GUIDED | STABILIZE,
#: as QGroundControl and MAVROS send it; PX4 reads only the CUSTOM_MODE_ENABLED bit.
PX4_SET_MODE_BASE = 29


def mode_command_params(autopilot: Autopilot, mode: str) -> tuple[float, float, float]:
    """DO_SET_MODE (176) ``(param1, param2, param3)`` for ``mode`` on ``autopilot``.

    Raises
    ------
    ValueError
        If the flavour is unknown or the mode is not one this package commands on it.
    """
    name = mode.upper()
    allowed = COMMANDABLE_MODES.get(autopilot)
    if allowed is None:
        raise ValueError(f"cannot set mode {name!r}: autopilot flavour is {autopilot.value} "
                         "(need a PX4 or ArduPilot heartbeat first)")
    if name not in allowed:
        raise ValueError(f"mode {name!r} is not supported on {autopilot.value}; "
                         f"choose one of {', '.join(allowed)}")
    if autopilot is Autopilot.PX4:
        main, sub = PX4_MODES[name]
        return float(PX4_SET_MODE_BASE), float(main), float(sub)
    number = ARDUCOPTER_MODES["LOITER" if name == "HOLD" else name]
    return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(number), 0.0


def custom_mode_of(autopilot: Autopilot, mode: str) -> int:
    """The HEARTBEAT ``custom_mode`` a vehicle reports while in ``mode``."""
    name = mode.upper()
    if autopilot is Autopilot.PX4:
        return px4_custom_mode(*PX4_MODES[name])
    if autopilot is Autopilot.ARDUPILOT:
        return ARDUCOPTER_MODES["LOITER" if name == "HOLD" else name]
    raise ValueError(f"no mode numbers for autopilot flavour {autopilot.value}")


def mode_name(autopilot: Autopilot, custom_mode: int) -> str:
    """HEARTBEAT ``custom_mode`` -> mode name for the flavour (``"UNKNOWN(<n>)"`` if unlisted).

    ArduPilot's LOITER is reported as ``"LOITER"`` (it is what ``HOLD`` selects there).
    """
    cm = int(custom_mode)
    if autopilot is Autopilot.PX4:
        main, sub = decode_px4_custom_mode(cm)
        for name, (m, s) in PX4_MODES.items():
            if m == main and (s == sub or (m != Px4MainMode.AUTO and s == 0)):
                return name
        return f"UNKNOWN({cm})"
    if autopilot is Autopilot.ARDUPILOT:
        for name, number in ARDUCOPTER_MODES.items():
            if number == cm:
                return name
        return f"UNKNOWN({cm})"
    return f"UNKNOWN({cm})"


_RESULT_NAMES = {
    0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
    5: "IN_PROGRESS", 6: "CANCELLED",
}


def command_result_name(result: int) -> str:
    """MAV_RESULT number -> name."""
    return _RESULT_NAMES.get(int(result), f"RESULT_{int(result)}")


class LandedState(int, enum.Enum):
    """EXTENDED_SYS_STATE landed_state (MAV_LANDED_STATE).

    An ``int`` mix-in (so ``int(state)`` is the wire value and it compares equal to it) that
    keeps :class:`enum.Enum`'s ``str()`` (``"LandedState.ON_GROUND"``), unlike IntEnum.
    """

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


#: EXTENDED_SYS_STATE landed_state (MAV_LANDED_STATE) number -> name.
LANDED_STATE_NAMES = {int(s): s.name for s in LandedState}


def parse_datagram(codec, data: bytes | None):
    """Feed one received datagram to a pymavlink ``codec`` and yield every message it
    completes, in order, ``BAD_DATA`` included (the caller decides what to do with those).

    Nothing is yielded for an empty ``data``.  Messages are yielded as they are parsed, so a
    caller that handles each one before asking for the next sees the same order as a
    hand-written ``parse_char`` loop.
    """
    chunk = data
    while data:
        m = codec.parse_char(chunk)
        chunk = b""
        if m is None:
            return
        yield m


def discard_partial_frame(codec) -> int:
    """Drop whatever a pymavlink ``codec`` holds of an incomplete frame; return its size in B.

    For datagram links (UDP) only: a frame never spans two datagrams, so bytes left after
    :func:`parse_datagram` are a truncated or hostile frame whose claimed length would
    otherwise swallow the start of the next datagram.  (pymavlink keeps them in ``buf``
    from ``buf_index`` on and remembers the length it expects in ``expected_length``; a
    codec without those internals is left alone and 0 returned.)
    """
    if not all(hasattr(codec, a) for a in ("buf", "buf_index", "expected_length", "buf_len")):
        return 0
    left = codec.buf_len()
    codec.buf = bytearray()
    codec.buf_index = 0
    codec.expected_length = mavlink2.HEADER_LEN_V1 + 2
    return left


def compact_parser(codec, threshold_bytes: int = 4096) -> None:
    """Free the bytes a pymavlink ``codec`` has already parsed (stream links).

    pymavlink 2.4.50 empties its buffer only when nothing is left in it, so on a stream
    that always ends mid-frame (TCP, serial; or garbage ending in a frame header) the
    consumed prefix grows without bound.  Keeps the unparsed tail.  (No-op on a codec
    without pymavlink's ``buf`` / ``buf_index``.)
    """
    if not isinstance(getattr(codec, "buf", None), bytearray) \
            or not isinstance(getattr(codec, "buf_index", None), int):
        return
    if codec.buf_index > threshold_bytes:
        del codec.buf[:codec.buf_index]
        codec.buf_index = 0
