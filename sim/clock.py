"""The simulation clock of a SITL run: published to the daemons, paced or gated.

Two ways a run relates simulation time to the daemons (``docs/sitl.md``):

* **lockstep** (daemons run ``cg-planner run --clock sim``): the simulator publishes
  :class:`planner.peers.Clock` ``(t, step)`` on ``cg/<swarm>/clock`` every
  ``period_s`` of simulation time (:class:`ClockPublisher`); each daemon's
  :class:`planner.ports.BusClock` follows it, so the daemons tick in simulation time and
  the run may go faster (or slower) than real time.  The daemon does not acknowledge a
  tick, so :class:`DaemonProgress` infers each daemon's progress from what it publishes
  every tick anyway (a follower's State, stamped ``now - lag``; the leader's twist, stamped
  with its telemetry time) and the simulator does not advance more than ``max_lead_s``
  ahead of the slowest daemon.  That bounds the lead; it is not an exact barrier (see
  ``docs/sitl.md`` for what an exact one needs from the daemon).
* **real time** (daemons on their wall clock): :class:`Pacer` holds the simulation to
  ``speed`` x the wall clock.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable

from planner.peers import Clock, Kind, LeaderTwist, State

__all__ = ["ClockPublisher", "Pacer", "DaemonProgress"]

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


class DaemonProgress:
    """How far each daemon has got in simulation time, from its own publications.

    Register :meth:`on_message` with an observer bus (kinds STATE and TWIST).  A follower's
    State is stamped with its EKF time, ``now - lag_s``; the leader's twist with the time of
    the telemetry it came from (at most one telemetry period before ``now``): both are
    published on every tick, so ``stamp + lag`` tells the daemon's clock (daemon time: what
    the Clock messages carry).
    """

    def __init__(self, vehicle_ids: Iterable[int], leader_id: int, lag_s: float) -> None:
        self.vehicle_ids = tuple(vehicle_ids)
        self.leader_id = int(leader_id)
        self.lag_s = float(lag_s)
        self._t: dict[int, float] = {}
        self._cond = threading.Condition()
        self.stalls = 0

    def on_message(self, msg) -> None:
        if isinstance(msg, State) and msg.vehicle_id != self.leader_id:
            t = msg.t_s + self.lag_s
        elif isinstance(msg, LeaderTwist) and msg.vehicle_id == self.leader_id:
            t = msg.t_s + self.lag_s
        else:
            return
        with self._cond:
            if t > self._t.get(msg.vehicle_id, -math.inf):
                self._t[msg.vehicle_id] = t
                self._cond.notify_all()

    kinds = (Kind.STATE, Kind.TWIST)

    def times(self) -> dict[int, float]:
        """Latest known simulation time of each daemon (absent: nothing heard yet)."""
        with self._cond:
            return dict(self._t)

    def _behind(self, t_s: float) -> list[int]:
        out = []
        for v in self.vehicle_ids:
            if v == self.leader_id:
                # the leader's twist is stamped with its telemetry time, which stops while
                # the telemetry is stale (it stalls the gate for no fault of the daemon):
                # the leader is not gated (docs/sitl.md)
                continue
            t = self._t.get(v, 0.0)   # a follower that has not published yet: at the start
            if t < t_s - 1e-9:
                out.append(v)
        return out

    def behind(self, t_s: float) -> list[int]:
        """Daemons known not to have reached ``t_s`` yet."""
        with self._cond:
            return self._behind(t_s)

    def wait_until_at(self, t_s: float, timeout_s: float, alive=lambda: True) -> bool:
        """Block until every daemon has reached ``t_s`` (True), or ``timeout_s`` of wall
        time passed, or ``alive()`` turned false (False, counted in ``stalls``)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if not self._behind(t_s):
                    return True
                left = deadline - time.monotonic()
                if left <= 0 or not alive():
                    self.stalls += 1
                    return False
                self._cond.wait(min(left, 0.1))
