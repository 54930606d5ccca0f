"""Hostile input on the Zenoh receive path (issue 9): the Inbox filter and a real PeerBus.

Sequences of received (kind, key, payload) mix valid messages of a few senders with
replays and old sequence numbers/times, payloads on another vehicle's key (wrong sender),
on another kind's key, on non-canonical keys, twists from non-leaders, and payloads that are
bit-flipped, cut, extended, NaN/inf-spliced, of another schema version, oversized or random.
An independent model of the receipt rules (docs/peers.md, "Validation") says what must be
accepted.  Properties:

* no exception escapes ``Inbox.offer`` / the bus's Zenoh handler;
* exactly the messages the model accepts reach the ``on_message`` consumer (and the
  latest-per-sender store), each finite and within limits;
* every received payload is counted once as accepted or under one rejection reason, the one
  the model names: ``<kind>.received == <kind>.accepted + sum(<kind>.rejected.*)``.

Payload validity itself (what ``decode`` accepts) is the codec's, fuzzed in test_wire.py;
here it is the oracle's first step.
"""

from __future__ import annotations

import re
import struct
import time

import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.peers import (MAX_PAYLOAD_BYTES, Clock, Inbox, Kind, LeaderTwist, Plan, Range,
                           Reason, SwarmKeys, WireError, decode)
from tests.peers import samples as S
from tests.peers.conftest import WAIT_S

pytestmark = pytest.mark.timeout(120)

SWARM = "alpha"
LEADER = 1
REASONS = {r.value for r in Reason} | {"internal_error"}
_ID_CHUNK = re.compile(r"[1-9][0-9]{0,4}")


# ------------------------------------------------------------------ the model

def model_sender(kind: Kind, key: str) -> int | None:
    if kind is Kind.CLOCK:
        return 0 if key == f"cg/{SWARM}/clock" else None
    prefix = f"cg/{SWARM}/{kind.value}/"
    if not key.startswith(prefix):
        return None
    chunk = key[len(prefix):]
    if not _ID_CHUNK.fullmatch(chunk) or int(chunk) > 0xFFFF:
        return None
    return int(chunk)


class Model:
    """What the receipt rules accept, written from the documentation."""

    def __init__(self):
        self.last: dict[tuple, float] = {}
        self.latest: dict[tuple, object] = {}

    def offer(self, kind: Kind, key: str, payload: bytes, via_bus: bool = False):
        """(accepted message or None, outcome: "accepted" or the rejection reason)."""
        if via_bus and len(payload) > MAX_PAYLOAD_BYTES:
            return None, "oversized"              # the bus refuses it before the key check
        sender = model_sender(kind, key)
        if sender is None:
            return None, "bad_key"
        try:
            msg = decode(payload)
        except WireError as exc:
            return None, exc.reason.value
        if msg.kind is not kind:
            return None, "wrong_kind"
        msg_sender = 0 if isinstance(msg, Clock) else msg.vehicle_id
        if msg_sender != sender:
            return None, "wrong_sender"
        if isinstance(msg, LeaderTwist) and msg.vehicle_id != LEADER:
            return None, "not_leader"
        # a plan's seq, a lockstep step (clock and tick acknowledgements), else the time
        order = msg.seq if isinstance(msg, Plan) else getattr(msg, "step", None)
        order = msg.t_s if order is None else order
        rk = (kind, msg.measurer_id, msg.peer_id) if isinstance(msg, Range) else (kind, sender)
        if rk in self.last and not order > self.last[rk]:
            return None, "stale_replayed"
        self.last[rk] = order
        self.latest[(kind, sender)] = msg
        return msg, "accepted"

    def leave(self, vid: int) -> None:
        for k in [k for k in self.last if k[0] is not Kind.CLOCK and k[1] == vid]:
            del self.last[k]
        for k in [k for k in self.latest if k[0] is not Kind.CLOCK and k[1] == vid]:
            del self.latest[k]


# ------------------------------------------------------------------ hostile offers

few_ids = st.integers(1, 4)
orders = st.integers(0, 6)       # small: replays and old values are frequent


@st.composite
def base_message(draw):
    kind = draw(st.sampled_from(list(Kind)))
    vid, o = draw(few_ids), draw(orders)
    if kind is Kind.PLAN:
        return S.plan(vehicle_id=vid, seq=o, t_start_s=float(draw(orders)))
    if kind is Kind.STATE:
        return S.state(vehicle_id=vid, t_s=float(o))
    if kind is Kind.TWIST:
        return S.twist(t_s=float(o), vehicle_id=draw(st.sampled_from([1, 1, 1, vid])))
    if kind is Kind.RANGE:
        peer = draw(few_ids.filter(lambda p: p != vid))
        return S.rng(measurer_id=vid, peer_id=peer, t_s=float(o))
    if kind is Kind.STATUS:
        return S.status(vehicle_id=vid, t_s=float(o))
    return S.clock(step=o, t_s=0.01 * o)


