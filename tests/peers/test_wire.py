"""Codec: round trips of every message, and rejection of every kind of bad payload."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from planner.peers import (DEFAULT_LIMITS, MAX_PAYLOAD_BYTES, SCHEMA_VERSION, Clock,
                           LeaderTwist, Limits, Mode, Plan, Range, Reason, State, Status,
                           WireError, decode, is_fresh, message_time_s, plan_size_bytes)
from planner.peers.wire import MAX_CONTROL_POINTS, peek_kind
from tests.peers import samples as S

NAN = struct.pack("<d", float("nan"))
INF = struct.pack("<d", float("inf"))


def reason_of(data, limits=DEFAULT_LIMITS) -> Reason:
    with pytest.raises(WireError) as info:
        decode(data, limits)
    return info.value.reason


# ------------------------------------------------------------------ round trips

@pytest.mark.parametrize("msg", S.all_samples(), ids=lambda m: type(m).__name__)
def test_every_message_round_trips_exactly(msg):
    data = msg.encode()
    assert isinstance(data, bytes) and len(data) <= MAX_PAYLOAD_BYTES
    back = decode(data)
    assert back == msg and type(back) is type(msg)
    assert type(msg).decode(data) == msg
    assert back.encode() == data


def test_encoded_sizes_are_the_documented_ones():
    assert len(S.plan(n=6).encode()) == plan_size_bytes(6) == 384
    assert plan_size_bytes(MAX_CONTROL_POINTS) == 2240
    assert len(S.state().encode()) == 174
    assert len(S.twist().encode()) == 46
    assert len(S.rng().encode()) == 32
    assert len(S.clock().encode()) == 20


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(S.messages)
def test_random_valid_messages_round_trip(msg):
    assert decode(msg.encode()) == msg


def test_decode_of_the_wrong_class_is_rejected():
    with pytest.raises(WireError) as info:
        State.decode(S.plan().encode())
    assert info.value.reason is Reason.WRONG_KIND


def test_plan_knots_are_clamped_uniform_over_the_duration():
    p = S.plan(n=6)
    k = p.knots_s()
    assert len(k) == 6 + 3 + 1
    np.testing.assert_allclose(k[:4], 10.0)
    np.testing.assert_allclose(k[-4:], 25.0)
    np.testing.assert_allclose(np.diff(k[3:7]), 5.0)
    assert p.is_valid_at(10.0) and p.is_valid_at(25.0) and not p.is_valid_at(25.01)


def test_messages_are_frozen_and_arrays_read_only():
    p = S.plan()
    with pytest.raises(AttributeError):
        p.seq = 7  # type: ignore[misc]
    with pytest.raises(ValueError):
        p.control_points[0, 0] = 1.0
    src = np.zeros((4, 6))
    p2 = Plan(2, 1, 0.0, 1.0, src, np.zeros(4), np.eye(4))
    src[0, 0] = 5.0  # the message holds its own copy
    assert p2.control_points[0, 0] == 0.0


def test_status_counters_are_read_only_and_neighbours_sorted():
    s = Status(2, 1.0, "braking", neighbour_ids=[5, 3], counters={"a": 1})
    assert s.mode is Mode.BRAKING and s.neighbour_ids == (3, 5)
    with pytest.raises(TypeError):
        s.counters["a"] = 2  # type: ignore[index]


# ------------------------------------------------------------------ framing

def test_wrong_version_is_rejected():
    data = bytearray(S.plan().encode())
    data[2] = SCHEMA_VERSION + 1
    assert reason_of(bytes(data)) is Reason.BAD_VERSION
    data[2] = 0
    assert reason_of(bytes(data)) is Reason.BAD_VERSION


def test_bad_magic_and_unknown_kind_are_rejected():
    data = bytearray(S.state().encode())
    assert reason_of(b"XX" + bytes(data[2:])) is Reason.BAD_MAGIC
    data[3] = 99
    assert reason_of(bytes(data)) is Reason.BAD_KIND


@pytest.mark.parametrize("msg", S.all_samples(), ids=lambda m: type(m).__name__)
def test_every_truncation_is_rejected(msg):
    data = msg.encode()
    for cut in range(len(data)):
        assert reason_of(data[:cut]) is Reason.TRUNCATED, cut


@pytest.mark.parametrize("msg", S.all_samples(), ids=lambda m: type(m).__name__)
def test_trailing_bytes_are_rejected(msg):
    assert reason_of(msg.encode() + b"\0") is Reason.TRAILING_BYTES


def test_oversized_payload_is_rejected_before_parsing():
    assert reason_of(S.plan().encode() + b"\0" * MAX_PAYLOAD_BYTES) is Reason.OVERSIZED
    assert reason_of(b"\xff" * (MAX_PAYLOAD_BYTES + 1)) is Reason.OVERSIZED


def test_non_bytes_payload_is_rejected():
    for junk in (None, "CG\x01\x01", 42, [1, 2]):
        assert reason_of(junk) is Reason.BAD_TYPE


def test_bytearray_and_memoryview_payloads_decode():
    data = S.state().encode()
    assert decode(bytearray(data)) == S.state()
    assert decode(memoryview(data)) == S.state()


# ------------------------------------------------------------------ content

def _patch(data: bytes, offset: int, raw: bytes) -> bytes:
    return data[:offset] + raw + data[offset + len(raw):]


# Offsets of float fields in the encodings (header 4 B).
PLAN_T0, PLAN_DUR, PLAN_CP = 4 + 12, 4 + 20, 4 + 28
STATE_T, STATE_X = 4 + 2, 4 + 10


@pytest.mark.parametrize("bad", [NAN, INF, struct.pack("<d", float("-inf"))])
def test_non_finite_values_are_rejected_everywhere(bad):
    plan = S.plan(n=6).encode()
    for off in (PLAN_T0, PLAN_DUR, PLAN_CP, PLAN_CP + 8 * 23, PLAN_CP + 8 * 24,
                PLAN_CP + 8 * 28, len(plan) - 8):
        assert reason_of(_patch(plan, off, bad)) is Reason.NON_FINITE, off
    state = S.state().encode()
    for off in (STATE_T, STATE_X, len(state) - 8):
        assert reason_of(_patch(state, off, bad)) is Reason.NON_FINITE
    for msg in (S.twist(), S.rng(), S.clock()):
        data = msg.encode()
        assert reason_of(_patch(data, len(data) - 8, bad)) is Reason.NON_FINITE
    status = S.status().encode()
    assert reason_of(_patch(status, 4 + 7, bad)) is Reason.NON_FINITE


def test_non_finite_values_are_rejected_by_constructors():
    with pytest.raises(WireError) as info:
        State(2, 1.0, [0, 0, np.nan, 0], np.eye(4))
    assert info.value.reason is Reason.NON_FINITE
    with pytest.raises(WireError):
        Range(2, 3, float("inf"), 1.0, 0.1)


def test_control_point_bound_is_configurable():
    p = S.plan(scale=1.0)
    big = Plan(2, 1, 0.0, 1.0, np.full((4, 6), 10.5), np.zeros(4), np.eye(4))
    assert reason_of(big.encode()) is Reason.OUT_OF_BOUNDS
    assert decode(big.encode(), Limits(max_abs_control=11.0)) == big
    assert reason_of(p.encode(), Limits(max_abs_control=0.5)) is Reason.OUT_OF_BOUNDS


@pytest.mark.parametrize("n", [0, 1, 3, MAX_CONTROL_POINTS + 1])
def test_plan_with_wrong_number_of_control_points_is_rejected(n):
    with pytest.raises(WireError) as info:
        Plan(2, 1, 0.0, 1.0, np.zeros((4, n)), np.zeros(4), np.eye(4))
    assert info.value.reason is Reason.BAD_SHAPE
    # and on the wire: forge the header's N to claim n with a consistent length
    good = S.plan(n=6).encode()
    forged = bytearray(good[:4 + 28])
    forged[4 + 3] = n & 0xFF
    body = forged + bytes(8 * (4 * (n & 0xFF))) + good[4 + 28 + 8 * 24:]
    if len(body) <= MAX_PAYLOAD_BYTES:
        assert reason_of(bytes(body)) is Reason.BAD_SHAPE


@pytest.mark.parametrize("shape", [(3, 6), (4,), (5, 6), (4, 6, 1)])
def test_plan_with_wrong_control_point_shape_is_rejected(shape):
    with pytest.raises(WireError) as info:
        Plan(2, 1, 0.0, 1.0, np.zeros(shape), np.zeros(4), np.eye(4))
    assert info.value.reason is Reason.BAD_SHAPE


def test_wrong_estimate_shapes_are_rejected():
    for x, p in (([0, 0, 0], np.eye(4)), (np.zeros(4), np.eye(3)), (np.zeros(5), np.eye(4))):
        with pytest.raises(WireError) as info:
            State(2, 1.0, x, p)
        assert info.value.reason is Reason.BAD_SHAPE


def test_asymmetric_or_indefinite_covariance_is_rejected():
    p = np.eye(4)
    p[0, 1] = 0.1
    with pytest.raises(WireError) as info:
        State(2, 1.0, np.zeros(4), p)
    assert info.value.reason is Reason.NOT_SYMMETRIC
    neg = np.eye(4)
    neg[2, 2] = -1e-3
    with pytest.raises(WireError) as info:
        State(2, 1.0, np.zeros(4), neg)
    assert info.value.reason is Reason.NOT_PSD
    indefinite = np.array([[1.0, 2.0, 0, 0], [2.0, 1.0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    with pytest.raises(WireError) as info:
        State(2, 1.0, np.zeros(4), indefinite)
    assert info.value.reason is Reason.NOT_PSD
    # tiny round-off asymmetry of a real EKF is accepted
    ok = np.eye(4) * 0.4
    ok[0, 1], ok[1, 0] = 0.1, 0.1 + 1e-15
    State(2, 1.0, np.zeros(4), ok)


@settings(max_examples=300, deadline=None)
@given(arrays(np.float64, (4, 4), elements=st.floats(-2, 2)),
       st.floats(-1.0, 1.0))
def test_psd_check_agrees_with_eigenvalues(a, shift):
    p = 0.5 * (a @ a.T + (a @ a.T).T) + shift * np.eye(4)
    lam_min = np.linalg.eigvalsh(p)[0]
    tol = 1e-9 * max(1.0, np.abs(p).max())
    if abs(lam_min) < 1e3 * tol:
        return  # too close to the threshold for either computation to be the judge
    accepted = True
    try:
        State(2, 1.0, np.zeros(4), p)
    except WireError as exc:
        assert exc.reason is Reason.NOT_PSD
        accepted = False
    assert accepted == (lam_min > 0)


def test_covariance_with_huge_entries_is_rejected():
    assert reason_of(_patch(S.state().encode(), STATE_X + 32, struct.pack("<d", 1e300))) \
        in (Reason.OUT_OF_BOUNDS, Reason.NOT_SYMMETRIC)


def test_bad_ids_are_rejected():
    for vid in (0, 70000, -1):
        with pytest.raises(WireError) as info:
            State(vid, 1.0, np.zeros(4), np.eye(4))
        assert info.value.reason is Reason.BAD_ID
    for bad in (True, 2.0, "2"):
        with pytest.raises(WireError) as info:
            State(bad, 1.0, np.zeros(4), np.eye(4))
        assert info.value.reason is Reason.BAD_FIELD
    assert reason_of(_patch(S.state().encode(), 4, b"\0\0")) is Reason.BAD_ID
    with pytest.raises(WireError) as info:
        Range(3, 3, 1.0, 1.0, 0.1)
    assert info.value.reason is Reason.BAD_ID
    with pytest.raises(WireError) as info:
        Status(2, 1.0, Mode.RUNNING, neighbour_ids=(2, 3))
    assert info.value.reason is Reason.BAD_ID
    with pytest.raises(WireError) as info:
        Status(2, 1.0, Mode.RUNNING, neighbour_ids=(3, 3))
    assert info.value.reason is Reason.BAD_ID


def test_range_bounds():
    for d, var in ((-0.1, 0.1), (1.0, 0.0), (1.0, -1.0)):
        with pytest.raises(WireError) as info:
            Range(2, 3, 1.0, d, var)
        assert info.value.reason is Reason.OUT_OF_BOUNDS
    far = Range(2, 3, 1.0, 1500.0, 0.1)
    assert reason_of(far.encode()) is Reason.OUT_OF_BOUNDS
    assert decode(far.encode(), Limits(max_distance_m=2000.0)) == far


def test_time_bounds():
    assert reason_of(Clock(-1.0, 3).encode()) is Reason.OUT_OF_BOUNDS
    assert reason_of(S.state(t_s=2e10).encode()) is Reason.OUT_OF_BOUNDS
    assert reason_of(LeaderTwist(1, 1.0, [11.0, 0, 0], 0.0).encode()) is Reason.OUT_OF_BOUNDS
    with pytest.raises(WireError):
        Plan(2, 1, 0.0, 0.0, np.zeros((4, 6)), np.zeros(4), np.eye(4))


def test_status_mode_flags_and_counters_are_checked():
    with pytest.raises(WireError) as info:
        Status(2, 1.0, "flying")
    assert info.value.reason is Reason.BAD_MODE
    with pytest.raises(WireError) as info:
        Status(2, 1.0, Mode.RUNNING, health=1 << 20)
    assert info.value.reason is Reason.BAD_FLAGS
    for counters in ({"Bad Name": 1}, {"x" * 49: 1}, {"a": -1}, {"a": 2**64}, {"a": 1.5},
                     {f"c{i}": 1 for i in range(49)}):
        with pytest.raises(WireError) as info:
            Status(2, 1.0, Mode.RUNNING, counters=counters)
        assert info.value.reason is Reason.BAD_COUNTERS
    data = bytearray(S.status().encode())
    data[4 + 2] = 0  # mode code 0
    assert reason_of(bytes(data)) is Reason.BAD_MODE
    data = bytearray(S.status().encode())
    data[4 + 3:4 + 7] = struct.pack("<I", 1 << 31)
    assert reason_of(bytes(data)) is Reason.BAD_FLAGS


def test_status_counter_forgeries_are_rejected():
    s = Status(2, 1.0, Mode.RUNNING, counters={"ab": 1, "cd": 2}).encode()
    dup = s.replace(b"cd", b"ab")
    assert reason_of(dup) is Reason.BAD_COUNTERS
    non_ascii = s.replace(b"cd", b"\xff\xfe")
    assert reason_of(non_ascii) is Reason.BAD_COUNTERS
    base = Status(2, 1.0, Mode.RUNNING, counters={"ab": 1}).encode()
    n_ct_off = 4 + 24
    forged = bytearray(base)
    forged[n_ct_off] = 255
    assert reason_of(bytes(forged)) is Reason.BAD_COUNTERS


# ------------------------------------------------------------------ freshness

def test_is_fresh_uses_the_receivers_clock():
    s = S.state(t_s=100.0)
    assert is_fresh(s, now_s=100.4, max_age_s=0.5)
    assert not is_fresh(s, now_s=100.6, max_age_s=0.5)
    assert is_fresh(s, now_s=99.8, max_age_s=0.5)
    assert not is_fresh(s, now_s=99.8, max_age_s=0.5, max_lead_s=0.1)
    assert message_time_s(S.plan(t_start_s=7.0)) == 7.0
    with pytest.raises(ValueError):
        is_fresh(s, now_s=float("nan"), max_age_s=1.0)


def test_limits_reject_nonsense():
    with pytest.raises(ValueError):
        Limits(max_abs_control=float("nan"))
    with pytest.raises(ValueError):
        Limits(max_distance_m=-1.0)


# ------------------------------------------------------------------ fuzzing (issue 9)

def _only_wire_errors(data: bytes) -> None:
    try:
        msg = decode(data)
    except WireError as exc:
        assert isinstance(exc.reason, Reason)
        return
    assert S.all_finite(msg)
    msg.check_bounds(DEFAULT_LIMITS)
    assert decode(msg.encode()) == msg


@settings(max_examples=1500, deadline=None)
@given(st.binary(max_size=MAX_PAYLOAD_BYTES + 16))
def test_random_bytes_raise_only_wire_errors(data):
    _only_wire_errors(data)


@settings(max_examples=600, deadline=None)
@given(st.sampled_from([b"CG\x01" + bytes([k]) for k in range(1, 7)]), st.binary(max_size=400))
def test_random_bodies_behind_a_valid_header_raise_only_wire_errors(header, body):
    _only_wire_errors(header + body)


@st.composite
def mutated(draw):
    data = bytearray(draw(S.messages).encode())
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "set", "float", "cut", "extend", "splice"]))
        if op == "flip" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i] = draw(st.integers(0, 255))
        elif op == "float" and len(data) >= 8:
            i = draw(st.integers(0, len(data) - 8))
            data[i:i + 8] = struct.pack("<d", draw(st.sampled_from(
                [float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 5e-324, 0.0, -0.0,
                 1e11, -1.0])))
        elif op == "cut" and data:
            del data[draw(st.integers(0, len(data) - 1)):]
        elif op == "extend":
            data += draw(st.binary(max_size=64))
        elif op == "splice" and data:
            i = draw(st.integers(0, len(data) - 1))
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
    return bytes(data)


@settings(max_examples=800, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_mutated_valid_messages_raise_only_wire_errors(data):
    _only_wire_errors(data)


def test_peek_kind_checks_the_header():
    assert peek_kind(S.rng().encode()).value == "range"
    with pytest.raises(WireError):
        peek_kind(b"CG")


def test_odd_buffers_are_handled():
    import array
    assert reason_of(memoryview(b"CG\x01\x01" * 10)[::2]) is Reason.BAD_MAGIC  # non-contiguous
    assert reason_of(memoryview(array.array("d", [1.0, 2.0]))) is Reason.BAD_MAGIC
    assert decode(memoryview(bytearray(S.clock().encode()))) == S.clock()


def test_constructors_reject_python_values_that_do_not_fit_a_float64():
    with pytest.raises(WireError) as info:
        Range(2, 3, 10**400, 1.0, 0.1)
    assert info.value.reason is Reason.NON_FINITE
    with pytest.raises(WireError) as info:
        State(2, 1.0, [10**400, 0, 0, 0], np.eye(4))
    assert info.value.reason is Reason.NON_FINITE
    with pytest.raises(WireError) as info:
        State(2, 1.0, ["a", 0, 0, 0], np.eye(4))
    assert info.value.reason is Reason.BAD_FIELD


# ------------------------------------------------------------------ lockstep tick acks

def test_tick_ack_round_trips_and_bad_ones_are_rejected():
    from planner.peers import TickAck
    ack = TickAck(3, 17, 0.850001, state_t_s=0.750001, twist_t_s=-1.0, plan_seq=4)
    data = ack.encode()
    assert len(data) == 46
    assert decode(data) == ack and TickAck.decode(data) == ack and decode(data).encode() == data
    assert TickAck(1, 0, 0.0) == decode(TickAck(1, 0, 0.0).encode())   # "none yet" fences
    body = data[4:]
    # every field is validated on receipt: id 0, negative clock time, NaN fence, a fence
    # below -1 (only -1 means "none"), truncation and trailing bytes
    assert reason_of(data[:4] + struct.pack("<H", 0) + body[2:]) is Reason.BAD_ID
    assert reason_of(TickAck(3, 17, -1.0).encode()) is Reason.OUT_OF_BOUNDS
    assert reason_of(data[:4] + body[:18] + NAN + body[26:]) is Reason.NON_FINITE
    assert reason_of(TickAck(3, 17, 1.0, state_t_s=-0.5).encode()) is Reason.OUT_OF_BOUNDS
    assert reason_of(data[:-1]) is Reason.TRUNCATED
    assert reason_of(data + b"\0") is Reason.TRAILING_BYTES
    with pytest.raises(WireError):
        TickAck(3, -1, 1.0)
