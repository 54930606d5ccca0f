"""The lockstep sync under faults (docs/daemon.md, "Lockstep"): which neighbours a tick
waits for follows their Zenoh liveliness and their acknowledgements.

Real parts: a lockstep daemon (vehicle 2) against a scripted MAVLink vehicle over UDP
loopback, real Zenoh sessions; the simulator publishes Clock steps and waits for the
daemon's TickAck of each (sim.clock.TickBarrier); the neighbour (vehicle 1) is a real
PeerBus that publishes TickAcks (or not) and whose session is closed and reopened: its
liveliness token goes and comes back.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

import planner.daemon as daemon_mod
import planner.ports as ports_mod
from flight.link import LinkConfig, SetpointStreamer, StreamerConfig, VehicleLink
from planner.daemon import Daemon
from planner.daemon_cli import FlightLinkAdapter
from planner.peers import PeerBus, Plan, TickAck
from planner.ports import LockstepClock
from sim.clock import ClockPublisher, TickBarrier
from tests.daemon.helpers import TrackingVehicle, WAIT_S
from tests.daemon.test_failure_paths import config, wait

TS = 0.05
#: a tick that waits shows no acknowledgement for this long (a free tick takes ~10-50 ms
#: here, under load up to a few hundred)
WAITS_S = 1.0


class Lockstep:
    def __init__(self, rig, swarm, start_at=0, first_ack=None):
        self.rig, self.swarm = rig, swarm
        cfg = config()
        self.veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
        self.sim = rig.bus(swarm, None)
        self.barrier = TickBarrier((2,))
        self.sim.on_message(self.barrier.on_message, kinds=TickBarrier.kinds)
        self.peer = self.open_peer()               # up before the daemon: the swarm's start
        bus = rig.bus(swarm, 2, leader_id=1)
        clock = LockstepClock(bus)
        host, port = self.veh.address
        link = VehicleLink(LinkConfig(connection=f"udpout:{host}:{port}", target_system=2,
                                      link_timeout_s=1.0), clock=clock.now_s).connect()
        rig.stack.callback(link.close)
        streamer = SetpointStreamer(link, StreamerConfig(rate_hz=20.0, tick_driven=True))
        self.d = Daemon(2, cfg, link=FlightLinkAdapter(link, streamer, lockstep=True), bus=bus,
                        ranges=bus, clock=clock, lockstep=True)
        self.d.start(wait_ready_s=30.0)
        assert wait(lambda: 2 in self.sim.alive() and 1 in bus.alive())
        self.bus = bus
        self.pub = ClockPublisher(self.sim, TS)
        if start_at:            # a late (restarted) daemon: the swarm is at step start_at
            self.peer.publish_tick(first_ack)
            for k in range(start_at + 1):       # the publisher numbers its steps 0, 1, ...
                self.clock(k)
            assert wait(lambda: bus.latest_clock() is not None
                        and bus.latest_clock().step == start_at)
        stop = threading.Event()
        th = threading.Thread(target=self.d.run, args=(stop,), daemon=True)
        th.start()
        rig.stack.callback(lambda: (stop.set(), th.join(10.0)))

    def open_peer(self) -> PeerBus:
        return self.rig.bus(self.swarm, 1, leader_id=1)

    def ack(self, step):
        self.peer.publish_tick(TickAck(1, step, step * TS + 1e-6, -1.0, -1.0, 0))

    def clock(self, step):
        self.pub.publish(step * TS)

    def acked(self, step, timeout=WAIT_S) -> bool:
        return self.barrier.wait_all(step, timeout)

    def step(self, k, peer_acks=True):
        """Clock k, the daemon's ack of it, then (optionally) the neighbour's."""
        self.clock(k)
        assert self.acked(k), (k, self.barrier.steps(), self.d.counters())
        if peer_acks:
            self.ack(k)


def test_a_neighbour_whose_token_goes_is_not_waited_for_and_is_again_once_back_and_acked(rig):
    ls = Lockstep(rig, "lsfault1")
    for k in range(5):
        ls.step(k)
    # alive, acknowledged before: its acknowledgement of step 5 is waited for
    ls.step(5, peer_acks=False)
    ls.clock(6)
    assert not ls.acked(6, WAITS_S)
    ls.ack(5)
    assert ls.acked(6)
    ls.ack(6)
    # its session closes (SIGKILL on hardware: the token goes): no wait, step after step
    ls.peer.close()
    assert wait(lambda: 1 not in ls.bus.alive())
    for k in range(7, 13):
        ls.step(k, peer_acks=False)
    # it comes back (a restarted daemon): not waited for until it has acknowledged a step
    ls.peer = ls.open_peer()
    assert wait(lambda: 1 in ls.bus.alive())
    ls.step(13)
    ls.step(14, peer_acks=False)      # acknowledged 13: waited for again from step 15 on
    ls.clock(15)
    assert not ls.acked(15, WAITS_S)
    ls.ack(14)
    assert ls.acked(15)
    c = ls.d.counters()
    assert c.get("lockstep.peer_timeout", 0) == 0 and c.get("tick.errors", 0) == 0, c


def test_a_stalled_neighbour_costs_one_timeout_not_one_per_step(rig, monkeypatch):
    monkeypatch.setattr(daemon_mod, "LOCKSTEP_PEER_TIMEOUT_S", 1.5)
    ls = Lockstep(rig, "lsfault2")
    for k in range(3):
        ls.step(k)
    # alive but silent (SIGSTOP, or a hung tick): step 3 waits out the timeout once ...
    ls.step(3, peer_acks=False)
    ls.clock(4)
    assert not ls.acked(4, 1.0)
    assert ls.acked(4, WAIT_S)
    assert ls.d.counters().get("lockstep.peer_timeout", 0) == 1
    # ... and the next steps do not wait for it at all
    for k in range(5, 12):
        ls.clock(k)
        assert ls.acked(k, 1.0), (k, ls.d.counters())
    assert ls.d.counters().get("lockstep.peer_timeout", 0) == 1
    # it acknowledges again: waited for again
    ls.ack(11)
    ls.step(12, peer_acks=False)
    ls.clock(13)
    assert not ls.acked(13, WAITS_S)
    ls.ack(12)
    assert ls.acked(13)
    assert ls.d.counters().get("lockstep.peer_timeout", 0) == 1


def test_a_daemon_behind_its_neighbours_does_not_wait_for_pruned_acknowledgements(rig):
    """The post-SIGCONT race: the daemon takes a step whose neighbour acknowledgement it no
    longer keeps (the neighbour is 100 steps ahead): the neighbour is past that step."""
    ls = Lockstep(rig, "lsfault3")
    for k in range(3):
        ls.step(k)
    for k in range(3, 100):            # the neighbour races ahead (its acks of 3..99)
        ls.ack(k)
    assert wait(lambda: ls.sim.latest_ticks().get(1) is not None
                and ls.sim.latest_ticks()[1].step == 99)
    ls.clock(3)
    assert ls.acked(3, 5.0), ls.d.counters()
    assert ls.d.counters().get("lockstep.peer_timeout", 0) == 0


def test_a_late_daemon_does_not_wait_for_messages_published_before_it_subscribed(rig):
    """A restarted daemon: the neighbour's acknowledgements name its Plan seq 5, published
    long before this daemon subscribed (it never arrives); newer ones are waited for."""
    start = 40
    ls = Lockstep(rig, "lsfault4", start_at=start,
                  first_ack=TickAck(1, start - 1, (start - 1) * TS, -1.0, -1.0, 5))
    assert ls.acked(start, 5.0), ls.d.counters()
    ls.peer.publish_tick(TickAck(1, start, start * TS, -1.0, -1.0, 5))
    for k in range(start + 1, start + 4):
        ls.clock(k)
        assert ls.acked(k, 5.0), (k, ls.d.counters())
        ls.peer.publish_tick(TickAck(1, k, k * TS, -1.0, -1.0, 5))
    # a newer plan named: waited for until it arrives
    k = start + 5
    ls.clock(k - 1)
    assert ls.acked(k - 1, 5.0)
    ls.peer.publish_tick(TickAck(1, k - 1, (k - 1) * TS, -1.0, -1.0, 6))
    ls.clock(k)
    assert not ls.acked(k, WAITS_S)
    ls.peer.publish_plan(Plan(1, 6, k * TS, 8.0, np.zeros((4, 6)), np.zeros(4),
                              np.zeros((4, 4)), 3))
    assert ls.acked(k, WAIT_S)
    assert ls.d.counters().get("lockstep.peer_timeout", 0) == 0


#: the lost-message wait the lost-Plan test runs with (planner.daemon's is 5 s): the wait it
#: checks lasts at least 0.5 of it, the tick after it well within WAIT_S
LOST_S = 2.0
#: the resync period the next two tests run with (planner.ports.LOCKSTEP_RESYNC_S is 5 s)
RESYNC_S = 1.0


def test_a_clock_step_that_never_arrived_is_taken_from_a_neighbours_acknowledgement(
        rig, monkeypatch):
    """The 8-vehicle freeze deadlock (docs/reliability.md): a daemon frozen longer than the
    Zenoh lease loses its session; the Clock published right after SIGCONT goes out before
    the session is back and never arrives.  The simulator waits for the daemon's ack of
    that step, the neighbours (which have acknowledged it) for the next Clock: nothing
    else is published.  Here that Clock is simply not published to the daemon; the
    neighbour's acknowledgement of the step names it (step, t)."""
    monkeypatch.setattr(ports_mod, "LOCKSTEP_RESYNC_S", RESYNC_S)
    ls = Lockstep(rig, "lsfault5")
    for k in range(3):
        ls.step(k)
    ls.ack(3)                      # the neighbour had Clock 3; this daemon never gets it
    ls.pub.step += 1               # (the simulator's step counter is past it)
    assert not ls.acked(3, 0.5 * RESYNC_S)      # no new Clock yet: it waits
    # well within two resync periods (a tick here takes ~10-50 ms, a few hundred under load)
    assert ls.acked(3, 2 * RESYNC_S + WAIT_S), ls.d.counters()
    ack = ls.sim.latest_ticks()[2]
    assert (ack.step, ack.t_s) == (3, 3 * TS + 1e-6)          # the neighbour's ack's t
    c = ls.d.counters()
    assert c.get("lockstep.step_from_ack", 0) == 1 and c.get("tick.errors", 0) == 0, c
    # the Clock of the next step arrives again: ticked from it, as before
    ls.step(4)
    assert ls.d.counters().get("lockstep.step_from_ack", 0) == 1


