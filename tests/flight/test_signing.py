"""MAVLink 2 signing: verify the HMAC before advancing the stream timestamp."""

from __future__ import annotations

import os

import pytest

from flight.protocol import mavlink2
from flight.signing import (SigningConfig, install_signing, load_key, signing_timestamp_now,
                            write_key)

KEY = bytes(range(32))
T2015 = 400_000_000_000   # a plausible signing timestamp (about 2026), 10 us units


def _heartbeat():
    return mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)


def _signed_sender(key=KEY, link_id=0):
    tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    tx.signing.secret_key = key
    tx.signing.sign_outgoing = True
    tx.signing.link_id = link_id
    tx.signing.timestamp = T2015
    return tx


def _forge(genuine: bytes, timestamp: int = 2**48 - 1) -> bytes:
    """Same header and payload as a genuine packet, a far-future timestamp, a junk HMAC."""
    b = bytearray(genuine)
    b[-12:-6] = timestamp.to_bytes(6, "little")
    b[-6:] = b"\x00" * 6
    return bytes(b)


def _receiver():
    rx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    rx.robust_parsing = True
    stats = install_signing(rx, KEY, initial_timestamp=T2015)
    return rx, stats


def _accepted(rx, buf: bytes) -> bool:
    m = rx.parse_char(buf)
    return m is not None and m.get_type() != "BAD_DATA"


def test_genuine_signed_stream_is_accepted():
    tx = _signed_sender()
    rx, stats = _receiver()
    for _ in range(3):
        assert _accepted(rx, _heartbeat().pack(tx))
    assert stats.accepted == 3 and stats.rejected_total == 0


def test_forged_far_future_timestamp_does_not_lock_out_the_genuine_stream():
    tx = _signed_sender()
    rx, stats = _receiver()
    assert _accepted(rx, _heartbeat().pack(tx))
    assert not _accepted(rx, _forge(_heartbeat().pack(tx)))
    assert stats.rejected_bad_signature == 1
    for _ in range(3):
        assert _accepted(rx, _heartbeat().pack(tx))
    assert stats.accepted == 4
    # our own outgoing timestamp was not dragged to 2**48 either
    assert rx.signing.timestamp < 2**47


def test_stock_pymavlink_2_4_50_is_locked_out_by_the_same_packet():
    """Why the workaround exists: the stock check advances the timestamp before the HMAC.

    If this starts failing, pymavlink has fixed the bug upstream.
    """
    tx = _signed_sender()
    rx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    rx.robust_parsing = True
    rx.signing.secret_key = KEY
    rx.signing.timestamp = T2015
    assert _accepted(rx, _heartbeat().pack(tx))
    assert not _accepted(rx, _forge(_heartbeat().pack(tx)))
    assert not _accepted(rx, _heartbeat().pack(tx))      # genuine, yet refused


def test_replay_and_wrong_key_and_unsigned_are_rejected_and_counted():
    tx = _signed_sender()
    rx, stats = _receiver()
    genuine = _heartbeat().pack(tx)
    assert _accepted(rx, genuine)
    assert not _accepted(rx, genuine)                     # replay: same timestamp
    assert stats.rejected_replay == 1
    other = _signed_sender(key=b"\x01" * 32)
    other.signing.timestamp = T2015 + 10_000
    assert not _accepted(rx, _heartbeat().pack(other))
    assert stats.rejected_bad_signature == 1
    plain = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    assert not _accepted(rx, _heartbeat().pack(plain))
    assert stats.rejected_unsigned == 1
    assert stats.rejected_total == 3 and stats.accepted == 1


def test_new_stream_more_than_a_minute_old_is_rejected():
    rx, stats = _receiver()
    tx = _signed_sender(link_id=5)
    tx.signing.timestamp = T2015 - 61 * 100_000
    assert not _accepted(rx, _heartbeat().pack(tx))
    assert stats.rejected_old_new_stream == 1


def test_allowed_unsigned_message_ids():
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    stats = install_signing(rx, KEY, accept_unsigned_msgids=(109,))
    plain = mavlink2.MAVLink(None, srcSystem=3, srcComponent=68)
    radio = mavlink2.MAVLink_radio_status_message(200, 190, 100, 10, 10, 0, 0)
    assert _accepted(rx, radio.pack(plain))
    assert not _accepted(rx, _heartbeat().pack(plain))
    assert (stats.accepted_unsigned, stats.rejected_unsigned) == (1, 1)


def test_key_files(tmp_path):
    raw = tmp_path / "raw.key"
    key = write_key(raw)
    assert load_key(raw) == key and len(key) == 32
    assert oct(os.stat(raw).st_mode & 0o777) == "0o600"
    hexfile = tmp_path / "hex.key"
    hexfile.write_text(KEY.hex() + "\n")
    assert load_key(hexfile) == KEY
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 31)
    with pytest.raises(ValueError, match="expected 32 raw bytes"):
        load_key(short)
    with pytest.raises(ValueError, match="cannot read"):
        load_key(tmp_path / "missing.key")


