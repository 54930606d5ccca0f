"""A small scripted MAVLink client for the SITL tests: a UDP socket and pymavlink's MAVLink 2
codec (no mavutil, so no process-wide dialect state), acting like an onboard computer
(component 191, MAV_TYPE_ONBOARD_CONTROLLER)."""

from __future__ import annotations

import socket

from pymavlink.dialects.v20 import common as mavlink

ONBOARD_COMPONENT = 191


class _Writer:
    def __init__(self, client: "ScriptedClient") -> None:
        self._client = client

    def write(self, buf: bytes) -> None:
        if self._client.peer is None:
            raise RuntimeError("no autopilot heard yet: cannot send")
        self._client.sock.sendto(buf, self._client.peer)


class ScriptedClient:
    """Listens on a free loopback port (like MAVSDK on 14540) and learns the autopilot's
    address from its first packet."""

    def __init__(self, system_id: int = 1, port: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(("127.0.0.1", port))
        except OSError:
            self.sock.close()
            raise
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.peer: tuple[str, int] | None = None
        self.mav = mavlink.MAVLink(_Writer(self), srcSystem=system_id, srcComponent=ONBOARD_COMPONENT)
        self.received: list = []
        self.last: dict[str, object] = {}
        self.acks: list = []

    def close(self) -> None:
        self.sock.close()

    def poll(self) -> list:
        """Read everything pending; remember the latest message of each type."""
        out = []
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            self.peer = addr
            for msg in self.mav.parse_buffer(data) or []:
                out.append(msg)
                self.last[msg.get_type()] = msg
                if msg.get_type() == "COMMAND_ACK":
                    self.acks.append(msg)
        self.received.extend(out)
        return out

    def command(self, target: int, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(target, 1, command, 0, *p)

    def velocity_body(self, target: int, time_boot_ms: int, vx_frd: float, vy_frd: float,
                      vz_frd: float, yaw_rate_frd: float, frame: int = mavlink.MAV_FRAME_BODY_NED,
                      type_mask: int = 1479) -> None:
        self.mav.set_position_target_local_ned_send(
            time_boot_ms, target, 1, frame, type_mask, 0.0, 0.0, 0.0,
            vx_frd, vy_frd, vz_frd, 0.0, 0.0, 0.0, 0.0, yaw_rate_frd)

    def heartbeat(self) -> None:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                0, 0, mavlink.MAV_STATE_ACTIVE)


class Lockstep:
    """World + autopilots + one scripted client, advanced together in simulation time.

    Each physics step: every autopilot steps at the current sim time (reads packets,
    controls, sends telemetry), the client reads what arrived and may send, then the world
    advances.  No wall-clock sleeps anywhere.
    """

    def __init__(self, world, autopilots, client: ScriptedClient) -> None:
        self.world = world
        self.autopilots = list(autopilots)
        self.client = client
        self.last_setpoint_sent_s: float | None = None

    def run(self, duration_s: float, on_step=None) -> None:
        """Advance ``duration_s``; ``on_step(k, time_s)`` is called after the client polled."""
        n = int(round(duration_s / self.world.timestep_s))
        for k in range(n):
            t = self.world.time_s
            for ap in self.autopilots:
                ap.step(t)
            self.client.poll()
            if on_step is not None:
                on_step(k, t)
            self.world.step()

    def stream(self, duration_s: float, target: int, setpoint_frd, rate_hz: float = 20.0,
               on_step=None, **kwargs) -> None:
        """Advance while streaming a body-frame velocity setpoint (vx, vy, vz, yaw_rate in
        MAV_FRAME_BODY_NED / FRD convention) at ``rate_hz``."""
        every = max(1, int(round(1.0 / (rate_hz * self.world.timestep_s))))

        def step(k, t):
            if k % every == 0:
                self.client.velocity_body(target, int(t * 1000), *setpoint_frd, **kwargs)
                self.last_setpoint_sent_s = t
            if on_step is not None:
                on_step(k, t)

        self.run(duration_s, step)

    def until(self, predicate, timeout_s: float) -> bool:
        """Advance until ``predicate()`` holds (checked every step) or ``timeout_s``."""
        n = int(round(timeout_s / self.world.timestep_s))
        for _ in range(n):
            if predicate():
                return True
            self.run(self.world.timestep_s)
        return predicate()
