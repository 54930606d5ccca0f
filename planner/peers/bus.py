"""The receiving filter (:class:`Inbox`) and the Zenoh transport (:class:`PeerBus`).

:class:`Inbox` is pure Python (no zenoh): every received payload goes through
:meth:`Inbox.offer`, which decodes, checks the key's sender, the leader, replays, counts
the outcome and keeps the latest accepted message per (kind, sender) plus a bounded FIFO of
ranges.  :class:`PeerBus` owns one zenoh.Session and feeds its subscribers into an Inbox.

Threading: Zenoh runs subscriber callbacks on its own threads.  All Inbox state is behind
one lock; user callbacks (``on_message``, ``on_join``, ``on_leave``) run on the Zenoh thread
after the lock is released, must be short, and any exception they raise is logged and
counted (``callback_errors``), never propagated into Zenoh.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Mapping

import zenoh

from planner.peers.config import zenoh_config
from planner.peers.keys import SwarmKeys
from planner.peers.wire import (DEFAULT_LIMITS, MAX_PAYLOAD_BYTES, MAX_VEHICLE_ID, Clock, Kind,
                                LeaderTwist, Limits, Message, Plan, Range, Reason, State, Status,
                                TickAck, WireError, decode, is_fresh)

__all__ = ["LEADER_ID", "KindQoS", "DEFAULT_QOS", "Inbox", "PeerBus"]

_log = logging.getLogger(__name__)

LEADER_ID = 1  # the project's convention: vehicle 1 is the leader

MessageCallback = Callable[[Message], None]
PresenceCallback = Callable[[int], None]


@dataclass(frozen=True)
class KindQoS:
    """Zenoh QoS of one message kind (applied to its publisher)."""

    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority
    express: bool


# Choices and the measurements behind them: docs/peers.md ("QoS").
DEFAULT_QOS: Mapping[Kind, KindQoS] = {
    # Setpoints and the EKF depend on these: never silently dropped (BLOCK).
    Kind.PLAN: KindQoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH, False),
    Kind.STATE: KindQoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH, True),
    Kind.TWIST: KindQoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.INTERACTIVE_HIGH, True),
    Kind.RANGE: KindQoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.DATA_HIGH, False),
    # Lockstep runs stall if a tick is lost: highest priority, no batching.
    Kind.CLOCK: KindQoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.REAL_TIME, True),
    # The daemons' per-tick acknowledgements close the lockstep barrier: same as the clock.
    Kind.TICK: KindQoS(zenoh.CongestionControl.BLOCK, zenoh.Priority.REAL_TIME, True),
    # Monitoring only: may be dropped under load, never competes with the above.
    Kind.STATUS: KindQoS(zenoh.CongestionControl.DROP, zenoh.Priority.DATA_LOW, False),
}

#: The simulator's bus (sim.runner): its radio's ranges go in the Clock's lane (REAL_TIME,
#: express), so that a step's ranges, published before the step's Clock on the same
#: session, arrive before it (one priority lane of a session is FIFO).  At DATA_HIGH the
#: express Clock could overtake a batched range under load, and the daemon's EKF then
#: refused it as too old: a seeded lockstep run differed from its twin by one range
#: (``range.rejected.too_old`` 1, session 12; docs/sitl.md).
SIMULATOR_QOS: Mapping[Kind, KindQoS] = {**DEFAULT_QOS, Kind.RANGE: DEFAULT_QOS[Kind.CLOCK]}


def _sender_of(msg: Message) -> int:
    if isinstance(msg, Clock):
        return 0
    return msg.vehicle_id


def _order_of(msg: Message) -> float:
    """What must strictly increase per (kind, sender) for a message to be new."""
    if isinstance(msg, Plan):
        return msg.seq
    if isinstance(msg, (Clock, TickAck)):
        return msg.step
    return msg.t_s


def _replay_key(msg: Message) -> tuple:
    if isinstance(msg, Range):
        return (Kind.RANGE, msg.measurer_id, msg.peer_id)
    return (msg.kind, _sender_of(msg))


class Inbox:
    """Thread-safe filter and store of received messages.

    Parameters
    ----------
    keys : the swarm's key layout (to read the sender id out of a key)
    limits : magnitude bounds for :func:`~planner.peers.wire.decode`
    leader_id : the only vehicle whose twist is accepted
    range_queue_size : capacity of the range FIFO; when full, the oldest range is dropped
        and counted as ``range.queue_overflow``
    """

    def __init__(self, keys: SwarmKeys, *, limits: Limits = DEFAULT_LIMITS,
                 leader_id: int = LEADER_ID, range_queue_size: int = 4096):
        if not 1 <= leader_id <= MAX_VEHICLE_ID:
            raise ValueError(f"leader_id must be in [1, {MAX_VEHICLE_ID}]")
        if range_queue_size < 1:
            raise ValueError("range_queue_size must be >= 1")
        self._keys = keys
        self._limits = limits
        self._leader_id = leader_id
        self._cond = threading.Condition(threading.RLock())
        self._latest: dict[tuple[Kind, int], Message] = {}
        self._last_order: dict[tuple, float] = {}
        self._ranges: collections.deque[Range] = collections.deque(maxlen=range_queue_size)
        self._counters: collections.Counter[str] = collections.Counter()
        self._alive: set[int] = set()
        self._warned: set[tuple[Kind, Reason]] = set()
        self._on_message: list[tuple[frozenset[Kind], MessageCallback]] = []
        self._on_join: list[PresenceCallback] = []
        self._on_leave: list[PresenceCallback] = []
        self._version = 0

    # ------------------------------------------------------------------ receiving
    def offer(self, kind: Kind, key: str, payload: bytes) -> Message | None:
        """Filter one received payload; return the accepted message or None (counted)."""
        kind = Kind(kind)
        try:
            msg = self._check(kind, key, payload)
        except WireError as exc:
            self.reject(kind, exc.reason, key, exc.detail)
            return None
        except Exception:  # a bug in the codec must not kill the Zenoh thread
            _log.exception("internal error decoding %s on %s", kind.value, key)
            self.count(f"{kind.value}.rejected.internal_error")
            return None
        with self._cond:
            rk = _replay_key(msg)
            order = _order_of(msg)
            last = self._last_order.get(rk)
            if last is not None and not order > last:
                stale = True
            else:
                stale = False
                self._last_order[rk] = order
                if isinstance(msg, Range):
                    if len(self._ranges) == self._ranges.maxlen:
                        self._counters["range.queue_overflow"] += 1
                    self._ranges.append(msg)
                self._latest[(msg.kind, _sender_of(msg))] = msg
                self._counters[f"{kind.value}.accepted"] += 1
                self._version += 1
                self._cond.notify_all()
                callbacks = [cb for kinds, cb in self._on_message if kind in kinds]
        if stale:
            self.reject(kind, Reason.STALE_REPLAYED, key,
                         f"order {order} not newer than last accepted {last}")
            return None
        for cb in callbacks:
            self._call(cb, msg)
        return msg

    def _check(self, kind: Kind, key: str, payload: bytes) -> Message:
        with self._cond:
            self._counters[f"{kind.value}.received"] += 1
        sender = self._keys.sender_of(key, kind)
        if sender is None:
            raise WireError(Reason.BAD_KEY, f"key {key!r} has no valid sender id")
        msg = decode(payload, self._limits)
        if msg.kind is not kind:
            raise WireError(Reason.WRONG_KIND, f"{msg.kind.value} payload on a {kind.value} key")
        if _sender_of(msg) != sender:
            raise WireError(Reason.WRONG_SENDER,
                            f"payload id {_sender_of(msg)} on key of vehicle {sender}")
        if isinstance(msg, LeaderTwist) and msg.vehicle_id != self._leader_id:
            raise WireError(Reason.NOT_LEADER,
                            f"twist from {msg.vehicle_id}, leader is {self._leader_id}")
        return msg

    def reject(self, kind: Kind, reason: Reason, key: str, detail: str) -> None:
        """Count and log one rejection (used by the transport for pre-decode checks)."""
        with self._cond:
            self._counters[f"{kind.value}.rejected.{reason.value}"] += 1
            self._version += 1
            self._cond.notify_all()
            first = (kind, reason) not in self._warned
            self._warned.add((kind, reason))
        # First of each (kind, reason) at WARNING, the rest at DEBUG: a flood cannot spam logs.
        _log.log(logging.WARNING if first else logging.DEBUG,
                 "rejected %s on %s: %s: %s", kind.value, key, reason.value, detail)

    def _call(self, cb: Callable, arg: object) -> None:
        try:
            cb(arg)
        except Exception:
            _log.exception("peer bus callback %r failed", cb)
            self.count("callback_errors")

    # ------------------------------------------------------------------ presence
    def presence(self, vehicle_id: int, alive: bool) -> None:
        """Record a liveliness change.  A vehicle that leaves has its latest plan, state,
        twist and status dropped and its replay history reset (a restarted daemon starts
        its sequence numbers again)."""
        with self._cond:
            changed = (vehicle_id not in self._alive) if alive else (vehicle_id in self._alive)
            if not changed:
                return
            if alive:
                self._alive.add(vehicle_id)
                self._counters["presence.joined"] += 1
                callbacks = list(self._on_join)
            else:
                self._alive.discard(vehicle_id)
                self._counters["presence.left"] += 1
                for k in [k for k in self._latest if k[1] == vehicle_id and k[0] is not Kind.CLOCK]:
                    del self._latest[k]
                for k in [k for k in self._last_order
                          if k[0] is not Kind.CLOCK and k[1] == vehicle_id]:
                    del self._last_order[k]
                callbacks = list(self._on_leave)
            self._version += 1
            self._cond.notify_all()
        for cb in callbacks:
            self._call(cb, vehicle_id)

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to counter ``name`` (wakes :meth:`wait_until`)."""
        with self._cond:
            self._counters[name] += n
            self._version += 1
            self._cond.notify_all()

    # ------------------------------------------------------------------ reading
    def latest(self, kind: Kind, sender: int = 0) -> Message | None:
        """Latest accepted message of ``kind`` from ``sender`` (0 for the clock), or None."""
        with self._cond:
            return self._latest.get((Kind(kind), sender))

    def latest_of(self, kind: Kind) -> dict[int, Message]:
        """Latest accepted message of ``kind`` per sender."""
        kind = Kind(kind)
        with self._cond:
            return {s: m for (k, s), m in self._latest.items() if k is kind}

    def latest_fresh(self, kind: Kind, now_s: float, max_age_s: float,
                     max_lead_s: float | None = None) -> dict[int, Message]:
        """Latest accepted message of ``kind`` per sender, keeping only those that
        :func:`~planner.peers.wire.is_fresh` accepts at ``now_s`` (the receiver's clock)."""
        return {s: m for s, m in self.latest_of(kind).items()
                if is_fresh(m, now_s, max_age_s, max_lead_s)}

    def drain_ranges(self, max_count: int | None = None) -> list[Range]:
        """Remove and return queued ranges, oldest first."""
        with self._cond:
            n = len(self._ranges) if max_count is None else min(max_count, len(self._ranges))
            return [self._ranges.popleft() for _ in range(n)]

    def counters(self) -> dict[str, int]:
        """Snapshot: ``<kind>.received``, ``<kind>.accepted``, ``<kind>.rejected.<reason>``,
        ``range.queue_overflow``, ``presence.joined/left``, ``callback_errors``, and the
        transport's ``<kind>.published`` / ``<kind>.publish_failed``."""
        with self._cond:
            return dict(sorted(self._counters.items()))

    def alive(self) -> frozenset[int]:
        """Ids whose liveliness token is currently present."""
        with self._cond:
            return frozenset(self._alive)

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Block until ``predicate()`` is true (re-evaluated after every accepted or rejected
        message, counter change and presence change) or ``timeout_s`` elapses; return the predicate's last value."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if predicate():
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self._cond.wait(remaining)

    def on_message(self, callback: MessageCallback, kinds: Iterable[Kind] | None = None) -> None:
        """Call ``callback(msg)`` for every accepted message of ``kinds`` (default all)."""
        ks = frozenset(Kind) if kinds is None else frozenset(Kind(k) for k in kinds)
        with self._cond:
            self._on_message.append((ks, callback))

    def on_presence(self, on_join: PresenceCallback | None = None,
                    on_leave: PresenceCallback | None = None) -> None:
        """Call ``on_join(id)`` / ``on_leave(id)`` when a liveliness token appears / vanishes."""
        with self._cond:
            if on_join is not None:
                self._on_join.append(on_join)
            if on_leave is not None:
                self._on_leave.append(on_leave)


