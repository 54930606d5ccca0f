"""The link against the project's PX4-like SITL autopilot (sim/autopilot.py), end to end.

MuJoCo physics stepped in a thread at (about) real time, real MAVLink over UDP loopback,
the link's clock injected as the simulation clock.  Covers what the planner daemon will
do: heartbeat, telemetry rates, warm-up, OFFBOARD, arm, fly a body-frame command, then a
dead planner: the stream brakes and stops and the autopilot's own failsafe (HOLD) engages.
"""

from __future__ import annotations

import threading
import time

import pytest

pytest.importorskip("mujoco")
autopilot_mod = pytest.importorskip("sim.autopilot")
world_mod = pytest.importorskip("sim.world")

from flight.link import (LinkConfig, SetpointStreamer, StreamerConfig,  # noqa: E402
                         StreamStatus, VehicleLink)


@pytest.fixture
def sitl():
    world = world_mod.World.build(1, world_mod.ground_poses([[0.0, 0.0, 0.3]]))
    link = VehicleLink(LinkConfig(connection="udpin:127.0.0.1:0", ack_timeout_s=0.3),
                       clock=lambda: world.time_s).connect()
    ap = autopilot_mod.Px4LikeAutopilot(world, 0, autopilot_mod.AutopilotConfig(
        instance=0, bind_port=0, remote_port=link.local_address[1])).start()
    stop = threading.Event()

    def stepper():
        t0 = time.monotonic()
        while not stop.is_set():
            ap.step(world.time_s)
            world.step()
            lead = world.time_s - (time.monotonic() - t0)
            if lead > 0:
                time.sleep(lead)

    th = threading.Thread(target=stepper, daemon=True)
    th.start()
    try:
        yield link, ap, world
    finally:
        stop.set()
        th.join(timeout=5.0)
        link.close()
        ap.close()


@pytest.mark.slow
def test_fly_body_velocity_then_dead_planner_hands_over_to_failsafe(sitl):
    link, ap, world = sitl
    info = link.wait_heartbeat(5.0)
    assert info.autopilot.value == "px4" and info.system_id == 1
    link.request_telemetry()
    s = SetpointStreamer(link, StreamerConfig(rate_hz=20.0, deadline_s=0.5, brake_s=0.5))
    mode_res, arm_res = link.engage_offboard(s)
    assert mode_res.ok and arm_res.ok
    t_end = time.monotonic() + 2.5
    while time.monotonic() < t_end:
        s.update((0.5, 0.0, 0.5), 0.3, link.clock())   # forward, up, counter-clockwise
        time.sleep(0.05)
    snap = link.telemetry()
    assert snap.mode.value == "OFFBOARD" and snap.armed.value is True
    # the SITL's own tests bound the settled error at 0.05 m/s and 0.02 rad/s; twice that
    # here because setpoints arrive on wall-time ticks, not in lockstep
    assert snap.vel_body_flu_m_s.value == pytest.approx((0.5, 0.0, 0.5), abs=0.1)
    assert snap.yaw_rate_flu_rad_s.value == pytest.approx(0.3, abs=0.04)
    assert snap.vel_body_flu_m_s.age_s < 0.1       # 50 Hz odometry requested
    # the planner dies: brake, stop, and the autopilot leaves OFFBOARD by itself
    t_dead = link.clock()
    snap = link.wait_telemetry(lambda x: x.mode.value == "HOLD", 6.0)
    assert s.status is StreamStatus.STOPPED_STALE
    # deadline 0.5 + brake 0.5 + COM_OF_LOSS_T 1.0 + one 1 Hz heartbeat + 0.5 s slack
    assert link.clock() - t_dead < 3.5
    # braking left the vehicle nearly still (the failsafe holds position from there)
    assert max(abs(c) for c in snap.vel_body_flu_m_s.value) < 0.3