def key_of(kind: Kind, sender: int | str | None, swarm: str = SWARM) -> str:
    if kind is Kind.CLOCK and sender is None:
        return f"cg/{swarm}/clock"
    return f"cg/{swarm}/{kind.value}/{sender}"


@st.composite
def mutate(draw, payload: bytes) -> bytes:
    data = bytearray(payload)
    op = draw(st.sampled_from(["flip", "cut", "extend", "float", "version", "kind_byte",
                               "random", "oversized"]))
    if op == "flip":
        for _ in range(draw(st.integers(1, 3))):
            i = draw(st.integers(0, len(data) - 1))
            data[i] ^= 1 << draw(st.integers(0, 7))
    elif op == "cut":
        del data[draw(st.integers(0, len(data) - 1)):]
    elif op == "extend":
        data += draw(st.binary(min_size=1, max_size=32))
    elif op == "float" and len(data) >= 12:
        i = draw(st.integers(4, len(data) - 8))
        data[i:i + 8] = struct.pack("<d", draw(st.sampled_from(
            [float("nan"), float("inf"), -float("inf"), 1e308, -1e300, 1e11])))
    elif op == "version":
        data[2] = draw(st.integers(0, 255).filter(lambda v: v != 1))
    elif op == "kind_byte":
        data[3] = draw(st.integers(0, 255))
    elif op == "random":
        return draw(st.binary(max_size=300))
    elif op == "oversized":
        data += bytes(draw(st.integers(MAX_PAYLOAD_BYTES - len(data) + 1, 12000)))
    return bytes(data)


@st.composite
def offers(draw):
    """One received (kind, key, payload)."""
    msg = draw(base_message())
    payload = msg.encode()
    kind = msg.kind
    sender = None if kind is Kind.CLOCK else (msg.measurer_id if kind is Kind.RANGE
                                               else msg.vehicle_id)
    which = draw(st.sampled_from(["valid"] * 4 + ["other_sender", "other_kind", "bad_chunk",
                                                  "other_swarm", "mutated", "mutated"]))
    key = key_of(kind, sender)
    if which == "other_sender" and kind is not Kind.CLOCK:
        key = key_of(kind, draw(st.integers(1, 6).filter(lambda i: i != sender)))
    elif which == "other_kind":
        kind = draw(st.sampled_from([k for k in Kind if k is not msg.kind]))
        key = key_of(kind, None if kind is Kind.CLOCK else (sender or 1))
    elif which == "bad_chunk":
        kind = Kind.CLOCK if kind is Kind.CLOCK else kind
        key = (f"cg/{SWARM}/clock/x" if kind is Kind.CLOCK else
               key_of(kind, draw(st.sampled_from(["0", "03", "70000", "x", "-1", "1e3"]))))
    elif which == "other_swarm":   # offered anyway (a bus never subscribes to it): bad_key
        key = key.replace(f"cg/{SWARM}/", draw(st.sampled_from(["cg/beta/", "cg/alphabet/",
                                                                "xx/alpha/"])), 1)
    elif which == "mutated":
        payload = draw(mutate(payload))
    return kind, key, payload


def _check_counters(counters: dict[str, int]) -> None:
    kinds = {name.split(".")[0] for name in counters if name.endswith(".received")}
    for k in kinds:
        rejected = {n: v for n, v in counters.items() if n.startswith(f"{k}.rejected.")}
        assert set(n.split(".", 2)[2] for n in rejected) <= REASONS, rejected
        assert counters[f"{k}.received"] == counters.get(f"{k}.accepted", 0) + sum(
            rejected.values()), counters
    assert not any(n.endswith("internal_error") for n in counters), counters
    assert counters.get("callback_errors", 0) == 0


def _delivered_is_sound(msg) -> None:
    assert S.all_finite(msg)
    msg.check_bounds()           # raises if beyond the default limits


# ------------------------------------------------------------------ in memory

@settings(max_examples=250, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(offers(), offers(), offers(), st.tuples(st.just("leave"), few_ids)),
                max_size=30))
