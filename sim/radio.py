"""The simulated ranging radio driver: :class:`~sim.radio_model.RangingRadioModel` sampled on
the world's true positions, each range published over Zenoh like a vehicle's UWB driver.

On hardware every vehicle runs a small driver that reads its UWB module and publishes the
two-way-ranging results it initiated on ``cg/<swarm>/range/<its id>``
(:class:`planner.peers.Range`: measurer, peer, time, distance, variance).  In a SITL run one
:class:`RadioDriver` in the simulator process plays all of those drivers: it publishes each
range on the key of the measuring (initiating) vehicle, through a
:class:`~planner.peers.PeerBus` without a vehicle id (no liveliness token, so it does not
pose as a vehicle).  What a daemon receives is therefore exactly what a real radio driver
would give it: the measured distance, its time stamp and the variance the radio reports.
Nothing else of the ground truth leaves the simulator.

Time stamps: ``time_offset_s + sim_time_s`` (0 in lockstep runs, whose daemons follow the
simulation clock; the run's epoch in real-time runs, whose daemons use wall time).

::

    driver = RadioDriver(RangingRadioModel(n, RadioConfig(), rng=seed,
                                           line_of_sight=world.line_of_sight),
                         bus, vehicle_ids=(1, 2, 3))
    fleet.run(..., on_step=lambda t: driver.sample(t, fleet.world.positions_enu_m()))
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from planner.peers import Range, WireError
from sim.radio_model import RangingRadioModel

__all__ = ["RadioDriver", "RadioStats"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RadioStats:
    """Counts of what the driver did: ranges published per measuring vehicle id, and those
    the bus refused (a range outside the wire limits, a transport error)."""

    published: dict[int, int] = field(default_factory=dict)
    refused: int = 0

    @property
    def total(self) -> int:
        return sum(self.published.values())


class RadioDriver:
    """Publishes the ranges of ``model`` for the vehicles ``vehicle_ids`` (wire ids, in the
    model's index order: model index k is vehicle ``vehicle_ids[k]``).

    Parameters
    ----------
    model : the measurement model (noise, bias, outliers, loss, NLOS, Du).
    bus : an open :class:`~planner.peers.PeerBus` with ``vehicle_id=None`` (or anything with
        ``publish_range(Range)``).
    vehicle_ids : wire id of each model index.
    time_offset_s : added to the simulation time to stamp each range (see module docstring).
    faults : injected range faults (``sim.faults.RangeDropoutFault`` /
        ``RangeOutlierFault``, ``cg-sim run --fault``), applied to the model's ranges after
        the model: a dropout withholds a range, an outlier adds its bias (with probability
        ``share``, from ``fault_rng``, a generator of its own so that the model's noise
        stream is the same with and without faults; the result clipped at 0).  Their times
        are ``sim_time_s - fault_time_origin_s`` (the hand-over in a run).  Counted per
        fault in :attr:`fault_counts` (``eligible``, ``dropped``, ``outliers``).
    """

    def __init__(self, model: RangingRadioModel, bus, vehicle_ids: Sequence[int],
                 time_offset_s: float = 0.0, faults: Sequence = (),
                 fault_time_origin_s: float = 0.0, fault_rng=None) -> None:
        ids = tuple(int(v) for v in vehicle_ids)
        if len(ids) != model.n_vehicles:
            raise ValueError(f"vehicle_ids: need {model.n_vehicles} ids (one per radio), got {len(ids)}")
        if len(set(ids)) != len(ids):
            raise ValueError(f"vehicle_ids: duplicates in {list(ids)}")
        if not model.config.noise_variance_m2 > 0:
            raise ValueError("radio noise_variance_m2 must be > 0: a range message carries a "
                             "positive variance")
        if not np.isfinite(time_offset_s):
            raise ValueError(f"time_offset_s must be finite, got {time_offset_s!r}")
        self.model = model
        self.bus = bus
        self.vehicle_ids = ids
        self.time_offset_s = float(time_offset_s)
        self._published = {v: 0 for v in ids}
        self._refused = 0
        self.faults = tuple(faults)
        self.fault_time_origin_s = float(fault_time_origin_s)
        self._fault_rng = fault_rng if fault_rng is not None else np.random.default_rng(0)
        self.fault_counts = [{"eligible": 0, "dropped": 0, "outliers": 0} for _ in self.faults]

    def sample(self, sim_time_s: float, positions_enu_m) -> list[Range]:
        """Measure the pairs whose TDMA slot fell since the last call on the true positions
        ``positions_enu_m`` (n, 3) at ``sim_time_s``, publish each range, return them."""
        out: list[Range] = []
        for m in self.model.sample(sim_time_s, positions_enu_m):
            a, b = self.vehicle_ids[m.initiator], self.vehicle_ids[m.responder]
            r = self._apply_faults(m.time_s - self.fault_time_origin_s, a, b, m.range_m)
            if r is None:
                continue
            try:
                msg = Range(a, b, self.time_offset_s + m.time_s, r, m.variance_m2)
                self.bus.publish_range(msg)
            except (WireError, ValueError) as exc:
                self._refused += 1
                log.warning("range %d->%d not published: %s", m.initiator, m.responder, exc)
                continue
            except Exception:  # a transport error: counted, the radio keeps going
                self._refused += 1
                log.exception("range %d->%d: publishing failed", m.initiator, m.responder)
                continue
            self._published[msg.measurer_id] += 1
            out.append(msg)
        return out

    def _apply_faults(self, t_s: float, a: int, b: int, r: float) -> float | None:
        for f, counts in zip(self.faults, self.fault_counts):
            if not f.applies(t_s, a, b):
                continue
            counts["eligible"] += 1
            if f.kind == "range-dropout":
                counts["dropped"] += 1
                return None
            if self._fault_rng.random() < f.share:
                counts["outliers"] += 1
                r = max(r + f.bias_m, 0.0)
        return r

    @property
    def stats(self) -> RadioStats:
        return RadioStats(dict(self._published), self._refused)
