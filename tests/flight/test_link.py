"""VehicleLink against the scripted vehicle over real UDP loopback."""

from __future__ import annotations

import math
import threading
import time

import pytest

from flight import protocol
from flight.link import (CommandError, CommandStatus, FlightError, LandedState, LinkConfig,
                         LinkTimeoutError, OrderError, SetpointStreamer, StreamerConfig,
                         VehicleLink)
from flight.protocol import Autopilot, mavlink2


def test_px4_sitl_defaults_follow_instance_numbering():
    cfg = LinkConfig.px4_sitl(2)
    assert cfg.connection == "udpin:127.0.0.1:14542"
    assert cfg.target_system == 3
    assert cfg.source_component == 191
    assert LinkConfig.px4_sitl(0).target_system == 1


@pytest.mark.parametrize("bad", ["udpin:127.0.0.1", "bogus:1:2", "udpout:host:70000", ""])
def test_malformed_connection_string_is_a_value_error(bad):
    with pytest.raises(ValueError, match="connection string"):
        LinkConfig(connection=bad)


def test_constructor_does_no_io():
    link = VehicleLink(LinkConfig(connection="udpin:127.0.0.1:0"))
    assert not link.connected and link.local_address is None
    with pytest.raises(FlightError, match="not connected"):
        link.arm()


