"""Hostile input on the MAVLink receive path (issue 9), over real UDP loopback.

A stranger's socket sends the link random bytes, oversized datagrams, truncated and
bit-flipped MAVLink 1 and 2 frames, CRC-valid frames with random payloads, valid telemetry
with NaN/inf fields, and frames of other systems and components, while the scripted vehicle
keeps streaming genuine telemetry.  Properties, checked after every hypothesis example:

* no exception escapes (no ``handler_error`` / ``parser_error``; the receive thread lives);
* the link's telemetry stays finite and within its plausibility bounds
  (``flight.link.TelemetryLimits``), and the genuine stream keeps it fresh;
* every datagram is accounted for: decoded packets, ``bad_packets`` or a rejection reason;
  the cases whose outcome is known in advance (non-finite or implausible fields, other
  systems, a partial frame at a datagram's end) are counted exactly under their reason.
"""

from __future__ import annotations

import math
import random
import re
import socket
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flight import protocol
from flight.link import RX_REJECT_REASONS, TelemetryLimits
from flight.protocol import mavlink2
from flight.signing import SigningConfig, install_signing, signing_timestamp_now, write_key

pytestmark = pytest.mark.timeout(120)

FUZZ = settings(max_examples=250, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])
SENTINEL_SYSID = 77   # the attacker's end-of-example marker: a heartbeat of another system
NONFINITE = st.sampled_from([math.nan, math.inf, -math.inf])
TELEMETRY_IDS = (mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_ATTITUDE,
                 mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ODOMETRY,
                 mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                 mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink2.MAVLINK_MSG_ID_COMMAND_ACK)


def crc_valid_frame(msgid: int, payload: bytes, *, v2: bool, sysid: int = 1, compid: int = 1,
                    seq: int = 0) -> bytes:
    """A frame with a correct checksum around an arbitrary payload (what an attacker who
    knows the dialect can send; the CRC is no defence against it)."""
    if v2:
        head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, seq, sysid, compid,
                           msgid & 0xFFFF, msgid >> 16)
    else:
        head = struct.pack("<BBBBBB", 0xFE, len(payload), seq, sysid, compid, msgid)
    crc = mavlink2.x25crc(head[1:] + payload)
    crc.accumulate(struct.pack("B", mavlink2.mavlink_map[msgid].crc_extra))
    return head + payload + struct.pack("<H", crc.crc)


def _codec(sysid: int, compid: int, v1: bool = False):
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if v1:
        mav.WIRE_PROTOCOL_VERSION = "1.0"
    return mav


def nonfinite_telemetry(draw) -> bytes:
    """A valid (CRC-correct) ATTITUDE, LOCAL_POSITION_NED or ODOMETRY of the vehicle with a
    non-finite value in a field the link uses."""
    bad = draw(NONFINITE)
    kind = draw(st.sampled_from(["attitude", "local_position", "odometry_v", "odometry_q"]))
    mav = _codec(1, 1, v1=draw(st.booleans()) and kind in ("attitude", "local_position"))
    if kind == "attitude":
        vals = [0.1, 0.05, 0.3, 0.0, 0.0, 0.2]          # roll pitch yaw p q r
        vals[draw(st.sampled_from([0, 1, 2, 4, 5]))] = bad
        msg = mavlink2.MAVLink_attitude_message(1000, *vals)
    elif kind == "local_position":
        vals = [0.0, 0.0, -1.0, 0.5, 0.1, 0.0]
        vals[draw(st.integers(3, 5))] = bad
        msg = mavlink2.MAVLink_local_position_ned_message(1000, *vals)
    else:
        v = [0.5, 0.0, 0.0]
        q = [1.0, 0.0, 0.0, 0.0]
        if kind == "odometry_v":
            v[draw(st.integers(0, 2))] = bad
        else:
            q[draw(st.integers(0, 3))] = bad
        msg = mavlink2.MAVLink_odometry_message(
            1000, protocol.FRAME_LOCAL_NED, protocol.FRAME_BODY_FRD, 0, 0, 0, q, *v, 0, 0, 0,
            [math.nan] * 21, [math.nan] * 21)
    return msg.pack(mav)


