"""`cg-flight inspect`: on a .tlog made by the link, on scripted anomalies, live, and errors."""

from __future__ import annotations

import io
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flight import cli
from flight.inspect import InspectLimits, InspectStatus, inspect_tlog
from flight.link import LinkConfig, SetpointStreamer, StreamerConfig, VehicleLink
from flight.protocol import Autopilot
from tests.flight.tlog_helpers import TlogBuilder


def _kinds(report, sysid=1):
    v = next(v for v in report.vehicles if v.system_id == sysid)
    return {a.kind: a for a in v.anomalies}


def _run_cli(argv, capsys):
    code = cli.main(["inspect", *argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def flight_tlog(make_pair, tmp_path):
    """A PX4 session recorded by the link: zero warm-up, OFFBOARD, arm, a real command."""
    p = tmp_path / "flight.tlog"
    link, veh = make_pair(link=dict(tlog_path=p))
    link.wait_heartbeat(2.0)
    s = SetpointStreamer(link, StreamerConfig(rate_hz=20.0))
    s.start()                                  # zero-velocity warm-up
    link.engage_offboard(s)
    link.wait_telemetry(lambda t: t.armed.value is True and t.mode.value == "OFFBOARD", 2.0)
    stamp = link.clock()
    s.update((0.5, 0.2, 0.1), 0.25, stamp)     # FLU: forward, left, up; counter-clockwise
    n = len(veh.setpoints)
    assert veh.wait_for(lambda v: len(v.setpoints) >= n + 10, 2.0)
    s.stop()
    link.close()
    return p


def test_report_on_a_tlog_from_the_link(flight_tlog):
    rep = inspect_tlog(flight_tlog)
    assert rep.status is InspectStatus.OK
    (v,) = rep.vehicles
    assert v.system_id == 1 and v.autopilot == "px4"
    assert v.armed is True and v.mode == "OFFBOARD"
    assert v.frames == {"BODY_NED (8)": v.setpoint_count}
    assert list(v.type_masks) == ["1479: uses velocity + yaw rate (ignores position, "
                                  "acceleration, yaw)"]
    # streamed at 20 Hz: the tlog stamps at send time; 15 % as in the streamer test
    assert v.rate_hz == pytest.approx(20.0, rel=0.15)
    assert v.jitter_ms < 25.0 and v.max_gap_s < 0.5
    c = v.last_command
    assert c.frame_kind == "body"
    assert c.vel_sent_m_s == pytest.approx((0.5, -0.2, -0.1), abs=1e-6)
    assert c.vel_paper_m_s == pytest.approx((0.5, 0.2, 0.1), abs=1e-6)
    assert c.yaw_rate_sent_rad_s == pytest.approx(-0.25, abs=1e-7)
    assert c.yaw_rate_paper_rad_s == pytest.approx(0.25, abs=1e-7)
    # the zero warm-up before OFFBOARD/arming is reported, but only as information
    kinds = _kinds(rep)
    assert kinds["NOT_ARMED"].severity.value == "info"
    assert kinds["NOT_EXTERNAL_MODE"].severity.value == "info"
    assert all(a.severity.value == "info" for a in v.anomalies)


def test_cli_json_on_the_link_tlog(flight_tlog, capsys):
    code, out, err = _run_cli([str(flight_tlog), "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["status"] == "ok"
    (v,) = doc["vehicles"]
    assert v["last_command"]["vel_paper_m_s"] == pytest.approx([0.5, 0.2, 0.1], abs=1e-6)
    assert "BODY_NED (8)" in v["frames"]


def test_cli_text_on_the_link_tlog(flight_tlog, capsys):
    code, out, _ = _run_cli([str(flight_tlog)], capsys)
    assert code == 0
    assert "vehicle 1 (px4, armed, mode OFFBOARD)" in out
    assert "frame BODY_NED (8)" in out and "FLU (+0.500, +0.200, +0.100)" in out


def test_every_anomaly_of_a_bad_px4_stream(tmp_path, capsys):
    p = tmp_path / "bad.tlog"
    b = TlogBuilder(p)
    b.heartbeat(0.0, Autopilot.PX4, "HOLD", armed=False)
    # 1 Hz, BODY_FRD, yaw angle instead of yaw rate, too fast; then a 3 s gap
    for t in (0.0, 1.0, 2.0, 5.0):
        b.setpoint(t, (2.0, 0.0, 0.0), 2.0, frame=12, mask=1479 - 1024 + 2048)
    b.close()
    rep = inspect_tlog(p)
    assert rep.status is InspectStatus.ANOMALIES
    k = _kinds(rep)
    for kind, sev in [("FRAME_REJECTED_PX4", "error"), ("RATE_LOW", "error"),
                      ("SPEED_LIMIT", "error"), ("GAP", "warning"),
                      ("MASK_YAW_ANGLE", "warning"), ("MASK_UNEXPECTED", "warning"),
                      ("NOT_ARMED", "warning"), ("NOT_EXTERNAL_MODE", "warning")]:
        assert k[kind].severity.value == sev, kind
    assert "YAW_RATE_LIMIT" not in k     # yaw rate is ignored by this mask
    assert "FRAME_REJECTED_ARDUPILOT" not in k   # the vehicle is PX4
    # at 1 Hz every interval (1, 1, 3 s) exceeds the 0.5 s gap bound
    assert k["GAP"].count == 3 and "longest 3.000 s" in k["GAP"].detail
    assert k["NOT_ARMED"].count == 4
    assert rep.vehicles[0].rate_hz == pytest.approx(3 / 5.0)
    code, out, _ = _run_cli([str(p)], capsys)
    assert code == 1 and "FRAME_REJECTED_PX4" in out


def test_ardupilot_frames_and_unknown_vehicle(tmp_path):
    p = tmp_path / "ap.tlog"
    b = TlogBuilder(p)
    b.heartbeat(0.0, Autopilot.ARDUPILOT, "GUIDED", armed=True)
    b.stream(0.0, 1.0, 10.0, frame=12)
    b.close()
    k = _kinds(inspect_tlog(p))
    assert "stops the vehicle" in k["FRAME_REJECTED_ARDUPILOT"].detail
    assert "FRAME_REJECTED_PX4" not in k and "NOT_ARMED" not in k
    p2 = tmp_path / "unknown.tlog"
    b = TlogBuilder(p2)
    b.stream(0.0, 1.0, 10.0, frame=9)            # no heartbeat at all
    b.close()
    k = _kinds(inspect_tlog(p2))
    assert k["FRAME_REJECTED_PX4"].severity.value == "error"
    assert "FRAME_REJECTED_ARDUPILOT" not in k     # ArduCopter accepts BODY_OFFSET_NED
    assert k["STATE_UNKNOWN"].severity.value == "info"


def test_local_ned_velocity_is_flagged_as_world_frame(tmp_path):
    p = tmp_path / "local.tlog"
    b = TlogBuilder(p)
    b.heartbeat(0.0, Autopilot.PX4, "OFFBOARD", armed=True)
    b.stream(0.0, 1.0, 20.0, vel_flu=(0.1, 0.0, 0.0), frame=1)
    b.close()
    rep = inspect_tlog(p)
    k = _kinds(rep)
    assert k["FRAME_WORLD_VELOCITY"].severity.value == "warning"
    assert rep.vehicles[0].last_command.frame_kind == "local"


def test_limits_are_inclusive_and_configurable(tmp_path, capsys):
    p = tmp_path / "lim.tlog"
    b = TlogBuilder(p)
    b.heartbeat(0.0, Autopilot.PX4, "OFFBOARD", armed=True)
    b.stream(0.0, 1.0, 20.0, vel_flu=(1.0, -1.0, 0.0), yaw_rate_flu=-1.0)   # at the bound
    b.close()
    assert inspect_tlog(p).status is InspectStatus.OK
    assert _kinds(inspect_tlog(p, InspectLimits(max_speed_m_s=0.99)))["SPEED_LIMIT"]
    k = _kinds(inspect_tlog(p, InspectLimits(max_yaw_rate_rad_s=0.5)))
    assert "YAW_RATE_LIMIT" in k and "SPEED_LIMIT" not in k
    code, _, _ = _run_cli([str(p), "--max-speed", "0.5"], capsys)
    assert code == 1


def test_nonzero_setpoints_while_disarmed_are_a_warning(tmp_path):
    p = tmp_path / "d.tlog"
    b = TlogBuilder(p)
    b.heartbeat(0.0, Autopilot.PX4, "OFFBOARD", armed=False)
    b.stream(0.0, 1.0, 20.0, vel_flu=(0.3, 0.0, 0.0))
    b.close()
    k = _kinds(inspect_tlog(p))
    assert k["NOT_ARMED"].severity.value == "warning"
    assert "20 of them non-zero" in k["NOT_ARMED"].detail
    assert "NOT_EXTERNAL_MODE" not in k


def test_accepted_commands_update_state_before_the_next_heartbeat(tmp_path):
    """Heartbeats come at 1 Hz; an accepted OFFBOARD/arm takes effect at its ACK."""
    p = tmp_path / "ack.tlog"
    b = TlogBuilder(p)
    b.heartbeat(0.0, Autopilot.PX4, "HOLD", armed=False)
    b.stream(0.0, 0.5, 20.0)                                  # zero warm-up
    b.command(0.5, 176, 29.0, 6.0, 0.0)                       # OFFBOARD, accepted
    b.command(0.52, 400, 1.0)                                 # arm, accepted
    b.command(0.54, 400, 0.0, result=4)                       # disarm FAILED: no effect
    b.stream(0.6, 0.95, 20.0, vel_flu=(0.4, 0.0, 0.0))        # before the next heartbeat
    b.close()
    rep = inspect_tlog(p)
    k = _kinds(rep)
    assert all(a.severity.value == "info" for a in k.values()), k
    v = rep.vehicles[0]
    assert v.armed is True and v.mode == "OFFBOARD"


@pytest.mark.parametrize("argv,match", [
    (["udpin:127.0.0.1"], "HOST:PORT"),
    (["udpout:localhost:99999"], "outside"),
    (["no-such-file.tlog"], "neither an existing .tlog"),
    (["x.tlog", "--max-speed", "-1"], "positive"),
])
def test_bad_input_is_a_clear_error_without_traceback(argv, match, capsys):
    with pytest.raises(SystemExit) if "--max-speed" in argv else _nullcontext():
        code, out, err = _run_cli(argv, capsys)
        assert code == 2
        assert match in err and "Traceback" not in err
    if "--max-speed" in argv:
        assert match in capsys.readouterr().err


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_corrupted_tlog_via_the_console_script(tmp_path):
    p = tmp_path / "broken.tlog"
    p.write_bytes(b"\x00" * 5 + b"garbage" * 10)
    exe = Path(sys.executable).with_name("cg-flight")
    proc = subprocess.run([str(exe), "inspect", str(p)], capture_output=True, text=True,
                          timeout=30)
    assert proc.returncode == 2
    assert "cg-flight: error:" in proc.stderr and "at byte 0" in proc.stderr
    assert "Traceback" not in proc.stderr


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_live_inspection_of_a_stream(capsys):
    port = _free_udp_port()
    sender = VehicleLink(LinkConfig(connection=f"udpout:127.0.0.1:{port}", target_system=2,
                                    target_component=1)).connect()
    s = SetpointStreamer(sender, StreamerConfig(rate_hz=20.0, deadline_s=5.0))
    s.update((0.1, 0.0, 0.0), 0.0, sender.clock())
    s.start()
    try:
        code, out, err = _run_cli([f"udpin:127.0.0.1:{port}", "--duration", "0.8", "--json"],
                                  capsys)
    finally:
        s.stop()
        sender.close()
    assert code == 0, err
    doc = json.loads(out)
    (v,) = doc["vehicles"]
    assert v["system_id"] == 2 and v["setpoint_count"] >= 8   # 0.8 s at 20 Hz, minus slack
    assert v["rate_hz"] == pytest.approx(20.0, rel=0.2)


def test_follow_a_growing_tlog(tmp_path):
    p = tmp_path / "grow.tlog"
    b = TlogBuilder(p)
    b.heartbeat(0.0, Autopilot.PX4, "OFFBOARD", armed=True)
    b.stream(0.0, 0.5, 20.0, vel_flu=(0.2, 0.0, 0.0))
    out = io.StringIO()
    args = cli_args([str(p), "--follow", "--duration", "0.9", "--interval", "0.3"])

    def append_later():
        time.sleep(0.35)
        b.stream(0.5, 1.0, 20.0, vel_flu=(0.2, 0.0, 0.0))
        b.close()

    t = threading.Thread(target=append_later)
    t.start()
    code = args.func(args, out=out)
    t.join()
    text = out.getvalue()
    assert code == 0
    assert text.count("source:") >= 2
    assert "10 setpoints" in text.split("source:")[1]      # first report: what was there
    assert "20 setpoints" in text.split("source:")[-1]     # last report: the appended ones


def cli_args(argv):
    import argparse

    from flight import inspect as insp

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    insp.register(sub)
    return parser.parse_args(["inspect", *argv])
