"""Test-only fault injection inside a daemon (``cg-planner run --test-fault SPEC``).

**For SITL tests only** (``cg-sim run --fault``, docs/sitl.md "Faults"): a daemon given
``--test-fault`` misbehaves on purpose.  Nothing here is used unless that option is given.

Daemon-side SPECs (times in the daemon's clock, which is mission time in lockstep runs;
``for`` omitted: to the end)::

    zenoh-drop:share=P,keys=K[|K...][,at=T,for=D][,seed=S]
    zenoh-drop:share=P,keys=K[|K...],from=I[|I...][,at=T,for=D][,seed=S]
    zenoh-delay:delay=S[,share=P],keys=K[|K...][,at=T,for=D][,seed=S]
    zenoh-reorder:share=P,keys=K[|K...][,at=T,for=D][,seed=S]
    solver-slow:delay=S[,at=T,for=D]
    solver-fail[:at=T,for=D]

K is one of ``plan``, ``state``, ``twist``, ``status``: what this daemon *publishes* is
dropped, delayed or reordered (:class:`planner.peers.faulty.FaultyPeerBus`).  With
``from=I|...`` (``zenoh-drop`` only) the fault is on this daemon's *receive* path instead:
what it receives on keys K from vehicles I is dropped before its receive filter sees it,
while every other receiver gets it (:class:`planner.peers.faulty.ReceiveDropFilter`; the
window [T, T + D) applies to the message's own time, a Plan's start or a t_s).  Solver
faults act on the jobs whose start time t0 is in [T, T + D) (:class:`FaultySolverWorker`).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

from planner.daemon import SolverWorker
from planner.optimize import PlanResult, SolveStatus

__all__ = ["ZENOH_KEYS", "ZenohFaultSpec", "SolverFaultSpec", "parse_daemon_fault",
           "daemon_fault_spec", "FaultySolverWorker"]

#: the message kinds a Zenoh fault may act on (the lockstep bookkeeping, clock and tick,
#: is the simulation's, not the vehicle's traffic; ranges come from the radio)
ZENOH_KEYS = ("plan", "state", "twist", "status")


@dataclass(frozen=True)
class ZenohFaultSpec:
    action: str                      # drop | delay | reorder
    keys: tuple[str, ...]
    share: float = 1.0
    delay_s: float = 0.0
    at_s: float = 0.0
    for_s: float = math.inf
    seed: int = 0
    #: receive side (drop only): the senders whose messages this daemon loses; () = the
    #: publish side (what this daemon puts is withheld from every receiver)
    from_ids: tuple[int, ...] = ()

    @property
    def kind(self) -> str:
        return f"zenoh-{self.action}"

    @property
    def receive_side(self) -> bool:
        return bool(self.from_ids)

    def active(self, t_s: float) -> bool:
        return self.at_s - 1e-9 <= t_s < self.at_s + self.for_s - 1e-9


@dataclass(frozen=True)
class SolverFaultSpec:
    action: str                      # slow | fail
    delay_s: float = 0.0
    at_s: float = 0.0
    for_s: float = math.inf

    @property
    def kind(self) -> str:
        return f"solver-{self.action}"

    def active(self, t_s: float) -> bool:
        return self.at_s - 1e-9 <= t_s < self.at_s + self.for_s - 1e-9


_DAEMON_KEYS = {
    "zenoh-drop": ({"share", "keys"}, {"at", "for", "seed", "from"}),
    # from= on delay / reorder: refused by parse_from with the reason (drop only)
    "zenoh-delay": ({"delay", "keys"}, {"share", "at", "for", "seed", "from"}),
    "zenoh-reorder": ({"share", "keys"}, {"at", "for", "seed", "from"}),
    "solver-slow": ({"delay"}, {"at", "for"}),
    "solver-fail": (set(), {"at", "for"}),
}


def split_spec(text: str, table: dict) -> tuple[str, dict[str, str]]:
    """``KIND:key=value,...`` -> (kind, {key: value}) checked against ``table`` (kind ->
    (required keys, optional keys)); ValueError with a clear message."""
    kind, sep, rest = text.strip().partition(":")
    if kind not in table:
        raise ValueError(f"unknown fault kind {kind!r} in {text!r}; kinds: {', '.join(table)}")
    need, optional = table[kind]
    kv: dict[str, str] = {}
    if sep and rest:
        for item in rest.split(","):
            key, eq, value = item.partition("=")
            key = key.strip()
            if not eq or not key or not value.strip():
                raise ValueError(f"{text!r}: expected key=value, got {item!r}")
            if key in kv:
                raise ValueError(f"{text!r}: {key} given twice")
            kv[key] = value.strip()
    elif need:
        raise ValueError(f"{text!r}: expected {kind}:key=value,...")
    missing = need - kv.keys()
    if missing:
        raise ValueError(f"{text!r}: {kind} needs {', '.join(sorted(missing))}")
    extra = kv.keys() - need - optional
    if extra:
        raise ValueError(f"{text!r}: {kind} takes no {', '.join(sorted(extra))} "
                         f"(keys: {', '.join(sorted(need | optional)) or 'none'})")
    return kind, kv


def number(text: str, kv: dict, key: str, lo: float = 0.0, lo_open: bool = False,
           hi: float | None = None) -> float:
    try:
        v = float(kv[key])
    except ValueError:
        raise ValueError(f"{text!r}: {key} must be a number, got {kv[key]!r}") from None
    if not math.isfinite(v) or v < lo or (lo_open and v == lo) or (hi is not None and v > hi):
        rng = f"in [{lo:g}, {hi:g}]" if hi is not None else \
            f"finite and {'>' if lo_open else '>='} {lo:g}"
        raise ValueError(f"{text!r}: {key} must be {rng}, got {kv[key]!r}")
    return v


def parse_keys(text: str, value: str) -> tuple[str, ...]:
    keys = tuple(k.strip() for k in value.split("|"))
    bad = [k for k in keys if k not in ZENOH_KEYS]
    if not keys or bad:
        raise ValueError(f"{text!r}: keys must be one or more of {'|'.join(ZENOH_KEYS)} "
                         f"joined by '|', got {value!r}")
    if len(set(keys)) != len(keys):
        raise ValueError(f"{text!r}: a key is given twice in {value!r}")
    return tuple(k for k in ZENOH_KEYS if k in keys)


def parse_from(text: str, kind: str, value: str) -> tuple[int, ...]:
    """``from=I|J...`` (the senders of a receive-side fault) -> sorted distinct ids >= 1."""
    if kind != "zenoh-drop":
        raise ValueError(f"{text!r}: from= (a fault on the receive side) is implemented for "
                         f"zenoh-drop only, not {kind}")
    try:
        ids = tuple(int(v) for v in value.split("|"))
    except ValueError:
        raise ValueError(f"{text!r}: from must be vehicle ids joined by '|', got "
                         f"{value!r}") from None
    if any(not 1 <= v <= 0xFFFF for v in ids):
        raise ValueError(f"{text!r}: from ids must be in [1, 65535], got {value!r}")
    if len(set(ids)) != len(ids):
        raise ValueError(f"{text!r}: an id is given twice in from={value}")
    return tuple(sorted(ids))


def window(text: str, kv: dict) -> tuple[float, float]:
    at = number(text, kv, "at") if "at" in kv else 0.0
    dur = number(text, kv, "for", lo_open=True) if "for" in kv else math.inf
    return at, dur


def parse_daemon_fault(text: str) -> ZenohFaultSpec | SolverFaultSpec:
    """A daemon-side SPEC (module docstring) -> its dataclass; ValueError if bad."""
    kind, kv = split_spec(text, _DAEMON_KEYS)
    at, dur = window(text, kv)
    if kind.startswith("zenoh-"):
        share = number(text, kv, "share", hi=1.0) if "share" in kv else 1.0
        delay = number(text, kv, "delay", lo_open=True) if kind == "zenoh-delay" else 0.0
        try:
            seed = int(kv.get("seed", "0"))
        except ValueError:
            raise ValueError(f"{text!r}: seed must be an integer, got {kv['seed']!r}") from None
        if seed < 0:
            raise ValueError(f"{text!r}: seed must be >= 0, got {seed}")
        senders = parse_from(text, kind, kv["from"]) if "from" in kv else ()
        return ZenohFaultSpec(kind[6:], parse_keys(text, kv["keys"]), share, delay, at, dur,
                              seed, senders)
    delay = number(text, kv, "delay", lo_open=True) if kind == "solver-slow" else 0.0
    return SolverFaultSpec(kind[7:], delay, at, dur)


def daemon_fault_spec(f: ZenohFaultSpec | SolverFaultSpec) -> str:
    """The canonical daemon-side SPEC of ``f`` (round-trips through parse_daemon_fault)."""
    parts = []
    if isinstance(f, ZenohFaultSpec):
        if f.action == "delay":
            parts.append(f"delay={f.delay_s:g}")
        if f.action != "delay" or f.share != 1.0:
            parts.append(f"share={f.share:g}")
        parts.append(f"keys={'|'.join(f.keys)}")
        if f.from_ids:
            parts.append(f"from={'|'.join(map(str, f.from_ids))}")
    elif f.action == "slow":
        parts.append(f"delay={f.delay_s:g}")
    if f.at_s:
        parts.append(f"at={f.at_s:g}")
    if math.isfinite(f.for_s):
        parts.append(f"for={f.for_s:g}")
    if isinstance(f, ZenohFaultSpec) and f.seed:
        parts.append(f"seed={f.seed}")
    return f.kind + (":" + ",".join(parts) if parts else "")


# ----------------------------------------------------------------------------- solver
class _FailingPlanner:
    """The real planner, except that a job whose t0 is in a ``solver-fail`` window is not
    solved: it comes back FAILED with the previous plan kept, as an IPOPT failure does."""

    def __init__(self, planner, faults) -> None:
        self._inner = planner
        self._faults = tuple(faults)
        self.failed = 0

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def solve(self, t0_s, *args, **kwargs):
        if any(f.action == "fail" and f.active(t0_s) for f in self._faults):
            self.failed += 1
            return PlanResult(SolveStatus.FAILED, self._inner.current, math.nan, math.nan, 0,
                              0.0, True, "injected solver failure (cg-planner --test-fault)")
        return self._inner.solve(t0_s, *args, **kwargs)


class FaultySolverWorker(SolverWorker):
    """:class:`planner.daemon.SolverWorker` with ``solver-slow`` / ``solver-fail`` faults.

    ``solver-slow:delay=S``: the result of a job started at t0 (in the fault's window) is
    handed to the daemon no earlier than t0 + S on the daemon's clock, and is stamped as
    finished at t0 + S.  The solve itself runs as usual (in lockstep the tick still waits
    for the computation, which takes no simulated time); the worker stays busy, so no new
    job is accepted, until the result is taken.  The daemon's own deadline check then
    decides: a result later than ``planner.solve_deadline_s`` is rejected as ``solve.late``.
    This is what a solve that really took S seconds looks like to the daemon.
    """

    def __init__(self, planner, clock, faults) -> None:
        faults = tuple(faults)
        super().__init__(_FailingPlanner(planner, faults), clock)
        self._faults = faults
        self._pending: tuple | None = None
        self._fault_lock = threading.Lock()
        self.delayed = 0

    @property
    def busy(self) -> bool:
        with self._fault_lock:
            if self._pending is not None:
                return True
        return super().busy

    def submit(self, job) -> bool:
        with self._fault_lock:
            if self._pending is not None:
                return False
        return super().submit(job)

    def take(self):
        got = super().take()
        with self._fault_lock:
            if got is not None:
                job, res, finished = got
                slow = [f for f in self._faults if f.action == "slow" and f.active(job.t0_s)]
                if slow:
                    self.delayed += 1
                    self._pending = (job, res, job.t0_s + max(f.delay_s for f in slow))
                    got = None
            if got is None and self._pending is not None and \
                    self.clock.now_s() >= self._pending[2] - 1e-9:
                got, self._pending = self._pending, None
        return got

    def counters(self) -> dict[str, int]:
        return {"fault.solver.failed": self.planner.failed, "fault.solver.delayed": self.delayed}


def with_counters(daemon, extra) -> None:
    """Add ``extra()`` (a dict of counters) to ``daemon.counters()`` (and so to its Status
    and ``--stats-out``)."""
    base = daemon.counters

    def counters():
        return {**base(), **extra()}
    daemon.counters = counters
