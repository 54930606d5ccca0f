"""PeerBus over real Zenoh sessions on loopback: exchange, rejection, replay, swarms, presence."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from planner.peers import Health, Inbox, Kind, Mode, PeerBus, Plan, Reason, SwarmKeys, WireError
from tests.peers import samples as S
from tests.peers.conftest import WAIT_S, matched_publisher, wait_alive

pytestmark = pytest.mark.timeout(60)


def test_two_sessions_exchange_plans_and_states(net):
    a = net.bus("alpha", 2)
    b = net.bus("alpha", 3)
    wait_alive(a, {2, 3})
    wait_alive(b, {2, 3})
    plan3 = S.plan(vehicle_id=3, seq=1)
    state3 = S.state(vehicle_id=3, t_s=10.0)
    b.publish_plan(plan3)
    b.publish_state(state3)
    a.publish_plan(S.plan(vehicle_id=2, seq=7))
    assert a.wait_until(lambda: a.latest_state(3) is not None and a.latest_plan(3) is not None,
                        WAIT_S)
    assert a.latest_plan(3) == plan3 and a.latest_state(3) == state3
    assert b.wait_until(lambda: b.latest_plan(2) is not None, WAIT_S)
    assert b.latest_plan(2).seq == 7
    # own publications are not delivered back
    assert a.latest_plan(2) is None and b.latest_plan(3) is None
    c = a.counters()
    assert c["plan.accepted"] == 1 and c["state.accepted"] == 1 and c["plan.published"] == 1
    assert not any(".rejected." in k for k in c)


def test_every_kind_crosses_the_bus(net):
    leader = net.bus("alpha", 1)
    sim = net.bus("alpha", None)      # simulator: clock and radio ranges of any measurer
    rx = net.bus("alpha", 2)
    wait_alive(rx, {1, 2})
    wait_alive(leader, {1, 2})
    got = []
    rx.on_message(got.append)
    leader.publish_twist(S.twist(t_s=1.0))
    leader.publish_status(S.status(vehicle_id=1))
    leader.publish_range(S.rng(measurer_id=1, peer_id=2))
    leader.publish_plan(S.plan(vehicle_id=1))
    leader.publish_state(S.state(vehicle_id=1))
    # the simulator has no token: wait until rx's clock/range subscriptions reach it
    assert sim.wait_until(lambda: sim.session.info.peers_zid() != [], WAIT_S)
    pub_ready = matched_publisher(sim.session, SwarmKeys("alpha").key(Kind.CLOCK))
    pub_ready.undeclare()
    sim.publish_clock(S.clock(step=1))
    sim.publish_range(S.rng(measurer_id=3, peer_id=2, t_s=2.0))
    assert rx.wait_until(lambda: len(got) == 7, WAIT_S), got
    assert {type(m).__name__ for m in got} == {"LeaderTwist", "Status", "Range", "Plan", "State",
                                                "Clock"}
    assert rx.latest_twist() == S.twist(t_s=1.0)
    assert rx.latest_clock() == S.clock(step=1)
    assert rx.latest_statuses()[1] == S.status(vehicle_id=1)
    ranges = rx.drain_ranges()
    assert sorted((r.measurer_id, r.peer_id) for r in ranges) == [(1, 2), (3, 2)]
    assert rx.drain_ranges() == []


def test_bad_payloads_published_raw_are_counted_and_not_delivered(net):
    rx = net.bus("alpha", 2)
    raw = net.raw_session()
    keys = SwarmKeys("alpha")
    delivered = []
    rx.on_message(delivered.append)
    pub = matched_publisher(raw, keys.key(Kind.PLAN, 3))
    good = S.plan(vehicle_id=3, seq=5).encode()
    nan_plan = good[:4 + 28] + b"\x00\x00\x00\x00\x00\x00\xf8\x7f" + good[4 + 36:]
    wrong_version = good[:2] + b"\x09" + good[3:]
    bad = {
        Reason.TRUNCATED: good[:100],
        Reason.OVERSIZED: good + bytes(5000),
        Reason.NON_FINITE: nan_plan,
        Reason.BAD_VERSION: wrong_version,
        Reason.WRONG_SENDER: S.plan(vehicle_id=4, seq=5).encode(),
        Reason.WRONG_KIND: S.state(vehicle_id=3).encode(),
        Reason.BAD_MAGIC: b"hello world, I am not a plan",
    }
    for payload in bad.values():
        pub.put(payload)
    pub.put(good)           # sentinel: same publisher, so it arrives after the bad ones
    assert rx.wait_until(lambda: rx.latest_plan(3) is not None, WAIT_S)
    c = rx.counters()
    for reason in bad:
        assert c.get(f"plan.rejected.{reason.value}") == 1, (reason, c)
    assert c["plan.received"] == len(bad) + 1 and c["plan.accepted"] == 1
    assert delivered == [S.plan(vehicle_id=3, seq=5)]
    # replays of the accepted bytes are dropped and counted
    pub.put(good)
    pub.put(S.plan(vehicle_id=3, seq=4).encode())
    pub.put(S.plan(vehicle_id=3, seq=6).encode())
    assert rx.wait_until(lambda: rx.latest_plan(3).seq == 6, WAIT_S)
    assert rx.counters()["plan.rejected.stale_replayed"] == 2
    assert [m.seq for m in delivered] == [5, 6]


def test_keys_with_bad_sender_ids_and_foreign_twists_are_rejected(net):
    rx = net.bus("alpha", 2)
    raw = net.raw_session()
    for chunk in ("03", "0", "70000", "x"):
        pub = matched_publisher(raw, f"cg/alpha/state/{chunk}")
        pub.put(S.state(vehicle_id=3).encode())
        pub.undeclare()
    twist_pub = matched_publisher(raw, "cg/alpha/twist/3")
    twist_pub.put(S.twist(vehicle_id=3).encode())
    sentinel = matched_publisher(raw, "cg/alpha/twist/1")
    sentinel.put(S.twist(vehicle_id=1).encode())
    assert rx.wait_until(lambda: rx.latest_twist() is not None, WAIT_S)
    assert rx.wait_until(lambda: rx.counters().get("state.rejected.bad_key") == 4, WAIT_S), \
        rx.counters()
    c = rx.counters()
    assert c["twist.rejected.not_leader"] == 1 and rx.latest_states() == {}


def test_states_replayed_or_reordered_in_time_are_dropped(net):
    a = net.bus("alpha", 2)
    b = net.bus("alpha", 3)
    wait_alive(a, {3})
    wait_alive(b, {2})
    for t in (1.0, 2.0, 2.0, 1.5, 3.0):
        b.publish_state(S.state(vehicle_id=3, t_s=t))
    assert a.wait_until(lambda: a.latest_state(3) is not None and a.latest_state(3).t_s == 3.0,
                        WAIT_S)
    c = a.counters()
    assert c["state.accepted"] == 3 and c["state.rejected.stale_replayed"] == 2


def test_two_swarms_on_one_network_do_not_cross_talk(net):
    a2, a3 = net.bus("alpha", 2), net.bus("alpha", 3)
    b7, b8 = net.bus("beta", 7), net.bus("beta", 8)
    observer = net.bus("alpha", None)
    for bus, ids in ((a2, {2, 3}), (a3, {2, 3}), (b7, {7, 8}), (b8, {7, 8}), (observer, {2, 3})):
        wait_alive(bus, ids)
    for seq in (1, 2):
        b8.publish_plan(S.plan(vehicle_id=8, seq=seq))
        b8.publish_state(S.state(vehicle_id=8, t_s=float(seq)))
        a3.publish_plan(S.plan(vehicle_id=3, seq=seq))
        a3.publish_state(S.state(vehicle_id=3, t_s=float(seq)))
    def got_both(bus, sender):
        # plans (batched) and states (express) may arrive in either order: wait for both
        return lambda: (getattr(bus.latest_state(sender), "t_s", 0) == 2.0
                        and getattr(bus.latest_plan(sender), "seq", 0) == 2)
    assert a2.wait_until(got_both(a2, 3), WAIT_S)
    assert b7.wait_until(got_both(b7, 8), WAIT_S)
    assert observer.wait_until(got_both(observer, 3), WAIT_S)
    for bus, own in ((a2, {3}), (b7, {8}), (observer, {3})):
        assert set(bus.latest_plans()) == own and set(bus.latest_states()) == own
        c = bus.counters()
        assert c["plan.received"] == 2 and c["state.received"] == 2, c
    assert a2.alive() == {2, 3} and b7.alive() == {7, 8} and observer.alive() == {2, 3}


def test_closed_session_token_disappears_and_presence_callbacks_fire(net):
    a = net.bus("alpha", 2)
    joined, left = [], threading.Event()
    a.on_presence(on_join=joined.append, on_leave=lambda vid: left.set() if vid == 3 else None)
    b = net.bus("alpha", 3)
    wait_alive(a, {2, 3})
    assert 3 in joined
    b.publish_plan(S.plan(vehicle_id=3, seq=9))
    assert a.wait_until(lambda: a.latest_plan(3) is not None, WAIT_S)
    b.close()
    assert left.wait(WAIT_S)
    assert a.alive() == {2}
    # a departed vehicle's plan is dropped and its replay history reset: a restarted
    # daemon whose sequence starts again at 1 is accepted
    assert a.latest_plan(3) is None
    b2 = net.bus("alpha", 3)
    wait_alive(a, {3})
    b2.publish_plan(S.plan(vehicle_id=3, seq=1))
    assert a.wait_until(lambda: a.latest_plan(3) is not None, WAIT_S)
    assert a.counters()["presence.left"] == 1


def test_killed_process_token_disappears(net):
    a = net.bus("alpha", 2)
    left = threading.Event()
    a.on_presence(on_leave=lambda vid: left.set() if vid == 5 else None)
    code = textwrap.dedent(f"""
        import sys, time
        from planner.peers import PeerBus, zenoh_config
        bus = PeerBus("alpha", 5).open(zenoh_config(connect=["{net.hub}"]))
        print("ready", flush=True)
        sys.stdin.read()
    """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        wait_alive(a, {5})
        t0 = time.monotonic()
        proc.kill()
        assert left.wait(WAIT_S)
        assert time.monotonic() - t0 < 2.0
        assert 5 not in a.alive()
    finally:
        proc.kill()
        proc.wait(WAIT_S)


def test_publish_refuses_other_vehicles_messages_and_out_of_limits_ones(net):
    bus = net.bus("alpha", 2)
    with pytest.raises(ValueError):
        bus.publish_plan(S.plan(vehicle_id=3))
    with pytest.raises(ValueError):
        bus.publish_twist(S.twist(vehicle_id=2))    # 2 is not the leader
    with pytest.raises(ValueError):
        bus.publish_range(S.rng(measurer_id=3, peer_id=2))
    wild = Plan(2, 1, 0.0, 1.0, np.full((4, 6), 50.0), np.zeros(4), np.eye(4))
    with pytest.raises(WireError) as info:
        bus.publish_plan(wild)
    assert info.value.reason is Reason.OUT_OF_BOUNDS
    assert "plan.published" not in bus.counters()


def test_bus_has_no_io_before_open_and_close_is_idempotent():
    bus = PeerBus("alpha", 2)
    assert not bus.is_open
    with pytest.raises(RuntimeError):
        bus.publish_plan(S.plan())
    bus.close()
    with pytest.raises(ValueError):
        PeerBus("al/pha", 2)
    with pytest.raises(ValueError):
        PeerBus("alpha", 0)


def test_callback_errors_are_counted_not_propagated(net):
    a = net.bus("alpha", 2)
    b = net.bus("alpha", 3)
    wait_alive(b, {2})

    def boom(msg):
        raise RuntimeError("user bug")
    a.on_message(boom, kinds=[Kind.STATE])
    b.publish_state(S.state(vehicle_id=3, t_s=1.0))
    b.publish_state(S.state(vehicle_id=3, t_s=2.0))
    assert a.wait_until(lambda: a.counters().get("callback_errors") == 2, WAIT_S)
    assert a.latest_state(3).t_s == 2.0


# ------------------------------------------------------------------ the Inbox alone

def test_inbox_queue_overflow_drops_oldest_and_counts():
    inbox = Inbox(SwarmKeys("alpha"), range_queue_size=3)
    for i in range(5):
        assert inbox.offer(Kind.RANGE, "cg/alpha/range/2", S.rng(t_s=float(i)).encode())
    assert [r.t_s for r in inbox.drain_ranges()] == [2.0, 3.0, 4.0]
    assert inbox.counters()["range.queue_overflow"] == 2


def test_inbox_replay_is_per_range_pair():
    inbox = Inbox(SwarmKeys("alpha"))
    assert inbox.offer(Kind.RANGE, "cg/alpha/range/2", S.rng(2, 3, t_s=1.0).encode())
    assert inbox.offer(Kind.RANGE, "cg/alpha/range/2", S.rng(2, 4, t_s=1.0).encode())
    assert inbox.offer(Kind.RANGE, "cg/alpha/range/2", S.rng(2, 3, t_s=1.0).encode()) is None
    assert inbox.counters()["range.rejected.stale_replayed"] == 1


def test_inbox_honours_a_configured_leader():
    inbox = Inbox(SwarmKeys("alpha"), leader_id=4)
    assert inbox.offer(Kind.TWIST, "cg/alpha/twist/1", S.twist(vehicle_id=1).encode()) is None
    assert inbox.offer(Kind.TWIST, "cg/alpha/twist/4", S.twist(vehicle_id=4).encode())
    assert inbox.counters()["twist.rejected.not_leader"] == 1


def test_status_carries_the_bus_counters():
    inbox = Inbox(SwarmKeys("alpha"))
    inbox.offer(Kind.PLAN, "cg/alpha/plan/2", b"junk")
    s = S.status()
    status = type(s)(vehicle_id=2, t_s=1.0, mode=Mode.WAITING, health=Health.NONE,
                     counters=inbox.counters())
    assert status.counters["plan.rejected.bad_magic"] == 1
    assert type(s).decode(status.encode()) == status


def test_huge_payloads_are_cut_off_without_losing_the_link(net):
    rx = net.bus("alpha", 2)
    raw = net.raw_session()
    pub = matched_publisher(raw, "cg/alpha/plan/3")
    pub.put(bytes(5000))            # over our 4096 B limit: counted, never copied or decoded
    pub.put(bytes(200_000))         # over the embedded config's 64 KB: Zenoh usually drops it,
    pub.put(S.plan(vehicle_id=3, seq=1).encode())   # else it arrives and is counted oversized
    assert rx.wait_until(lambda: rx.latest_plan(3) is not None, WAIT_S)
    c = rx.counters()
    assert c["plan.rejected.oversized"] in (1, 2)
    assert c["plan.received"] == 1 + c["plan.rejected.oversized"]   # only the valid plan kept
    assert raw.info.peers_zid() != []


def test_latest_fresh_filters_by_the_receivers_clock():
    inbox = Inbox(SwarmKeys("alpha"))
    inbox.offer(Kind.PLAN, "cg/alpha/plan/2", S.plan(vehicle_id=2, t_start_s=10.0).encode())
    inbox.offer(Kind.PLAN, "cg/alpha/plan/3", S.plan(vehicle_id=3, t_start_s=12.0).encode())
    assert set(inbox.latest_fresh(Kind.PLAN, now_s=12.5, max_age_s=1.0)) == {3}
    assert set(inbox.latest_fresh(Kind.PLAN, now_s=12.5, max_age_s=3.0)) == {2, 3}
    assert inbox.latest_fresh(Kind.PLAN, now_s=20.0, max_age_s=1.0) == {}