@pytest.mark.parametrize("autopilot", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_heartbeat_detects_flavour_and_learns_component(make_pair, autopilot):
    link, veh = make_pair(autopilot, vehicle=dict(component_id=1))
    info = link.wait_heartbeat(2.0)
    assert info.autopilot is autopilot
    assert info.system_id == 1 and info.component_id == 1
    assert link.telemetry().link_alive


def test_our_heartbeat_is_an_onboard_controller(make_pair):
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    assert veh.wait_for(lambda v: len(v.heartbeats) >= 1, 2.0)
    hb = veh.heartbeats[-1].msg
    assert hb.type == protocol.MAV_TYPE_ONBOARD_CONTROLLER
    assert hb.autopilot == protocol.MAV_AUTOPILOT_INVALID
    assert hb.get_srcComponent() == 191
    assert hb.get_srcSystem() == 1


def test_wait_heartbeat_times_out_with_a_clear_error():
    with VehicleLink(LinkConfig(connection="udpin:127.0.0.1:0", target_system=7)) as link:
        t0 = time.monotonic()
        with pytest.raises(LinkTimeoutError, match="no heartbeat from vehicle system 7"):
            link.wait_heartbeat(0.3)
        assert time.monotonic() - t0 < 1.0


def test_heartbeats_of_another_system_are_ignored(make_pair):
    link, veh = make_pair(link=dict(target_system=5), vehicle=dict(system_id=4))
    with pytest.raises(LinkTimeoutError):
        link.wait_heartbeat(0.3)
    assert link.stats().ignored_other_system > 0


def test_arm_and_disarm_round_trip(make_pair):
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    res = link.arm()
    assert res.status is CommandStatus.ACCEPTED and res.attempts == 1
    assert veh.armed
    link.wait_telemetry(lambda s: s.armed.value is True, 2.0)
    link.disarm()
    assert not veh.armed
    cmd = veh.commands[-1].msg
    assert cmd.command == 400 and cmd.param1 == 0.0 and cmd.target_component == 1


def test_unanswered_command_retries_then_raises(make_pair):
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    veh.silent_commands.add(protocol.MAV_CMD_COMPONENT_ARM_DISARM)
    t0 = time.monotonic()
    with pytest.raises(CommandError, match="no COMMAND_ACK after 3 attempt") as exc:
        link.arm()
    elapsed = time.monotonic() - t0
    assert exc.value.result.status is CommandStatus.NO_ACK
    # 3 attempts x 0.2 s ack timeout; loopback adds ms, a loaded machine maybe 0.2 s
    assert 0.55 < elapsed < 1.2
    arms = [r.msg for r in veh.commands if r.msg.command == 400]
    assert [m.confirmation for m in arms] == [0, 1, 2]


def test_command_answered_on_second_attempt_succeeds(make_pair):
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    veh.answer_from_attempt[protocol.MAV_CMD_COMPONENT_ARM_DISARM] = 2
    res = link.arm()
    assert res.ok and res.attempts == 2


def test_denied_command_raises_without_retrying(make_pair):
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    veh.deny_commands.add(protocol.MAV_CMD_COMPONENT_ARM_DISARM)
    with pytest.raises(CommandError, match="DENIED") as exc:
        link.arm()
    assert exc.value.result.attempts == 1


@pytest.mark.parametrize("autopilot,mode,expected", [
    (Autopilot.PX4, "HOLD", (4 << 16) | (3 << 24)),
    (Autopilot.PX4, "LAND", (4 << 16) | (6 << 24)),
    (Autopilot.ARDUPILOT, "GUIDED", 4),
    (Autopilot.ARDUPILOT, "LAND", 9),
])
def test_set_mode_sends_the_flavours_numbers(make_pair, autopilot, mode, expected):
    link, veh = make_pair(autopilot)
    link.wait_heartbeat(2.0)
    link.set_mode(mode)
    assert veh.custom_mode == expected
    snap = link.wait_telemetry(lambda s: s.mode.value == mode, 2.0)
    assert snap.mode.age_s < 1.0


def test_set_mode_rejects_modes_of_the_other_flavour(make_pair):
    link, veh = make_pair(Autopilot.PX4)
    link.wait_heartbeat(2.0)
    with pytest.raises(ValueError, match="GUIDED.*not supported on px4"):
        link.set_mode("GUIDED")
    assert not [r for r in veh.commands if r.msg.command == 176]


def test_px4_offboard_refused_before_streaming(make_pair):
    link, veh = make_pair(Autopilot.PX4)
    link.wait_heartbeat(2.0)
    with pytest.raises(OrderError, match="streaming"):
        link.set_mode("OFFBOARD")
    assert not veh.commands  # nothing was sent to the vehicle


def test_engage_offboard_streams_then_switches_then_arms(make_pair):
    link, veh = make_pair(Autopilot.PX4)
    link.wait_heartbeat(2.0)
    streamer = SetpointStreamer(link, StreamerConfig(rate_hz=20.0))
    streamer.update((0.2, 0.0, 0.0), 0.0, link.clock())
    mode_res, arm_res = link.engage_offboard(streamer)
    assert mode_res.ok and arm_res.ok
    assert veh.mode() == "OFFBOARD" and veh.armed
    t_mode = next(r.t for r in veh.commands if r.msg.command == 176)
    t_arm = next(r.t for r in veh.commands if r.msg.command == 400)
    first_sp = veh.setpoints[0].t
    # order: setpoints for at least the warm-up (0.25 s, minus one 50 ms period of
    # scheduling slack), then the mode switch, then arming
    assert first_sp + 0.2 <= t_mode < t_arm
    streamer.stop()


def test_ardupilot_engage_uses_guided_then_arm(make_pair):
    link, veh = make_pair(Autopilot.ARDUPILOT)
    link.wait_heartbeat(2.0)
    streamer = SetpointStreamer(link)
    link.engage_offboard(streamer)
    assert veh.mode() == "GUIDED" and veh.armed
    cmds = [r.msg.command for r in veh.commands]
    assert cmds == [176, 400]


def test_takeoff_px4_converts_to_amsl_and_ardupilot_stays_relative(make_pair):
    link, veh = make_pair(Autopilot.PX4, vehicle=dict(telemetry_hz=50.0))
    link.wait_heartbeat(2.0)
    link.wait_telemetry(lambda s: link._home_amsl_m.value is not None, 2.0)
    link.takeoff(2.5)
    assert veh.takeoff_altitudes[-1] == pytest.approx(102.5, abs=1e-3)  # home 100 m AMSL
    link2, veh2 = make_pair(Autopilot.ARDUPILOT)
    link2.wait_heartbeat(2.0)
    link2.takeoff(2.5)
    assert veh2.takeoff_altitudes[-1] == pytest.approx(2.5)
    with pytest.raises(ValueError, match="altitude"):
        link2.takeoff(-1.0)


def test_request_telemetry_sets_intervals_and_reports_refusals(make_pair):
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    veh.unsupported_intervals.add(mavlink2.MAVLINK_MSG_ID_ODOMETRY)
    results = link.request_telemetry(((30, 50.0), (331, 50.0)))
    assert veh.intervals_us[30] == pytest.approx(20000.0)
    assert [r.status for r in results] == [CommandStatus.ACCEPTED, CommandStatus.UNSUPPORTED]


@pytest.mark.parametrize("source", ["odometry", "local_position"])
def test_telemetry_is_typed_and_in_the_paper_frame(make_pair, source):
    link, veh = make_pair(vehicle=dict(velocity_source=source))
    veh.yaw_ned_rad = 0.7
    veh.vel_body_frd_m_s = (0.5, -0.25, -0.1)    # forward, 0.25 left, 0.1 up
    veh.yawspeed_frd_rad_s = -0.3                 # counter-clockwise 0.3 rad/s
    veh.armed = True
    link.wait_heartbeat(2.0)
    # wait for a heartbeat and odometry sent after the state above was set
    snap = link.wait_telemetry(lambda s: s.armed.value is True
                               and s.vel_body_flu_m_s.value is not None
                               and abs(s.vel_body_flu_m_s.value[0] - 0.5) < 1e-3
                               and s.yaw_rate_flu_rad_s.value is not None
                               and abs(s.yaw_rate_flu_rad_s.value - 0.3) < 1e-3
                               and s.landed_state.value is not None, 2.0)
    # float32 on the wire: 1e-6 relative; the local-position path goes through yaw 0.7
    # and back, still within 1e-5
    assert snap.vel_body_flu_m_s.value == pytest.approx((0.5, 0.25, 0.1), abs=1e-5)
    assert snap.yaw_rate_flu_rad_s.value == pytest.approx(0.3, abs=1e-6)
    assert snap.attitude.value.yaw_ned_rad == pytest.approx(0.7, abs=1e-6)
    assert snap.attitude.value.yaw_enu_rad == pytest.approx(math.pi / 2 - 0.7, abs=1e-6)
    assert snap.landed_state.value is LandedState.ON_GROUND
    # telemetry at 20 Hz: every value is younger than a few periods
    assert snap.vel_body_flu_m_s.age_s < 0.5 and snap.armed.age_s < 0.5


def test_ages_follow_the_injected_clock(make_pair):
    fake = {"t": 1000.0}
    link, veh = make_pair(clock=lambda: fake["t"])
    link.wait_heartbeat(2.0)
    veh.paused.set()
    time.sleep(0.15)  # let packets in flight land (stamped t = 1000); loopback takes < 1 ms
    fake["t"] = 1010.0
    snap = link.telemetry()
    assert snap.heartbeat_age_s == pytest.approx(10.0, abs=1e-9)
    assert not snap.link_alive  # 10 s > link_timeout_s = 3 s
    assert snap.attitude.age_s == pytest.approx(10.0, abs=1e-9)


def test_close_joins_threads(make_pair):
    before = threading.active_count()
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    s = SetpointStreamer(link)
    s.start()
    link.close()
    veh.close()
    assert threading.active_count() <= before
    assert s.status.value == "idle"
