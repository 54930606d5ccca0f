"""The simulation clock of a SITL run: published to the daemons, paced or gated.

Two ways a run relates simulation time to the daemons (``docs/sitl.md``):

* **lockstep** (daemons run ``cg-planner run --clock sim``): the simulator publishes
  :class:`planner.peers.Clock` ``(t, step)`` on ``cg/<swarm>/clock`` every
  ``period_s`` of simulation time (:class:`ClockPublisher`); each daemon ticks once per
  step (:class:`planner.ports.LockstepClock`) and acknowledges it on
  ``cg/<swarm>/tick/<id>``; :class:`TickBarrier` holds the simulation at step k until
  every daemon has acknowledged k (a true barrier), so the run may go faster (or slower)
  than real time and is reproducible.
* **real time** (daemons on their wall clock): :class:`Pacer` holds the simulation to
  ``speed`` x the wall clock.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable

from planner.peers import Clock, Kind, TickAck

__all__ = ["ClockPublisher", "Pacer", "TickBarrier"]

log = logging.getLogger(__name__)


class ClockPublisher:
    """Publishes ``Clock(t, step)`` on a bus (a :class:`~planner.peers.PeerBus` without a
    vehicle id), at most once per ``period_s`` of simulation time; ``step`` counts the
    published ticks from 0."""

    def __init__(self, bus, period_s: float, time_offset_s: float = 0.0) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"clock period must be > 0, got {period_s!r}")
        self.bus = bus
        self.period_s = float(period_s)
        self.time_offset_s = float(time_offset_s)
        self.step = 0
        self.last_t_s: float | None = None

    def due(self, sim_time_s: float) -> bool:
        return self.last_t_s is None or sim_time_s >= self.last_t_s + self.period_s - 1e-9

    #: published times are the tick's nominal time k * period plus this: a daemon that
    #: waits for ``now >= next_t`` with ``next_t`` accumulated by repeated ``+= Ts`` must
    #: not see ``14.449999999999999 < 14.450000000000003`` and wait for a tick the gate
    #: withholds (the run deadlocked exactly so at 14.45 s before this)
    EPSILON_S = 1e-6

    def publish(self, sim_time_s: float) -> Clock:
        t = self.time_offset_s + float(sim_time_s)
        t = round(t / self.period_s) * self.period_s + self.EPSILON_S
        msg = Clock(max(t, 0.0), self.step)
        self.bus.publish_clock(msg)
        self.step += 1
        self.last_t_s = float(sim_time_s)
        return msg


class Pacer:
    """Holds simulation time to ``speed`` x wall time from the moment of :meth:`reset`."""

    def __init__(self, speed: float = 1.0) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.speed = float(speed)
        self._t0_sim = 0.0
        self._t0_wall = time.monotonic()
        self.max_late_s = 0.0

    def reset(self, sim_time_s: float) -> None:
        self._t0_sim, self._t0_wall = float(sim_time_s), time.monotonic()

    def wait(self, sim_time_s: float) -> None:
        """Sleep until the wall clock reaches ``sim_time_s`` (scaled); record lateness."""
        ahead = (sim_time_s - self._t0_sim) / self.speed - (time.monotonic() - self._t0_wall)
        if ahead > 0:
            time.sleep(ahead)
        else:
            self.max_late_s = max(self.max_late_s, -ahead)


class TickBarrier:
    """The lockstep barrier: which daemons have acknowledged which clock step.

    Register :meth:`on_message` with an observer bus (kind TICK).  Every daemon, leader
    included, publishes :class:`planner.peers.TickAck` ``(id, step)`` after its tick at
    clock step ``step`` (``cg-planner run --clock sim``); the simulator advances past step
    k only when :meth:`wait_all` says every daemon has acknowledged k.

    Fault injection (``cg-sim run --fault``): :meth:`release` takes a daemon out of the
    barrier (one the fault plan killed, for good; one it froze, until :meth:`rejoin`), so
    the simulation goes on without it, as a real vehicle's clock does.  Only the fault
    plan releases: a daemon that dies unplanned stays in the barrier, and the run ends
    with an error (``alive()`` of :meth:`wait_all`).  :meth:`last_ack` is each daemon's
    last acknowledgement received while it was in the barrier.
    """

    kinds = (Kind.TICK,)

    def __init__(self, vehicle_ids: Iterable[int]) -> None:
        self.vehicle_ids = tuple(vehicle_ids)
        self._step: dict[int, int] = {}
        self._last: dict[int, TickAck] = {}
        self._released: set[int] = set()
        self._cond = threading.Condition()
        self.stalls = 0

    def on_message(self, msg) -> None:
        if not isinstance(msg, TickAck) or msg.vehicle_id not in self.vehicle_ids:
            return
        with self._cond:
            if msg.vehicle_id in self._released:
                return      # a released daemon's (or the runner's stand-in) acks do not count
            if msg.step > self._step.get(msg.vehicle_id, -1):
                self._step[msg.vehicle_id] = msg.step
                self._last[msg.vehicle_id] = msg
                self._cond.notify_all()

    def release(self, vehicle_id: int) -> None:
        """The barrier stops waiting for ``vehicle_id`` (a planned kill or freeze)."""
        with self._cond:
            self._released.add(vehicle_id)
            self._cond.notify_all()

    def rejoin(self, vehicle_id: int) -> None:
        """The barrier waits for ``vehicle_id`` again (its freeze ended)."""
        with self._cond:
            self._released.discard(vehicle_id)

    def released(self) -> frozenset[int]:
        with self._cond:
            return frozenset(self._released)

    def last_ack(self, vehicle_id: int) -> TickAck | None:
        with self._cond:
            return self._last.get(vehicle_id)

    def steps(self) -> dict[int, int]:
        """Latest acknowledged step of each daemon (absent: none yet)."""
        with self._cond:
            return dict(self._step)

    def _behind(self, step: int) -> list[int]:
        return [v for v in self.vehicle_ids
                if v not in self._released and self._step.get(v, -1) < step]

    def behind(self, step: int) -> list[int]:
        """Daemons that have not acknowledged ``step`` yet."""
        with self._cond:
            return self._behind(step)

    def wait_all(self, step: int, timeout_s: float, alive=lambda: True) -> bool:
        """Block until every daemon has acknowledged ``step`` (True), or ``timeout_s`` of
        wall time passed, or ``alive()`` turned false (False, counted in ``stalls``)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if not self._behind(step):
                    return True
                left = deadline - time.monotonic()
                if left <= 0 or not alive():
                    self.stalls += 1
                    return False
                self._cond.wait(min(left, 0.1))