LIMITS = TelemetryLimits()


def implausible_telemetry(draw) -> bytes:
    """A valid (CRC-correct) frame of the vehicle whose fields are finite but outside
    :class:`TelemetryLimits`: a speed, a body rate, an angle or a home altitude."""
    kind = draw(st.sampled_from(["speed_lpos", "speed_odom", "rate", "angle", "home"]))
    mav = _codec(1, 1)
    big = draw(st.floats(1.01, 1e30))
    sign = draw(st.sampled_from([-1.0, 1.0]))
    if kind == "speed_lpos":
        v = [0.0, 0.0, 0.0]
        v[draw(st.integers(0, 2))] = sign * big * LIMITS.max_speed_m_s
        msg = mavlink2.MAVLink_local_position_ned_message(1000, 0.0, 0.0, -1.0, *v)
    elif kind == "speed_odom":
        v = [0.0, 0.0, 0.0]
        v[draw(st.integers(0, 2))] = sign * big * LIMITS.max_speed_m_s
        msg = mavlink2.MAVLink_odometry_message(
            1000, protocol.FRAME_LOCAL_NED, protocol.FRAME_BODY_FRD, 0, 0, 0, [1, 0, 0, 0], *v,
            0, 0, 0, [math.nan] * 21, [math.nan] * 21)
    elif kind == "rate":
        vals = [0.1, 0.05, 0.3, 0.0, 0.0, 0.2]          # roll pitch yaw p q r
        vals[draw(st.sampled_from([4, 5]))] = sign * big * LIMITS.max_angular_rate_rad_s
        msg = mavlink2.MAVLink_attitude_message(1000, *vals)
    elif kind == "angle":
        vals = [0.1, 0.05, 0.3, 0.0, 0.0, 0.2]
        axis = draw(st.sampled_from([0, 1, 2]))
        bound = math.pi / 2 if axis == 1 else math.pi
        vals[axis] = sign * (bound + 0.01 + draw(st.floats(0.0, 1e6)))
        msg = mavlink2.MAVLink_attitude_message(1000, *vals)
    else:
        lo, hi = LIMITS.home_amsl_m
        home_m = draw(st.sampled_from([lo - 1.0, hi + 1.0]))
        # alt - relative_alt is the home altitude (mm); int32 fields
        rel_mm = 5000
        msg = mavlink2.MAVLink_global_position_int_message(
            1000, 0, 0, int(home_m * 1000) + rel_mm, rel_mm, 0, 0, 0, 0)
    return msg.pack(mav)


@st.composite
def hostile(draw):
    """(datagram, expected exact counter deltas) for one hostile datagram."""
    kind = draw(st.sampled_from(["random", "oversized", "crc_valid", "nonfinite", "implausible",
                                 "mutated", "other_system", "poison", "burst"]))
    expect: dict[str, int] = {}
    if kind == "random":
        data = draw(st.binary(min_size=1, max_size=600))
    elif kind == "oversized":
        n = draw(st.integers(8000, 65507))
        data = random.Random(draw(st.integers(0, 2**32))).randbytes(n)
    elif kind == "crc_valid":
        msgid = draw(st.sampled_from(TELEMETRY_IDS))
        v2 = draw(st.booleans()) or msgid > 255
        data = crc_valid_frame(msgid, draw(st.binary(min_size=0, max_size=255 if v2 else 120)),
                               v2=v2, compid=draw(st.sampled_from([1, 1, 1, 0, 191])))
    elif kind == "nonfinite":
        data = nonfinite_telemetry(draw)
        expect["non_finite"] = 1
    elif kind == "implausible":
        data = implausible_telemetry(draw)
        expect["implausible"] = 1
    elif kind == "mutated":
        genuine = bytearray(nonfinite_telemetry(draw) if draw(st.booleans()) else
                            mavlink2.MAVLink_attitude_message(1, 0.1, 0.1, 0.1, 0, 0, 0)
                            .pack(_codec(1, 1)))
        for _ in range(draw(st.integers(1, 4))):
            i = draw(st.integers(0, len(genuine) - 1))
            genuine[i] ^= 1 << draw(st.integers(0, 7))
        cut = draw(st.integers(1, len(genuine)))
        data = bytes(genuine[:cut])
    elif kind == "other_system":
        sysid = draw(st.sampled_from([2, 3, 255]))
        data = mavlink2.MAVLink_attitude_message(1, math.nan, 0, 0, 0, 0, 0).pack(
            _codec(sysid, 1))
        expect["ignored_other_system"] = 1
    elif kind == "poison":
        # a v2 header claiming 255 bytes: alone in its datagram it must not eat the next one
        data = bytes([0xFD, 0xFF]) + draw(st.binary(max_size=8))
        expect["truncated_datagram"] = 1
    else:  # several frames in one datagram, the last one truncated
        parts = [nonfinite_telemetry(draw) for _ in range(draw(st.integers(1, 4)))]
        tail = nonfinite_telemetry(draw)
        data = b"".join(parts) + tail[:draw(st.integers(1, len(tail) - 1))]
        expect["non_finite"] = len(parts)
        expect["truncated_datagram"] = 1
    return data, expect


