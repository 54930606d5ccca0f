"""A scripted MAVLink vehicle for tests: a real peer on UDP loopback, not a mock.

It speaks MAVLink 2 through pymavlink's codec on its own socket, like PX4 SITL's offboard
port: it sends HEARTBEAT (PX4 or ArduPilot flavour), ATTITUDE, ODOMETRY or
LOCAL_POSITION_NED, EXTENDED_SYS_STATE and GLOBAL_POSITION_INT at configured rates,
answers COMMAND_LONG with COMMAND_ACK (arm, mode, takeoff, message interval), and records
every setpoint and command it receives with its arrival time.  Scripted behaviours: stay
silent to some commands, answer only from the n-th attempt, deny some, refuse OFFBOARD
unless setpoints have been streaming (as PX4 does).
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from dataclasses import dataclass

from flight import protocol
from flight.protocol import Autopilot, mavlink2


@dataclass(frozen=True)
class Received:
    """A message the vehicle received, with its arrival time (time.monotonic)."""

    t: float
    msg: object


class ScriptedVehicle:
    """A loopback MAVLink vehicle.

    Parameters
    ----------
    autopilot : Autopilot
        PX4 or ARDUPILOT: heartbeat ``autopilot`` field and mode numbering.
    system_id, component_id : int
    heartbeat_hz, telemetry_hz : float
        Faster than a real vehicle's 1 Hz heartbeat so tests wait less.
    velocity_source : str
        ``"odometry"`` (ODOMETRY, body FRD) or ``"local_position"`` (LOCAL_POSITION_NED).
    offboard_min_stream_s : float
        PX4 flavour: OFFBOARD is denied unless setpoints have arrived for this long, the
        last one less than 0.5 s ago.
    signing_key : bytes, optional
        Sign outgoing packets (stock pymavlink signing).
    verify_first : bool
        With ``signing_key``: check incoming signatures with the project's
        :func:`flight.signing.install_signing` (verify the HMAC first, count rejections in
        ``signing_stats``; every unsigned packet refused) instead of pymavlink's stock check.
    """

    def __init__(self, autopilot: Autopilot = Autopilot.PX4, *, system_id: int = 1,
                 component_id: int = 1, heartbeat_hz: float = 20.0,
                 telemetry_hz: float = 20.0, velocity_source: str = "odometry",
                 offboard_min_stream_s: float = 0.2, signing_key: bytes | None = None,
                 send_telemetry: bool = True, verify_first: bool = False) -> None:
        self.autopilot = autopilot
        self.system_id = system_id
        self.component_id = component_id
        self.heartbeat_hz = heartbeat_hz
        self.telemetry_hz = telemetry_hz
        self.velocity_source = velocity_source
        self.offboard_min_stream_s = offboard_min_stream_s
        self.signing_key = signing_key
        self.send_telemetry = send_telemetry
        self.verify_first = verify_first
        self.signing_stats = None
        # scripted behaviour
        self.silent_commands: set[int] = set()
        self.answer_from_attempt: dict[int, int] = {}
        self.deny_commands: set[int] = set()
        self.unsupported_intervals: set[int] = set()
        # vehicle state
        self.armed = False
        self.custom_mode = 0
        self.landed_state = 1
        self.vel_body_frd_m_s = (0.0, 0.0, 0.0)
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self.yaw_ned_rad = 0.0
        self.yawspeed_frd_rad_s = 0.0
        self.home_amsl_m = 100.0
        # records
        self.setpoints: list[Received] = []
        self.commands: list[Received] = []
        self.heartbeats: list[Received] = []
        self.intervals_us: dict[int, float] = {}
        self.takeoff_altitudes: list[float] = []
        self._cond = threading.Condition()
        self._sock: socket.socket | None = None
        self._peer = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._mav = None
        self._send_lock = threading.Lock()
        self._setpoint_stream_start: float | None = None
        #: set to stop sending anything (heartbeats, telemetry); commands are still answered
        self.paused = threading.Event()

    # -- lifecycle --
    def start(self, peer: tuple[str, int] | None = None) -> "ScriptedVehicle":
        """Bind 127.0.0.1:0; send to ``peer`` (else to whoever sends first)."""
        self._mav = mavlink2.MAVLink(None, srcSystem=self.system_id,
                                     srcComponent=self.component_id)
        self._mav.robust_parsing = True
        if self.signing_key is not None:
            self._mav.signing.secret_key = self.signing_key
            self._mav.signing.sign_outgoing = True
            self._mav.signing.link_id = 1
            self._mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
            if self.verify_first:
                from flight.signing import install_signing
                self.signing_stats = install_signing(self._mav, self.signing_key, link_id=1)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(("127.0.0.1", 0))
        self._peer = peer
        self._stop.clear()
        self._threads = [threading.Thread(target=self._rx, daemon=True),
                         threading.Thread(target=self._tx, daemon=True)]
        for t in self._threads:
            t.start()
        return self

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- helpers for tests --
    def wait_for(self, predicate, timeout_s: float = 3.0) -> bool:
        """Wait until ``predicate(self)`` is true (re-checked on each received message)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not predicate(self):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(min(remaining, 0.05))
        return True

    def send(self, msg) -> None:
        with self._send_lock:
            buf = msg.pack(self._mav)
            self._mav.seq = (self._mav.seq + 1) % 256
        self.send_raw(buf)

    def send_raw(self, data: bytes) -> None:
        if self._peer is not None:
            self._sock.sendto(data, self._peer)

    def heartbeat_message(self):
        ap = (protocol.MAV_AUTOPILOT_PX4 if self.autopilot is Autopilot.PX4
              else protocol.MAV_AUTOPILOT_ARDUPILOTMEGA)
        base = protocol.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            protocol.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
        return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, ap, base,
                                                  self.custom_mode, mavlink2.MAV_STATE_ACTIVE,
                                                  3)

    def mode(self) -> str:
        return protocol.mode_name(self.autopilot, self.custom_mode)

    # -- threads --
    def _tx(self) -> None:
        hb_period = 1.0 / self.heartbeat_hz
        tm_period = 1.0 / self.telemetry_hz
        next_hb = next_tm = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if self.paused.is_set():
                next_hb = next_tm = now + hb_period
            if now >= next_hb:
                self.send(self.heartbeat_message())
                next_hb += hb_period
            if self.send_telemetry and now >= next_tm:
                self._send_telemetry()
                next_tm += tm_period
            nxt = min(next_hb, next_tm) if self.send_telemetry else next_hb
            self._stop.wait(max(nxt - time.monotonic(), 0.0))

    def _send_telemetry(self) -> None:
        ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
        self.send(mavlink2.MAVLink_attitude_message(
            ms, self.roll_rad, self.pitch_rad, self.yaw_ned_rad, 0.0, 0.0,
            self.yawspeed_frd_rad_s))
        vx, vy, vz = self.vel_body_frd_m_s
        c, s = math.cos(self.yaw_ned_rad), math.sin(self.yaw_ned_rad)
        if self.velocity_source == "odometry":
            # level attitude: quaternion of a pure yaw rotation
            q = [math.cos(self.yaw_ned_rad / 2), 0.0, 0.0, math.sin(self.yaw_ned_rad / 2)]
            self.send(mavlink2.MAVLink_odometry_message(
                ms * 1000, protocol.FRAME_LOCAL_NED, protocol.FRAME_BODY_FRD, 0.0, 0.0, 0.0,
                q, vx, vy, vz, 0.0, 0.0, self.yawspeed_frd_rad_s, [math.nan] * 21,
                [math.nan] * 21))
        else:
            self.send(mavlink2.MAVLink_local_position_ned_message(
                ms, 0.0, 0.0, 0.0, c * vx - s * vy, s * vx + c * vy, vz))
        self.send(mavlink2.MAVLink_extended_sys_state_message(0, self.landed_state))
        self.send(mavlink2.MAVLink_global_position_int_message(
            ms, 0, 0, int(self.home_amsl_m * 1000), 0, 0, 0, 0, 0))

    def _rx(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._sock], [], [], 0.05)
            if not ready:
                continue
            try:
                data, addr = self._sock.recvfrom(65535)
            except OSError:
                return
            if self._peer is None:
                self._peer = addr
            chunk = data
            while True:
                m = self._mav.parse_char(chunk)
                chunk = b""
                if m is None:
                    break
                if m.get_type() == "BAD_DATA":
                    continue
                self._on_message(m)

    def _on_message(self, m) -> None:
        now = time.monotonic()
        mtype = m.get_type()
        with self._cond:
            if mtype == "HEARTBEAT":
                self.heartbeats.append(Received(now, m))
            elif mtype == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == self.system_id:
                last = self.setpoints[-1].t if self.setpoints else None
                if last is None or now - last > 0.5:
                    self._setpoint_stream_start = now
                self.setpoints.append(Received(now, m))
            elif mtype == "COMMAND_LONG" and m.target_system == self.system_id:
                self.commands.append(Received(now, m))
                result = self._command_result(m, now)
                if result is not None:
                    self.send(mavlink2.MAVLink_command_ack_message(
                        m.command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))
            self._cond.notify_all()

    def _command_result(self, m, now: float) -> int | None:
        cmd = m.command
        if cmd in self.silent_commands:
            return None
        if m.confirmation + 1 < self.answer_from_attempt.get(cmd, 1):
            return None
        if cmd in self.deny_commands:
            return mavlink2.MAV_RESULT_DENIED
        if cmd == protocol.MAV_CMD_COMPONENT_ARM_DISARM:
            self.armed = m.param1 == 1.0
            self.landed_state = 1 if not self.armed else self.landed_state
            return mavlink2.MAV_RESULT_ACCEPTED
        if cmd == protocol.MAV_CMD_DO_SET_MODE:
            if not int(m.param1) & protocol.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink2.MAV_RESULT_DENIED
            if self.autopilot is Autopilot.PX4:
                custom = (int(m.param2) << 16) | (int(m.param3) << 24)
                if custom == protocol.custom_mode_of(Autopilot.PX4, "OFFBOARD"):
                    streaming = (self.setpoints and now - self.setpoints[-1].t < 0.5
                                 and now - self._setpoint_stream_start
                                 >= self.offboard_min_stream_s)
                    if not streaming:
                        return mavlink2.MAV_RESULT_DENIED
            else:
                custom = int(m.param2)
            self.custom_mode = custom
            return mavlink2.MAV_RESULT_ACCEPTED
        if cmd == protocol.MAV_CMD_NAV_TAKEOFF:
            self.takeoff_altitudes.append(m.param7)
            self.landed_state = 2
            return mavlink2.MAV_RESULT_ACCEPTED
        if cmd == protocol.MAV_CMD_SET_MESSAGE_INTERVAL:
            if int(m.param1) in self.unsupported_intervals:
                return mavlink2.MAV_RESULT_UNSUPPORTED
            self.intervals_us[int(m.param1)] = m.param2
            return mavlink2.MAV_RESULT_ACCEPTED
        return mavlink2.MAV_RESULT_UNSUPPORTED
