"""The ports of the planner daemon: small Protocols for the world it talks to.

:mod:`planner.daemon` depends on these only (no pymavlink, no zenoh).  Concrete adapters:
``flight.link`` behind :class:`planner.daemon_cli.FlightLinkAdapter` (the vehicle link),
:class:`planner.peers.PeerBus` (the peer bus and the range source: ranges from the radio
driver arrive over Zenoh), and the clocks below.

Time: one injected :class:`Clock`.  :class:`WallClock` is ``time.time()`` (epoch seconds, so
that the time stamps in plans mean the same on every machine of a swarm: the vehicles' clocks
must be synchronized, NTP/PTP slewed, not stepped).  :class:`BusClock` follows the Clock
messages a simulator publishes (lockstep runs).  :class:`ManualClock` is set by its owner
(tests, benchmarks).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping, Protocol, runtime_checkable

__all__ = ["Clock", "WallClock", "ManualClock", "BusClock", "LockstepClock", "AckedStep",
           "VehicleTelemetry", "VehicleLinkPort", "PeerBusPort", "RangeSourcePort",
           "LOCKSTEP_RESYNC_S"]

#: lockstep: wall time :meth:`LockstepClock.next_step` waits for a new Clock step before it
#: also takes a step that a neighbour has acknowledged (a Clock lost across a Zenoh session
#: re-establishment, e.g. after SIGCONT of a daemon frozen longer than the Zenoh lease), and
#: between two calls of its ``idle`` callback (the daemon repeats its last TickAck then).
#: Longer than a healthy tick waits for its slowest neighbour (docs/daemon.md, "Lockstep").
LOCKSTEP_RESYNC_S = 5.0


@runtime_checkable
class Clock(Protocol):
    """The daemon's time source (seconds)."""

    def now_s(self) -> float: ...

    def sleep_until(self, t_s: float, stop: threading.Event) -> bool:
        """Block until ``now_s() >= t_s`` or ``stop`` is set; True if ``stop`` was set."""
        ...


class WallClock:
    """``time.time()``; sleeps on ``stop`` so a shutdown wakes it at once."""

    def now_s(self) -> float:
        return time.time()

    def sleep_until(self, t_s: float, stop: threading.Event) -> bool:
        delay = t_s - time.time()
        if delay <= 0:
            return stop.is_set()
        return stop.wait(delay)


class ManualClock:
    """A clock its owner advances (``set``/``advance``); ``sleep_until`` waits for it."""

    def __init__(self, t0_s: float = 0.0) -> None:
        self._t = float(t0_s)
        self._cond = threading.Condition()

    def now_s(self) -> float:
        with self._cond:
            return self._t

    def set(self, t_s: float) -> None:
        with self._cond:
            self._t = max(self._t, float(t_s))
            self._cond.notify_all()

    def advance(self, dt_s: float) -> float:
        with self._cond:
            self._t += float(dt_s)
            self._cond.notify_all()
            return self._t

    def sleep_until(self, t_s: float, stop: threading.Event) -> bool:
        with self._cond:
            while self._t < t_s and not stop.is_set():
                self._cond.wait(0.05)
        return stop.is_set()


class ClockSource(Protocol):
    """What :class:`BusClock` needs of a peer bus (PeerBus has both)."""

    def latest_clock(self): ...

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool: ...


class BusClock:
    """Simulation time from the bus's Clock messages (``cg/<swarm>/clock``), for lockstep
    runs.  Before the first tick ``now_s()`` is ``start_s`` (0)."""

    def __init__(self, bus: ClockSource, start_s: float = 0.0) -> None:
        self._bus = bus
        self._start = float(start_s)

    def now_s(self) -> float:
        c = self._bus.latest_clock()
        return self._start if c is None else float(c.t_s)

    def sleep_until(self, t_s: float, stop: threading.Event) -> bool:
        while not stop.is_set():
            if self._bus.wait_until(lambda: self.now_s() >= t_s or stop.is_set(), 0.1):
                break
        return stop.is_set()


