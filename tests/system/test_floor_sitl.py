"""The altitude floor in a SITL run (docs/reliability.md, "Altitude floor"): real MuJoCo
vehicles with the PX4-like autopilots over UDP MAVLink, three `cg-planner run` daemons on
loopback Zenoh, lockstep.

The vehicles hover at 1.5 m (the runner's lowest take-off height) when the daemons take
over, i.e. below the floor's braking height (floor + stopping distance from u_max = 0.5 +
1.5 = 2.0 m with the defaults): every descent the plans command from there is limited by
the floor, so the run both makes the floor act (the daemons count it) and checks that the
vehicles stay above it.

Tolerance: planner.safety.AltitudeFloor keeps a first-order vertical velocity loop with
tau <= latency / 4 on the floor to within 2 Ts v(floor + 2 Ts u_max) (9.5 mm,
tests/unit/test_floor.py).  The MuJoCo vehicle adds its attitude and thrust loops: while
it tilts to accelerate horizontally the vertical loop sees a thrust transient.  Its size
is bounded by what the velocity loop lets through: the vertical velocity error it leaves
decays with tau = 0.25 s, and it is at most the error the loop holds during a tilt of up
to max_tilt (35 deg), whose hover-thrust deficit 1 - cos(35 deg) = 0.18 g corrected at
vel_p_z 4/s leaves v_err <= 0.18 g / 4 = 0.45 m/s only until the thrust rises, one
attitude-loop time constant (~0.05 s): <= 0.45 * 0.05 = 0.023 m.  Both: 0.035 m.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from planner.config import SafetySection
from planner.spline import InputSpline
from sim.runner import RunConfig, SitlRun

FLOOR = SafetySection().altitude_floor()
TS = 0.05
U_MAX = 1.0
G = 9.81
TILT = math.radians(35.0)
VEL_P_Z = 4.0
ATT_TAU = 0.05
TOL_M = (2 * TS * FLOOR.max_descent_m_s(FLOOR.floor_m + 2 * TS * U_MAX)
         + (1 - math.cos(TILT)) * G / VEL_P_Z * ATT_TAU)


def lowest_commanded_height_m(out, vid: int) -> float:
    """The lowest height vehicle ``vid``'s plans commanded: each plan's vertical input
    (clipped to the input box, as the daemon does) integrated over the time it was in force
    (to the next plan's start) from the vehicle's true height at its start.  Independent of
    the daemon's floor: what the planner asked for, not what was flown."""
    rec = np.load(out / "recording.npz")
    t = rec["truth_t"] - float(rec["t_handover"])
    z = rec["truth_poses"][:, vid - 1, 2]
    plans = sorted((p for p in json.loads((out / "plans.json").read_text())
                    if p["vehicle_id"] == vid), key=lambda p: p["t_start_s"])
    lowest = math.inf
    for i, p in enumerate(plans):
        s = InputSpline(p["t_start_s"], p["duration_s"], np.array(p["control_points"]),
                        p["degree"])
        t1 = min(plans[i + 1]["t_start_s"] if i + 1 < len(plans) else s.t_end_s, s.t_end_s)
        tt = np.arange(s.t_start_s, t1, 0.01)
        if len(tt) < 2:
            continue
        vz = np.clip(s.evaluate(tt)[:, 2], -U_MAX, U_MAX)
        h = z[np.argmin(abs(t - s.t_start_s))] + np.concatenate([[0.0], np.cumsum(vz[:-1])
                                                                 * 0.01])
        lowest = min(lowest, float(h.min()))
    return lowest


@pytest.fixture(scope="module")
def low_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("floor")
    run = SitlRun(RunConfig(n_robots=3, duration_s=10.0, seed=0, takeoff_alt_m=1.5,
                            out_dir=str(out)))
    return run, run.run(), out


@pytest.mark.slow
def test_no_plan_takes_a_vehicle_below_the_floor(low_run):
    run, res, out = low_run
    r = res.record
    assert r["daemon_exit_codes"] == {1: 0, 2: 0, 3: 0}
    clipped = {}
    for vid in (1, 2, 3):
        counters = json.loads((out / f"daemon{vid}.json").read_text()).get("counters", {})
        clipped[vid] = counters.get("floor.clipped_ticks", 0)
        assert counters.get("floor.no_altitude_ticks", 0) == 0, counters   # telemetry was there
    assert sum(clipped.values()) > 0, clipped        # the plans did command descents here
    commanded = {vid: lowest_commanded_height_m(out, vid) for vid in (1, 2, 3)}
    assert min(commanded.values()) < FLOOR.floor_m, commanded   # ... through the floor
    assert TOL_M < 0.04
    assert r["min_height_m"] >= FLOOR.floor_m - TOL_M, (r["min_height_m"], TOL_M, clipped,
                                                        commanded)