class PeerBus:
    """One vehicle's (or an observer's) connection to its swarm over Zenoh.

    Parameters
    ----------
    swarm : swarm name (validated, see :mod:`planner.peers.keys`)
    vehicle_id : this vehicle's id; it declares the liveliness token ``cg/<swarm>/alive/<id>``
        and may publish only its own plan/state/twist/status/ranges.  None for an observer
        or a non-vehicle publisher (the simulator's clock, a radio publishing ranges of
        every vehicle): no token, and ranges of any measurer may be published.
    limits : bounds applied to received and to published messages
    leader_id : the vehicle whose twist is accepted (default 1)
    range_queue_size : capacity of the received-range FIFO
    qos : QoS per kind (default :data:`DEFAULT_QOS`)
    kinds : kinds to subscribe to (default all)

    No I/O happens until :meth:`open`; use as a context manager or call :meth:`close`.
    """

    def __init__(self, swarm: str, vehicle_id: int | None = None, *,
                 limits: Limits = DEFAULT_LIMITS, leader_id: int = LEADER_ID,
                 range_queue_size: int = 4096, qos: Mapping[Kind, KindQoS] = DEFAULT_QOS,
                 kinds: Iterable[Kind] | None = None):
        self.keys = SwarmKeys(swarm)
        if vehicle_id is not None and (isinstance(vehicle_id, bool) or not isinstance(vehicle_id, int)
                                       or not 1 <= vehicle_id <= MAX_VEHICLE_ID):
            raise ValueError(f"vehicle_id must be None or an int in [1, {MAX_VEHICLE_ID}]")
        missing = set(Kind) - set(qos)
        if missing:
            raise ValueError(f"qos lacks kinds {sorted(k.value for k in missing)}")
        self.vehicle_id = vehicle_id
        self.leader_id = leader_id
        self.limits = limits
        self.inbox = Inbox(self.keys, limits=limits, leader_id=leader_id,
                           range_queue_size=range_queue_size)
        self._qos = dict(qos)
        self._kinds = frozenset(Kind) if kinds is None else frozenset(Kind(k) for k in kinds)
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list = []
        self._token = None
        self._lock = threading.Lock()
        self._rx_filter: Callable[[Kind, str, bytes, Callable], None] | None = None

    def set_receive_filter(self, fn: Callable[[Kind, str, bytes, Callable], None]) -> None:
        """Test only (``cg-planner run --test-fault zenoh-drop:...,from=I``,
        :class:`planner.peers.faulty.ReceiveDropFilter`): every payload that arrives goes
        to ``fn(kind, key, payload, offer)`` instead of straight to the Inbox; ``fn`` calls
        ``offer(kind, key, payload)`` (:meth:`Inbox.offer`) for what it lets through, zero
        or more times.  Call before :meth:`open`."""
        if self._session is not None:
            raise RuntimeError("set the receive filter before open()")
        self._rx_filter = fn

    # ------------------------------------------------------------------ lifecycle
    def open(self, config: zenoh.Config | None = None) -> "PeerBus":
        """Open the Zenoh session (embedded default config if None), subscribe, declare the
        liveliness token.  Returns self."""
        if self._session is not None:
            raise RuntimeError("PeerBus is already open")
        session = zenoh.open(config if config is not None else zenoh_config())
        try:
            remote = zenoh.Locality.REMOTE  # never receive our own publications
            for kind in self._kinds:
                self._subscribers.append(session.declare_subscriber(
                    self.keys.subscription(kind), self._make_handler(kind), allowed_origin=remote))
            self._subscribers.append(session.liveliness().declare_subscriber(
                self.keys.alive_subscription, self._on_liveliness, history=True))
            if self.vehicle_id is not None:
                self._token = session.liveliness().declare_token(self.keys.alive(self.vehicle_id))
        except Exception:
            session.close()
            self._subscribers.clear()
            raise
        self._session = session
        _log.info("peer bus open: swarm %s, vehicle %s, zid %s", self.keys.swarm,
                  self.vehicle_id, session.zid())
        return self

    def close(self) -> None:
        """Withdraw the token, undeclare everything and close the session (idempotent)."""
        session, self._session = self._session, None
        if session is None:
            return
        try:
            if self._token is not None:
                self._token.undeclare()
            for pub in self._publishers.values():
                pub.undeclare()
            for sub in self._subscribers:
                sub.undeclare()
        finally:
            self._token = None
            self._publishers.clear()
            self._subscribers.clear()
            session.close()
        _log.info("peer bus closed: swarm %s, vehicle %s", self.keys.swarm, self.vehicle_id)

    def __enter__(self) -> "PeerBus":
        if self._session is None:
            self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._session is not None

    @property
    def session(self) -> zenoh.Session:
        """The underlying session (for diagnostics; publish through the methods below)."""
        if self._session is None:
            raise RuntimeError("PeerBus is not open")
        return self._session

    # ------------------------------------------------------------------ receiving glue
    def _make_handler(self, kind: Kind) -> Callable[[zenoh.Sample], None]:
        def handler(sample: zenoh.Sample) -> None:
            try:
                if sample.kind != zenoh.SampleKind.PUT:
                    self.inbox.count(f"{kind.value}.ignored_delete")
                    return
                key = str(sample.key_expr)
                if len(sample.payload) > MAX_PAYLOAD_BYTES:  # don't even copy it
                    self.inbox.count(f"{kind.value}.received")
                    self.inbox.reject(kind, Reason.OVERSIZED, key,
                                      f"{len(sample.payload)} B > {MAX_PAYLOAD_BYTES} B")
                    return
                payload = sample.payload.to_bytes()
            except Exception:
                _log.exception("could not read a %s sample", kind.value)
                self.inbox.count(f"{kind.value}.rejected.internal_error")
                return
            rx_filter = self._rx_filter
            if rx_filter is None:
                self.inbox.offer(kind, key, payload)
                return
            try:
                rx_filter(kind, key, payload, self.inbox.offer)
            except Exception:  # a bug in the test-only filter must not kill the Zenoh thread
                _log.exception("receive filter failed on a %s sample", kind.value)
                self.inbox.count("fault.rx.internal_error")
        return handler

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        try:
            key = str(sample.key_expr)
            vid = self.keys.alive_id_of(key)
            if vid is None:
                self.inbox.count("alive.rejected.bad_key")
                _log.debug("liveliness token with bad key %s", key)
                return
            self.inbox.presence(vid, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            _log.exception("liveliness handler failed")
            self.inbox.count("alive.rejected.internal_error")

    # ------------------------------------------------------------------ publishing
    def _publisher(self, key: str, kind: Kind) -> zenoh.Publisher:
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                q = self._qos[kind]
                pub = self.session.declare_publisher(
                    key, congestion_control=q.congestion_control, priority=q.priority,
                    express=q.express)
                self._publishers[key] = pub
            return pub

    def _publish(self, msg: Message, sender: int | None) -> None:
        msg.check_bounds(self.limits)  # never send what a peer with our limits would reject
        key = self.keys.key(msg.kind, sender)
        try:
            self._publisher(key, msg.kind).put(msg.encode())
        except Exception:
            self.inbox.count(f"{msg.kind.value}.publish_failed")
            raise
        self.inbox.count(f"{msg.kind.value}.published")

    def _own(self, msg: Message, what: str) -> int:
        if self.vehicle_id is None or msg.vehicle_id != self.vehicle_id:
            raise ValueError(f"{what} of vehicle {msg.vehicle_id} cannot be published by "
                             f"bus of vehicle {self.vehicle_id}")
        return msg.vehicle_id

    def publish_plan(self, plan: Plan) -> None:
        """Publish this vehicle's plan on ``cg/<swarm>/plan/<id>``."""
        self._publish(plan, self._own(plan, "plan"))

    def publish_state(self, state: State) -> None:
        """Publish this vehicle's EKF estimate on ``cg/<swarm>/state/<id>``."""
        self._publish(state, self._own(state, "state"))

    def publish_twist(self, twist: LeaderTwist) -> None:
        """Publish the leader's twist on ``cg/<swarm>/twist/<id>`` (leader only)."""
        sender = self._own(twist, "twist")
        if sender != self.leader_id:
            raise ValueError(f"vehicle {sender} is not the leader ({self.leader_id})")
        self._publish(twist, sender)

    def publish_range(self, rng: Range) -> None:
        """Publish a range on ``cg/<swarm>/range/<measurer>`` (own measurer, or any if the
        bus has no vehicle id, e.g. a simulated radio)."""
        if self.vehicle_id is not None and rng.measurer_id != self.vehicle_id:
            raise ValueError(f"range measured by {rng.measurer_id} cannot be published by "
                             f"bus of vehicle {self.vehicle_id}")
        self._publish(rng, rng.measurer_id)

    def publish_status(self, status: Status) -> None:
        """Publish this vehicle's status on ``cg/<swarm>/status/<id>``."""
        self._publish(status, self._own(status, "status"))

    def publish_clock(self, clock: Clock) -> None:
        """Publish the simulation clock on ``cg/<swarm>/clock``."""
        self._publish(clock, None)

    def publish_tick(self, tick: TickAck) -> None:
        """Publish this vehicle's lockstep tick acknowledgement on ``cg/<swarm>/tick/<id>``."""
        self._publish(tick, self._own(tick, "tick"))

    # ------------------------------------------------------------------ reading (delegates)
    def latest_plan(self, vehicle_id: int) -> Plan | None:
        return self.inbox.latest(Kind.PLAN, vehicle_id)  # type: ignore[return-value]

    def latest_plans(self) -> dict[int, Plan]:
        return self.inbox.latest_of(Kind.PLAN)  # type: ignore[return-value]

    def latest_state(self, vehicle_id: int) -> State | None:
        return self.inbox.latest(Kind.STATE, vehicle_id)  # type: ignore[return-value]

    def latest_states(self) -> dict[int, State]:
        return self.inbox.latest_of(Kind.STATE)  # type: ignore[return-value]

    def latest_twist(self) -> LeaderTwist | None:
        return self.inbox.latest(Kind.TWIST, self.leader_id)  # type: ignore[return-value]

    def latest_statuses(self) -> dict[int, Status]:
        return self.inbox.latest_of(Kind.STATUS)  # type: ignore[return-value]

    def latest_clock(self) -> Clock | None:
        return self.inbox.latest(Kind.CLOCK, 0)  # type: ignore[return-value]

    def latest_ticks(self) -> dict[int, TickAck]:
        return self.inbox.latest_of(Kind.TICK)  # type: ignore[return-value]

    def latest_fresh(self, kind: Kind, now_s: float, max_age_s: float,
                     max_lead_s: float | None = None) -> dict[int, Message]:
        """Latest message of ``kind`` per sender, fresh at ``now_s`` (see ``is_fresh``)."""
        return self.inbox.latest_fresh(kind, now_s, max_age_s, max_lead_s)

    def drain_ranges(self, max_count: int | None = None) -> list[Range]:
        return self.inbox.drain_ranges(max_count)

    def counters(self) -> dict[str, int]:
        return self.inbox.counters()

    def alive(self) -> frozenset[int]:
        return self.inbox.alive()

    def wait_until(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        return self.inbox.wait_until(predicate, timeout_s)

    def on_message(self, callback: MessageCallback, kinds: Iterable[Kind] | None = None) -> None:
        self.inbox.on_message(callback, kinds)

    def on_presence(self, on_join: PresenceCallback | None = None,
                    on_leave: PresenceCallback | None = None) -> None:
        self.inbox.on_presence(on_join, on_leave)