def other_system_packets(data: bytes, signed: bool) -> int:
    """How many packets of ``data`` a fresh receiver decodes as known messages of a system
    other than the vehicle's (1): long random datagrams do contain CRC-valid frames.  The
    stranger cannot sign, so a signing receiver (any key) decodes none of them."""
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    if signed:
        install_signing(rx, bytes(32), initial_timestamp=signing_timestamp_now())
    return sum(1 for m in protocol.parse_datagram(rx, data)
               if m.get_type() != "BAD_DATA" and not isinstance(m, mavlink2.MAVLink_unknown)
               and m.get_srcSystem() != 1)


def _counts(link) -> dict[str, int]:
    s = link.stats()
    out = dict(s.rejected)
    out.update(received=s.packets_received, bad_packets=s.bad_packets,
               ignored_other_system=s.ignored_other_system)
    if s.signing is not None:
        out.update(signing_rejected=s.signing.rejected_total)
    return out


def _telemetry_is_finite(snap) -> bool:
    """Finite, and within the plausibility bounds the link promises."""
    vals = []
    ok = True
    if snap.vel_body_flu_m_s.value is not None:
        vals += list(snap.vel_body_flu_m_s.value)
        ok = ok and math.hypot(*snap.vel_body_flu_m_s.value) <= LIMITS.max_speed_m_s
    if snap.yaw_rate_flu_rad_s.value is not None:
        vals.append(snap.yaw_rate_flu_rad_s.value)
        ok = ok and abs(snap.yaw_rate_flu_rad_s.value) <= LIMITS.max_angular_rate_rad_s
    if snap.attitude.value is not None:
        a = snap.attitude.value
        vals += [a.roll_rad, a.pitch_rad, a.yaw_ned_rad]
        ok = ok and LIMITS.attitude_ok(a.roll_rad, a.pitch_rad, a.yaw_ned_rad)
    return ok and all(math.isfinite(v) for v in vals)


class Attacker:
    """A stranger's UDP socket aimed at the link, with an end-of-example sentinel.

    The sentinel is a heartbeat of another system (``SENTINEL_SYSID``), signed with the
    swarm's key when the link signs (so it passes the check and is then ignored): it is the
    only thing that raises ``ignored_other_system`` besides what a test plants, so waiting
    for it proves that every datagram sent before it (UDP on loopback keeps one socket's
    datagrams in order) has been processed.
    """

    def __init__(self, link, key: bytes | None = None):
        self.link = link
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.target = link.local_address
        self.sentinel = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
        self.mav = _codec(SENTINEL_SYSID, 1)
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 9
            self.mav.signing.timestamp = signing_timestamp_now()
        self.expected_other = link.stats().ignored_other_system

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.target)

    def sync(self, planted_other: int = 0, timeout_s: float = 5.0) -> None:
        """Send the sentinel and wait until the link has processed it; ``planted_other``
        is how many frames of other systems the test sent since the last sync."""
        self.expected_other += planted_other + 1
        self.send(self.sentinel.pack(self.mav))
        deadline = time.monotonic() + timeout_s
        while self.link.stats().ignored_other_system < self.expected_other:
            assert time.monotonic() < deadline, "the link stopped processing datagrams"
            time.sleep(0.0005)

    def close(self) -> None:
        self.sock.close()


