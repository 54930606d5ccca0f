"""The SITL autopilot driven over real MAVLink 2 on UDP loopback by a scripted client, with
real MuJoCo physics, in lockstep (simulation time, no sleeps).

Error bounds of the tracking tests, and where they come from.  There is no sensor noise
and no disturbance (the autopilot flies on ground truth), so the error after a settling
time is the residual of the closed-loop transient:
* horizontal velocity: the velocity loop (K = 2 1/s) over the attitude loop (7 1/s)
  behaves like a first-order lag of time constant ~ 1/2 + 1/7 ~ 0.65 s.  2.5 s after a
  1 m/s step the linear residual is exp(-2.5/0.65) ~ 2 % = 0.02 m/s; the velocity
  integrator (0.4 1/s^2, active only below 0.3 m/s of error) adds a slow tail of the same
  order.  Bound: 0.05 m/s (2.5x the estimate).
* yaw rate: yaw-rate feed-forward plus a yaw-attitude loop of 3 1/s over a rate loop of
  8 1/s: after 1.5 s the residual of a 0.5 rad/s step is below 0.5 * exp(-1.5 * 3) ~
  0.006 rad/s.  Bound: 0.02 rad/s.
* velocity and yaw rate together (what the planner sends): the heading-frame setpoint
  rotates; the autopilot feeds the centripetal acceleration forward, so the same bounds
  apply once settled (3 s).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flight.frames import enu_to_ned, flu_to_frd, yaw_enu_to_ned
from sim.autopilot import (AutopilotConfig, FlightMode, LandedState, Px4LikeAutopilot,
                           decode_px4_custom_mode, px4_custom_mode)
from sim.world import World, ground_poses
from tests.sim.mavclient import Lockstep, ScriptedClient

SYSID = 1
OFFBOARD = px4_custom_mode(6)
HOLD = px4_custom_mode(4, 3)
TAKEOFF_ALT_M = 2.0


@pytest.fixture
def sitl():
    world = World.build(1, ground_poses([[0.0, 0.0, 0.3]]))
    client = ScriptedClient()
    ap = Px4LikeAutopilot(world, 0, AutopilotConfig(instance=0, bind_port=0, remote_port=client.port))
    ap.start()
    try:
        yield Lockstep(world, [ap], client), ap
    finally:
        ap.close()
        client.close()


def _ack(client: ScriptedClient, command: int):
    for msg in reversed(client.acks):
        if msg.command == command:
            return msg
    return None


def _command(ls: Lockstep, command: int, *params: float):
    n_before = len(ls.client.acks)
    ls.client.command(SYSID, command, *params)
    assert ls.until(lambda: len(ls.client.acks) > n_before, 0.1), f"no COMMAND_ACK for {command}"
    return ls.client.acks[-1]


def _connect_arm_takeoff(ls: Lockstep) -> None:
    assert ls.until(lambda: "HEARTBEAT" in ls.client.last, 1.5)
    assert _command(ls, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    # PX4 reads param7 as AMSL: home altitude from GLOBAL_POSITION_INT (alt - relative_alt)
    assert ls.until(lambda: "GLOBAL_POSITION_INT" in ls.client.last, 1.0)
    gpos = ls.client.last["GLOBAL_POSITION_INT"]
    home_amsl_m = (gpos.alt - gpos.relative_alt) / 1000.0
    ack = _command(ls, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                   home_amsl_m + TAKEOFF_ALT_M)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    ls.run(4.0)
    assert ls.client.last["HEARTBEAT"].custom_mode == HOLD  # PX4 loiters after takeoff
    assert ls.client.last["EXTENDED_SYS_STATE"].landed_state == mavlink.MAV_LANDED_STATE_IN_AIR


def _enter_offboard(ls: Lockstep, setpoint_frd=(0.0, 0.0, 0.0, 0.0)) -> None:
    ls.stream(1.2, SYSID, setpoint_frd)
    ls.client.velocity_body(SYSID, 0, *setpoint_frd)
    ack = _command(ls, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED


class _Recorder:
    """Ground-truth samples (time, heading-frame velocity FLU, body yaw rate FLU)."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.rows: list[tuple] = []

    def __call__(self, k, t) -> None:
        st = self.world.state(0)
        self.rows.append((t, *st.velocity_heading_flu_m_s, st.body_rates_flu_rad_s[2]))

    def after(self, t0: float) -> np.ndarray:
        a = np.array(self.rows)
        return a[a[:, 0] >= t0]


