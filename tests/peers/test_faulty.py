"""planner.peers.faulty.FaultyPeerBus (the test-only Zenoh faults of `cg-sim run --fault
zenoh-*`) over real PeerBus sessions on loopback: what a receiver gets, what the rewritten
TickAck names, what is counted.  The SITL side is tests/system/test_faults_zenoh.py."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from planner.fault_injection import daemon_fault_spec, parse_daemon_fault
from planner.peers import Kind, PeerBus, SwarmKeys, TickAck, WireError
from planner.peers.faulty import RECEIVE_KINDS, FaultyPeerBus, ReceiveDropFilter
from planner.ports import ManualClock
from tests.peers import samples as S
from tests.peers.conftest import WAIT_S, wait_alive

pytestmark = pytest.mark.timeout(60)


def _pair(net, *specs):
    tx, rx = net.bus("alpha", 2), net.bus("alpha", 3)
    wait_alive(tx, {2, 3})
    wait_alive(rx, {2, 3})
    clock = ManualClock(0.0)
    got = []
    rx.on_message(got.append)
    return FaultyPeerBus(tx, [parse_daemon_fault(s) for s in specs], clock, 2), rx, clock, got


def _until(rx, pred):
    assert rx.wait_until(pred, WAIT_S)


def test_dropped_states_never_arrive_and_the_ack_names_the_last_one_put(net):
    bus, rx, clock, got = _pair(net, "zenoh-drop:share=1,keys=state,at=1,for=1")
    acks = []
    for t in (0.5, 1.0, 1.5, 2.0):
        clock.set(t)
        bus.publish_state(S.state(vehicle_id=2, t_s=t))
        bus.publish_tick(TickAck(2, int(t * 20), t, t, -1.0, 0))   # the daemon names t
        acks.append(t)
    _until(rx, lambda: len(rx.latest_ticks()) and rx.latest_ticks()[2].step == 40
           and rx.latest_state(2) is not None and rx.latest_state(2).t_s == 2.0)
    states = [m.t_s for m in got if m.kind is Kind.STATE]
    ticks = {m.step: m.state_t_s for m in got if m.kind is Kind.TICK}
    assert states == [0.5, 2.0]
    # the fence of the ticks that withheld their state names the last state put instead
    assert ticks == {10: 0.5, 20: 0.5, 30: 0.5, 40: 2.0}
    c = bus.counters()
    assert c["fault.state.eligible"] == 2 and c["fault.state.dropped"] == 2
    assert c["state.published"] == 2 and c["fault.tick.rewritten"] == 2


def test_a_delayed_plan_goes_out_at_the_first_tick_after_its_release_time(net):
    bus, rx, clock, got = _pair(net, "zenoh-delay:delay=0.4,keys=plan")
    clock.set(1.0)
    bus.publish_plan(S.plan(vehicle_id=2, seq=1, t_start_s=1.0))
    bus.publish_tick(TickAck(2, 20, 1.0, -1.0, -1.0, 1))
    clock.set(1.35)
    bus.publish_tick(TickAck(2, 27, 1.35, -1.0, -1.0, 1))
    _until(rx, lambda: len(rx.latest_ticks()) and rx.latest_ticks()[2].step == 27)
    assert rx.latest_plan(2) is None                    # not yet: due at 1.4
    clock.set(1.4)
    bus.publish_tick(TickAck(2, 28, 1.4, -1.0, -1.0, 1))
    _until(rx, lambda: rx.latest_plan(2) is not None and rx.latest_ticks()[2].step == 28)
    ticks = {m.step: m.plan_seq for m in got if m.kind is Kind.TICK}
    assert ticks == {20: 0, 27: 0, 28: 1}
    c = bus.counters()
    assert c["fault.plan.delayed"] == 1 and c["fault.plan.released"] == 1
    assert c["fault.held_now"] == 0


def test_a_reordered_state_follows_the_next_one_and_is_refused_as_a_replay(net):
    bus, rx, clock, got = _pair(net, "zenoh-reorder:share=1,keys=state")
    for t in (1.0, 2.0, 3.0):
        clock.set(t)
        bus.publish_state(S.state(vehicle_id=2, t_s=t))
    # 1.0 held, 2.0 put then 1.0 (refused by the receiver: older), 3.0 held
    sentinel = S.status(vehicle_id=2, t_s=3.0)
    bus.publish_status(sentinel)
    _until(rx, lambda: rx.counters().get("state.rejected.stale_replayed", 0) == 1
           and rx.latest_statuses().get(2) is not None)
    assert [m.t_s for m in got if m.kind is Kind.STATE] == [2.0]
    c = bus.counters()
    assert c["fault.state.reordered"] == 2 and c["state.published"] == 2
    assert c["fault.held_now"] == 1


def test_what_the_bus_would_refuse_is_refused_even_when_a_fault_would_withhold_it(net):
    bus, _, clock, _ = _pair(net, "zenoh-drop:share=1,keys=state")
    clock.set(1.0)
    bad = S.state(vehicle_id=2, t_s=-5.0)        # a negative time: out of bounds
    with pytest.raises((WireError, ValueError)):
        bus.publish_state(bad)
    assert "fault.state.eligible" not in bus.counters()


# ----------------------------------------------------------------------------- receive side
# (zenoh-drop:...,from=I: planner.peers.faulty.ReceiveDropFilter on one daemon's bus)

def _receiver(net, vehicle_id, *specs):
    """A real PeerBus with the receive-side faults installed before it opens."""
    bus = PeerBus("alpha", vehicle_id)
    filt = ReceiveDropFilter([parse_daemon_fault(s) for s in specs], vehicle_id, bus.keys,
                             bus.inbox.count, bus.limits).install(bus)
    bus.open(net.config())
    net.stack.callback(bus.close)
    return bus, filt


def _by_sender(bus, kinds):
    got = collections.defaultdict(list)
    bus.on_message(lambda m: got[(m.kind, m.vehicle_id)].append(m), kinds=kinds)
    return got


def _predicted_drops(seed, receiver, k, sender, kind, n, share):
    """The documented draws, replayed independently: one per eligible message, in order."""
    rng = np.random.default_rng([seed, receiver, k, sender, RECEIVE_KINDS.index(kind)])
    return rng.random(n) < share


def test_a_receive_side_drop_loses_only_the_chosen_link_at_its_share(net):
    """Vehicle 3 loses 40 % of vehicle 2's States and Plans whose own time is in [5, 25) s;
    nothing else is lost: not vehicle 1's States or twists at 3, not vehicle 2's Status at
    3, not vehicle 2's States and Plans at vehicle 1 (same publication, another link)."""
    share, seed, at, dur = 0.4, 7, 5.0, 20.0
    rx, _ = _receiver(net, 3, f"zenoh-drop:share={share},keys=state|plan,from=2,"
                              f"at={at:g},for={dur:g},seed={seed}")
    b1, b2 = net.bus("alpha", 1), net.bus("alpha", 2)
    for b in (rx, b1, b2):
        wait_alive(b, {1, 2, 3})
    got3 = _by_sender(rx, [Kind.STATE, Kind.PLAN, Kind.TWIST, Kind.STATUS])
    got1 = _by_sender(b1, [Kind.STATE, Kind.PLAN])
    n_states, n_plans = 600, 60                       # 20 Hz and 2 Hz over 30 s
    t_states = [round(0.05 * i, 6) for i in range(n_states)]
    t_plans = [0.5 * i for i in range(n_plans)]
    for i, t in enumerate(t_states):
        b2.publish_state(S.state(vehicle_id=2, t_s=t))
        b1.publish_state(S.state(vehicle_id=1, t_s=t))
        b1.publish_twist(S.twist(t_s=t))
        if i % 10 == 0:
            b2.publish_plan(S.plan(vehicle_id=2, seq=i // 10 + 1, t_start_s=t_plans[i // 10]))
            b2.publish_status(S.status(vehicle_id=2, t_s=t))
    c3 = rx.counters

    def settled():
        c = c3()
        return (c.get("state.received", 0) + c.get("state.dropped_on_receive", 0) == 2 * n_states
                and c.get("plan.received", 0) + c.get("plan.dropped_on_receive", 0) == n_plans
                and c.get("twist.received", 0) == n_states
                and c.get("status.received", 0) == n_plans)
    _until(rx, settled)
    _until(b1, lambda: b1.counters().get("state.received", 0) == n_states
           and b1.counters().get("plan.received", 0) == n_plans)
    c = c3()
    total_elig = total_drop = 0
    for kind, times, order in ((Kind.STATE, t_states, lambda m: m.t_s),
                               (Kind.PLAN, t_plans, lambda m: m.seq)):
        eligible = [i for i, t in enumerate(times) if at <= t < at + dur]
        drops = _predicted_drops(seed, 3, 0, 2, kind, len(eligible), share)
        lost = {eligible[j] for j in np.flatnonzero(drops)}
        want = [i for i in range(len(times)) if i not in lost]
        have = [order(m) for m in got3[(kind, 2)]]
        # exactly the messages the seeded draws pick, in order; none outside the window
        assert have == ([times[i] for i in want] if kind is Kind.STATE else
                        [i + 1 for i in want]), kind
        k = kind.value
        assert c[f"fault.rx.{k}.eligible.2"] == len(eligible)
        assert c.get(f"fault.rx.{k}.dropped.2", 0) == c[f"{k}.dropped_on_receive"] == len(lost)
        total_elig, total_drop = total_elig + len(eligible), total_drop + len(lost)
        # the other link of the same publication lost nothing
        assert [order(m) for m in got1[(kind, 2)]] == \
            (times if kind is Kind.STATE else list(range(1, n_plans + 1)))
    # the rate: Binomial(n, 0.4), n = 440 eligible.  The draws are seeded (so this is one
    # fixed number), but it must be a fair draw: within 4 standard deviations (9.8 here),
    # which a correct generator misses for one seed in ~16 000
    assert abs(total_drop - share * total_elig) <= 4 * math.sqrt(total_elig * share * (1 - share))
    # vehicle 1's States and twists, and vehicle 2's Status, all reached vehicle 3
    assert [m.t_s for m in got3[(Kind.STATE, 1)]] == t_states
    assert len(got3[(Kind.TWIST, 1)]) == n_states and len(got3[(Kind.STATUS, 2)]) == n_plans
    # a drop on receive is neither received nor refused: the Inbox's sums still hold
    for k in ("state", "plan"):
        refused = sum(v for n, v in c.items() if n.startswith(f"{k}.rejected."))
        assert c[f"{k}.received"] == c[f"{k}.accepted"] + refused and refused == 0
    assert "state.dropped_on_receive" not in b1.counters()
    assert not [n for n in b1.counters() if n.startswith("fault.")]


def test_an_ack_naming_a_message_dropped_on_receive_names_the_one_before_it(net):
    """Lockstep: vehicle 3 must never wait for a message of vehicle 2 that it dropped.  An
    ack that arrives before the message it names is held until that message arrives; it
    then goes to the Inbox as is (the message got through) or naming the newest message
    accepted before it (the message was dropped)."""
    rx, filt = _receiver(net, 3, "zenoh-drop:share=1,keys=state|plan,from=2,at=2,for=1")
    tx = net.bus("alpha", 2)
    wait_alive(rx, {2, 3})
    wait_alive(tx, {2, 3})
    acks = []
    rx.on_message(acks.append, kinds=[Kind.TICK])
    tx.publish_state(S.state(vehicle_id=2, t_s=1.0))          # outside the window: kept
    tx.publish_plan(S.plan(vehicle_id=2, seq=1, t_start_s=1.0))
    tx.publish_tick(TickAck(2, 20, 1.0, 1.0, -1.0, 1))
    _until(rx, lambda: len(acks) == 1)
    # the ack first, then the State it names (in the window: dropped) and a Plan (dropped)
    held0 = rx.counters().get("fault.rx.tick.held", 0)     # the first may have waited too
    tx.publish_tick(TickAck(2, 40, 2.0, 2.0, -1.0, 2))
    _until(rx, lambda: rx.counters().get("fault.rx.tick.held", 0) == held0 + 1)
    assert [a.step for a in acks] == [20]                     # held: 2.0 may still come
    tx.publish_state(S.state(vehicle_id=2, t_s=2.0))
    _until(rx, lambda: rx.counters().get("state.dropped_on_receive", 0) == 1)
    assert [a.step for a in acks] == [20]                     # still held: plan 2 not seen
    tx.publish_plan(S.plan(vehicle_id=2, seq=2, t_start_s=2.0))
    _until(rx, lambda: len(acks) == 2)
    tx.publish_state(S.state(vehicle_id=2, t_s=3.0))          # after the window: kept
    tx.publish_tick(TickAck(2, 60, 3.0, 3.0, -1.0, 2))
    _until(rx, lambda: len(acks) == 3)
    assert [(a.step, a.state_t_s, a.plan_seq) for a in acks] == \
        [(20, 1.0, 1), (40, 1.0, 1), (60, 3.0, 1)]
    c = rx.counters()
    assert c["fault.rx.tick.rewritten"] == 2 and c["plan.dropped_on_receive"] == 1
    assert filt.held_now() == 0
    assert rx.latest_state(2).t_s == 3.0 and rx.latest_plan(2).seq == 1


@pytest.mark.parametrize("spec, message", [
    ("zenoh-delay:delay=1,keys=plan,from=1", "implemented for zenoh-drop only"),
    ("zenoh-reorder:share=0.3,keys=state,from=1", "implemented for zenoh-drop only"),
    ("zenoh-drop:share=0.3,keys=state,from=x", "from must be vehicle ids joined by '|'"),
    ("zenoh-drop:share=0.3,keys=state,from=1|1", "an id is given twice"),
    ("zenoh-drop:share=0.3,keys=state,from=0", "from ids must be in [1, 65535]"),
    ("zenoh-drop:share=0.3,keys=state,from=", "expected key=value"),
])
def test_bad_receive_side_specs_are_one_clear_error(spec, message):
    with pytest.raises(ValueError) as info:
        parse_daemon_fault(spec)
    assert message in str(info.value) and spec in str(info.value)


def test_receive_side_specs_round_trip_and_a_daemon_cannot_lose_its_own_messages():
    f = parse_daemon_fault("zenoh-drop:share=0.4,keys=plan|state,from=3|1,at=2,for=4,seed=5")
    assert f.from_ids == (1, 3) and f.receive_side and f.keys == ("plan", "state")
    assert parse_daemon_fault(daemon_fault_spec(f)) == f
    with pytest.raises(ValueError, match="receives nothing from itself"):
        ReceiveDropFilter([f], 3, SwarmKeys("alpha"), lambda *a: None)
    with pytest.raises(ValueError, match="zenoh-drop with from="):
        ReceiveDropFilter([parse_daemon_fault("zenoh-drop:share=1,keys=state")], 2,
                          SwarmKeys("alpha"), lambda *a: None)