def _run_fuzz(link, veh, key: bytes | None) -> None:
    signed = key is not None
    link.wait_heartbeat(2.0)
    link.wait_telemetry(lambda s: s.vel_body_flu_m_s.value is not None
                        and s.attitude.value is not None, 2.0)
    attacker = Attacker(link, key)
    rx_thread = next(t for t in link._threads if t.name == "mavlink-rx")

    @FUZZ
    @given(st.lists(hostile(), min_size=1, max_size=3))
    def check(batch):
        before = _counts(link)
        for data, _ in batch:
            attacker.send(data)
        others = sum(other_system_packets(data, signed) for data, _ in batch)
        attacker.sync(others)
        after = _counts(link)
        delta = {k: after.get(k, 0) - before.get(k, 0) for k in after}
        assert rx_thread.is_alive()
        assert delta.get("handler_error", 0) == 0 and delta.get("parser_error", 0) == 0
        assert set(link.stats().rejected) <= set(RX_REJECT_REASONS)
        snap = link.telemetry()
        assert _telemetry_is_finite(snap), snap
        # every datagram left a trace somewhere (the sentinel adds 1 to received or signing)
        assert sum(max(v, 0) for v in delta.values()) >= len(batch) + 1
        if signed:
            # nothing the stranger sends is signed: refused by the signature check, counted
            # there, and never seen by the telemetry handlers
            assert delta.get("non_finite", 0) == 0 and delta.get("implausible", 0) == 0
            assert delta["signing_rejected"] >= sum(
                e.get("non_finite", 0) + e.get("implausible", 0)
                + e.get("ignored_other_system", 0) for _, e in batch)
        else:
            # CRC-valid random frames of the vehicle may add their own non-finite
            # rejections; the ones we planted are all counted
            for reason in ("non_finite", "implausible"):
                want = sum(e.get(reason, 0) for _, e in batch)
                assert delta.get(reason, 0) >= want, (reason, delta, want)
            assert others >= sum(e.get("ignored_other_system", 0) for _, e in batch)
        assert delta["ignored_other_system"] == others + 1   # exactly, plus the sentinel
        want_truncated = sum(e.get("truncated_datagram", 0) for _, e in batch)
        assert delta.get("truncated_datagram", 0) >= want_truncated

    try:
        check()
    finally:
        attacker.close()
    # the genuine stream survived all of it and is still fresh
    t0 = link.stats().packets_received
    snap = link.wait_telemetry(lambda s: link.stats().packets_received > t0 + 20, 3.0)
    assert snap.link_alive and snap.heartbeat_age_s < 0.5
    assert snap.vel_body_flu_m_s.age_s < 0.5 and snap.attitude.age_s < 0.5
    assert _telemetry_is_finite(snap)
    assert snap.vel_body_flu_m_s.value == pytest.approx((0.7, 0.0, 0.0), abs=1e-6)
    assert snap.attitude.value.yaw_ned_rad == pytest.approx(0.0, abs=1e-6)


def test_hostile_datagrams_never_crash_the_link_or_reach_its_telemetry(make_pair):
    link, veh = make_pair(vehicle=dict(telemetry_hz=50.0))
    veh.vel_body_frd_m_s = (0.7, 0.0, 0.0)
    _run_fuzz(link, veh, None)


def test_hostile_datagrams_against_a_signed_link(make_pair, tmp_path):
    key = bytes(range(32))
    write_key(tmp_path / "k.key", key)
    link, veh = make_pair(link=dict(signing=SigningConfig(tmp_path / "k.key")),
                          vehicle=dict(signing_key=key, telemetry_hz=50.0))
    veh.vel_body_frd_m_s = (0.7, 0.0, 0.0)
    _run_fuzz(link, veh, key)
    assert link.stats().signing.rejected_replay == 0
    # the same counts as flat names a Status message can carry
    counters = link.counters()
    assert all(re.fullmatch(r"[a-z0-9_.\-]{1,48}", name) for name in counters), counters
    assert counters["mavlink.signing.rejected.unsigned"] == \
        link.stats().signing.rejected_unsigned > 0
    assert counters["mavlink.bad_packets"] >= counters["mavlink.signing.rejected.unsigned"]
    assert {f"mavlink.rejected.{r}" for r in link.stats().rejected} <= set(counters)


