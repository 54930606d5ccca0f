"""The clocks of planner.ports: the bus clock follows Clock messages of a real PeerBus
(lockstep runs), the manual clock wakes its sleepers, the wall clock wakes on stop."""

from __future__ import annotations

import threading
import time

from planner.peers import Clock
from planner.ports import BusClock, ManualClock, WallClock


def test_bus_clock_follows_the_simulators_clock_messages(rig):
    sim = rig.bus("lockstep")
    bus = rig.bus("lockstep", 2)
    clock = BusClock(bus)
    assert clock.now_s() == 0.0
    stop = threading.Event()
    woke = []
    t = threading.Thread(target=lambda: woke.append(clock.sleep_until(0.5, stop)))
    t.start()
    for step in range(1, 8):
        time.sleep(0.05)
        sim.publish_clock(Clock(step=step, t_s=0.1 * step))
        if not t.is_alive():
            break
    t.join(5.0)
    assert woke == [False]                     # woken by time, not by stop
    assert 0.5 <= clock.now_s() <= 0.7 + 1e-9
    # a stop wakes a sleeper whose time never comes
    t2 = threading.Thread(target=lambda: woke.append(clock.sleep_until(100.0, stop)))
    t2.start()
    stop.set()
    t2.join(5.0)
    assert woke == [False, True]


def test_manual_and_wall_clocks():
    c = ManualClock(10.0)
    stop = threading.Event()
    out = []
    t = threading.Thread(target=lambda: out.append(c.sleep_until(10.5, stop)))
    t.start()
    c.advance(0.2)
    assert t.is_alive()
    c.set(11.0)
    t.join(2.0)
    assert out == [False] and c.now_s() == 11.0
    c.set(5.0)
    assert c.now_s() == 11.0                   # never goes back
    w = WallClock()
    stop.set()
    t0 = time.monotonic()
    assert w.sleep_until(w.now_s() + 10.0, stop) is True
    assert time.monotonic() - t0 < 1.0
