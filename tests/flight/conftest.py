"""Fixtures: a VehicleLink and a ScriptedVehicle talking over UDP loopback on free ports."""

from __future__ import annotations

import pytest

from flight.link import LinkConfig, VehicleLink
from flight.protocol import Autopilot
from tests.flight.scripted_vehicle import ScriptedVehicle


@pytest.fixture
def make_pair():
    """Factory: ``make_pair(autopilot, link=dict(...), vehicle=dict(...)) -> (link, vehicle)``.

    The link binds udpin:127.0.0.1:0 (a free port); the vehicle binds another free port and
    sends to the link, as PX4 SITL sends from 14580+k to 14540+k.  Short command timeouts
    keep the suite fast: 0.2 s per attempt is > 100x the loopback round trip.
    """
    made = []

    def _make(autopilot: Autopilot = Autopilot.PX4, link: dict | None = None,
              vehicle: dict | None = None, clock=None):
        params = dict(connection="udpin:127.0.0.1:0", target_system=1, ack_timeout_s=0.2,
                      command_retries=2, offboard_warmup_s=0.25, heartbeat_hz=10.0)
        params.update(link or {})
        kwargs = {} if clock is None else {"clock": clock}
        lk = VehicleLink(LinkConfig(**params), **kwargs).connect()
        veh = ScriptedVehicle(autopilot, **(vehicle or {})).start(peer=lk.local_address)
        made.append((lk, veh))
        return lk, veh

    yield _make
    for lk, veh in made:
        lk.close()
        veh.close()
