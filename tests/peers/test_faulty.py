"""planner.peers.faulty.FaultyPeerBus (the test-only Zenoh faults of `cg-sim run --fault
zenoh-*`) over real PeerBus sessions on loopback: what a receiver gets, what the rewritten
TickAck names, what is counted.  The SITL side is tests/system/test_faults_zenoh.py."""

from __future__ import annotations

import pytest

from planner.fault_injection import parse_daemon_fault
from planner.peers import Kind, TickAck, WireError
from planner.peers.faulty import FaultyPeerBus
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
