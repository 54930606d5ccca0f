"""Fault injection for `cg-sim run --fault SPEC` (docs/sitl.md, docs/reliability.md).

SPEC grammar, one fault per ``--fault`` (repeatable)::

    KIND:key=value[,key=value...]

    kill:vehicle=V,at=T                  SIGKILL daemon V at mission time T
    restart:vehicle=V,at=T[,after=D]     SIGKILL daemon V at T, start a fresh `cg-planner run`
                                         for it at T + D (default 1 s): it rejoins
    freeze:vehicle=V,at=T,for=D          SIGSTOP daemon V at T, SIGCONT at T + D
    mavlink-loss:vehicle=V,at=T,for=D    the tap drops every MAVLink packet between
                                         vehicle V's autopilot and its daemon in [T, T + D)
    range-dropout:at=T,for=D[,pair=I-J]  no range of pair I-J (default: every pair) in [T, T + D)
    range-outlier:share=P,bias=B[,at=T,for=D][,pair=I-J]
                                         each range (of pair I-J) in [T, T + D) (default: the
                                         whole mission) gets +B metres with probability P
    zenoh-drop:share=P,keys=K[|K..][,vehicle=V][,at=T,for=D]
                                         daemon V (default: every daemon) does not put a
                                         share P of its messages on keys K (plan, state,
                                         twist, status) on Zenoh in [T, T + D)
    zenoh-delay:delay=S[,share=P],keys=K[,vehicle=V][,at=T,for=D]
                                         ... puts them S simulated seconds late (default P 1)
    zenoh-reorder:share=P,keys=K[,vehicle=V][,at=T,for=D]
                                         ... puts them right after the next one on the key
    zenoh-drop:share=P,keys=K[|K..],vehicle=V,from=I[|J..][,at=T,for=D]
                                         per link, on the receive side: daemon V loses a
                                         share P of what it receives on keys K from
                                         vehicles I, J (every other receiver gets it); the
                                         window applies to the message's own time
    solver-slow:vehicle=V,delay=S[,at=T,for=D]
                                         the result of a solve daemon V starts in [T, T + D)
                                         reaches it S simulated seconds after the start
    solver-fail:vehicle=V[,at=T,for=D]   every solve daemon V starts in [T, T + D) fails
    clock-jump:at=T,by=S                 the simulation clock (the Clock messages the
                                         daemons follow, and the radio's range stamps)
                                         jumps by S seconds (forward S > 0, backward S < 0)

Times are simulated seconds since the hand-over (daemon time 0), vehicles are wire ids
(1 = leader); ``for`` omitted: to the mission's end.  Parsed into frozen dataclasses; a bad
SPEC is an ``argparse`` error.  The Zenoh and solver faults act inside the daemons (the
runner passes each daemon its share as ``cg-planner run --test-fault SPEC``, see
:mod:`planner.fault_injection`); they and clock jumps need a lockstep run.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from planner.fault_injection import (SolverFaultSpec, ZenohFaultSpec, number as _number,
                                     parse_from, parse_keys, split_spec)

__all__ = ["KillFault", "RestartFault", "FreezeFault", "MavlinkLossFault", "RangeDropoutFault",
           "RangeOutlierFault", "ZenohFault", "SolverFault", "ClockJumpFault", "Fault",
           "DAEMON_SIDE", "parse_fault", "fault_arg", "check_faults", "fault_spec",
           "daemon_spec"]


@dataclass(frozen=True)
class KillFault:
    vehicle: int
    at_s: float
    kind = "kill"

    @property
    def end_s(self) -> float:
        return math.inf


@dataclass(frozen=True)
class RestartFault:
    """SIGKILL at ``at_s``, a new daemon process for the vehicle at ``at_s + after_s``."""

    vehicle: int
    at_s: float
    after_s: float = 1.0
    kind = "restart"

    @property
    def end_s(self) -> float:
        return self.at_s + self.after_s


class _Interval:
    """A fault active over [at_s, at_s + for_s)."""

    @property
    def end_s(self) -> float:
        return self.at_s + self.for_s


class _RangeInterval(_Interval):
    """A range fault: active over its interval, on one pair (wire ids) or on all."""

    def applies(self, t_s: float, a: int, b: int) -> bool:
        return (self.at_s <= t_s < self.end_s
                and (self.pair is None or self.pair == (min(a, b), max(a, b))))


@dataclass(frozen=True)
class FreezeFault(_Interval):
    vehicle: int
    at_s: float
    for_s: float
    kind = "freeze"


@dataclass(frozen=True)
class MavlinkLossFault(_Interval):
    vehicle: int
    at_s: float
    for_s: float
    kind = "mavlink-loss"


@dataclass(frozen=True)
class RangeDropoutFault(_RangeInterval):
    at_s: float
    for_s: float
    pair: tuple[int, int] | None = None      # wire ids (i < j); None: every pair
    kind = "range-dropout"


@dataclass(frozen=True)
class RangeOutlierFault(_RangeInterval):
    share: float
    bias_m: float
    at_s: float = 0.0
    for_s: float = math.inf
    pair: tuple[int, int] | None = None
    kind = "range-outlier"


@dataclass(frozen=True)
class ZenohFault(_Interval):
    """What daemon ``vehicle`` (None: every daemon) publishes on ``keys`` in the window is
    dropped / delayed / reordered (in its publish path: planner.peers.faulty).  With
    ``from_ids`` (drop only): what daemon ``vehicle`` receives on ``keys`` from those
    vehicles is dropped on its receive path (planner.peers.faulty.ReceiveDropFilter)."""
    action: str                      # drop | delay | reorder
    keys: tuple[str, ...]
    share: float
    delay_s: float = 0.0
    vehicle: int | None = None
    at_s: float = 0.0
    for_s: float = math.inf
    from_ids: tuple[int, ...] = ()   # receive side: the senders (vehicle is the receiver)

    @property
    def kind(self) -> str:
        return f"zenoh-{self.action}"

    @property
    def receive_side(self) -> bool:
        return bool(self.from_ids)


@dataclass(frozen=True)
class SolverFault(_Interval):
    """Daemon ``vehicle``'s solves started in the window are late by ``delay_s`` (slow) or
    fail (planner.fault_injection.FaultySolverWorker)."""
    action: str                      # slow | fail
    vehicle: int
    delay_s: float = 0.0
    at_s: float = 0.0
    for_s: float = math.inf

    @property
    def kind(self) -> str:
        return f"solver-{self.action}"


@dataclass(frozen=True)
class ClockJumpFault:
    """From ``at_s`` on, the simulation clock the daemons see is ``by_s`` ahead (or behind)."""
    at_s: float
    by_s: float
    kind = "clock-jump"

    @property
    def end_s(self) -> float:
        return math.inf


Fault = (KillFault | RestartFault | FreezeFault | MavlinkLossFault | RangeDropoutFault | RangeOutlierFault
         | ZenohFault | SolverFault | ClockJumpFault)
#: the kinds that act inside the daemons (cg-planner run --test-fault)
DAEMON_SIDE = (ZenohFault, SolverFault)

_KEYS = {
    "kill": ({"vehicle", "at"}, set()),
    "restart": ({"vehicle", "at"}, {"after"}),
    "freeze": ({"vehicle", "at", "for"}, set()),
    "mavlink-loss": ({"vehicle", "at", "for"}, set()),
    "range-dropout": ({"at", "for"}, {"pair"}),
    "range-outlier": ({"share", "bias"}, {"at", "for", "pair"}),
    "zenoh-drop": ({"share", "keys"}, {"vehicle", "at", "for", "from"}),
    # from= on delay / reorder: refused by parse_from with the reason (drop only)
    "zenoh-delay": ({"delay", "keys"}, {"share", "vehicle", "at", "for", "from"}),
    "zenoh-reorder": ({"share", "keys"}, {"vehicle", "at", "for", "from"}),
    "solver-slow": ({"vehicle", "delay"}, {"at", "for"}),
    "solver-fail": ({"vehicle"}, {"at", "for"}),
    "clock-jump": ({"at", "by"}, set()),
}


def parse_fault(text: str) -> Fault:
    """``KIND:key=value,...`` -> a fault dataclass; ValueError with a clear message."""
    kind, kv = split_spec(text, _KEYS)

    def number(key: str, lo: float = 0.0, lo_open: bool = False) -> float:
        try:
            v = float(kv[key])
        except ValueError:
            raise ValueError(f"{text!r}: {key} must be a number, got {kv[key]!r}") from None
        if not math.isfinite(v) or v < lo or (lo_open and v == lo):
            raise ValueError(f"{text!r}: {key} must be finite and {'>' if lo_open else '>='} "
                             f"{lo:g}, got {kv[key]!r}")
        return v

    def vehicle() -> int:
        try:
            v = int(kv["vehicle"])
        except ValueError:
            raise ValueError(f"{text!r}: vehicle must be an integer id, got {kv['vehicle']!r}") from None
        if v < 1:
            raise ValueError(f"{text!r}: vehicle must be >= 1, got {v}")
        return v

    def pair() -> tuple[int, int] | None:
        if "pair" not in kv:
            return None
        a, dash, b = kv["pair"].partition("-")
        try:
            i, j = int(a), int(b)
        except ValueError:
            raise ValueError(f"{text!r}: pair must be I-J (vehicle ids), got {kv['pair']!r}") from None
        if not dash or i < 1 or j < 1 or i == j:
            raise ValueError(f"{text!r}: pair must be two different ids I-J, got {kv['pair']!r}")
        return (min(i, j), max(i, j))

    if kind == "kill":
        return KillFault(vehicle(), number("at"))
    if kind == "restart":
        return RestartFault(vehicle(), number("at"),
                            number("after", lo_open=True) if "after" in kv else 1.0)
    if kind == "freeze":
        return FreezeFault(vehicle(), number("at"), number("for", lo_open=True))
    if kind == "mavlink-loss":
        return MavlinkLossFault(vehicle(), number("at"), number("for", lo_open=True))
    if kind == "range-dropout":
        return RangeDropoutFault(number("at"), number("for", lo_open=True), pair())
    at = number("at") if "at" in kv else 0.0
    dur = number("for", lo_open=True) if "for" in kv else math.inf
    if kind.startswith("zenoh-"):
        share = _number(text, kv, "share", hi=1.0) if "share" in kv else 1.0
        delay = number("delay", lo_open=True) if kind == "zenoh-delay" else 0.0
        senders = parse_from(text, kind, kv["from"]) if "from" in kv else ()
        receiver = vehicle() if "vehicle" in kv else None
        if senders and receiver is None:
            raise ValueError(f"{text!r}: from= needs vehicle=, the receiving daemon")
        if receiver in senders:
            raise ValueError(f"{text!r}: vehicle {receiver} receives nothing from itself: "
                             f"from= must name other vehicles")
        return ZenohFault(kind[6:], parse_keys(text, kv["keys"]), share, delay, receiver, at,
                          dur, senders)
    if kind.startswith("solver-"):
        delay = number("delay", lo_open=True) if kind == "solver-slow" else 0.0
        return SolverFault(kind[7:], vehicle(), delay, at, dur)
    if kind == "clock-jump":
        try:
            by = float(kv["by"])
        except ValueError:
            raise ValueError(f"{text!r}: by must be a number (s), got {kv['by']!r}") from None
        if not math.isfinite(by) or by == 0 or abs(by) > 60.0:
            raise ValueError(f"{text!r}: by must be non-zero and within +-60 s, got {kv['by']!r}")
        return ClockJumpFault(number("at"), by)
    share = number("share")
    if share > 1.0:
        raise ValueError(f"{text!r}: share must be in [0, 1], got {kv['share']!r}")
    try:
        bias = float(kv["bias"])
    except ValueError:
        raise ValueError(f"{text!r}: bias must be a number (m), got {kv['bias']!r}") from None
    if not math.isfinite(bias) or abs(bias) > 100.0:
        raise ValueError(f"{text!r}: bias must be finite and within +-100 m, got {kv['bias']!r}")
    return RangeOutlierFault(share, bias, at, dur, pair())


def fault_arg(text: str) -> Fault:
    """argparse ``type=`` for ``--fault``."""
    try:
        return parse_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def check_faults(faults, n_robots: int, duration_s: float, realtime: bool = False) -> None:
    """Cross-checks against the run (ValueError): ids exist, times inside the mission, at
    most one process fault per daemon (a killed or frozen daemon cannot be frozen again),
    Zenoh faults on one daemon's key not overlapping, a clock never set before 0, daemon-side
    faults and clock jumps in lockstep only."""
    busy: dict[int, list] = {}
    zenoh: list = []
    jump = 0.0
    for f in faults:
        if isinstance(f, (*DAEMON_SIDE, ClockJumpFault)) and realtime:
            raise ValueError(f"fault {fault_spec(f)}: needs a lockstep run (not --realtime)")
        if isinstance(f, ClockJumpFault):
            ids = []
        elif hasattr(f, "vehicle"):
            ids = ([] if f.vehicle is None else [f.vehicle]) + list(getattr(f, "from_ids", ()))
        else:
            ids = list(f.pair or ())
        for v in ids:
            if not 1 <= v <= n_robots:
                raise ValueError(f"fault {fault_spec(f)}: vehicle {v} not in 1..{n_robots}")
        if f.at_s >= duration_s:
            raise ValueError(f"fault {fault_spec(f)}: at = {f.at_s:g} s is not before the "
                             f"mission's end ({duration_s:g} s)")
        if isinstance(f, FreezeFault) and f.end_s >= duration_s:
            raise ValueError(f"fault {fault_spec(f)}: the freeze must end before the mission "
                             f"ends ({duration_s:g} s), so the daemon can be stopped cleanly")
        if isinstance(f, RestartFault) and f.end_s >= duration_s:
            raise ValueError(f"fault {fault_spec(f)}: the restart must come before the mission "
                             f"ends ({duration_s:g} s)")
        if isinstance(f, (KillFault, FreezeFault, RestartFault)):
            for g in busy.get(f.vehicle, []):
                if f.at_s < g.end_s and g.at_s < f.end_s:
                    raise ValueError(f"faults {fault_spec(g)} and {fault_spec(f)} overlap on "
                                     f"daemon {f.vehicle}")
            busy.setdefault(f.vehicle, []).append(f)
        if isinstance(f, ZenohFault):
            for g in zenoh:
                same_daemon = f.vehicle is None or g.vehicle is None or f.vehicle == g.vehicle
                # publish side and receive side are different paths; two receive-side
                # faults overlap only for a sender they share
                same_path = f.receive_side == g.receive_side and (
                    not f.receive_side or set(f.from_ids) & set(g.from_ids))
                if (same_daemon and same_path and set(f.keys) & set(g.keys)
                        and f.at_s < g.end_s and g.at_s < f.end_s):
                    raise ValueError(f"faults {fault_spec(g)} and {fault_spec(f)} overlap on "
                                     f"the same daemon's {'|'.join(sorted(set(f.keys) & set(g.keys)))}")
            zenoh.append(f)
    restarted = {f.vehicle for f in faults if isinstance(f, RestartFault)}
    for f in faults:
        if isinstance(f, ZenohFault) and f.receive_side and f.vehicle in restarted:
            # a restarted daemon's first acknowledgements from a neighbour may name
            # messages published before it subscribed: the receive filter would hold them
            raise ValueError(f"fault {fault_spec(f)}: a receive-side Zenoh fault on a "
                             f"restarted daemon ({f.vehicle}) is not supported")
    for f in sorted((f for f in faults if isinstance(f, ClockJumpFault)), key=lambda f: f.at_s):
        jump += f.by_s
        if f.at_s + jump < 0:
            raise ValueError(f"fault {fault_spec(f)}: the clock would be set before 0 "
                             f"(at + the jumps so far = {f.at_s + jump:g} s)")


def fault_spec(f: Fault) -> str:
    """The canonical SPEC of a fault (round-trips through :func:`parse_fault`)."""
    if isinstance(f, KillFault):
        return f"kill:vehicle={f.vehicle},at={f.at_s:g}"
    if isinstance(f, RestartFault):
        return f"restart:vehicle={f.vehicle},at={f.at_s:g},after={f.after_s:g}"
    if isinstance(f, (FreezeFault, MavlinkLossFault)):
        return f"{f.kind}:vehicle={f.vehicle},at={f.at_s:g},for={f.for_s:g}"
    pair = f",pair={f.pair[0]}-{f.pair[1]}" if getattr(f, "pair", None) else ""
    if isinstance(f, RangeDropoutFault):
        return f"range-dropout:at={f.at_s:g},for={f.for_s:g}{pair}"
    if isinstance(f, ClockJumpFault):
        return f"clock-jump:at={f.at_s:g},by={f.by_s:g}"
    if isinstance(f, (ZenohFault, SolverFault)):
        d = daemon_spec(f)
        kind, _, rest = d.partition(":")
        v = f",vehicle={f.vehicle}" if f.vehicle is not None else ""
        return f"{kind}:{rest}{v}" if rest else f"{kind}:{v[1:]}"
    window = f",at={f.at_s:g}" + (f",for={f.for_s:g}" if math.isfinite(f.for_s) else "")
    return f"range-outlier:share={f.share:g},bias={f.bias_m:g}{window}{pair}"


def daemon_spec(f, seed: int = 0) -> str:
    """The ``cg-planner run --test-fault`` SPEC of a daemon-side fault (no vehicle: it goes
    to the daemon(s) concerned; ``seed`` seeds the Zenoh faults' draws)."""
    from planner.fault_injection import daemon_fault_spec
    if isinstance(f, ZenohFault):
        return daemon_fault_spec(ZenohFaultSpec(f.action, f.keys, f.share, f.delay_s, f.at_s,
                                                f.for_s, seed, f.from_ids))
    return daemon_fault_spec(SolverFaultSpec(f.action, f.delay_s, f.at_s, f.for_s))