def test_a_daemon_waiting_after_a_neighbour_came_back_repeats_its_last_acknowledgement(
        rig, monkeypatch):
    """The other half of the deadlock: the thawed daemon's own ack of the step may be the
    message lost across the session re-establishment (and the neighbours' acks, which the
    thawed daemon needs, too).  A daemon that has waited LOCKSTEP_RESYNC_S for the next step
    publishes its last ack again, if a neighbour's token has come back within
    LOCKSTEP_ACK_REPEAT_WINDOW_S (a session was re-established); a simulator that never
    received it (here a bus opened after the ack went out) counts it then.  A healthy slow
    step (no token came back) repeats nothing: a copy is rejected as a replay."""
    monkeypatch.setattr(ports_mod, "LOCKSTEP_RESYNC_S", RESYNC_S)
    ls = Lockstep(rig, "lsfault6")
    for k in range(3):
        ls.step(k)
    late = rig.bus("lsfault6", None)
    barrier = TickBarrier((2,))
    late.on_message(barrier.on_message, kinds=TickBarrier.kinds)
    assert wait(lambda: 2 in late.alive())
    assert not barrier.wait_all(2, 2.5 * RESYNC_S)        # waits, repeats nothing
    c = ls.d.counters()
    assert c.get("lockstep.resync_waits", 0) >= 2 and c.get("lockstep.ack_repeated", 0) == 0, c
    ls.peer.close()                                       # the neighbour's session goes ...
    assert wait(lambda: 1 not in ls.bus.alive())
    ls.peer = ls.open_peer()                              # ... and is re-established
    assert wait(lambda: 1 in ls.bus.alive())
    assert barrier.wait_all(2, 2 * RESYNC_S + WAIT_S), ls.d.counters()
    # the daemon counts the repeat once its publish returned, which can be after the
    # barrier already has it (a CI run read the counter in between: 0)
    assert wait(lambda: ls.d.counters().get("lockstep.ack_repeated", 0) >= 1), ls.d.counters()
    c = ls.d.counters()
    assert late.latest_ticks()[2].step == 2          # the same ack: nothing was ticked
    assert c["tick.count"] == 3, c