def test_a_two_byte_datagram_does_not_swallow_the_next_genuine_packet(make_pair):
    """Regression: pymavlink keeps a partial frame across calls, so a datagram ``FD FF``
    (a v2 header claiming 255 bytes) ate the following datagrams, genuine ones included."""
    link, veh = make_pair(vehicle=dict(send_telemetry=False, heartbeat_hz=1.0))
    link.wait_heartbeat(3.0)
    attacker = Attacker(link)
    try:
        mav = _codec(1, 1)
        received = link.stats().packets_received
        for i in range(20):
            attacker.send(b"\xfd\xff")
            # a genuine-looking attitude of the vehicle, in its own datagram
            attacker.send(mavlink2.MAVLink_attitude_message(i, 0, 0, 0.01 * i, 0, 0, 0).pack(mav))
        attacker.sync()
        assert link.stats().packets_received - received >= 20 + 1
        assert link.stats().rejected["truncated_datagram"] >= 20
        assert link.telemetry().attitude.value.yaw_ned_rad == pytest.approx(0.19, abs=1e-6)
    finally:
        attacker.close()


def test_a_strangers_datagram_does_not_redirect_the_setpoints(make_pair):
    """Regression: udpin replied to the last sender, so one junk datagram from anywhere
    took our heartbeats and setpoints until the vehicle spoke again."""
    link, veh = make_pair(vehicle=dict(send_telemetry=False, heartbeat_hz=20.0))
    link.wait_heartbeat(2.0)
    veh.paused.set()          # the vehicle goes quiet: the stranger's datagram is the last one
    attacker = Attacker(link)
    try:
        attacker.send(b"junk that is not MAVLink")
        attacker.send(crc_valid_frame(0, bytes(9), v2=True, sysid=42))   # another system
        attacker.sync(planted_other=1)
        n = len(veh.setpoints)
        for _ in range(5):
            link.send_velocity_setpoint((0.1, 0.0, 0.0), 0.0)
        assert veh.wait_for(lambda v: len(v.setpoints) >= n + 5, 2.0)
        attacker.sock.settimeout(0.2)
        with pytest.raises(socket.timeout):
            attacker.sock.recv(65535)   # nothing of ours went to the stranger
    finally:
        veh.paused.clear()
        attacker.close()


def test_ack_floods_are_bounded_and_counted(make_pair):
    link, veh = make_pair(vehicle=dict(send_telemetry=False))
    link.wait_heartbeat(2.0)
    for _ in range(100):
        veh.send(mavlink2.MAVLink_command_ack_message(31000, 0, 0, 0, 1, 191))
    attacker = Attacker(link)
    try:
        attacker.sync()
    finally:
        attacker.close()
    assert link.stats().rejected["ack_overflow"] >= 100 - 32
    assert len(link._acks) <= 32
    # the vehicle still answers commands after the flood
    assert link.arm().ok


def test_other_components_and_non_autopilot_heartbeats_are_counted(make_pair):
    link, veh = make_pair(vehicle=dict(send_telemetry=False))
    link.wait_heartbeat(2.0)
    attacker = Attacker(link)
    try:
        gcs = _codec(1, 190)     # same system, another component
        attacker.send(mavlink2.MAVLink_attitude_message(1, 0, 0, 2.0, 0, 0, 0).pack(gcs))
        attacker.send(mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_GCS, protocol.MAV_AUTOPILOT_INVALID, 128, 0, 4, 3).pack(gcs))
        attacker.sync()
    finally:
        attacker.close()
    rejected = link.stats().rejected
    assert rejected["other_component"] >= 1 and rejected["not_vehicle_heartbeat"] >= 1
    assert link.telemetry().attitude.value is None     # the other component's attitude
    assert link.telemetry().armed.value is False       # the GCS heartbeat's "armed" bit


