"""The daemon's lockstep mode (`cg-planner run --clock sim`) against real parts: a scripted
MAVLink vehicle over UDP loopback, real Zenoh sessions on loopback, the real EKF, and a
"simulator" that publishes Clock steps and waits for the daemon's TickAck of each one (the
barrier of sim.runner).

The daemon is started after the simulator has published its first steps: the case that
deadlocked the old lockstep at t = 0.80 s (a loop accumulating next_t += Ts from a published
tick time drifted past the published time of step 15; docs/sitl.md).
"""

from __future__ import annotations

import threading
import time

from flight.link import LinkConfig, SetpointStreamer, StreamerConfig, VehicleLink
from planner.daemon import Daemon
from planner.daemon_cli import FlightLinkAdapter
from planner.peers import Kind
from planner.ports import LockstepClock
from sim.clock import ClockPublisher, TickBarrier
from tests.daemon.helpers import TrackingVehicle, WAIT_S
from tests.daemon.test_failure_paths import config, wait

N_STEPS = 60          # 3 s of simulation time, well past step 15
LATE_STEPS = 3        # steps published before the daemon runs


def test_a_late_lockstep_daemon_acknowledges_every_step_and_sends_one_setpoint_per_tick(rig):
    cfg = config()
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    sim = rig.bus("lockstep", None)
    barrier = TickBarrier((2,))
    sim.on_message(barrier.on_message, kinds=TickBarrier.kinds)
    states = []
    sim.on_message(states.append, kinds=[Kind.STATE])
    bus = rig.bus("lockstep", 2, leader_id=1)
    clock = LockstepClock(bus)
    host, port = veh.address
    link = VehicleLink(LinkConfig(connection=f"udpout:{host}:{port}", target_system=2,
                                  link_timeout_s=1.0), clock=clock.now_s).connect()
    rig.stack.callback(link.close)
    streamer = SetpointStreamer(link, StreamerConfig(rate_hz=20.0, tick_driven=True))
    daemon = Daemon(2, cfg, link=FlightLinkAdapter(link, streamer, lockstep=True), bus=bus,
                    ranges=bus, clock=clock, lockstep=True)
    daemon.start(wait_ready_s=30.0)
    assert wait(lambda: 2 in sim.alive())
    pub = ClockPublisher(sim, 0.05)
    for k in range(LATE_STEPS):
        pub.publish(k * 0.05)
    assert wait(lambda: bus.latest_clock() is not None and bus.latest_clock().step == LATE_STEPS - 1)
    stop = threading.Event()
    th = threading.Thread(target=daemon.run, args=(stop,), daemon=True)
    th.start()
    rig.stack.callback(lambda: (stop.set(), th.join(10.0)))
    t0 = time.monotonic()
    # the daemon ticks first on the newest step it finds; from then on every step is acked
    assert barrier.wait_all(LATE_STEPS - 1, WAIT_S), barrier.steps()
    for k in range(LATE_STEPS, N_STEPS):
        time.sleep(0.01)    # the scripted vehicle's heartbeat is on wall time (20 Hz)
        pub.publish(k * 0.05)
        assert barrier.wait_all(k, WAIT_S), (k, barrier.steps())
    wall = time.monotonic() - t0
    c = daemon.counters()
    assert c["tick.count"] == N_STEPS - LATE_STEPS + 1
    assert c.get("lockstep.steps_skipped", 0) == 0 and c.get("lockstep.peer_timeout", 0) == 0
    assert c.get("tick.errors", 0) == 0
    # the barrier is real: the daemon never ran ahead of the clock it was given
    assert daemon.clock.now_s() == bus.latest_clock().t_s
    # the stream is pumped once per tick: one setpoint per 50 ms step once the link is up
    # (the first ticks: no heartbeat yet), at 5x real time here; never stale meanwhile
    ticks_alive = c["tick.count"] - c.get("link.not_alive_ticks", 0)
    assert ticks_alive > N_STEPS // 2, c
    assert wait(lambda: len(veh.last_setpoints(10_000)) >= ticks_alive - 1)
    n_sp = len(veh.last_setpoints(10_000))
    assert ticks_alive - 1 <= n_sp <= ticks_alive, (n_sp, ticks_alive, wall)
    assert streamer.status.value == "streaming" and streamer.zero_sent_count == 0
    # the ack's fence names the newest State the daemon published (States and acks travel
    # on different keys: the newest State can reach this subscriber after the ack naming it,
    # so the newest one is looked up again while waiting)
    assert wait(lambda: sim.latest_ticks()[2].state_t_s == max(s.t_s for s in states))
    last = max(states, key=lambda s: s.t_s)
    assert abs(last.t_s - (bus.latest_clock().t_s - cfg.estimation.lag)) < 1e-6
    stop.set()
    th.join(10.0)
    assert not th.is_alive()
