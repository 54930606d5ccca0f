"""`cg-flight ping` against the scripted vehicle: answered, unanswered, absent, bad input."""

from __future__ import annotations

import json

import pytest

from flight import cli, protocol
from tests.flight.scripted_vehicle import ScriptedVehicle


@pytest.fixture
def vehicle():
    veh = ScriptedVehicle().start()      # waits for our first packet to learn where we are
    yield veh
    veh.close()


def _ping(argv, capsys):
    code = cli.main(["ping", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_ping_reports_the_vehicle_and_the_ack(vehicle, capsys):
    host, port = vehicle.address
    code, out, err = _ping([f"udpout:{host}:{port}", "--json", "--timeout", "2"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["autopilot"] == "px4" and doc["system_id"] == 1 and doc["armed"] is False
    assert doc["command"]["status"] == "ACCEPTED"
    assert vehicle.intervals_us[0] == pytest.approx(1e6)     # HEARTBEAT at 1 Hz


def test_unanswered_command_is_a_clear_error(vehicle, capsys):
    vehicle.silent_commands.add(protocol.MAV_CMD_SET_MESSAGE_INTERVAL)
    host, port = vehicle.address
    code, out, err = _ping([f"udpout:{host}:{port}", "--ack-timeout", "0.1", "--retries", "1"],
                           capsys)
    assert code == 1
    assert "no COMMAND_ACK after 2 attempt(s)" in err and "Traceback" not in err


def test_no_vehicle_is_a_clear_error(capsys):
    code, _, err = _ping(["udpin:127.0.0.1:0", "--timeout", "0.2", "--sysid", "9"], capsys)
    assert code == 1 and "no heartbeat from vehicle system 9" in err


def test_malformed_connection_string(capsys):
    code, _, err = _ping(["udpout:nowhere"], capsys)
    assert code == 2 and "connection string" in err and "Traceback" not in err


def test_missing_key_file(tmp_path, capsys):
    code, _, err = _ping(["udpin:127.0.0.1:0", "--key", str(tmp_path / "none.key")], capsys)
    assert code == 2 and "cannot read signing key" in err