def _bound_cases():
    """(name, message just inside a bound, message just outside it): LIMITS at 0.99 / 1.01."""
    vmax, wmax = LIMITS.max_speed_m_s, LIMITS.max_angular_rate_rad_s
    lo, hi = LIMITS.home_amsl_m
    att = mavlink2.MAVLink_attitude_message
    lpos = mavlink2.MAVLink_local_position_ned_message
    pitch = 1.55                                    # cos = 0.0208: yaw-angle rate = r / cos

    def odom(vx):
        return mavlink2.MAVLink_odometry_message(
            1, protocol.FRAME_LOCAL_NED, protocol.FRAME_BODY_FRD, 0, 0, 0, [1, 0, 0, 0],
            vx, 0, 0, 0, 0, 0, [math.nan] * 21, [math.nan] * 21)

    def home(amsl_m):
        rel_mm = 5000
        return mavlink2.MAVLink_global_position_int_message(
            1, 0, 0, int(round(amsl_m * 1000)) + rel_mm, rel_mm, 0, 0, 0, 0)

    inside = 0.99 * vmax / math.sqrt(2.0)
    return [
        ("speed, LOCAL_POSITION_NED", lpos(1, 0, 0, -1, inside, inside, 0),
         lpos(1, 0, 0, -1, 1.01 * vmax, 0, 0)),
        ("speed, ODOMETRY", odom(0.99 * vmax), odom(1.01 * vmax)),
        ("yaw body rate", att(1, 0, 0, 0.5, 0, 0, 0.99 * wmax), att(1, 0, 0, 0.5, 0, 0, 1.01 * wmax)),
        ("pitch body rate", att(1, 0, 0, 0.5, 0, 0.99 * wmax, 0), att(1, 0, 0, 0.5, 0, 1.01 * wmax, 0)),
        ("derived yaw-angle rate", att(1, 0, pitch, 0.5, 0, 0, 0.99 * wmax * math.cos(pitch)),
         att(1, 0, pitch, 0.5, 0, 0, 1.01 * wmax * math.cos(pitch))),
        ("roll angle", att(1, 0.99 * math.pi, 0, 0.5, 0, 0, 0), att(1, math.pi + 0.01, 0, 0.5, 0, 0, 0)),
        ("pitch angle", att(1, 0, 0.99 * math.pi / 2, 0.5, 0, 0, 0),
         att(1, 0, math.pi / 2 + 0.01, 0.5, 0, 0, 0)),
        ("yaw angle (float32 pi accepted)", att(1, 0, 0, math.pi, 0, 0, 0),
         att(1, 0, 0, math.pi + 0.01, 0, 0, 0)),
        ("home altitude, low end", home(lo + 1.0), home(lo - 1.0)),
        ("home altitude, high end", home(hi - 1.0), home(hi + 1.0)),
    ]


def test_plausibility_bounds_are_where_the_limits_say(make_pair):
    """Just inside each bound is accepted, just outside refused: counted, value kept."""
    link, veh = make_pair(vehicle=dict(send_telemetry=False))
    link.wait_heartbeat(2.0)
    attacker = Attacker(link)
    mav = _codec(1, 1)

    def snapshot():
        t = link.telemetry()
        return (t.vel_body_flu_m_s.value, t.yaw_rate_flu_rad_s.value, t.attitude.value)

    try:
        attacker.send(mavlink2.MAVLink_attitude_message(1, 0.0, 0.0, 0.0, 0, 0, 0).pack(mav))
        attacker.sync()
        for name, ok_msg, bad_msg in _bound_cases():
            before = link.stats().rejected.get("implausible", 0)
            previous = snapshot()
            attacker.send(ok_msg.pack(mav))
            attacker.sync()
            assert link.stats().rejected.get("implausible", 0) == before, name
            accepted = snapshot()
            # every telemetry case differs from the one before it: the value landed
            assert name.startswith("home") or accepted != previous, name
            attacker.send(bad_msg.pack(mav))
            attacker.sync()
            assert link.stats().rejected.get("implausible", 0) == before + 1, name
            assert snapshot() == accepted, name           # the refused value never landed
        t = link.telemetry()
        assert t.attitude.value.yaw_ned_rad == pytest.approx(math.pi, abs=1e-6)
        assert math.hypot(*t.vel_body_flu_m_s.value) == pytest.approx(0.99 * LIMITS.max_speed_m_s)
    finally:
        attacker.close()


