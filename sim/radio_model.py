"""Measurement model of a UWB two-way-ranging radio (DW1000/DW3000 class).  Pure: no network,
no simulator; line of sight comes in as a callable (``World.line_of_sight`` in a run).

For each unordered pair of vehicles (i < j) one two-way-ranging exchange happens every
``1 / rate_hz`` seconds, time-shared across the swarm (TDMA): pair p of P has its slots at
``(k + p / P) / rate_hz``.  One exchange yields one range, reported with ``i`` as the
initiator; a transport may deliver it to both ends.

A measured range is

    r = d + b_ij + n + o + e_nlos,      n ~ N(0, noise_variance_m2)

with ``d`` the true distance, ``b_ij`` a constant per-pair bias (drawn once from
N(0, pair_bias_std_m^2), or given), ``o`` an outlier term (with probability
``outlier_probability``: uniform in [-outlier_magnitude_m, +outlier_magnitude_m]) and
``e_nlos`` a positive excess delay when the line of sight is blocked (exponential with mean
``nlos_bias_mean_m``: a blocked first path makes ranges only longer).  Ranges are clipped at
0.  No range is produced beyond ``max_range_m`` (Du), and an exchange is lost with
probability ``loss_probability`` plus a share rising smoothly (smoothstep) from 0 at
``edge_loss_start_m`` to ``edge_loss_probability`` at ``max_range_m``.
Each measurement carries the variance the radio driver would report (the configured
noise variance): nothing of the ground truth leaves this module.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["RadioConfig", "RangeMeasurement", "RangingRadioModel", "smoothstep"]


@dataclass(frozen=True)
class RadioConfig:
    """Radio parameters.  Defaults are the paper's idealised radio (Section VI); use
    :meth:`dw1000_like` for the imperfections of real hardware."""

    rate_hz: float = 10.0
    """Ranging rate of each pair."""
    noise_variance_m2: float = 0.03
    """The paper's r_ij = 0.3 Ts m^2, read as the discrete variance of one sample, with
    Ts = 0.1 s (one sample per radio period): 0.03 m^2 (sigma ~ 0.17 m)."""
    max_range_m: float = 7.0
    """Du of the paper: no measurement beyond."""
    pair_bias_std_m: float = 0.0
    outlier_probability: float = 0.0
    outlier_magnitude_m: float = 1.0
    loss_probability: float = 0.0
    edge_loss_probability: float = 0.0
    edge_loss_start_m: float = 5.0
    nlos_bias_mean_m: float = 0.3
    """Mean positive excess range when the line of sight is blocked (tens of cm for UWB)."""

    def __post_init__(self) -> None:
        def check(name: str, ok: bool) -> None:
            if not ok:
                raise ValueError(f"RadioConfig.{name} out of range: {getattr(self, name)!r}")
        fin = math.isfinite
        check("rate_hz", fin(self.rate_hz) and self.rate_hz > 0)
        check("noise_variance_m2", fin(self.noise_variance_m2) and self.noise_variance_m2 >= 0)
        check("max_range_m", fin(self.max_range_m) and self.max_range_m > 0)
        check("pair_bias_std_m", fin(self.pair_bias_std_m) and self.pair_bias_std_m >= 0)
        for name in ("outlier_probability", "loss_probability", "edge_loss_probability"):
            v = getattr(self, name)
            check(name, fin(v) and 0.0 <= v <= 1.0)
        check("outlier_magnitude_m", fin(self.outlier_magnitude_m) and self.outlier_magnitude_m >= 0)
        check("edge_loss_start_m", fin(self.edge_loss_start_m)
              and 0 <= self.edge_loss_start_m < self.max_range_m)
        check("nlos_bias_mean_m", fin(self.nlos_bias_mean_m) and self.nlos_bias_mean_m >= 0)
        if self.loss_probability + self.edge_loss_probability > 1.0:
            raise ValueError("loss_probability + edge_loss_probability must not exceed 1")

    @classmethod
    def dw1000_like(cls, **overrides) -> RadioConfig:
        """Imperfections of a DW1000-class radio (REFERENCE.md): sigma 0.1 m, per-pair bias
        of a few cm, 1 % outliers of up to 1 m, 2 % base loss rising to 30 % at Du, NLOS
        excess of 0.3 m on average."""
        params = dict(noise_variance_m2=0.01, pair_bias_std_m=0.05, outlier_probability=0.01,
                      outlier_magnitude_m=1.0, loss_probability=0.02, edge_loss_probability=0.3,
                      edge_loss_start_m=5.0, nlos_bias_mean_m=0.3)
        params.update(overrides)
        return cls(**params)


@dataclass(frozen=True)
class RangeMeasurement:
    """One two-way-ranging result."""

    time_s: float
    initiator: int
    responder: int
    range_m: float
    variance_m2: float


def smoothstep(x: float) -> float:
    """0 for x <= 0, 1 for x >= 1, 3x^2 - 2x^3 in between."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x * x * (3.0 - 2.0 * x)


