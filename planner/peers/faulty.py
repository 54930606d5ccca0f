"""Test-only: a :class:`~planner.peers.bus.PeerBus` whose publications are dropped,
delayed or reordered (``cg-planner run --test-fault zenoh-...``; docs/sitl.md "Faults").

The faults act in the real publish path: a dropped message is never put on Zenoh, a
delayed one is put later, a reordered one is put right after the next message on its key.
Receivers see exactly what a lossy, late or reordering link would give them, through their
unchanged receive path (a reordered or late message older than one already accepted is
counted there as ``<kind>.rejected.stale_replayed``).

Decisions are drawn from one generator per fault (``numpy.random.default_rng([seed,
vehicle, index])``), one draw per eligible message in publication order, and delays are
measured on the daemon's clock; in a lockstep run the daemon publishes from its tick only,
so a seeded run stays reproducible.

Lockstep: a daemon's :class:`~planner.peers.wire.TickAck` names the newest State, twist and
Plan it published, and its neighbours wait for those before their next tick.  The ack is
rewritten here to name the newest ones actually *put* (a message withheld by a fault is
not waited for, as nothing would wait for it on hardware).  Held (delayed) messages go out
at the end of the first tick at or after their release time, before the ack.
"""

from __future__ import annotations

import collections
import threading

import numpy as np

from planner.peers.wire import Kind, Plan, TickAck

__all__ = ["FaultyPeerBus"]


def _order(msg) -> float:
    return float(msg.seq) if isinstance(msg, Plan) else float(msg.t_s)


class FaultyPeerBus:
    """Wraps an open-able :class:`PeerBus` (everything but the publish calls is delegated).

    Parameters
    ----------
    bus : the real bus
    faults : :class:`planner.fault_injection.ZenohFaultSpec` (at most one per key and time)
    clock : the daemon's clock (``now_s()``: fault windows and delays)
    vehicle_id : for the generators' seeds
    """

    def __init__(self, bus, faults, clock, vehicle_id: int) -> None:
        self._bus = bus
        self._faults = tuple(faults)
        self._clock = clock
        self._rngs = [np.random.default_rng([f.seed, vehicle_id, k])
                      for k, f in enumerate(self._faults)]
        self._lock = threading.RLock()
        self._held: list[tuple[float, int, Kind, object]] = []     # (release t, n, kind, msg)
        self._n = 0
        self._reorder: dict[Kind, object] = {}
        self._last_put: dict[Kind, float] = {}
        self._counts: collections.Counter[str] = collections.Counter()
        self._send = {Kind.PLAN: bus.publish_plan, Kind.STATE: bus.publish_state,
                      Kind.TWIST: bus.publish_twist, Kind.STATUS: bus.publish_status}

    def __getattr__(self, name):
        return getattr(self._bus, name)

    # ------------------------------------------------------------------ publishing
    def publish_plan(self, msg) -> None:
        self._offer(Kind.PLAN, msg)

    def publish_state(self, msg) -> None:
        self._offer(Kind.STATE, msg)

    def publish_twist(self, msg) -> None:
        self._offer(Kind.TWIST, msg)

    def publish_status(self, msg) -> None:
        self._offer(Kind.STATUS, msg)

    def publish_tick(self, ack: TickAck) -> None:
        """Release what is due, then the ack, naming only what was put."""
        with self._lock:
            self._release(self._clock.now_s())
            st = self._last_put.get(Kind.STATE, -1.0)
            tw = self._last_put.get(Kind.TWIST, -1.0)
            pl = int(self._last_put.get(Kind.PLAN, 0))
            if ack.state_t_s > st or ack.twist_t_s > tw or ack.plan_seq > pl:
                self._counts["fault.tick.rewritten"] += 1
                ack = TickAck(ack.vehicle_id, ack.step, ack.t_s, min(ack.state_t_s, st),
                              min(ack.twist_t_s, tw), min(ack.plan_seq, pl))
        self._bus.publish_tick(ack)

    def _put(self, kind: Kind, msg) -> None:
        self._send[kind](msg)          # raises on failure: the daemon counts it
        self._last_put[kind] = max(self._last_put.get(kind, -1.0), _order(msg))

    def _offer(self, kind: Kind, msg) -> None:
        with self._lock:
            now = self._clock.now_s()
            self._release(now)
            k = next((k for k, f in enumerate(self._faults)
                      if kind.value in f.keys and f.active(now)), None)
            if k is None:
                self._put(kind, msg)
                self._flush_reordered(kind)
                return
            # what the real bus would refuse is refused now, as it would be (the daemon
            # counts it): a withheld message must be one that would have gone out
            msg.check_bounds(self._bus.limits)
            f = self._faults[k]
            name = f"fault.{kind.value}"
            self._counts[f"{name}.eligible"] += 1
            hit = bool(self._rngs[k].random() < f.share)
            if f.action == "drop" and hit:
                self._counts[f"{name}.dropped"] += 1
                return
            if f.action == "delay" and hit:
                self._counts[f"{name}.delayed"] += 1
                self._n += 1
                self._held.append((now + f.delay_s, self._n, kind, msg))
                return
            if f.action == "reorder" and hit and kind not in self._reorder:
                self._counts[f"{name}.reordered"] += 1
                self._reorder[kind] = msg      # goes out right after the next one
                return
            self._put(kind, msg)
            self._flush_reordered(kind)

    def _flush_reordered(self, kind: Kind) -> None:
        held = self._reorder.pop(kind, None)
        if held is not None:
            try:
                self._put(kind, held)
            except Exception:   # noqa: BLE001 - not the current message's failure: counted
                self._counts[f"fault.{kind.value}.release_failed"] += 1

    def _release(self, now: float) -> None:
        due = sorted(h for h in self._held if h[0] <= now + 1e-9)
        if not due:
            return
        self._held = [h for h in self._held if h[0] > now + 1e-9]
        for _, _, kind, msg in due:
            self._counts[f"fault.{kind.value}.released"] += 1
            try:
                self._put(kind, msg)
            except Exception:   # noqa: BLE001 - like a failed publish: counted
                self._counts[f"fault.{kind.value}.release_failed"] += 1

    # ------------------------------------------------------------------ reading
    def fault_counters(self) -> dict[str, int]:
        with self._lock:
            held = len(self._held) + len(self._reorder)
            out = dict(self._counts)
        out["fault.held_now"] = held
        return out

    def counters(self) -> dict[str, int]:
        return {**self._bus.counters(), **self.fault_counters()}