def test_signed_link_over_udp_survives_a_forged_packet(make_pair, tmp_path):
    key_path = tmp_path / "swarm.key"
    write_key(key_path, KEY)
    link, veh = make_pair(link=dict(signing=SigningConfig(key_path)),
                          vehicle=dict(signing_key=KEY))
    link.wait_heartbeat(2.0)
    stats = link.stats().signing
    # the vehicle (stock pymavlink check, no forgeries sent to it) accepts our signed traffic
    assert veh.wait_for(lambda v: len(v.heartbeats) >= 1, 2.0)
    assert veh._mav.signing.goodsig_count >= 1
    # an unsigned heartbeat claiming "armed" is rejected and does not change the state
    liar = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    veh.armed = False
    veh.send_raw(mavlink2.MAVLink_heartbeat_message(2, 12, 129, 0, 4, 3).pack(liar))
    # a forged packet with a far-future timestamp on the vehicle's own stream
    with veh._send_lock:
        genuine = veh.heartbeat_message().pack(veh._mav)
    veh.send_raw(_forge(genuine))
    assert link.wait_telemetry(lambda s: stats.rejected_bad_signature >= 1
                               and stats.rejected_unsigned >= 1, 2.0)
    accepted = stats.accepted
    # genuine heartbeats keep arriving and keep being accepted (vehicle sends at 20 Hz)
    snap = link.wait_telemetry(lambda s: stats.accepted >= accepted + 5, 2.0)
    assert snap.link_alive and snap.heartbeat_age_s < 0.5
    assert snap.armed.value is False
    assert stats.rejected_replay == 0


def _find_sent(tlog_path, mtype, our_sys=1, our_comp=191):
    from flight.tlog import read_tlog
    return [r.raw for r in read_tlog(tlog_path)
            if r.msg.get_type() == mtype and r.msg.get_srcSystem() == our_sys
            and r.msg.get_srcComponent() == our_comp]


def test_a_signing_vehicle_refuses_forged_commands_and_setpoints_over_udp(make_pair, tmp_path):
    """The vehicle side of signing (the same verify-first check, on the scripted vehicle's
    codec): COMMAND_LONG and SET_POSITION_TARGET_LOCAL_NED that are unsigned, signed with
    another key, replayed verbatim, or stamped 2**48 - 1 with a junk HMAC are refused and
    counted; our genuine signed commands and setpoints are accepted before and after."""
    import socket
    key_path = tmp_path / "swarm.key"
    write_key(key_path, KEY)
    tlog = tmp_path / "link.tlog"
    link, veh = make_pair(link=dict(signing=SigningConfig(key_path), tlog_path=tlog),
                          vehicle=dict(signing_key=KEY, verify_first=True,
                                       send_telemetry=False))
    link.wait_heartbeat(2.0)
    vstats = veh.signing_stats
    link.request_telemetry(((mavlink2.MAVLINK_MSG_ID_ATTITUDE, 10.0),))   # a genuine command
    for _ in range(3):
        link.send_velocity_setpoint((0.2, 0.0, 0.0), 0.0)                # genuine setpoints
    assert veh.wait_for(lambda v: len(v.setpoints) >= 3 and len(v.commands) >= 1, 2.0)
    genuine_cmd = _find_sent(tlog, "COMMAND_LONG")[-1]
    genuine_sp = _find_sent(tlog, "SET_POSITION_TARGET_LOCAL_NED")[-1]
    n_cmd, n_sp = len(veh.commands), len(veh.setpoints)

    arm = mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    fast = mavlink2.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, 8, 1479, 0, 0, 0, 9.0, 0, 0, 0, 0, 0, 0, 0.0)
    unsigned = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    wrong_key = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    wrong_key.signing.secret_key = b"\x07" * 32
    wrong_key.signing.sign_outgoing = True
    wrong_key.signing.timestamp = signing_timestamp_now() + 1000
    forged = [arm.pack(unsigned), fast.pack(unsigned),                 # unsigned
              arm.pack(wrong_key), fast.pack(wrong_key),               # another key
              genuine_cmd, genuine_sp,                                 # replayed verbatim
              _forge(genuine_cmd), _forge(genuine_sp)]                 # 2**48 - 1, junk HMAC
    attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for buf in forged:
            attacker.sendto(buf, veh.address)
        assert veh.wait_for(lambda v: vstats.rejected_total >= len(forged), 2.0)
    finally:
        attacker.close()
    assert vstats.rejected_unsigned == 2
    assert vstats.rejected_bad_signature == 4       # wrong key (2) and far-future forgeries (2)
    assert vstats.rejected_replay == 2
    assert len(veh.commands) == n_cmd and len(veh.setpoints) == n_sp and not veh.armed
    # the genuine stream survives: the next setpoints and a command go through
    for _ in range(3):
        link.send_velocity_setpoint((0.3, 0.0, 0.0), 0.0)
    assert veh.wait_for(lambda v: len(v.setpoints) >= n_sp + 3, 2.0)
    assert all(abs(r.msg.vx - 9.0) > 1 for r in veh.setpoints)
    assert link.arm().ok and veh.armed
    assert vstats.rejected_total == len(forged)
