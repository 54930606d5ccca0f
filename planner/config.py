"""One TOML file per swarm: who flies, the noise, the sensing ranges, the planner, the safety
timings.  Parsed at the edge (``load_swarm_config`` / ``parse_swarm_config``) into frozen
dataclasses; every error is a :class:`SwarmConfigError` (a ``ValueError``) naming the key.

Defaults are the paper's values (Section VI) where it gives them, marked ``# paper``; the
others are this project's choices, explained in ``docs/daemon.md``.

Example (every table and key optional except ``swarm.vehicle_ids`` and one ``x0`` per
follower)::

    [swarm]
    vehicle_ids = [1, 2, 3]
    leader_id = 1

    [estimation]
    ts_s = 0.05

    [planner]
    horizon_s = 15.0
    replan_period_s = 1.0

    [vehicles.2]
    x0 = [3.0, 0.0, 0.0, 0.0]      # initial leader-frame estimate (m, m, m, rad)
    mavlink = "udpin:127.0.0.1:14541"
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from planner.estimation import EstimationConfig
from planner.model import D_LOW_M, D_UP_M
from planner.optimize import COLLISION_RULES, Objective, PlannerConfig
from planner.safety import AltitudeFloor

__all__ = [
    "SwarmConfigError", "SwarmSpec", "EstimationSection", "PlanningSection", "SafetySection",
    "DaemonSection", "VehicleSpec", "SwarmConfig", "parse_swarm_config", "load_swarm_config",
]


class SwarmConfigError(ValueError):
    """A swarm config value is missing, of the wrong type or out of range; names the key."""


def _fail(key: str, msg: str) -> SwarmConfigError:
    return SwarmConfigError(f"swarm config: {key}: {msg}")


def _number(key: str, v: Any, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False, allow_inf: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _fail(key, f"must be a number, got {v!r}")
    v = float(v)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise _fail(key, f"must be finite, got {v!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise _fail(key, f"must be {'>' if lo_open else '>='} {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise _fail(key, f"must be <= {hi}, got {v!r}")
    return v


def _integer(key: str, v: Any, *, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _fail(key, f"must be an integer, got {v!r}")
    if lo is not None and v < lo:
        raise _fail(key, f"must be >= {lo}, got {v!r}")
    if hi is not None and v > hi:
        raise _fail(key, f"must be <= {hi}, got {v!r}")
    return v


def _choice(key: str, v: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(v, str) or v not in choices:
        raise _fail(key, f"must be one of {', '.join(choices)}; got {v!r}")
    return v


def _boolean(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise _fail(key, f"must be true or false, got {v!r}")
    return v


@dataclass(frozen=True)
class SwarmSpec:
    """[swarm]: the vehicles (wire ids, 1-based) and the leader."""

    vehicle_ids: tuple[int, ...] = (1, 2, 3)   # paper: 3 robots (Tables I, II)
    leader_id: int = 1                          # robot 1 of the paper

    def __post_init__(self) -> None:
        ids = self.vehicle_ids
        if not isinstance(ids, (tuple, list)) or len(ids) < 2:
            raise _fail("swarm.vehicle_ids", f"need a list of at least 2 ids, got {ids!r}")
        ids = tuple(_integer("swarm.vehicle_ids", i, lo=1, hi=255) for i in ids)
        if len(set(ids)) != len(ids):
            raise _fail("swarm.vehicle_ids", f"duplicate ids in {list(ids)}")
        object.__setattr__(self, "vehicle_ids", ids)
        _integer("swarm.leader_id", self.leader_id, lo=1)
        if self.leader_id not in ids:
            raise _fail("swarm.leader_id", f"{self.leader_id} is not in swarm.vehicle_ids {list(ids)}")

    def index_of(self, vehicle_id: int) -> int:
        """0-based array index of the estimation/planning modules (0 = the leader)."""
        followers = [i for i in self.vehicle_ids if i != self.leader_id]
        if vehicle_id == self.leader_id:
            return 0
        return 1 + followers.index(vehicle_id)

    def id_of(self, index: int) -> int:
        followers = [i for i in self.vehicle_ids if i != self.leader_id]
        return self.leader_id if index == 0 else followers[index - 1]


@dataclass(frozen=True)
class EstimationSection:
    """[estimation]: the EKF (see :class:`planner.estimation.EstimationConfig`)."""

    ts_s: float = 0.05                      # EKF period Ts (paper does not give it)
    range_var_m2: float | None = None       # None: paper's 0.3 * Ts (discrete variance)
    p0_diag: tuple[float, float, float, float] = (0.4, 0.4, 0.4, 0.3)   # paper P0
    gate_sigma: float = 4.0                 # innovation gate (Crazyflie LPS: 4 sigma)
    lag_s: float = 0.1                      # EKF runs this far behind now (late ranges)
    neighbour_state_max_age_s: float = 0.2  # a neighbour estimate older than this is unused
    twist_max_age_s: float = 0.25           # leader twist older: predicted with zero twist
    range_timeout_s: float = 1.0            # no accepted range for this long: RANGES unhealthy
    q_vel_m2_s: float = 1e-3                # process noise: telemetry velocity error intensity
    q_yaw_rad2_s: float = 1e-4              # process noise: yaw-rate error intensity

    def __post_init__(self) -> None:
        _number("estimation.ts_s", self.ts_s, lo=0.001, hi=1.0)
        if self.range_var_m2 is not None:
            _number("estimation.range_var_m2", self.range_var_m2, lo=0.0, lo_open=True)
        p0 = self.p0_diag
        if not isinstance(p0, (tuple, list)) or len(p0) != 4:
            raise _fail("estimation.p0_diag", f"need 4 numbers (m^2, m^2, m^2, rad^2), got {p0!r}")
        object.__setattr__(self, "p0_diag", tuple(
            _number("estimation.p0_diag", v, lo=0.0, lo_open=True) for v in p0))
        _number("estimation.gate_sigma", self.gate_sigma, lo=0.0, lo_open=True)
        _number("estimation.lag_s", self.lag_s, lo=0.0, hi=1.0)
        for name in ("neighbour_state_max_age_s", "twist_max_age_s", "range_timeout_s"):
            _number(f"estimation.{name}", getattr(self, name), lo=0.0, lo_open=True)
        for name in ("q_vel_m2_s", "q_yaw_rad2_s"):
            _number(f"estimation.{name}", getattr(self, name), lo=0.0)

    @property
    def lag(self) -> float:
        return float(self.lag_s)

    @property
    def r_m2(self) -> float:
        return 0.3 * self.ts_s if self.range_var_m2 is None else float(self.range_var_m2)


@dataclass(frozen=True)
class PlanningSection:
    """[planner]: Problem 1 and the receding horizon."""

    objective: str = "same"            # paper eq. (37); "trace" = eq. (35)
    n_ctrl: int = 6                    # paper: N = 6 (3 robots)
    degree: int = 3
    n_steps: int = 24
    u_low: float = -1.0                # paper ul
    u_up: float = 1.0                  # paper uu
    d_low_m: float = D_LOW_M           # paper Dl = 5 m
    d_up_m: float = D_UP_M             # paper Du = 7 m
    collision_m: float = 1.0           # yl
    keep_within_m: float = D_LOW_M
    # a pair found closer than yl separates at this speed; a tree edge found longer than
    # keep_within_m shrinks at this one; an edge that cannot be kept at all costs this
    # much per m^2 of growth (docs/math.md, "Connectivity"; defaults: PlannerConfig's)
    separation_speed_m_s: float = PlannerConfig.separation_speed_m_s
    edge_shrink_speed_m_s: float = PlannerConfig.edge_shrink_speed_m_s
    edge_penalty_per_m2: float = PlannerConfig.edge_penalty_per_m2
    # replans (warm-started) stop at IPOPT's acceptable level with this scaled KKT error;
    # the full tolerance is PlannerConfig.tol (docs/performance.md, session 13)
    warm_acceptable_tol: float = PlannerConfig.warm_acceptable_tol
    # "distance" (the paper's rule) or "halfspace": consistent when neighbours re-plan at
    # once (Jacobi), over the next T_r + solve deadline (planner.optimize.PlannerConfig,
    # docs/math.md); not the default: in one SITL run (tests/system/test_faults_clock.py)
    # it let a pair close to 1.85 m where "distance" kept 4.2 m, cause not found yet
    collision_rule: str = "distance"
    horizon_mode: str = "receding"     # or "fixed_tf" (the paper's fixed final time)
    horizon_s: float = 15.0            # paper tf = 15 s; receding: T_h
    replan_period_s: float = 1.0       # T_r
    min_horizon_s: float = 2.0         # fixed_tf: no replanning below this remaining time
    max_solve_s: float = 0.5           # IPOPT wall-time cap
    solve_deadline_s: float | None = None  # result later than t0 + this is late; None: T_r
    initial_guess: str = "random"      # first solve from a random path (paper) or "zero"
    seed: int = 0                      # of the random initial guess (plus the vehicle id)

    def __post_init__(self) -> None:
        _choice("planner.objective", self.objective, ("same", "trace"))
        _integer("planner.degree", self.degree, lo=1, hi=7)
        _integer("planner.n_ctrl", self.n_ctrl, lo=self.degree + 1, hi=64)
        _integer("planner.n_steps", self.n_steps, lo=2, hi=1000)
        _number("planner.u_low", self.u_low)
        _number("planner.u_up", self.u_up)
        if not self.u_low < self.u_up:
            raise _fail("planner.u_up", f"must exceed planner.u_low ({self.u_low}), got {self.u_up}")
        _number("planner.d_low_m", self.d_low_m, lo=0.0, lo_open=True)
        _number("planner.d_up_m", self.d_up_m, lo=0.0, lo_open=True)
        if not self.d_low_m < self.d_up_m:
            raise _fail("planner.d_up_m", f"must exceed planner.d_low_m ({self.d_low_m})")
        _number("planner.collision_m", self.collision_m, lo=0.0, lo_open=True)
        _number("planner.keep_within_m", self.keep_within_m, lo=0.0, lo_open=True)
        if not self.collision_m < self.keep_within_m <= self.d_up_m:
            raise _fail("planner.keep_within_m",
                        "need planner.collision_m < keep_within_m <= planner.d_up_m")
        for name in ("separation_speed_m_s", "edge_shrink_speed_m_s", "edge_penalty_per_m2"):
            _number(f"planner.{name}", getattr(self, name), lo=0.0, lo_open=True)
        _number("planner.warm_acceptable_tol", self.warm_acceptable_tol, lo=PlannerConfig.tol,
                hi=1.0)
        _choice("planner.collision_rule", self.collision_rule, COLLISION_RULES)
        _choice("planner.horizon_mode", self.horizon_mode, ("receding", "fixed_tf"))
        _number("planner.horizon_s", self.horizon_s, lo=0.0, lo_open=True, hi=600.0)
        _number("planner.replan_period_s", self.replan_period_s, lo=0.0, lo_open=True)
        _number("planner.min_horizon_s", self.min_horizon_s, lo=0.0, lo_open=True)
        _number("planner.max_solve_s", self.max_solve_s, lo=0.0, lo_open=True)
        if self.solve_deadline_s is not None:
            _number("planner.solve_deadline_s", self.solve_deadline_s, lo=0.0, lo_open=True)
        _choice("planner.initial_guess", self.initial_guess, ("random", "zero"))
        _integer("planner.seed", self.seed, lo=0)

    @property
    def deadline_s(self) -> float:
        return self.replan_period_s if self.solve_deadline_s is None else self.solve_deadline_s

    def planner_config(self) -> PlannerConfig:
        return PlannerConfig(n_ctrl=self.n_ctrl, degree=self.degree, n_steps=self.n_steps,
                             u_low=self.u_low, u_up=self.u_up, d_low_m=self.d_low_m,
                             d_up_m=self.d_up_m, collision_m=self.collision_m,
                             keep_within_m=self.keep_within_m,
                             collision_rule=self.collision_rule,
                             separation_speed_m_s=self.separation_speed_m_s,
                             edge_shrink_speed_m_s=self.edge_shrink_speed_m_s,
                             edge_penalty_per_m2=self.edge_penalty_per_m2,
                             warm_acceptable_tol=self.warm_acceptable_tol,
                             halfspace_window_s=self.replan_period_s + self.deadline_s,
                             max_wall_time_s=self.max_solve_s)

    @property
    def objective_enum(self) -> Objective:
        return Objective(self.objective)


@dataclass(frozen=True)
class SafetySection:
    """[safety]: what the daemon does when things go wrong (docs/daemon.md, failure paths)."""

    plan_max_age_s: float = 3.0           # own plan older than this (since its start): expired
    neighbour_plan_max_age_s: float = 3.0  # neighbour plan older: ignored (predicted hovering)
    brake_s: float = 1.0                  # zero velocity for this long once the plan expired
    hold_s: float = 2.0                   # then zero velocity ("hold") for this long ...
    after_hold: str = "stop_stream"       # ... then stop streaming (autopilot failsafe) or "hold"
    auto_engage: bool = False             # never arm / switch to offboard unless true
    telemetry_max_age_s: float = 0.5      # own velocity older: not used by the EKF
    neighbour_timeout_s: float = 1.0      # a neighbour whose state/twist is older is absent
    # range guard (planner.safety, docs/math.md): brake while a measured range is below
    # yl + 3 sigma_r + L * guard_latency_s; the latency covers the range period and the
    # vehicle's reaction (not its full stopping distance: docs/daemon.md)
    range_guard: bool = True
    guard_latency_s: float = 0.25
    guard_range_max_age_s: float = 0.25   # older ranges neither trip nor clear the guard
    # altitude floor (planner.safety.AltitudeFloor, docs/daemon.md): no descent command below
    # floor_m above home (0: off); braking at floor_decel_m_s2 after floor_latency_s, which
    # is 4 x the SITL vertical velocity loop's 0.25 s lag (no overshoot: critical damping)
    floor_m: float = 0.5
    floor_decel_m_s2: float = 1.0
    floor_latency_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("plan_max_age_s", "neighbour_plan_max_age_s", "telemetry_max_age_s",
                     "neighbour_timeout_s", "guard_latency_s", "guard_range_max_age_s",
                     "floor_decel_m_s2"):
            _number(f"safety.{name}", getattr(self, name), lo=0.0, lo_open=True)
        _number("safety.floor_m", self.floor_m, lo=0.0)
        _number("safety.floor_latency_s", self.floor_latency_s, lo=0.0)
        _boolean("safety.range_guard", self.range_guard)
        for name in ("brake_s", "hold_s"):
            _number(f"safety.{name}", getattr(self, name), lo=0.0)
        _choice("safety.after_hold", self.after_hold, ("stop_stream", "hold"))
        _boolean("safety.auto_engage", self.auto_engage)

    def altitude_floor(self) -> AltitudeFloor | None:
        """The altitude floor, or None when ``floor_m`` is 0 (off)."""
        if self.floor_m == 0:
            return None
        return AltitudeFloor(self.floor_m, self.floor_decel_m_s2, self.floor_latency_s)


@dataclass(frozen=True)
class DaemonSection:
    """[daemon]: rates of what the daemon publishes."""

    status_period_s: float = 0.5
    setpoint_rate_hz: float = 20.0

    def __post_init__(self) -> None:
        _number("daemon.status_period_s", self.status_period_s, lo=0.0, lo_open=True)
        _number("daemon.setpoint_rate_hz", self.setpoint_rate_hz, lo=5.0, hi=100.0)


@dataclass(frozen=True)
class VehicleSpec:
    """[vehicles.<id>]: per-vehicle values."""

    x0: tuple[float, float, float, float] | None = None   # initial leader-frame estimate
    mavlink: str | None = None                              # connection string

    def __post_init__(self) -> None:
        if self.x0 is not None:
            if not isinstance(self.x0, (tuple, list)) or len(self.x0) != 4:
                raise _fail("vehicles.x0", f"need 4 numbers (x, y, z m, yaw rad), got {self.x0!r}")
            object.__setattr__(self, "x0", tuple(_number("vehicles.x0", v) for v in self.x0))
        if self.mavlink is not None and not isinstance(self.mavlink, str):
            raise _fail("vehicles.mavlink", f"must be a string, got {self.mavlink!r}")


@dataclass(frozen=True)
class SwarmConfig:
    """The whole swarm config.  ``estimation_config()`` / ``planning.planner_config()`` give
    the math modules' configs."""

    swarm: SwarmSpec = field(default_factory=SwarmSpec)
    estimation: EstimationSection = field(default_factory=EstimationSection)
    planner: PlanningSection = field(default_factory=PlanningSection)
    safety: SafetySection = field(default_factory=SafetySection)
    daemon: DaemonSection = field(default_factory=DaemonSection)
    vehicles: Mapping[int, VehicleSpec] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for vid in self.vehicles:
            if vid not in self.swarm.vehicle_ids:
                raise _fail(f"vehicles.{vid}", f"vehicle {vid} is not in swarm.vehicle_ids")

    def vehicle(self, vehicle_id: int) -> VehicleSpec:
        return self.vehicles.get(vehicle_id, VehicleSpec())

    def initial_estimate(self, vehicle_id: int) -> np.ndarray:
        """x0 of a follower (required for followers: the EKF needs a starting point)."""
        if vehicle_id == self.swarm.leader_id:
            return np.zeros(4)
        x0 = self.vehicle(vehicle_id).x0
        if x0 is None:
            raise _fail(f"vehicles.{vehicle_id}.x0",
                        "missing: a follower needs its initial leader-frame estimate")
        return np.asarray(x0, dtype=float)

    def estimation_config(self) -> EstimationConfig:
        e = self.estimation
        return EstimationConfig(ts_s=e.ts_s, range_var_m2=e.range_var_m2, p0_diag=e.p0_diag,
                                d_up_m=self.planner.d_up_m, gate_sigma=e.gate_sigma,
                                max_neighbor_age_s=e.neighbour_state_max_age_s,
                                q_vel_m2_s=e.q_vel_m2_s, q_yaw_rad2_s=e.q_yaw_rad2_s)

    @property
    def range_intensity_m2_s(self) -> float:
        """Continuous range-noise intensity R = r Ts given to the Gramian."""
        return self.estimation.r_m2 * self.estimation.ts_s


