"""The setpoint stream: wire format, rate, and the stale-source behaviour."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from flight import protocol
from flight.link import (LinkConfig, SetpointSource, SetpointStreamer, StreamerConfig,
                         StreamStatus, VehicleLink)


def _unconnected_streamer(**cfg) -> SetpointStreamer:
    link = VehicleLink(LinkConfig(connection="udpin:127.0.0.1:0"), clock=lambda: 0.0)
    return SetpointStreamer(link, StreamerConfig(**cfg))


def test_step_sequence_fresh_brake_stop_is_deterministic():
    s = _unconnected_streamer(deadline_s=0.5, brake_s=0.3)
    s.source.update((0.4, 0.1, 0.0), 0.2, stamp_s=10.0)
    assert s.step(10.5).vel_body_flu_m_s == (0.4, 0.1, 0.0)    # age == deadline: fresh
    assert s.status is StreamStatus.STREAMING
    sp = s.step(10.51)                                          # stale: brake
    assert sp.vel_body_flu_m_s == (0.0, 0.0, 0.0) and sp.yaw_rate_flu_rad_s == 0.0
    assert s.status is StreamStatus.BRAKING
    assert s.step(10.80).vel_body_flu_m_s == (0.0, 0.0, 0.0)   # 0.29 s into the brake
    assert s.step(10.82) is None                                # brake over: stop
    assert s.status is StreamStatus.STOPPED_STALE


def test_fresh_update_during_braking_resumes():
    s = _unconnected_streamer(deadline_s=0.5, brake_s=0.5)
    s.source.update((0.4, 0.0, 0.0), 0.0, stamp_s=0.0)
    assert s.step(0.6).vel_body_flu_m_s == (0.0, 0.0, 0.0)
    s.source.update((0.3, 0.0, 0.0), 0.0, stamp_s=0.7)
    assert s.step(0.75).vel_body_flu_m_s == (0.3, 0.0, 0.0)
    assert s.status is StreamStatus.STREAMING
    # and a later staleness brakes for a full brake_s again
    assert s.step(1.3).vel_body_flu_m_s == (0.0, 0.0, 0.0)
    assert s.step(1.79) is not None and s.step(1.81) is None


def test_no_source_at_all_never_streams_a_command():
    s = _unconnected_streamer(brake_s=0.0)
    assert s.step(0.0) is None
    assert s.status is StreamStatus.STOPPED_STALE


@pytest.mark.parametrize("rate", [4.9, 0.0, math.nan, 1000.0])
def test_rate_below_5hz_or_absurd_is_rejected(rate):
    with pytest.raises(ValueError, match="rate_hz"):
        StreamerConfig(rate_hz=rate)


@pytest.mark.parametrize("vel,w", [((math.nan, 0, 0), 0.0), ((0, 0), 0.0), ((0, 0, 0), math.inf)])
def test_source_rejects_bad_commands(vel, w):
    with pytest.raises(ValueError):
        SetpointSource().update(vel, w, 0.0)


def test_stamp_from_the_future_is_rejected():
    s = _unconnected_streamer(deadline_s=0.5)
    with pytest.raises(ValueError, match="ahead of the link clock"):
        s.update((0, 0, 0), 0.0, stamp_s=5.0)


def test_wire_format_is_body_ned_mask_1479_in_frd(make_pair):
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    s = SetpointStreamer(link)
    s.update((0.5, 0.25, -0.125), 0.375, link.clock())   # FLU, counter-clockwise
    s.start()
    assert veh.wait_for(lambda v: len(v.setpoints) >= 3, 2.0)
    s.stop()
    m = veh.setpoints[-1].msg
    assert m.coordinate_frame == protocol.FRAME_BODY_NED == 8
    assert m.type_mask == protocol.MASK_VELOCITY_YAW_RATE == 1479
    assert (m.target_system, m.target_component) == (1, 1)
    # these values are exact in float32
    assert (m.vx, m.vy, m.vz) == (0.5, -0.25, 0.125)
    assert m.yaw_rate == -0.375


def test_rate_is_20hz_by_default(make_pair):
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    s = SetpointStreamer(link, StreamerConfig(deadline_s=5.0))
    s.update((0.1, 0.0, 0.0), 0.0, link.clock())
    s.start()
    assert veh.wait_for(lambda v: len(v.setpoints) >= 16, 3.0)
    s.stop()
    t = np.array([r.t for r in veh.setpoints[:16]])
    mean_dt = float(np.mean(np.diff(t)))
    # absolute schedule: the mean of 15 intervals is off by at most (end jitter)/15;
    # 15 % allows ~100 ms of scheduling delay at the ends on a loaded 2-core machine
    assert mean_dt == pytest.approx(0.05, rel=0.15)


def test_stale_source_brakes_then_goes_silent_and_stays_silent(make_pair):
    fake = {"t": 0.0}
    link, veh = make_pair(clock=lambda: fake["t"])
    link.wait_heartbeat(2.0)
    s = SetpointStreamer(link, StreamerConfig(deadline_s=0.5, brake_s=0.5))
    s.update((0.6, 0.0, 0.0), 0.1, stamp_s=0.0)
    s.start()
    assert veh.wait_for(lambda v: len(v.setpoints) >= 2, 2.0)
    assert veh.setpoints[-1].msg.vx == pytest.approx(0.6)
    fake["t"] = 0.6                                        # source now 0.6 s old
    assert veh.wait_for(lambda v: v.setpoints[-1].msg.vx == 0.0, 2.0)
    assert s.status is StreamStatus.BRAKING
    assert veh.setpoints[-1].msg.yaw_rate == 0.0
    fake["t"] = 1.2                                        # brake (0.5 s) over
    deadline = time.monotonic() + 2.0
    while s.status is not StreamStatus.STOPPED_STALE and time.monotonic() < deadline:
        veh.wait_for(lambda v: False, 0.02)
    assert s.status is StreamStatus.STOPPED_STALE
    # a fresh command does not silently restart the stream; it stays quiet
    s.update((0.6, 0.0, 0.0), 0.0, stamp_s=1.2)
    n = len(veh.setpoints)
    assert not veh.wait_for(lambda v: len(v.setpoints) > n, 0.25)  # 5 periods at 20 Hz
    # only an explicit start() resumes
    s.start()
    assert veh.wait_for(lambda v: len(v.setpoints) > n, 1.0)
    assert veh.setpoints[-1].msg.vx == pytest.approx(0.6)
    s.stop()


def test_dead_planner_real_time_timeline(make_pair):
    link, veh = make_pair()
    link.wait_heartbeat(2.0)
    cfg = StreamerConfig(rate_hz=20.0, deadline_s=0.2, brake_s=0.2)
    s = SetpointStreamer(link, cfg)
    t0 = link.clock()
    s.update((0.3, 0.0, 0.0), 0.0, stamp_s=t0)            # the planner's last word
    s.start()
    deadline = time.monotonic() + 3.0
    while s.status is not StreamStatus.STOPPED_STALE and time.monotonic() < deadline:
        veh.wait_for(lambda v: False, 0.02)
    assert s.status is StreamStatus.STOPPED_STALE
    veh.wait_for(lambda v: False, 0.1)                      # let the last datagram land
    sps = veh.setpoints
    nonzero = [r.t for r in sps if r.msg.vx != 0.0]
    zero = [r.t for r in sps if r.msg.vx == 0.0]
    assert nonzero and zero
    slack = 0.1   # one period (0.05 s) of tick granularity + scheduling on a busy machine
    # the stale command is not sent past its deadline ...
    assert max(nonzero) <= t0 + cfg.deadline_s + slack
    # ... zero velocity follows, and then nothing after deadline + brake
    assert min(zero) > max(nonzero)
    assert max(zero) <= t0 + cfg.deadline_s + cfg.brake_s + slack
    assert s.zero_sent_count == len(zero)


def test_hold_zero_bridges_the_hand_over_then_brakes():
    s = _unconnected_streamer(deadline_s=0.5, brake_s=0.5)   # its link clock reads 0.0
    s.hold_zero(2.0)                                          # until t = 2.0
    assert s.step(1.0).vel_body_flu_m_s == (0.0, 0.0, 0.0)
    assert s.status is StreamStatus.STREAMING                 # not braking: hand-over
    s.source.update((0.2, 0.0, 0.0), 0.0, stamp_s=1.5)        # the planner speaks: it wins
    assert s.step(1.6).vel_body_flu_m_s == (0.2, 0.0, 0.0)
    assert s.step(2.05).vel_body_flu_m_s == (0.0, 0.0, 0.0)   # stale, hold over: brake
    assert s.status is StreamStatus.BRAKING
    assert s.step(2.54).vel_body_flu_m_s == (0.0, 0.0, 0.0)   # 0.49 s into the brake
    assert s.step(2.56) is None
