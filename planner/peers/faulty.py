"""Test-only: a :class:`~planner.peers.bus.PeerBus` whose publications are dropped,
delayed or reordered (``cg-planner run --test-fault zenoh-...``; docs/sitl.md "Faults"),
and a receive filter that drops what one daemon receives from chosen senders
(``zenoh-drop:...,from=I``: :class:`ReceiveDropFilter`, at the end of this module).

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

import bisect
import collections
import threading

import numpy as np

from planner.peers.keys import SwarmKeys
from planner.peers.wire import (DEFAULT_LIMITS, Kind, Limits, Plan, TickAck, WireError, decode,
                                message_time_s)

__all__ = ["FaultyPeerBus", "ReceiveDropFilter", "RECEIVE_KINDS"]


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


# ---------------------------------------------------------------------------- receive side
#: the kinds a receive-side fault may drop, in the order that seeds their generators
RECEIVE_KINDS = (Kind.PLAN, Kind.STATE, Kind.TWIST, Kind.STATUS)
#: lockstep acknowledgements held per sender before the oldest goes out unchecked
MAX_HELD_ACKS = 256
#: accepted orders remembered per (sender, kind), to rewrite an acknowledgement
_DELIVERED_KEPT = 512


class ReceiveDropFilter:
    """Drops a share of what one daemon *receives* from chosen senders (a per-link loss);
    install with :meth:`planner.peers.bus.PeerBus.set_receive_filter` before ``open``.

    Each fault is a :class:`planner.fault_injection.ZenohFaultSpec` with ``action`` drop and
    ``from_ids`` set.  A payload on key ``cg/<swarm>/<kind>/<j>`` with ``j`` in a fault's
    ``from_ids`` and ``kind`` in its ``keys`` is *eligible* if it decodes to a message of
    that kind and sender whose own time (a Plan's ``t_start_s``, otherwise ``t_s``) is in
    the fault's window; it is then dropped with probability ``share``: it never reaches
    the Inbox (not counted as received, refused or accepted, not delivered to any
    callback) and is counted as ``<kind>.dropped_on_receive`` and
    ``fault.rx.<kind>.dropped.<j>`` (eligible: ``fault.rx.<kind>.eligible.<j>``).
    Everything else goes to the Inbox unchanged, which applies its receipt rules as
    always (a payload that does not decode is never eligible: the Inbox refuses it).

    Draws: one generator per (fault k, sender j, kind), ``numpy.random.default_rng([seed,
    receiver id, k, j, RECEIVE_KINDS.index(kind)])``, one draw per eligible message in
    arrival order.  One publisher's messages on one key arrive in publication order, and
    the window is on the message's own time, so a seeded lockstep run drops the same
    messages every time.

    Lockstep: a neighbour's :class:`TickAck` names the newest State, twist and Plan it put,
    and the daemon waits for those before its next tick.  A TickAck from a watched sender
    is held here until every message of a watched kind it names has arrived (an ack can
    overtake them: it has a higher priority; ``fault.rx.tick.held`` counts the acks that
    had to wait), then goes to the Inbox naming, instead of a
    message dropped here, the newest one of that kind the Inbox accepted before it
    (``fault.rx.tick.rewritten``): the daemon never waits for a message it cannot get.
    More than :data:`MAX_HELD_ACKS` held from one sender: the oldest goes out unchecked
    (``fault.rx.tick.released_unchecked``).  When a sender's liveliness token goes, its
    held acks are discarded (``fault.rx.tick.discarded``) and its history is reset (a
    restarted sender starts its sequence again), as the Inbox does.
    """

    def __init__(self, faults, vehicle_id: int, keys: SwarmKeys, count,
                 limits: Limits = DEFAULT_LIMITS) -> None:
        self._faults = tuple(faults)
        bad = [f for f in self._faults if f.action != "drop" or not f.from_ids]
        if bad:
            raise ValueError(f"receive-side faults are zenoh-drop with from=, got {bad}")
        if vehicle_id in {j for f in self._faults for j in f.from_ids}:
            raise ValueError(f"vehicle {vehicle_id} receives nothing from itself: from= "
                             f"must name other vehicles")
        self._vid = vehicle_id
        self._keys = keys
        self._limits = limits
        self._count = count                  # counter sink: Inbox.count(name, n=1)
        self._watched: dict[int, set[Kind]] = {}
        for f in self._faults:
            for j in f.from_ids:
                self._watched.setdefault(j, set()).update(Kind(k) for k in f.keys)
        self._rngs: dict[tuple[int, int, Kind], np.random.Generator] = {}
        self._lock = threading.RLock()
        self._seen: dict[tuple[int, Kind], float] = {}
        self._delivered: dict[tuple[int, Kind], list[float]] = {}
        self._held: dict[int, collections.deque] = {}

    def install(self, bus) -> "ReceiveDropFilter":
        """Hook into ``bus`` (a :class:`PeerBus`, not yet open)."""
        bus.set_receive_filter(self)
        bus.on_presence(on_leave=self._on_leave)
        return self

    # ------------------------------------------------------------------ the filter
    def __call__(self, kind: Kind, key: str, payload: bytes, offer) -> None:
        with self._lock:
            sender = self._keys.sender_of(key, kind)
            kinds = self._watched.get(sender) if sender is not None else None
            if not kinds:
                offer(kind, key, payload)
                return
            if kind is Kind.TICK:
                self._on_tick(sender, key, payload, offer)
                return
            if kind not in kinds:
                offer(kind, key, payload)
                return
            try:
                msg = decode(payload, self._limits)
            except WireError:
                offer(kind, key, payload)       # the Inbox refuses and counts it
                return
            if msg.kind is not kind or msg.vehicle_id != sender:
                offer(kind, key, payload)
                return
            order = float(msg.seq) if isinstance(msg, Plan) else float(msg.t_s)
            if self._drop(kind, sender, message_time_s(msg)):
                self._count(f"{kind.value}.dropped_on_receive")
                self._count(f"fault.rx.{kind.value}.dropped.{sender}")
            elif offer(kind, key, payload) is not None:
                got = self._delivered.setdefault((sender, kind), [])
                bisect.insort(got, order)
                del got[:-_DELIVERED_KEPT]
            sk = (sender, kind)
            self._seen[sk] = max(self._seen.get(sk, -np.inf), order)
            self._release(sender, offer)

    def _drop(self, kind: Kind, sender: int, t_s: float) -> bool:
        for k, f in enumerate(self._faults):
            if sender in f.from_ids and kind.value in f.keys and f.active(t_s):
                self._count(f"fault.rx.{kind.value}.eligible.{sender}")
                rng = self._rngs.get((k, sender, kind))
                if rng is None:
                    rng = self._rngs[(k, sender, kind)] = np.random.default_rng(
                        [f.seed, self._vid, k, sender, RECEIVE_KINDS.index(kind)])
                return bool(rng.random() < f.share)
        return False

    # ------------------------------------------------------------------ lockstep acks
    def _on_tick(self, sender: int, key: str, payload: bytes, offer) -> None:
        try:
            ack = decode(payload, self._limits)
        except WireError:
            offer(Kind.TICK, key, payload)
            return
        if not isinstance(ack, TickAck) or ack.vehicle_id != sender:
            offer(Kind.TICK, key, payload)
            return
        held = self._held.setdefault(sender, collections.deque())
        held.append((key, payload, ack))
        self._release(sender, offer)
        if held and held[-1][2] is ack:
            self._count("fault.rx.tick.held")      # it waits for a message it names
        if len(held) > MAX_HELD_ACKS:
            key0, payload0, _ = held.popleft()
            self._count("fault.rx.tick.released_unchecked")
            offer(Kind.TICK, key0, payload0)
            self._release(sender, offer)

    def _fenced(self, sender: int, ack: TickAck) -> TickAck | None:
        """``ack`` as it may go to the Inbox, or None while a message it names may still
        arrive."""
        kinds = self._watched.get(sender, set())
        named = {Kind.STATE: ack.state_t_s, Kind.TWIST: ack.twist_t_s,
                 Kind.PLAN: float(ack.plan_seq)}
        out = dict(named)
        for kind, x in named.items():
            names_none = x <= 0 if kind is Kind.PLAN else x < 0
            if kind not in kinds or names_none:
                continue
            if self._seen.get((sender, kind), -np.inf) < x:
                return None
            got = self._delivered.get((sender, kind), [])
            i = bisect.bisect_right(got, x)
            if not (i and got[i - 1] == x):      # not accepted here: name the one before
                out[kind] = got[i - 1] if i else (0.0 if kind is Kind.PLAN else -1.0)
        if out == named:
            return ack
        self._count("fault.rx.tick.rewritten")
        return TickAck(ack.vehicle_id, ack.step, ack.t_s, out[Kind.STATE], out[Kind.TWIST],
                       int(out[Kind.PLAN]))

    def _release(self, sender: int, offer) -> None:
        held = self._held.get(sender)
        while held:
            key, payload, ack = held[0]
            out = self._fenced(sender, ack)
            if out is None:
                return
            held.popleft()
            offer(Kind.TICK, key, payload if out is ack else out.encode())

    def _on_leave(self, vehicle_id: int) -> None:
        with self._lock:
            held = self._held.pop(vehicle_id, None)
            if held:
                self._count("fault.rx.tick.discarded", len(held))
            for d in (self._seen, self._delivered):
                for k in [k for k in d if k[0] == vehicle_id]:
                    del d[k]

    def held_now(self) -> int:
        """Acknowledgements held at this moment (all senders)."""
        with self._lock:
            return sum(len(h) for h in self._held.values())