def test_takeoff_tracks_body_velocity_and_yaw_rate_steps_then_lands(sitl):
    ls, ap = sitl
    world = ls.world
    _connect_arm_takeoff(ls)
    z = world.position_enu_m(0)[2] - ap.home_enu_m[2]
    assert abs(z - TAKEOFF_ALT_M) < 0.15
    _enter_offboard(ls)
    ls.stream(1.05, SYSID, (0.0, 0.0, 0.0, 0.0))     # one heartbeat period
    assert ls.client.last["HEARTBEAT"].custom_mode == OFFBOARD

    # 1. forward velocity step, 1 m/s (FRD x = FLU x)
    rec = _Recorder(world)
    t0 = world.time_s
    ls.stream(4.0, SYSID, (1.0, 0.0, 0.0, 0.0), on_step=rec)
    err = rec.after(t0 + 2.5)[:, 1:4] - np.array([1.0, 0.0, 0.0])
    assert np.abs(err).max() < 0.05, f"velocity step error {np.abs(err).max():.3f} m/s"

    # 2. yaw-rate step in hover: +0.5 rad/s counter-clockwise = -0.5 rad/s in FRD
    ls.stream(3.0, SYSID, (0.0, 0.0, 0.0, 0.0))        # stop first
    rec = _Recorder(world)
    t0 = world.time_s
    ls.stream(3.0, SYSID, (0.0, 0.0, 0.0, -0.5), on_step=rec)
    yaw_rate_err = rec.after(t0 + 1.5)[:, 4] - 0.5
    assert np.abs(yaw_rate_err).max() < 0.02, f"yaw-rate error {np.abs(yaw_rate_err).max():.4f}"

    # 3. the planner's kind of command: forward, left, up and yaw rate together
    rec = _Recorder(world)
    t0 = world.time_s
    cmd_flu = np.array([0.8, 0.4, 0.3])
    vx, vy, vz = flu_to_frd(cmd_flu)
    ls.stream(5.0, SYSID, (vx, vy, vz, -0.4), on_step=rec)
    after = rec.after(t0 + 3.0)
    assert np.abs(after[:, 1:4] - cmd_flu).max() < 0.05
    assert np.abs(after[:, 4] - 0.4).max() < 0.02

    # telemetry agrees with ground truth: ODOMETRY body velocity in FRD
    odo = ls.client.last["ODOMETRY"]
    assert (odo.frame_id, odo.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD)
    assert np.allclose([odo.vx, odo.vy, odo.vz], flu_to_frd(cmd_flu), atol=0.06)

    # 4. land: descends, detects touchdown, auto-disarms
    ack = _command(ls, mavlink.MAV_CMD_NAV_LAND)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    assert ls.until(lambda: ap.landed_state == LandedState.ON_GROUND, 12.0)
    assert world.position_enu_m(0)[2] < world.config.airframe.rest_height_m + 0.02
    assert ls.until(lambda: not ap.armed, 3.0)
    ls.run(1.1)
    hb = ls.client.last["HEARTBEAT"]
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert ls.client.last["EXTENDED_SYS_STATE"].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND


