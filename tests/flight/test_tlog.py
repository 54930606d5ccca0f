"""The .tlog writer and reader; pymavlink must read what we write."""

from __future__ import annotations

import pytest
from pymavlink import mavutil

from flight.link import SetpointStreamer, StreamerConfig
from flight.protocol import mavlink2
from flight.tlog import TlogError, TlogWriter, read_tlog
from tests.flight.tlog_helpers import T0, TlogBuilder
from flight.protocol import Autopilot


def _sample(path):
    b = TlogBuilder(path)
    b.heartbeat(0.0, Autopilot.PX4, "HOLD", armed=False)
    b.setpoint(0.05, (0.5, 0.25, 0.0), 0.1)
    b.setpoint(0.10, (0.5, 0.25, 0.0), 0.1)
    b.close()


def test_record_layout_is_big_endian_microseconds_then_packet(tmp_path):
    p = tmp_path / "a.tlog"
    with TlogWriter(p) as w:
        pkt = mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(
            mavlink2.MAVLink(None, 1, 1))
        w.write(pkt, time_s=1_700_000_000.123456)
    data = p.read_bytes()
    assert int.from_bytes(data[:8], "big") == 1_700_000_000_123_456 & ~3
    assert data[8:] == pkt


def test_round_trip(tmp_path):
    p = tmp_path / "a.tlog"
    _sample(p)
    recs = list(read_tlog(p))
    assert [r.msg.get_type() for r in recs] == [
        "HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_LOCAL_NED"]
    # microsecond stamps with the two link bits cleared: within 4 us
    assert recs[1].time_s == pytest.approx(T0 + 0.05, abs=4e-6)
    assert recs[2].msg.vy == -0.25


def test_pymavlink_reads_our_file(tmp_path):
    p = tmp_path / "a.tlog"
    _sample(p)
    mlog = mavutil.mavlink_connection(str(p))
    seen = []
    while True:
        m = mlog.recv_match()
        if m is None:
            break
        seen.append(m)
    mlog.close()
    assert [m.get_type() for m in seen] == [
        "HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_LOCAL_NED"]
    assert seen[1]._timestamp == pytest.approx(T0 + 0.05, abs=4e-6)
    assert seen[1].coordinate_frame == 8 and seen[1].type_mask == 1479


def test_link_records_both_directions_and_pymavlink_reads_it(make_pair, tmp_path):
    p = tmp_path / "link.tlog"
    link, veh = make_pair(link=dict(tlog_path=p))
    link.wait_heartbeat(2.0)
    s = SetpointStreamer(link, StreamerConfig())
    s.update((0.3, 0.0, 0.0), 0.0, link.clock())
    s.start()
    assert veh.wait_for(lambda v: len(v.setpoints) >= 3, 2.0)
    link.arm()
    s.stop()
    link.close()
    recs = list(read_tlog(p))
    kinds = {(r.msg.get_type(), r.msg.get_srcComponent()) for r in recs}
    assert ("HEARTBEAT", 191) in kinds            # ours, sent
    assert ("HEARTBEAT", 1) in kinds              # the vehicle's, received
    assert ("SET_POSITION_TARGET_LOCAL_NED", 191) in kinds
    assert ("COMMAND_LONG", 191) in kinds and ("COMMAND_ACK", 1) in kinds
    assert ("ATTITUDE", 1) in kinds
    times = [r.time_s for r in recs]
    assert times == sorted(times)
    mlog = mavutil.mavlink_connection(str(p))
    n = 0
    while mlog.recv_match() is not None:
        n += 1
    mlog.close()
    assert n == len(recs)


def test_truncated_file_is_an_error_naming_the_offset(tmp_path):
    p = tmp_path / "a.tlog"
    _sample(p)
    data = p.read_bytes()
    p.write_bytes(data[:-5])
    with pytest.raises(TlogError, match="truncated"):
        list(read_tlog(p))


def test_garbage_is_not_a_tlog(tmp_path):
    p = tmp_path / "a.tlog"
    p.write_bytes(b"this is not a tlog at all, just text\n" * 3)
    with pytest.raises(TlogError, match="implausible timestamp .* at byte 0"):
        list(read_tlog(p))


def test_flipped_payload_byte_fails_the_crc(tmp_path):
    p = tmp_path / "a.tlog"
    _sample(p)
    data = bytearray(p.read_bytes())
    first_len = 8 + (10 + data[9] + 2)            # heartbeat record
    data[first_len + 8 + 12] ^= 0x55              # inside the second packet's payload
    p.write_bytes(bytes(data))
    with pytest.raises(TlogError, match=f"corrupted packet in tlog at byte {first_len + 8}"):
        list(read_tlog(p))


def test_missing_file(tmp_path):
    with pytest.raises(TlogError, match="cannot read"):
        list(read_tlog(tmp_path / "nope.tlog"))