class RangingRadioModel:
    """Pairwise ranges for ``n_vehicles`` with a seeded generator.

    Parameters
    ----------
    n_vehicles : number of vehicles (>= 2 for any range to exist).
    config : radio parameters.
    rng : a ``numpy.random.Generator`` or an integer seed.
    line_of_sight : ``f(i, j) -> bool``; None means always in line of sight.
    pair_bias_m : optional explicit biases ``{(i, j): metres}`` with i < j; pairs not
        listed get a bias drawn from N(0, pair_bias_std_m^2).
    """

    def __init__(self, n_vehicles: int, config: RadioConfig | None = None,
                 rng: np.random.Generator | int = 0,
                 line_of_sight: Callable[[int, int], bool] | None = None,
                 pair_bias_m: Mapping[tuple[int, int], float] | None = None) -> None:
        if not isinstance(n_vehicles, (int, np.integer)) or n_vehicles < 1:
            raise ValueError(f"n_vehicles must be a positive integer, got {n_vehicles!r}")
        self.config = config or RadioConfig()
        self.n_vehicles = int(n_vehicles)
        self._rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self._los = line_of_sight
        self.pairs: list[tuple[int, int]] = list(itertools.combinations(range(self.n_vehicles), 2))
        given = dict(pair_bias_m or {})
        for key, value in given.items():
            if key not in self.pairs:
                raise ValueError(f"pair_bias_m key {key!r} is not a pair (i, j) with i < j < n")
            if not math.isfinite(value):
                raise ValueError(f"pair_bias_m[{key!r}] must be finite")
        std = self.config.pair_bias_std_m
        self.pair_bias_m: dict[tuple[int, int], float] = {
            p: float(given[p]) if p in given else (float(self._rng.normal(0.0, std)) if std > 0 else 0.0)
            for p in self.pairs}
        period = 1.0 / self.config.rate_hz
        n_pairs = max(len(self.pairs), 1)
        self._period_s = period
        self._next_due_s = [k * period / n_pairs for k in range(len(self.pairs))]

    # -------------------------------------------------------------------- pure parts
    def loss_probability(self, distance_m: float) -> float:
        """Probability that an exchange at ``distance_m`` yields no range (1 beyond Du)."""
        c = self.config
        if distance_m > c.max_range_m:
            return 1.0
        x = (distance_m - c.edge_loss_start_m) / (c.max_range_m - c.edge_loss_start_m)
        return c.loss_probability + c.edge_loss_probability * smoothstep(x)

    def measure_pair(self, i: int, j: int, distance_m: float, blocked: bool) -> float | None:
        """One exchange between i and j at true distance ``distance_m``: a range or None."""
        c = self.config
        if not (math.isfinite(distance_m) and distance_m >= 0):
            raise ValueError(f"distance_m must be finite and >= 0, got {distance_m!r}")
        if distance_m > c.max_range_m:
            return None
        rng = self._rng
        if rng.random() < self.loss_probability(distance_m):
            return None
        key = (i, j) if i < j else (j, i)
        r = distance_m + self.pair_bias_m.get(key, 0.0)
        if c.noise_variance_m2 > 0:
            r += rng.normal(0.0, math.sqrt(c.noise_variance_m2))
        if c.outlier_probability > 0 and rng.random() < c.outlier_probability:
            r += rng.uniform(-c.outlier_magnitude_m, c.outlier_magnitude_m)
        if blocked and c.nlos_bias_mean_m > 0:
            r += rng.exponential(c.nlos_bias_mean_m)
        return max(r, 0.0)

    # -------------------------------------------------------------------- scheduled
    def sample(self, time_s: float, positions_enu_m) -> list[RangeMeasurement]:
        """The ranges whose TDMA slot fell in (previous call, ``time_s``], measured on
        ``positions_enu_m`` (shape (n, 3), the positions at ``time_s``).  Call it at least
        once per slot spacing (e.g. every physics step); a pair whose slots were skipped
        yields one range, not a backlog."""
        pos = np.asarray(positions_enu_m, dtype=float)
        if pos.shape != (self.n_vehicles, 3):
            raise ValueError(f"positions_enu_m must have shape ({self.n_vehicles}, 3), got {pos.shape}")
        if not np.all(np.isfinite(pos)):
            raise ValueError("positions_enu_m must be finite")
        out: list[RangeMeasurement] = []
        var = self.config.noise_variance_m2
        for k, (i, j) in enumerate(self.pairs):
            due = self._next_due_s[k]
            if time_s + 1e-12 < due:
                continue
            missed = math.floor((time_s - due) / self._period_s + 1e-9)
            self._next_due_s[k] = due + (missed + 1) * self._period_s
            d = float(np.linalg.norm(pos[i] - pos[j]))
            blocked = False
            if self._los is not None and d <= self.config.max_range_m:
                blocked = not self._los(i, j)
            r = self.measure_pair(i, j, d, blocked)
            if r is not None:
                out.append(RangeMeasurement(time_s=float(time_s), initiator=i, responder=j,
                                            range_m=r, variance_m2=var))
        return out