def test_offboard_switch_without_a_prior_stream_is_rejected(sitl):
    ls, ap = sitl
    assert ls.until(lambda: "HEARTBEAT" in ls.client.last, 1.5)
    set_offboard = (mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)

    ack = _command(ls, *set_offboard)
    assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    # too short a stream (0.5 s) ...
    ls.stream(0.5, SYSID, (0.0, 0.0, 0.0, 0.0))
    assert _command(ls, *set_offboard).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    # ... too slow a stream (1 Hz < 2 Hz) ...
    ls.run(1.0)
    ls.stream(3.0, SYSID, (0.0, 0.0, 0.0, 0.0), rate_hz=1.0)
    ls.run(0.6)
    assert _command(ls, *set_offboard).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    # ... frames PX4 does not accept for this message do not count as a stream
    ls.stream(1.5, SYSID, (0.0, 0.0, 0.0, 0.0), frame=mavlink.MAV_FRAME_BODY_FRD)
    ls.stream(1.5, SYSID, (0.0, 0.0, 0.0, 0.0), frame=mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
    assert ap.stats.setpoints_rejected >= 58
    assert _command(ls, *set_offboard).result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    ls.run(1.1)
    assert ls.client.last["HEARTBEAT"].custom_mode == HOLD
    # a proper stream (20 Hz for > 1 s) makes the switch possible
    ls.stream(1.2, SYSID, (0.0, 0.0, 0.0, 0.0))
    assert _command(ls, *set_offboard).result == mavlink.MAV_RESULT_ACCEPTED
    assert ap.mode == FlightMode.OFFBOARD


def test_offboard_loss_falls_back_to_hold_and_the_vehicle_stops(sitl):
    """After the last setpoint PX4 keeps flying it for COM_OF_LOSS_T = 1 s, then holds.

    Bound on the stop: the hold point is the position at the switch; braking from 1 m/s
    through the position loop (1 1/s) over the velocity loop (time constant ~0.65 s) carries
    the vehicle past it by about v * 0.65 s ~ 0.65 m at most (critically damped cascade,
    measured 0.39 m), and brings it back; 5 s later (> 5 time constants of the
    position loop) it is within 0.1 m of the hold point and slower than 0.05 m/s.
    """
    ls, ap = sitl
    world = ls.world
    _connect_arm_takeoff(ls)
    _enter_offboard(ls)
    ls.stream(3.0, SYSID, (1.0, 0.0, 0.0, 0.0))
    t_last = ls.last_setpoint_sent_s
    switch = {}

    def watch(k, t):
        if "t" not in switch and ap.mode == FlightMode.HOLD:
            switch["t"] = t
            switch["p"] = world.position_enu_m(0)
        if "t" in switch:
            switch["max_dev"] = max(switch.get("max_dev", 0.0),
                                    float(np.linalg.norm(world.position_enu_m(0) - switch["p"])))

    ls.run(6.5, watch)
    assert "t" in switch, "no fallback to hold"
    delay = switch["t"] - t_last
    # the autopilot reads a packet at its next step (one physics step after it was sent)
    # and checks the timeout every step: 1 s after receipt, within two physics steps
    dt = world.timestep_s
    assert 1.0 <= delay <= 1.0 + 2 * dt + 1e-9, f"fallback after {delay:.3f} s, expected COM_OF_LOSS_T = 1 s"
    assert ap.stats.offboard_losses == 1
    assert decode_px4_custom_mode(ls.client.last["HEARTBEAT"].custom_mode) == (4, 3)
    assert switch["max_dev"] < 0.65
    assert np.linalg.norm(world.position_enu_m(0) - switch["p"]) < 0.1
    assert np.linalg.norm(world.velocity_enu_m_s(0)) < 0.05
    assert any(m.get_type() == "STATUSTEXT" and "offboard" in m.text for m in ls.client.received)


def test_heartbeat_and_telemetry_speak_px4(sitl):
    ls, ap = sitl
    assert ls.until(lambda: "ODOMETRY" in ls.client.last and "ATTITUDE" in ls.client.last, 1.5)
    hb = ls.client.last["HEARTBEAT"]
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == HOLD and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert _command(ls, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    ls.run(1.05)
    assert ls.client.last["HEARTBEAT"].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert _command(ls, 31337).result == mavlink.MAV_RESULT_UNSUPPORTED

    # SET_MESSAGE_INTERVAL: ODOMETRY at 100 Hz, ATTITUDE off
    assert _command(ls, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 331, 10_000).result == mavlink.MAV_RESULT_ACCEPTED
    assert _command(ls, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 30, -1).result == mavlink.MAV_RESULT_ACCEPTED
    ls.run(0.01)
    counts = {"ODOMETRY": 0, "ATTITUDE": 0}
    n0 = len(ls.client.received)
    ls.run(2.0)
    for m in ls.client.received[n0:]:
        if m.get_type() in counts:
            counts[m.get_type()] += 1
    assert counts["ATTITUDE"] == 0
    assert 199 <= counts["ODOMETRY"] <= 201

    # telemetry in the frames MAVLink expects, against ground truth at the same instant
    # (lockstep: what the client just read was sent from the state before the next step)
    world = ls.world
    world.data.qvel[0:3] = [0.3, -0.2, 0.1]     # give it a velocity and a yaw to compare
    ls.run(0.5)
    n0 = len(ls.client.received)

    def snapshot(k, t):
        for m in ls.client.received[n0:]:
            if m.get_type() == "ODOMETRY" and "odo" not in snap:
                snap["odo"] = (m, world.state(0))
            if m.get_type() == "LOCAL_POSITION_NED" and "lpos" not in snap:
                snap["lpos"] = (m, world.state(0))

    snap: dict = {}
    ls.run(0.2, snapshot)
    odo, st = snap["odo"]
    assert np.allclose([odo.x, odo.y, odo.z], enu_to_ned(st.position_enu_m - ap.home_enu_m), atol=1e-5)
    assert np.allclose([odo.vx, odo.vy, odo.vz], flu_to_frd(st.velocity_body_flu_m_s), atol=1e-5)
    w_, x_, y_, z_ = odo.q
    yaw_ned = math.atan2(2 * (w_ * z_ + x_ * y_), 1 - 2 * (y_ * y_ + z_ * z_))
    assert abs(yaw_ned - float(yaw_enu_to_ned(st.yaw_rad))) < 1e-5
    lpos, st = snap["lpos"]
    assert np.allclose([lpos.vx, lpos.vy, lpos.vz], enu_to_ned(st.velocity_enu_m_s), atol=1e-5)


def test_sitl_ports_follow_px4_numbering():
    cfg = AutopilotConfig(instance=3)
    assert cfg.system_id == 4
    assert cfg.resolved_bind_port == 14583 and cfg.resolved_remote_port == 14543
    with pytest.raises(ValueError):
        AutopilotConfig(instance=-1)
    with pytest.raises(ValueError):
        AutopilotConfig(bind_port=70000)


def test_disarm_in_flight_is_denied_unless_forced(sitl):
    ls, ap = sitl
    _connect_arm_takeoff(ls)
    assert _command(ls, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == mavlink.MAV_RESULT_DENIED
    assert ap.armed
    assert _command(ls, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == mavlink.MAV_RESULT_ACCEPTED
    assert not ap.armed


def test_unused_command_params_may_be_nan(sitl):
    """MAVSDK sends NaN in the params a command does not use (MAVLink allows NaN or 0); an
    int(NaN) in a handler used to raise out of step() and stop the vehicle."""
    ls, ap = sitl
    nan = math.nan
    assert ls.until(lambda: "HEARTBEAT" in ls.client.last, 1.5)
    arm = _command(ls, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, nan, nan, nan, nan, nan, nan)
    assert arm.result == mavlink.MAV_RESULT_ACCEPTED and ap.armed
    disarm = _command(ls, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, nan, nan, nan, nan, nan, nan)
    assert disarm.result == mavlink.MAV_RESULT_ACCEPTED and not ap.armed
    mode = _command(ls, mavlink.MAV_CMD_DO_SET_MODE, nan, 4, 3, nan, nan, nan, nan)
    assert mode.result == mavlink.MAV_RESULT_UNSUPPORTED
    hb = ls.client.last["HEARTBEAT"]
    ls.run(1.1)                                   # still stepping and talking (1 Hz heartbeat)
    assert ls.client.last["HEARTBEAT"] is not hb
    assert ls.client.last["HEARTBEAT"].custom_mode == HOLD


def test_takeoff_altitude_is_amsl_like_px4(sitl):
    ls, ap = sitl
    assert ls.until(lambda: "HEARTBEAT" in ls.client.last, 1.5)
    takeoff = mavlink.MAV_CMD_NAV_TAKEOFF
    nan = math.nan
    # disarmed: denied
    assert _command(ls, takeoff, 0, 0, 0, nan, nan, nan, nan).result == mavlink.MAV_RESULT_DENIED
    assert _command(ls, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    # a relative altitude (2 m) is far below home (488 m AMSL): denied, not a dive
    assert _command(ls, takeoff, 0, 0, 0, nan, nan, nan, 2.0).result == mavlink.MAV_RESULT_DENIED
    assert ap.mode == FlightMode.HOLD
    # NaN: MIS_TAKEOFF_ALT (2.5 m) above home
    assert _command(ls, takeoff, 0, 0, 0, nan, nan, nan, nan).result == mavlink.MAV_RESULT_ACCEPTED
    assert ls.until(lambda: ap.mode == FlightMode.HOLD, 6.0)
    assert abs(ls.world.position_enu_m(0)[2] - ap.home_enu_m[2] - 2.5) < 0.15
    ls.run(2.1)
    home = ls.client.last["HOME_POSITION"]
    assert home.altitude == 488_000


def test_frame_matrices_agree_with_flight_frames():
    """The autopilot's telemetry uses matrices derived from flight.frames; they must give
    exactly what the functions give, and R_ned_frd must map FRD vectors like the chain
    frd_to_flu -> R_enu_flu -> enu_to_ned."""
    from flight.frames import enu_to_ned as e2n, flu_to_frd as l2d, frd_to_flu as d2l
    from sim.autopilot import _M_ENU_TO_NED, _M_FLU_TO_FRD, rotation_ned_frd
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.normal(size=3)
        assert np.allclose(_M_ENU_TO_NED @ v, e2n(v))
        assert np.allclose(_M_FLU_TO_FRD @ v, l2d(v))
        a = rng.normal(size=3)
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        rot = q * np.sign(np.linalg.det(q))
        assert np.allclose(rotation_ned_frd(rot) @ a, e2n(rot @ d2l(a)))


def test_fast_telemetry_path_equals_the_matrix_path():
    from sim.autopilot import _Telemetry, rotation_ned_frd
    from sim.state import VehicleState
    rng = np.random.default_rng(3)
    for _ in range(10):
        q, _r = np.linalg.qr(rng.normal(size=(3, 3)))
        rot = q * np.sign(np.linalg.det(q))
        st = VehicleState(0.0, rng.normal(size=3), np.array([1.0, 0, 0, 0]), rot,
                          rng.normal(size=3), rng.normal(size=3))
        home = rng.normal(size=3)
        tm = _Telemetry.of(st, home)
        assert np.allclose(tm.position_ned, enu_to_ned(st.position_enu_m - home))
        assert np.allclose(tm.velocity_ned, enu_to_ned(st.velocity_enu_m_s))
        assert np.allclose(tm.velocity_body_frd, flu_to_frd(rot.T @ st.velocity_enu_m_s))
        assert np.allclose(tm.rates_frd, flu_to_frd(st.body_rates_flu_rad_s))
        r = rotation_ned_frd(rot)
        w, x, y, z = tm.quaternion_ned_frd
        r_q = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        assert np.allclose(r_q, r, atol=1e-9)


def test_command_int_and_legacy_set_mode_are_understood(sitl):
    ls, ap = sitl
    assert ls.until(lambda: "HEARTBEAT" in ls.client.last, 1.5)
    mav = ls.client.mav
    n = len(ls.client.acks)
    mav.command_int_send(SYSID, 1, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0)
    assert ls.until(lambda: len(ls.client.acks) > n, 0.1) and ap.armed
    # takeoff with a relative-altitude frame: z = 1.5 m above home
    mav.command_int_send(SYSID, 1, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_CMD_NAV_TAKEOFF,
                         0, 0, 0, 0, math.nan, math.nan, 0, 0, 1.5)
    assert ls.until(lambda: ap.mode == FlightMode.TAKEOFF, 0.1)
    assert ls.client.acks[-1].result == mavlink.MAV_RESULT_ACCEPTED
    assert ls.until(lambda: ap.mode == FlightMode.HOLD, 6.0)
    assert abs(ls.world.position_enu_m(0)[2] - ap.home_enu_m[2] - 1.5) < 0.15
    n = len(ls.client.acks)
    mav.set_mode_send(SYSID, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode(4, 6))
    assert ls.until(lambda: len(ls.client.acks) > n, 0.1)
    assert ls.client.acks[-1].command == mavlink.MAV_CMD_DO_SET_MODE
    assert ap.mode == FlightMode.LAND
