"""Build .tlog files for tests with the real codec (a vehicle and a sender, both scripted)."""

from __future__ import annotations

from flight import protocol
from flight.link import velocity_setpoint_message
from flight.protocol import Autopilot, mavlink2
from flight.tlog import TlogWriter

T0 = 1_765_500_000.0   # Dec 2025, seconds since the epoch


class TlogBuilder:
    """Write vehicle heartbeats and setpoints to a .tlog at chosen times."""

    def __init__(self, path, vehicle_sysid: int = 1) -> None:
        self.writer = TlogWriter(path).open()
        self.vehicle = mavlink2.MAVLink(None, srcSystem=vehicle_sysid, srcComponent=1)
        self.sender = mavlink2.MAVLink(None, srcSystem=vehicle_sysid, srcComponent=191)
        self.sysid = vehicle_sysid

    def heartbeat(self, t: float, autopilot: Autopilot, mode: str, armed: bool) -> None:
        ap = (protocol.MAV_AUTOPILOT_PX4 if autopilot is Autopilot.PX4
              else protocol.MAV_AUTOPILOT_ARDUPILOTMEGA)
        base = 1 | (128 if armed else 0)
        msg = mavlink2.MAVLink_heartbeat_message(
            2, ap, base, protocol.custom_mode_of(autopilot, mode), 4, 3)
        self.writer.write(msg.pack(self.vehicle), T0 + t)

    def command(self, t: float, command: int, *params: float, result: int = 0) -> None:
        """A COMMAND_LONG from the sender and the vehicle's COMMAND_ACK right after it."""
        p = tuple(params) + (0.0,) * (7 - len(params))
        self.writer.write(mavlink2.MAVLink_command_long_message(
            self.sysid, 1, command, 0, *p).pack(self.sender), T0 + t)
        self.writer.write(mavlink2.MAVLink_command_ack_message(
            command, result, 0, 0, self.sysid, 191).pack(self.vehicle), T0 + t + 0.002)

    def setpoint(self, t: float, vel_flu=(0.0, 0.0, 0.0), yaw_rate_flu=0.0, *,
                 frame: int | None = None, mask: int | None = None) -> None:
        msg = velocity_setpoint_message(int(t * 1000), self.sysid, 1, vel_flu, yaw_rate_flu)
        if frame is not None:
            msg.coordinate_frame = frame
        if mask is not None:
            msg.type_mask = mask
        self.writer.write(msg.pack(self.sender), T0 + t)

    def stream(self, t_start: float, t_end: float, rate_hz: float, **kw) -> None:
        n = int(round((t_end - t_start) * rate_hz))
        for i in range(n):
            self.setpoint(t_start + i / rate_hz, **kw)

    def close(self) -> None:
        self.writer.close()
