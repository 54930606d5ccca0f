"""Zenoh key layout of one swarm: ``cg/<swarm>/<kind>/<vehicle_id>``.

=========================  ==========================================  ==============
key                        payload                                     publisher
=========================  ==========================================  ==============
cg/<swarm>/plan/<id>       :class:`~planner.peers.wire.Plan`           vehicle <id>
cg/<swarm>/state/<id>      :class:`~planner.peers.wire.State`          vehicle <id>
cg/<swarm>/twist/<id>      :class:`~planner.peers.wire.LeaderTwist`    the leader <id>
cg/<swarm>/range/<id>      :class:`~planner.peers.wire.Range`          radio of measurer <id>
cg/<swarm>/status/<id>     :class:`~planner.peers.wire.Status`         vehicle <id>
cg/<swarm>/clock           :class:`~planner.peers.wire.Clock`          the simulator
cg/<swarm>/alive/<id>      liveliness token (no payload)               vehicle <id>
=========================  ==========================================  ==============

``<id>`` is the decimal vehicle id, 1..65535, without leading zeros; a key whose last
chunk is anything else is rejected (``bad_key``).  ``<swarm>`` matches
``[A-Za-z0-9_-]{1,32}``, so it can never contain a Zenoh wildcard (``*``, ``**``), a
separator (``/``), a verbatim chunk (``@``) or the characters ``$ # ?`` that Zenoh
reserves; two swarms therefore share no key.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from planner.peers.wire import MAX_VEHICLE_ID, Kind

__all__ = ["PREFIX", "SWARM_NAME_MAX_LEN", "validate_swarm_name", "SwarmKeys", "parse_vehicle_id"]

PREFIX = "cg"
SWARM_NAME_MAX_LEN = 32
_SWARM_RE = re.compile(r"[A-Za-z0-9_\-]{1,%d}" % SWARM_NAME_MAX_LEN)
_ID_RE = re.compile(r"[1-9][0-9]{0,4}")
ALIVE = "alive"


def validate_swarm_name(name: object) -> str:
    """Return ``name`` if it is a valid swarm name, else raise ``ValueError`` saying why."""
    if not isinstance(name, str):
        raise ValueError(f"swarm name must be a str, got {type(name).__name__}")
    if not name:
        raise ValueError("swarm name must not be empty")
    if len(name) > SWARM_NAME_MAX_LEN:
        raise ValueError(f"swarm name {name!r} longer than {SWARM_NAME_MAX_LEN} characters")
    if not _SWARM_RE.fullmatch(name):
        bad = sorted({c for c in name if not re.fullmatch(r"[A-Za-z0-9_\-]", c)})
        raise ValueError(f"swarm name {name!r} has characters {bad!r}; allowed: letters, "
                         "digits, '_' and '-' (no '/', '*', '$', '#', '?', '@', spaces)")
    return name


def _check_id(vehicle_id: int) -> int:
    if isinstance(vehicle_id, bool) or not isinstance(vehicle_id, int) \
            or not 1 <= vehicle_id <= MAX_VEHICLE_ID:
        raise ValueError(f"vehicle id must be an int in [1, {MAX_VEHICLE_ID}], got {vehicle_id!r}")
    return vehicle_id


def parse_vehicle_id(chunk: str) -> int | None:
    """The vehicle id of a key's last chunk, or None if it is not a canonical id."""
    if not _ID_RE.fullmatch(chunk):
        return None
    v = int(chunk)
    return v if v <= MAX_VEHICLE_ID else None


@dataclass(frozen=True)
class SwarmKeys:
    """Key expressions of one swarm (validated name)."""

    swarm: str

    def __post_init__(self) -> None:
        validate_swarm_name(self.swarm)

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.swarm}"

    def key(self, kind: Kind, vehicle_id: int | None = None) -> str:
        """Concrete key of ``kind`` sent by ``vehicle_id`` (none for the clock)."""
        kind = Kind(kind)
        if kind is Kind.CLOCK:
            if vehicle_id is not None:
                raise ValueError("the clock key has no vehicle id")
            return f"{self.root}/clock"
        return f"{self.root}/{kind.value}/{_check_id(vehicle_id)}"  # type: ignore[arg-type]

    def subscription(self, kind: Kind) -> str:
        """Key expression matching every sender of ``kind`` in this swarm."""
        kind = Kind(kind)
        return f"{self.root}/clock" if kind is Kind.CLOCK else f"{self.root}/{kind.value}/*"

    def alive(self, vehicle_id: int) -> str:
        return f"{self.root}/{ALIVE}/{_check_id(vehicle_id)}"

    @property
    def alive_subscription(self) -> str:
        return f"{self.root}/{ALIVE}/*"

    def sender_of(self, key: str, kind: Kind) -> int | None:
        """Sender id encoded in ``key`` of ``kind`` (None if the key is not canonical).

        Returns 0 for the clock, which has no sender.
        """
        kind = Kind(kind)
        if kind is Kind.CLOCK:
            return 0 if key == f"{self.root}/clock" else None
        prefix = f"{self.root}/{kind.value}/"
        if not key.startswith(prefix):
            return None
        return parse_vehicle_id(key[len(prefix):])

    def alive_id_of(self, key: str) -> int | None:
        prefix = f"{self.root}/{ALIVE}/"
        return parse_vehicle_id(key[len(prefix):]) if key.startswith(prefix) else None