def test_inbox_accepts_exactly_what_the_rules_allow_and_counts_every_rejection(ops):
    inbox = Inbox(SwarmKeys(SWARM), leader_id=LEADER)
    model = Model()
    delivered = []
    inbox.on_message(delivered.append)
    expected_delivered = []
    expected_counts: dict[str, int] = {}
    for op in ops:
        if op[0] == "leave":
            inbox.presence(op[1], True)
            inbox.presence(op[1], False)
            model.leave(op[1])
            continue
        kind, key, payload = op
        want, outcome = model.offer(kind, key, payload)
        got = inbox.offer(kind, key, payload)          # must not raise
        assert (got is None) == (want is None), (outcome, key, payload[:16])
        if want is not None:
            assert got == want
            expected_delivered.append(want)
            _delivered_is_sound(got)
        name = f"{kind.value}.{'accepted' if outcome == 'accepted' else 'rejected.' + outcome}"
        expected_counts[name] = expected_counts.get(name, 0) + 1
        expected_counts[f"{kind.value}.received"] = \
            expected_counts.get(f"{kind.value}.received", 0) + 1
    assert delivered == expected_delivered
    counters = inbox.counters()
    _check_counters(counters)
    for name, n in expected_counts.items():
        assert counters.get(name, 0) == n, (name, counters)
    for (kind, sender), msg in model.latest.items():
        assert inbox.latest(kind, sender) == msg
    assert len(inbox.latest_of(Kind.PLAN)) == sum(1 for k in model.latest if k[0] is Kind.PLAN)


def test_a_forged_far_future_time_locks_out_only_until_the_sender_leaves():
    """Within an admitted session a message is not authenticated: one carrying t_s = 1e10
    on a vehicle's key shadows that vehicle's states until its token goes (then the replay
    history is reset).  Access control (docs/peers.md) is what keeps strangers off the key."""
    inbox = Inbox(SwarmKeys(SWARM))
    key = key_of(Kind.STATE, 3)
    assert inbox.offer(Kind.STATE, key, S.state(vehicle_id=3, t_s=1e10).encode()) is not None
    assert inbox.offer(Kind.STATE, key, S.state(vehicle_id=3, t_s=11.0).encode()) is None
    assert inbox.counters()["state.rejected.stale_replayed"] == 1
    inbox.presence(3, True)
    inbox.presence(3, False)
    assert inbox.offer(Kind.STATE, key, S.state(vehicle_id=3, t_s=12.0).encode()) is not None


# ------------------------------------------------------------------ over real Zenoh

def test_a_real_bus_delivers_exactly_what_the_rules_allow(net):
    """The same hostile sequences published raw by a stranger's session (the swarm's and
    another swarm's keys) into a real PeerBus over loopback TCP."""
    rx = net.bus(SWARM, 9)
    raw = net.raw_session()
    delivered = []
    rx.on_message(delivered.append)
    model = Model()
    # establish every route with payloads the model ignores (non-canonical keys)
    warm = [(k, key_of(k, "0") if k is not Kind.CLOCK else f"cg/{SWARM}/clock") for k in Kind]
    deadline = time.monotonic() + WAIT_S
    while not all(rx.counters().get(f"{k.value}.received", 0) for k in Kind):
        assert time.monotonic() < deadline, rx.counters()
        for k, key in warm:
            if not rx.counters().get(f"{k.value}.received", 0):
                raw.put(key, b"warm-up" if k is not Kind.CLOCK else b"")
        time.sleep(0.02)
    seen = {"received": sum(v for n, v in rx.counters().items() if n.endswith(".received"))}

    @settings(max_examples=60, deadline=None, database=None,
              suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
    @given(st.lists(st.one_of(offers(), st.tuples(st.just("beta"), offers())), min_size=1,
                    max_size=25))
    def check(batch):
        before = rx.counters()
        n_before = len(delivered)
        expected = []
        expected_counts: dict[str, int] = {}
        on_alpha = 0
        for item in batch:
            if item[0] == "beta":       # another swarm's key: never even received
                kind, key, payload = item[1]
                raw.put(key.replace(f"cg/{SWARM}/", "cg/beta/", 1), payload,
                        congestion_control=zenoh.CongestionControl.BLOCK)
                continue
            kind, key, payload = item
            raw.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            if not key.startswith(f"cg/{SWARM}/") or (
                    kind is Kind.CLOCK and key != f"cg/{SWARM}/clock"):
                continue                # matches no subscription of the bus
            on_alpha += 1
            want, outcome = model.offer(kind, key, payload, via_bus=True)
            if want is not None:
                expected.append(want)
            name = f"{kind.value}.{'accepted' if outcome == 'accepted' else 'rejected.' + outcome}"
            expected_counts[name] = expected_counts.get(name, 0) + 1
        total = seen["received"] + on_alpha

        def all_in():
            return sum(v for n, v in rx.counters().items() if n.endswith(".received")) >= total
        assert rx.wait_until(all_in, WAIT_S), (rx.counters(), total)
        seen["received"] = total
        after = rx.counters()
        assert sum(v for n, v in after.items() if n.endswith(".received")) == total
        _check_counters(after)
        for name, n in expected_counts.items():
            assert after.get(name, 0) - before.get(name, 0) == n, (name, before, after)
        got = delivered[n_before:]
        # one session keeps order per key; across keys only the sets must agree
        assert sorted(m.encode() for m in got) == sorted(m.encode() for m in expected)
        for m in got:
            _delivered_is_sound(m)

    check()
    assert rx.alive() == {9}
