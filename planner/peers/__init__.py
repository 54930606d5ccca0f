"""planner.peers: the wire schema of what vehicles exchange, and its Zenoh transport.

An I/O adapter (numpy + zenoh only; it imports none of the pure-math modules).  Full
description, sizes, QoS measurements and config examples: ``docs/peers.md``.

Public API
----------
Schema (:mod:`planner.peers.wire`, pure, no zenoh)::

    Plan(vehicle_id, seq, t_start_s, duration_s, control_points (4, N), x_hat (4,), P (4, 4),
         degree=3)                    .knots_s() .t_end_s .is_valid_at(t_s)
    State(vehicle_id, t_s, x_hat (4,), P (4, 4))
    LeaderTwist(vehicle_id, t_s, v_body_flu_m_s (3,), yaw_rate_rad_s)
    Range(measurer_id, peer_id, t_s, distance_m, variance_m2)
    Status(vehicle_id, t_s, mode: Mode, health: Health = NONE, last_solve_duration_s = 0.0,
           neighbour_ids = (), counters = {})
    Clock(t_s, step)
    TickAck(vehicle_id, step, t_s, state_t_s=-1, twist_t_s=-1, plan_seq=0)   # lockstep barrier
    msg.encode() -> bytes;  Cls.decode(data, limits=DEFAULT_LIMITS) -> Cls
    decode(data, limits=DEFAULT_LIMITS) -> Message   # any kind
    msg.check_bounds(limits)                         # WireError(out_of_bounds)
    WireError(ValueError) .reason: Reason .detail: str
    Limits(...) frozen, DEFAULT_LIMITS; Kind, Mode, Health, Reason enums
    is_fresh(msg, now_s, max_age_s, max_lead_s=None) -> bool; message_time_s(msg) -> float
    SCHEMA_VERSION, MAX_PAYLOAD_BYTES, plan_size_bytes(n)

Keys (:mod:`planner.peers.keys`)::

    SwarmKeys(swarm).key(kind, vehicle_id) / .subscription(kind) / .alive(id)
    validate_swarm_name(name) -> name   # ValueError

Config (:mod:`planner.peers.config`)::

    zenoh_config(*, config_file=None, mode=None, listen=None, connect=None,
                 multicast_scouting=None) -> zenoh.Config   # ConfigError(ValueError)

Transport (:mod:`planner.peers.bus`)::

    bus = PeerBus(swarm, vehicle_id=None, *, limits=DEFAULT_LIMITS, leader_id=1,
                  range_queue_size=4096, qos=DEFAULT_QOS, kinds=None)
    bus.open(config=None) -> bus; bus.close(); with PeerBus(...) as bus: ...
    bus.publish_plan / publish_state / publish_twist / publish_range / publish_status /
        publish_clock(msg) / publish_tick(msg)            # ValueError if not ours, WireError if out of limits
    bus.latest_plan(id) / latest_plans() / latest_state(id) / latest_states() /
        latest_twist() / latest_statuses() / latest_clock() / latest_ticks() /
        drain_ranges(max_count=None)
    bus.latest_fresh(kind, now_s, max_age_s, max_lead_s=None) -> dict[int, Message]
    bus.counters() -> dict[str, int]; bus.alive() -> frozenset[int]
    bus.on_message(cb, kinds=None); bus.on_presence(on_join=None, on_leave=None)
    bus.wait_until(predicate, timeout_s) -> bool

Receipt rules (all rejections counted as ``<kind>.rejected.<reason>``, never delivered):
decode errors (see :class:`Reason`), a key whose id differs from the payload's
(``wrong_sender``), a twist not from the leader (``not_leader``), and per sender a plan
whose ``seq`` (state/twist/status/range: ``t_s``, range per (measurer, peer); clock:
``step``) is not strictly newer than the last accepted (``stale_replayed``).  Age is the
receiver's call: ``is_fresh(msg, clock.now_s(), max_age_s)``.
"""

from planner.peers.bus import DEFAULT_QOS, LEADER_ID, SIMULATOR_QOS, Inbox, KindQoS, PeerBus
from planner.peers.config import ConfigError, validate_endpoint, zenoh_config
from planner.peers.keys import SwarmKeys, validate_swarm_name
from planner.peers.wire import (DEFAULT_LIMITS, MAX_PAYLOAD_BYTES, SCHEMA_VERSION, Clock, Health,
                                Kind, LeaderTwist, Limits, Message, Mode, Plan, Range, Reason,
                                State, Status, TickAck, WireError, decode, is_fresh,
                                message_time_s, plan_size_bytes)

__all__ = [
    "DEFAULT_QOS", "LEADER_ID", "SIMULATOR_QOS", "Inbox", "KindQoS", "PeerBus",
    "ConfigError", "validate_endpoint", "zenoh_config",
    "SwarmKeys", "validate_swarm_name",
    "DEFAULT_LIMITS", "MAX_PAYLOAD_BYTES", "SCHEMA_VERSION", "Clock", "Health", "Kind",
    "LeaderTwist", "Limits", "Message", "Mode", "Plan", "Range", "Reason", "State", "Status",
    "TickAck", "WireError", "decode", "is_fresh", "message_time_s", "plan_size_bytes",
]