_SECTIONS = {"swarm": SwarmSpec, "estimation": EstimationSection, "planner": PlanningSection,
             "safety": SafetySection, "daemon": DaemonSection}


def _build(section: str, cls, table: Any):
    if not isinstance(table, dict):
        raise _fail(section, f"must be a table, got {table!r}")
    known = {f.name for f in fields(cls)}
    for key in table:
        if key not in known:
            raise _fail(f"{section}.{key}", f"unknown key (known: {', '.join(sorted(known))})")
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in table.items()}
    try:
        return cls(**kwargs)
    except SwarmConfigError as exc:
        # name the key by its section path (per-vehicle tables)
        raise SwarmConfigError(str(exc).replace("swarm config: vehicles.",
                                                f"swarm config: {section}.")) from None


def parse_swarm_config(data: Mapping[str, Any]) -> SwarmConfig:
    """A :class:`SwarmConfig` from the parsed TOML tables (raises :class:`SwarmConfigError`)."""
    for key in data:
        if key not in _SECTIONS and key != "vehicles":
            raise _fail(key, f"unknown table (known: {', '.join(sorted([*_SECTIONS, 'vehicles']))})")
    kwargs = {name: _build(name, cls, data[name]) for name, cls in _SECTIONS.items() if name in data}
    vehicles = {}
    raw = data.get("vehicles", {})
    if not isinstance(raw, dict):
        raise _fail("vehicles", "must be a table of [vehicles.<id>] tables")
    for key, table in raw.items():
        try:
            vid = int(key)
        except ValueError:
            raise _fail(f"vehicles.{key}", "table name must be a vehicle id") from None
        vehicles[vid] = _build(f"vehicles.{key}", VehicleSpec, table)
    return SwarmConfig(**kwargs, vehicles=vehicles)


def load_swarm_config(path: str | Path) -> SwarmConfig:
    """Read and validate a swarm TOML file."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise SwarmConfigError(f"swarm config: cannot read {p}: {exc.strerror}") from None
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SwarmConfigError(f"swarm config: {p}: invalid TOML: {exc}") from None
    return parse_swarm_config(data)