def test_a_neighbour_back_after_its_token_went_is_not_waited_for_what_it_sent_meanwhile(rig):
    """After a freeze longer than the Zenoh lease the thawed daemon's session is
    re-established: every neighbour's token goes and comes back in its view, and what they
    published in between never arrives.  Their acknowledgements keep naming their last
    Plan (published meanwhile; a follower replans every T_r) until the next one: waiting
    for it cost 30 s every other step in a 4-vehicle freeze run.  The first ack received
    since the token came back is the floor; newer messages are waited for again."""
    ls = Lockstep(rig, "lsfault7")
    for k in range(3):
        ls.step(k)
    ls.peer.close()
    assert wait(lambda: 1 not in ls.bus.alive())
    ls.step(3, peer_acks=False)
    ls.peer = ls.open_peer()
    assert wait(lambda: 1 in ls.bus.alive())
    # its first ack since it is back names Plan 5, sent while this daemon could not hear it
    ls.peer.publish_tick(TickAck(1, 3, 3 * TS + 1e-6, -1.0, -1.0, 5))
    ls.clock(4)
    assert ls.acked(4, WAIT_S), ls.d.counters()
    # a newer Plan named: waited for until it arrives
    ls.peer.publish_tick(TickAck(1, 4, 4 * TS + 1e-6, -1.0, -1.0, 6))
    ls.clock(5)
    assert not ls.acked(5, WAITS_S)
    ls.peer.publish_plan(Plan(1, 6, 5 * TS, 8.0, np.zeros((4, 6)), np.zeros(4),
                              np.zeros((4, 4)), 3))
    assert ls.acked(5, WAIT_S)
    assert ls.d.counters().get("lockstep.peer_timeout", 0) == 0


