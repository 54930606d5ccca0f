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

import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping, Protocol, runtime_checkable

__all__ = ["Clock", "WallClock", "ManualClock", "BusClock", "LockstepClock", "VehicleTelemetry",
           "VehicleLinkPort", "PeerBusPort", "RangeSourcePort"]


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

    def next_step(self, after_step: int | None, stop: threading.Event):
        """Block until a Clock message with a step after ``after_step`` (any, if None) has
        arrived; return it, or None once ``stop`` is set."""
        def ready():
            c = self._bus.latest_clock()
            return stop.is_set() or (c is not None and (after_step is None or c.step > after_step))
        while not self._bus.wait_until(ready, 0.1):
            pass
        return None if stop.is_set() else self._bus.latest_clock()

    def sleep_until(self, t_s: float, stop: threading.Event) -> bool:
        """Wait until the committed time reaches ``t_s`` (the owner commits)."""
        while not stop.is_set() and self.now_s() < t_s:
            stop.wait(0.01)
        return stop.is_set()


@dataclass(frozen=True)
class VehicleTelemetry:
    """What the daemon reads from its flight controller, on the daemon's clock.

    ``vel_body_flu_m_s`` (3,) yaw-aligned body frame FLU, m/s, and ``yaw_rate_flu_rad_s``
    (counter-clockwise) are None if never received; ``velocity_age_s`` is their age (inf if
    never).  ``link_alive``: a vehicle heartbeat within the link timeout.
    ``stream``: the setpoint stream's state (``idle``, ``streaming``, ``braking``,
    ``stopped_stale``).
    """

    link_alive: bool
    vel_body_flu_m_s: tuple[float, float, float] | None
    yaw_rate_flu_rad_s: float | None
    velocity_age_s: float
    armed: bool | None
    mode: str | None
    stream: str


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
