"""Fixtures: real Zenoh sessions on loopback TCP, free ports, multicast scouting off."""

from __future__ import annotations

import socket
import threading
from contextlib import ExitStack

import pytest
import zenoh

from planner.peers import PeerBus, zenoh_config

WAIT_S = 10.0  # upper bound of every event-driven wait; normally met in milliseconds


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Net:
    """A loopback Zenoh network: a hub endpoint every bus listens on or connects to."""

    def __init__(self, stack: ExitStack):
        self.stack = stack
        self.hub = f"tcp/127.0.0.1:{free_port()}"
        self._hub_taken = False

    def config(self) -> zenoh.Config:
        if not self._hub_taken:
            self._hub_taken = True
            return zenoh_config(listen=[self.hub])
        return zenoh_config(listen=["tcp/127.0.0.1:0"], connect=[self.hub])

    def bus(self, swarm: str = "alpha", vehicle_id: int | None = None, **kw) -> PeerBus:
        bus = PeerBus(swarm, vehicle_id, **kw)
        bus.open(self.config())
        self.stack.callback(bus.close)
        return bus

    def raw_session(self) -> zenoh.Session:
        s = zenoh.open(self.config())
        self.stack.callback(s.close)
        return s


@pytest.fixture
def net():
    with ExitStack() as stack:
        yield Net(stack)


def wait_alive(bus: PeerBus, ids) -> None:
    ids = set(ids)
    assert bus.wait_until(lambda: ids <= bus.alive(), WAIT_S), (ids, bus.alive())


def matched_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A raw publisher, returned once a remote subscriber matches its key (event-driven)."""
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    matched = threading.Event()
    listener = pub.declare_matching_listener(
        lambda status: matched.set() if status.matching else None)
    if pub.matching_status:
        matched.set()
    assert matched.wait(WAIT_S), f"no subscriber matched {key}"
    listener.undeclare()
    return pub