def test_a_named_message_that_never_arrives_is_taken_as_lost_after_a_bounded_wait(
        rig, monkeypatch):
    """The 8-vehicle soak's freeze (docs/reliability.md, session 6): the thawed daemon did
    not see its neighbours' tokens go, yet their Plans of the frozen time never arrived; their
    acknowledgements kept naming them and it waited LOCKSTEP_PEER_TIMEOUT_S (30 s) at nearly
    every step.  A message not there LOCKSTEP_NAMED_LOST_S after the ack that names it is
    taken as lost (one bounded wait, counted); newer messages are waited for again."""
    monkeypatch.setattr(daemon_mod, "LOCKSTEP_NAMED_LOST_S", LOST_S)
    ls = Lockstep(rig, "lsfault8")
    for k in range(3):
        ls.step(k)
    ls.step(3, peer_acks=False)
    # the token stays up; its ack names Plan 5, which this daemon never receives
    ls.peer.publish_tick(TickAck(1, 3, 3 * TS + 1e-6, -1.0, -1.0, 5))
    ls.clock(4)
    assert not ls.acked(4, 0.5 * LOST_S)
    assert ls.acked(4, LOST_S + WAIT_S), ls.d.counters()
    c = ls.d.counters()
    assert c.get("lockstep.named_lost", 0) == 1 and c.get("lockstep.peer_timeout", 0) == 0, c
    # the acks that go on naming it (until the next plan) cost no wait
    for k in range(5, 8):
        ls.peer.publish_tick(TickAck(1, k - 1, (k - 1) * TS + 1e-6, -1.0, -1.0, 5))
        ls.clock(k)
        assert ls.acked(k, WAITS_S), (k, ls.d.counters())
    # a newer Plan named: waited for until it arrives, not taken as lost
    ls.peer.publish_tick(TickAck(1, 7, 7 * TS + 1e-6, -1.0, -1.0, 6))
    ls.clock(8)
    assert not ls.acked(8, 0.5 * LOST_S)
    ls.peer.publish_plan(Plan(1, 6, 8 * TS, 8.0, np.zeros((4, 6)), np.zeros(4),
                              np.zeros((4, 4)), 3))
    assert ls.acked(8, WAIT_S)
    c = ls.d.counters()
    assert c.get("lockstep.named_lost", 0) == 1 and c.get("lockstep.peer_timeout", 0) == 0, c


if __name__ == "__main__":   # pragma: no cover
    pytest.main([__file__, "-q"])