def test_stream_links_free_what_they_have_parsed():
    """pymavlink empties its buffer only when nothing is left in it; on a stream that always
    ends mid-frame it grew without bound.  ``compact_parser`` keeps only the tail."""
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    frame = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(_codec(1, 1))
    got = 0
    stream = frame * 2000
    step = 7   # chunks never aligned with frames: the buffer is never empty between them
    for i in range(0, len(stream), step):
        got += sum(1 for m in protocol.parse_datagram(rx, stream[i:i + step])
                   if m.get_type() == "HEARTBEAT")
        protocol.compact_parser(rx)
        assert len(rx.buf) <= 4096 + 2 * step
    assert got == 2000


def test_unknown_message_ids_are_refused_even_unsigned_on_a_signed_link(make_pair, tmp_path):
    """Regression: pymavlink 2.4.50 returns a message of an id its dialect lacks *before*
    checking the CRC or the signature, so on a signed link an unsigned frame with an unknown
    id claiming the vehicle's system was handled (and could choose where udpin replies)."""
    key = bytes(range(32))
    write_key(tmp_path / "k.key", key)
    link, veh = make_pair(link=dict(signing=SigningConfig(tmp_path / "k.key")),
                          vehicle=dict(signing_key=key, send_telemetry=False))
    link.wait_heartbeat(2.0)
    veh.paused.set()
    attacker = Attacker(link, key)
    try:
        head = struct.pack("<BBBBBBBHB", 0xFD, 4, 0, 0, 0, 1, 1, 0xBEEF, 0x77)   # id 0x77BEEF
        attacker.send(head + b"\x01\x02\x03\x04" + b"\x00\x00")
        attacker.sync()
        assert link.stats().rejected["unknown_message"] == 1
        n = len(veh.setpoints)
        link.send_velocity_setpoint((0.1, 0.0, 0.0), 0.0)
        assert veh.wait_for(lambda v: len(v.setpoints) >= n + 1, 2.0)   # still ours
        attacker.sock.settimeout(0.2)
        with pytest.raises(socket.timeout):
            attacker.sock.recv(65535)
    finally:
        veh.paused.clear()
        attacker.close()


def test_replayed_signed_packets_are_refused_over_udp(make_pair, tmp_path):
    """Genuine packets of the vehicle, recorded by our own .tlog and sent again verbatim by
    a stranger, are refused as replays and counted; the telemetry they carry is not taken
    again (a replayed ATTITUDE from the past would otherwise roll the attitude back)."""
    from flight.tlog import read_tlog
    key = bytes(range(32))
    write_key(tmp_path / "k.key", key)
    tlog = tmp_path / "rx.tlog"
    link, veh = make_pair(link=dict(signing=SigningConfig(tmp_path / "k.key"), tlog_path=tlog),
                          vehicle=dict(signing_key=key, telemetry_hz=50.0))
    veh.yaw_ned_rad = 0.5
    link.wait_telemetry(lambda s: s.attitude.value is not None
                        and abs(s.attitude.value.yaw_ned_rad - 0.5) < 1e-6, 2.0)
    old = [r.raw for r in read_tlog(tlog) if r.msg.get_srcSystem() == 1
           and r.msg.get_srcComponent() == 1 and r.msg.get_type() == "ATTITUDE"]
    assert old
    veh.yaw_ned_rad = -1.0
    link.wait_telemetry(lambda s: abs(s.attitude.value.yaw_ned_rad + 1.0) < 1e-6, 2.0)
    veh.paused.set()                 # no fresh genuine attitude from here on
    time.sleep(0.1)
    stats = link.stats().signing
    replays = stats.rejected_replay
    attacker = Attacker(link, key)
    try:
        for raw in old[:20]:
            attacker.send(raw)
        attacker.sync()
    finally:
        veh.paused.clear()
        attacker.close()
    assert stats.rejected_replay - replays == len(old[:20])
    assert link.telemetry().attitude.value.yaw_ned_rad == pytest.approx(-1.0, abs=1e-6)
