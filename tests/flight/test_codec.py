"""Encoding in memory: pymavlink's pack/parse round trip of what the link sends."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flight import protocol
from flight.link import velocity_setpoint_message
from flight.protocol import Autopilot, mavlink2


def _codec(sysid=1, compid=191):
    return mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def _round_trip(msg, tx=None, rx=None):
    tx = tx or _codec()
    rx = rx or _codec(255, 0)
    buf = msg.pack(tx)
    out = rx.parse_buffer(buf)
    assert out is not None and len(out) == 1
    return buf, out[0]


speed = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=60)
@given(st.tuples(speed, speed, speed), st.floats(-3.0, 3.0, allow_nan=False))
def test_velocity_setpoint_round_trip(v_flu, w_flu):
    msg = velocity_setpoint_message(123456, 3, 1, v_flu, w_flu)
    buf, back = _round_trip(msg)
    assert buf[0] == 0xFD                       # MAVLink 2
    assert back.get_type() == "SET_POSITION_TARGET_LOCAL_NED"
    assert (back.time_boot_ms, back.target_system, back.target_component) == (123456, 3, 1)
    assert back.coordinate_frame == 8 and back.type_mask == 1479
    # float32 on the wire: |x| <= 5 rounds by at most 5 * 2**-24 < 3e-7
    assert np.allclose([back.vx, back.vy, back.vz],
                       [v_flu[0], -v_flu[1], -v_flu[2]], rtol=0, atol=3e-7)
    assert back.yaw_rate == pytest.approx(-w_flu, abs=2e-7)
    assert back.get_srcSystem() == 1 and back.get_srcComponent() == 191


def test_velocity_setpoint_rejects_wrong_shape():
    with pytest.raises(ValueError):
        velocity_setpoint_message(0, 1, 1, (1.0, 2.0), 0.0)


def test_mask_and_frame_words():
    assert protocol.MASK_VELOCITY_YAW_RATE == 1 + 2 + 4 + 64 + 128 + 256 + 1024
    assert protocol.describe_type_mask(1479) == \
        "uses velocity + yaw rate (ignores position, acceleration, yaw)"
    assert protocol.describe_type_mask(0b110111111000) == \
        "uses position (ignores velocity, acceleration, yaw, yaw rate)"
    assert "FORCE" in protocol.describe_type_mask(1479 | 512)
    assert protocol.frame_name(8) == "BODY_NED" and protocol.frame_name(99) == "FRAME_99"


@pytest.mark.parametrize("autopilot,mode,params,custom", [
    (Autopilot.PX4, "OFFBOARD", (29.0, 6.0, 0.0), 393216),
    (Autopilot.PX4, "HOLD", (29.0, 4.0, 3.0), 50593792),
    (Autopilot.PX4, "LAND", (29.0, 4.0, 6.0), 100925440),
    (Autopilot.ARDUPILOT, "GUIDED", (1.0, 4.0, 0.0), 4),
    (Autopilot.ARDUPILOT, "LAND", (1.0, 9.0, 0.0), 9),
])
def test_mode_numbers(autopilot, mode, params, custom):
    assert protocol.mode_command_params(autopilot, mode) == params
    assert protocol.custom_mode_of(autopilot, mode) == custom
    assert protocol.mode_name(autopilot, custom) == mode


def test_unknown_flavour_cannot_set_modes():
    with pytest.raises(ValueError, match="flavour is unknown"):
        protocol.mode_command_params(Autopilot.UNKNOWN, "LAND")


def test_corrupted_crc_is_detected_in_memory():
    buf = bytearray(velocity_setpoint_message(1, 1, 1, (1, 0, 0), 0).pack(_codec()))
    buf[15] ^= 0xFF
    rx = _codec()
    with pytest.raises(mavlink2.MAVError, match="CRC"):
        rx.parse_buffer(bytes(buf))
