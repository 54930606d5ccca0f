"""Fixtures: an in-process daemon wired to real parts (Zenoh on loopback, MAVLink over UDP
loopback to a scripted vehicle), run on its own thread with the wall clock."""

from __future__ import annotations

import threading
from contextlib import ExitStack

import pytest

from flight.link import LinkConfig, SetpointStreamer, StreamerConfig, VehicleLink
from planner.daemon import Daemon
from planner.daemon_cli import FlightLinkAdapter
from planner.peers import PeerBus
from planner.ports import WallClock
from tests.daemon.helpers import Hub


class Rig:
    def __init__(self, stack: ExitStack) -> None:
        self.stack = stack
        self.hub = Hub()
        self.clock = WallClock()

    def bus(self, swarm: str, vehicle_id: int | None = None, **kw) -> PeerBus:
        bus = PeerBus(swarm, vehicle_id, **kw).open(self.hub.config())
        self.stack.callback(bus.close)
        return bus

    def vehicle(self, v):
        v.start()
        self.stack.callback(v.close)
        return v

    def daemon(self, vehicle_id: int, config, vehicle, swarm: str, *, run: bool = True,
               planner=None):
        """A Daemon for ``vehicle_id`` whose link talks udpout to ``vehicle``'s port."""
        host, port = vehicle.address
        link = VehicleLink(LinkConfig(connection=f"udpout:{host}:{port}",
                                      target_system=vehicle.system_id, heartbeat_hz=10.0,
                                      link_timeout_s=1.0,
                                      ack_timeout_s=0.2), clock=self.clock.now_s).connect()
        self.stack.callback(link.close)
        streamer = SetpointStreamer(link, StreamerConfig(rate_hz=config.daemon.setpoint_rate_hz))
        bus = self.bus(swarm, vehicle_id, leader_id=config.swarm.leader_id)
        d = Daemon(vehicle_id, config, link=FlightLinkAdapter(link, streamer), bus=bus,
                   ranges=bus, clock=self.clock, planner=planner)
        d.start(wait_ready_s=30.0)
        if run:
            stop = threading.Event()
            t = threading.Thread(target=d.run, args=(stop,), daemon=True)
            t.start()

            def halt():
                stop.set()
                t.join(timeout=10.0)
            self.stack.callback(halt)
            d.stop_event = stop
            d.thread = t
        return d


@pytest.fixture
def rig():
    with ExitStack() as stack:
        yield Rig(stack)