class LockstepClock:
    """Simulation time of a lockstep run, advanced by its owner one Clock step at a time.

    ``now_s()`` is the time of the step the daemon has *committed* to (:meth:`commit`), not
    of the newest Clock message: MAVLink packets the simulator sent before publishing step
    k are stamped with step k - 1 even when the receive thread handles them after the
    Clock message of step k arrived (the daemon drains its link before it commits).
    Before the first commit ``now_s()`` is ``start_s`` (0).
    """

    def __init__(self, bus: ClockSource, start_s: float = 0.0) -> None:
        self._bus = bus
        self._t = float(start_s)
        self._lock = threading.Lock()

    def now_s(self) -> float:
        with self._lock:
            return self._t

    def commit(self, t_s: float) -> None:
        with self._lock:
            self._t = max(self._t, float(t_s))

    def next_step(self, after_step: int | None, stop: threading.Event,
                  idle: Callable[[], None] | None = None,
                  resync_s: float | None = None):
        """Block until a Clock message with a step after ``after_step`` (any, if None) has
        arrived; return it, or None once ``stop`` is set.

        After ``resync_s`` (default :data:`LOCKSTEP_RESYNC_S`) of wall time without one, a neighbour's TickAck of a step after
        ``after_step`` is taken as that step (an :class:`AckedStep`, the newest acknowledged:
        a daemon acknowledges only a step whose Clock was published, and its ack carries
        the Clock's ``t_s``), and ``idle()`` is called, then again every ``resync_s``.  A
        Clock published while this daemon's Zenoh session was being re-established (a
        freeze longer than the lease) never arrives: the simulator waits at its barrier for
        this daemon's ack of it, the neighbours wait for the next Clock, and nothing else
        is published (the 8-vehicle soak deadlock of docs/reliability.md)."""
        if resync_s is None:
            resync_s = LOCKSTEP_RESYNC_S
        if not (math.isfinite(resync_s) and resync_s > 0):
            raise ValueError(f"resync_s must be finite and > 0, got {resync_s!r}")
        latest_ticks = getattr(self._bus, "latest_ticks", None)
        found: list = []

        def newer(step) -> bool:
            return after_step is None or step > after_step

        def ready_clock() -> bool:
            c = self._bus.latest_clock()
            if stop.is_set() or (c is not None and newer(c.step)):
                found[:] = [c]
                return True
            return False

        def ready_any() -> bool:
            if ready_clock():
                return True
            acks = latest_ticks() if callable(latest_ticks) else {}
            best = max((a for a in acks.values() if newer(a.step)), key=lambda a: a.step,
                       default=None)
            if best is not None:
                found[:] = [AckedStep(float(best.t_s), int(best.step), int(best.vehicle_id))]
                return True
            return False
        t_resync = time.monotonic() + resync_s
        ready = ready_clock
        while not self._bus.wait_until(ready, 0.1):
            if time.monotonic() >= t_resync:
                ready = ready_any
                t_resync = time.monotonic() + resync_s
                if idle is not None:
                    idle()
        return None if stop.is_set() else found[0]

    def sleep_until(self, t_s: float, stop: threading.Event) -> bool:
        """Wait until the committed time reaches ``t_s`` (the owner commits)."""
        while not stop.is_set() and self.now_s() < t_s:
            stop.wait(0.01)
        return stop.is_set()


@dataclass(frozen=True)
class AckedStep:
    """A lockstep step known from a neighbour's TickAck rather than from its Clock message
    (:meth:`LockstepClock.next_step`): the same ``t_s`` and ``step`` as the Clock."""

    t_s: float
    step: int
    acked_by: int


@dataclass(frozen=True)
class VehicleTelemetry:
    """What the daemon reads from its flight controller, on the daemon's clock.

    ``vel_body_flu_m_s`` (3,) yaw-aligned body frame FLU, m/s, and ``yaw_rate_flu_rad_s``
    (counter-clockwise) are None if never received; ``velocity_age_s`` is their age (inf if
    never).  ``link_alive``: a vehicle heartbeat within the link timeout.
    ``stream``: the setpoint stream's state (``idle``, ``streaming``, ``braking``,
    ``stopped_stale``).  ``alt_above_home_m``: the vehicle's height above its home (m, up;
    MAVLink LOCAL_POSITION_NED's -z), None if never received, ``altitude_age_s`` its age.
    """

    link_alive: bool
    vel_body_flu_m_s: tuple[float, float, float] | None
    yaw_rate_flu_rad_s: float | None
    velocity_age_s: float
    armed: bool | None
    mode: str | None
    stream: str
    alt_above_home_m: float | None = None
    altitude_age_s: float = math.inf


class VehicleLinkPort(Protocol):
    """The flight controller, seen by the daemon."""

    def telemetry(self) -> VehicleTelemetry: ...

    def start_stream(self) -> None:
        """Start (or restart) the setpoint stream (zero velocity until the first update)."""

    def stop_stream(self) -> None:
        """Stop sending setpoints (the autopilot's offboard-loss failsafe then engages)."""

    def update_setpoint(self, vel_body_flu_m_s, yaw_rate_flu_rad_s: float, stamp_s: float) -> None:
        """The command to stream now; a command not refreshed goes stale (the stream brakes
        and stops on its own: flight.link.SetpointStreamer)."""

    def engage(self) -> None:
        """Switch to offboard/guided and arm (only called with ``safety.auto_engage``)."""


class PeerBusPort(Protocol):
    """The neighbours (planner.peers.PeerBus satisfies it)."""

    def publish_plan(self, plan) -> None: ...
    def publish_state(self, state) -> None: ...
    def publish_twist(self, twist) -> None: ...
    def publish_status(self, status) -> None: ...
    def latest_fresh(self, kind, now_s: float, max_age_s: float,
                     max_lead_s: float | None = None) -> Mapping[int, object]: ...
    def latest_twist(self): ...
    def alive(self) -> frozenset[int]: ...
    def counters(self) -> dict[str, int]: ...


class RangeSourcePort(Protocol):
    """Ranges measured by the radios (planner.peers.PeerBus: ``cg/<swarm>/range/*``)."""

    def drain_ranges(self, max_count: int | None = None) -> Iterable: ...
