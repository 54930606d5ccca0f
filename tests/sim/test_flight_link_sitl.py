"""The project's own MAVLink client (flight.link.VehicleLink + SetpointStreamer) flies a
simulated vehicle: heartbeat/flavour detection, telemetry requests, arm, PX4 (AMSL)
takeoff, the offboard hand-over, body-velocity tracking and landing.

The link works on wall-clock time (threads, timeouts), so here the fleet runs paced to the
wall clock in a background thread, at 3x real time: the autopilot's rules are in sim time,
so the link's 20 Hz stream arrives at ~7 Hz of sim time (still > 2 Hz) and its 1 s warm-up
covers 3 s of sim time.  Tolerance on tracking: 0.1 m/s and 0.05 rad/s, twice the lockstep
test's bounds, because telemetry arrives with thread and pacing jitter.
"""

from __future__ import annotations

import threading
import time

import pytest

link_mod = pytest.importorskip("flight.link")

from sim.vehicles import FleetConfig, SitlFleet  # noqa: E402

SPEED = 3.0


def _wait(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@pytest.mark.slow
def test_flight_link_flies_the_simulated_vehicle():
    link = link_mod.VehicleLink(link_mod.LinkConfig(connection="udpin:127.0.0.1:0", target_system=1))
    link.connect()
    port = link.local_address[1]
    stop = threading.Event()
    fleet = SitlFleet(FleetConfig(n_vehicles=1, local_port_base=0, remote_port_base=port)).start()
    sim = threading.Thread(target=fleet.run, kwargs=dict(realtime=True, speed=SPEED,
                                                         should_stop=stop.is_set), daemon=True)
    sim.start()
    streamer = None
    try:
        info = link.wait_heartbeat(5.0)
        assert info.autopilot.name == "PX4" and info.component_id == 1
        results = link.request_telemetry()
        assert all(r.ok for r in results), results
        time.sleep(0.5)                                   # GLOBAL_POSITION_INT -> home AMSL
        link.arm()
        link.takeoff(2.0)
        assert _wait(lambda: link.telemetry().landed_state.value == link_mod.LandedState.IN_AIR
                     and link.telemetry().mode.value == "HOLD", 8.0)
        ap = fleet.autopilots[0]
        assert abs(fleet.world.position_enu_m(0)[2] - ap.home_enu_m[2] - 2.0) < 0.2

        streamer = link_mod.SetpointStreamer(link)
        streamer.hold_zero(3.0)
        link.engage_offboard(streamer)
        assert _wait(lambda: link.telemetry().mode.value == "OFFBOARD", 2.0)
        cmd_v, cmd_w = (0.6, -0.2, 0.0), 0.3
        end = time.monotonic() + 3.0 / SPEED + 1.0        # > 3 s of sim time to settle
        while time.monotonic() < end:
            streamer.update(cmd_v, cmd_w, link.clock())
            time.sleep(0.05)
        tm = link.telemetry()
        v = tm.vel_body_flu_m_s.value
        assert max(abs(a - b) for a, b in zip(v, cmd_v)) < 0.1, v
        assert abs(tm.yaw_rate_flu_rad_s.value - cmd_w) < 0.05
        streamer.stop()
        link.land()
        assert _wait(lambda: link.telemetry().landed_state.value == link_mod.LandedState.ON_GROUND, 10.0)
        assert _wait(lambda: link.telemetry().armed.value is False, 4.0)
    finally:
        if streamer is not None:
            streamer.stop()
        stop.set()
        sim.join(5.0)
        fleet.close()
        link.close()
