"""Fault injection for `cg-sim run --fault SPEC` (docs/sitl.md, docs/reliability.md).

SPEC grammar, one fault per ``--fault`` (repeatable)::

    KIND:key=value[,key=value...]

    kill:vehicle=V,at=T                  SIGKILL daemon V at mission time T
    freeze:vehicle=V,at=T,for=D          SIGSTOP daemon V at T, SIGCONT at T + D
    mavlink-loss:vehicle=V,at=T,for=D    the tap drops every MAVLink packet between
                                         vehicle V's autopilot and its daemon in [T, T + D)
    range-dropout:at=T,for=D[,pair=I-J]  no range of pair I-J (default: every pair) in [T, T + D)
    range-outlier:share=P,bias=B[,at=T,for=D][,pair=I-J]
                                         each range (of pair I-J) in [T, T + D) (default: the
                                         whole mission) gets +B metres with probability P

Times are simulated seconds since the hand-over (daemon time 0), vehicles are wire ids
(1 = leader).  Parsed into frozen dataclasses; a bad SPEC is an ``argparse`` error.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

__all__ = ["KillFault", "FreezeFault", "MavlinkLossFault", "RangeDropoutFault",
           "RangeOutlierFault", "Fault", "parse_fault", "fault_arg", "check_faults",
           "fault_spec"]


@dataclass(frozen=True)
class KillFault:
    vehicle: int
    at_s: float
    kind = "kill"

    @property
    def end_s(self) -> float:
        return math.inf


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


Fault = KillFault | FreezeFault | MavlinkLossFault | RangeDropoutFault | RangeOutlierFault

_KEYS = {
    "kill": ({"vehicle", "at"}, set()),
    "freeze": ({"vehicle", "at", "for"}, set()),
    "mavlink-loss": ({"vehicle", "at", "for"}, set()),
    "range-dropout": ({"at", "for"}, {"pair"}),
    "range-outlier": ({"share", "bias"}, {"at", "for", "pair"}),
}


def parse_fault(text: str) -> Fault:
    """``KIND:key=value,...`` -> a fault dataclass; ValueError with a clear message."""
    kind, sep, rest = text.strip().partition(":")
    if kind not in _KEYS:
        raise ValueError(f"unknown fault kind {kind!r} in {text!r}; kinds: {', '.join(_KEYS)}")
    if not sep or not rest:
        raise ValueError(f"{text!r}: expected {kind}:key=value,...")
    kv: dict[str, str] = {}
    for item in rest.split(","):
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or not key or not value.strip():
            raise ValueError(f"{text!r}: expected key=value, got {item!r}")
        if key in kv:
            raise ValueError(f"{text!r}: {key} given twice")
        kv[key] = value.strip()
    need, optional = _KEYS[kind]
    missing = need - kv.keys()
    if missing:
        raise ValueError(f"{text!r}: {kind} needs {', '.join(sorted(missing))}")
    extra = kv.keys() - need - optional
    if extra:
        raise ValueError(f"{text!r}: {kind} takes no {', '.join(sorted(extra))} "
                         f"(keys: {', '.join(sorted(need | optional))})")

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
    if kind == "freeze":
        return FreezeFault(vehicle(), number("at"), number("for", lo_open=True))
    if kind == "mavlink-loss":
        return MavlinkLossFault(vehicle(), number("at"), number("for", lo_open=True))
    if kind == "range-dropout":
        return RangeDropoutFault(number("at"), number("for", lo_open=True), pair())
    share = number("share")
    if share > 1.0:
        raise ValueError(f"{text!r}: share must be in [0, 1], got {kv['share']!r}")
    try:
        bias = float(kv["bias"])
    except ValueError:
        raise ValueError(f"{text!r}: bias must be a number (m), got {kv['bias']!r}") from None
    if not math.isfinite(bias) or abs(bias) > 100.0:
        raise ValueError(f"{text!r}: bias must be finite and within +-100 m, got {kv['bias']!r}")
    at = number("at") if "at" in kv else 0.0
    dur = number("for", lo_open=True) if "for" in kv else math.inf
    return RangeOutlierFault(share, bias, at, dur, pair())


def fault_arg(text: str) -> Fault:
    """argparse ``type=`` for ``--fault``."""
    try:
        return parse_fault(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def check_faults(faults, n_robots: int, duration_s: float) -> None:
    """Cross-checks against the run (ValueError): ids exist, times inside the mission, at
    most one process fault per daemon (a killed or frozen daemon cannot be frozen again)."""
    busy: dict[int, list] = {}
    for f in faults:
        ids = [f.vehicle] if hasattr(f, "vehicle") else list(f.pair or ())
        for v in ids:
            if not 1 <= v <= n_robots:
                raise ValueError(f"fault {fault_spec(f)}: vehicle {v} not in 1..{n_robots}")
        if f.at_s >= duration_s:
            raise ValueError(f"fault {fault_spec(f)}: at = {f.at_s:g} s is not before the "
                             f"mission's end ({duration_s:g} s)")
        if isinstance(f, FreezeFault) and f.end_s >= duration_s:
            raise ValueError(f"fault {fault_spec(f)}: the freeze must end before the mission "
                             f"ends ({duration_s:g} s), so the daemon can be stopped cleanly")
        if isinstance(f, (KillFault, FreezeFault)):
            for g in busy.get(f.vehicle, []):
                if f.at_s < g.end_s and g.at_s < f.end_s:
                    raise ValueError(f"faults {fault_spec(g)} and {fault_spec(f)} overlap on "
                                     f"daemon {f.vehicle}")
            busy.setdefault(f.vehicle, []).append(f)


def fault_spec(f: Fault) -> str:
    """The canonical SPEC of a fault (round-trips through :func:`parse_fault`)."""
    if isinstance(f, KillFault):
        return f"kill:vehicle={f.vehicle},at={f.at_s:g}"
    if isinstance(f, (FreezeFault, MavlinkLossFault)):
        return f"{f.kind}:vehicle={f.vehicle},at={f.at_s:g},for={f.for_s:g}"
    pair = f",pair={f.pair[0]}-{f.pair[1]}" if f.pair else ""
    if isinstance(f, RangeDropoutFault):
        return f"range-dropout:at={f.at_s:g},for={f.for_s:g}{pair}"
    window = f",at={f.at_s:g}" + (f",for={f.for_s:g}" if math.isfinite(f.for_s) else "")
    return f"range-outlier:share={f.share:g},bias={f.bias_m:g}{window}{pair}"
