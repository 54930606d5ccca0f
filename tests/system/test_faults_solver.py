"""Slow and failing solvers in a SITL run (docs/reliability.md F8).

One 9.5 s lockstep run (~30-40 s of wall time on the 2-core machine), real IPOPT solves in
real daemons (``cg-planner run --test-fault``, planner.fault_injection):

* ``solver-fail:vehicle=2,at=0.5``: every solve daemon 2 starts from 0.5 s on fails (it
  comes back FAILED, the previous plan kept, as an IPOPT failure does);
* ``solver-slow:vehicle=3,delay=0.5,for=3``: daemon 3's solves started before 3 s reach it
  0.5 simulated seconds after their start (within ``planner.solve_deadline_s``, 3 s);
* ``solver-slow:vehicle=3,delay=3.5,at=3,for=1``: its solve started in [3, 4) s reaches it
  3.5 s late, past the deadline.

"Slow" in simulated time: in lockstep a solve takes no simulated time, so a slow result is
held by the worker and handed to the daemon at t0 + S on the daemon's clock, stamped so;
the worker stays busy until then (no new solve), and the daemon's own deadline check
decides.  Bounds from the configuration: Ts, ``safety.brake_s`` (1 s), ``safety.hold_s``
(2 s), ``safety.after_hold`` = stop_stream, the run's ``plan_max_age_s`` (5 s) and
``solve_deadline_s`` (3 s), the status period, the autopilot's offboard-loss timeout.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from planner.config import DaemonSection, PlanningSection, SafetySection
from planner.spline import InputSpline
from sim.autopilot import AutopilotConfig
from sim.faults import parse_fault
from sim.runner import RunConfig, SitlRun

CFG = RunConfig()
TS = CFG.clock_period_s
MAX_AGE_S = CFG.plan_max_age_s
DEADLINE_S = CFG.solve_deadline_s
SAFETY = SafetySection()
STATUS_PERIOD_S = DaemonSection().status_period_s
OFFBOARD_LOSS_S = AutopilotConfig().offboard_loss_timeout_s
U_LOW, U_UP = PlanningSection().u_low, PlanningSection().u_up
FAIL_AT_S = 0.5
DURATION_S = 9.5
SPECS = (f"solver-fail:vehicle=2,at={FAIL_AT_S:g}", "solver-slow:vehicle=3,delay=0.5,for=3",
         "solver-slow:vehicle=3,delay=3.5,at=3,for=1")


@pytest.fixture(scope="module")
def solver_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("solver_faults")
    cfg = RunConfig(duration_s=DURATION_S, seed=0, out_dir=str(out),
                    faults=tuple(parse_fault(s) for s in SPECS))
    res = SitlRun(cfg).run()
    return (res, json.loads((out / "faults.json").read_text()),
            json.loads((out / "plans.json").read_text()), np.load(out / "recording.npz"))


def _c(faults, vid, name):
    return faults["daemons"][str(vid)]["counters"].get(name, 0)


def _first(entries, pred):
    return next((e for e in entries if pred(e)), None)


def test_a_failing_solver_keeps_the_last_plan_while_valid_then_brakes_then_holds(solver_run):
    res, faults, plans, rec = solver_run
    th = float(rec["t_handover"])
    own = [p for p in plans if p["vehicle_id"] == 2]
    # every solve from FAIL_AT_S on failed: no plan of vehicle 2 starts after it
    assert own and all(p["t_start_s"] - th < FAIL_AT_S for p in own)
    n_fail = _c(faults, 2, "fault.solver.failed")
    assert n_fail >= 3 and _c(faults, 2, "solve.failed") == n_fail
    assert _c(faults, 2, "solve.accepted") == len(own)
    last = own[-1]
    tp = last["t_start_s"] - th
    plan = InputSpline(tp, last["duration_s"], np.asarray(last["control_points"]),
                       last["degree"])
    t_exp = tp + MAX_AGE_S             # the last tick on the plan is <= t_exp
    t_hold = t_exp + SAFETY.brake_s
    t_stop = t_hold + SAFETY.hold_s
    assert t_stop + OFFBOARD_LOSS_S + TS < DURATION_S   # the run shows every phase
    sp = rec["setpoints_2"]
    t = sp[:, 0] - th
    # while valid: the setpoints are the plan (float32 on the wire), or zero while the
    # range guard brakes (counted in guard.brake_ticks)
    on = (t >= FAIL_AT_S) & (t <= t_exp - 1e-6)
    u = np.clip(np.array([plan.evaluate(x)[0] for x in t[on]]), U_LOW, U_UP)
    is_plan = np.all(np.abs(sp[on, 1:] - u) < 1e-4, axis=1)
    is_zero = np.all(sp[on, 1:] == 0.0, axis=1)
    assert np.all(is_plan | is_zero)
    assert (~is_plan).sum() <= _c(faults, 2, "guard.brake_ticks")
    assert is_plan.sum() >= 0.8 * on.sum()          # mostly flown, not braked
    # expired: zero velocity (brake, then hold) from the first tick after t_exp ...
    after = (t > t_exp + 1e-6) & (t < t_stop - 1e-6)
    assert after.sum() >= round((t_stop - t_exp) / TS) - 2
    assert np.all(sp[after, 1:] == 0.0)
    # ... and never a setpoint from the expired plan again: after the hold the stream
    # stops (after_hold = stop_stream), nothing is sent to the end of the mission
    assert not np.any(t > t_stop + TS + 1e-6), t[t > t_stop]
    assert _c(faults, 2, "plan.expired") == 1
    assert _c(faults, 2, "stream.stopped_after_hold") == 1
    # the daemon says so: BRAKING, then HOLDING, each within a status period, never
    # RUNNING again
    status = faults["daemon_status"]["2"]
    brk = _first(status, lambda e: e[1] == "braking" and e[0] >= t_exp - SAFETY.brake_s)
    hold = _first(status, lambda e: e[1] == "holding")
    assert brk is not None and hold is not None, status
    assert brk[0] <= t_exp + TS + STATUS_PERIOD_S
    assert t_hold - 1e-6 <= hold[0] <= t_hold + TS + STATUS_PERIOD_S, status
    assert not any(e[0] > hold[0] and e[1] in ("running", "degraded") for e in status), status
    # the autopilot's offboard-loss failsafe takes the vehicle once the stream stopped
    ts_last = t.max()
    modes = faults["autopilot_modes"]["2"]
    ap_hold = _first(modes, lambda e: e[0] > ts_last and e[1] == "HOLD")
    assert ap_hold is not None, modes
    assert ts_last + OFFBOARD_LOSS_S < ap_hold[0] <= ts_last + OFFBOARD_LOSS_S + TS + 1e-6
    # the others planned on
    for vid in (1, 3):
        assert _c(faults, vid, "plan.expired") == 0
    assert res.record["daemon_exit_codes"] == {1: 0, 2: 0, 3: 0}
    assert res.record["min_distance_m"] >= 1.0


def test_a_slow_solver_delivers_late_and_past_the_deadline_is_rejected(solver_run):
    res, faults, plans, rec = solver_run
    th = float(rec["t_handover"])
    start = {p["seq"]: p["t_start_s"] - th for p in plans if p["vehicle_id"] == 3}
    pubs = faults["daemons"]["3"]["plan_publications"]
    assert [s for s, _ in pubs] == sorted(start)         # every accepted plan went out
    slow = [(s, t) for s, t in pubs if start[s] < 3.0]
    # a result within the deadline arrives (and the plan goes out) 0.5 s after its start:
    # exactly, on the 50 ms tick grid
    assert len(slow) >= 2 and all(abs(t - start[s] - 0.5) < 1e-6 for s, t in slow), pubs
    # the solve started in [3, 4): 3.5 s late > solve_deadline_s: rejected, counted; no plan
    # starts in that window; the worker was busy meanwhile (no other solve)
    assert _c(faults, 3, "solve.late") == 1
    assert not any(3.0 <= t0 < 4.0 for t0 in start.values()), start
    assert _c(faults, 3, "solve.skipped_busy") > 0
    # every slow job was delayed: the accepted ones, the late one, and any IPOPT refused
    other = (_c(faults, 3, "solve.submitted") - _c(faults, 3, "solve.accepted")
             - _c(faults, 3, "solve.late"))
    assert len(slow) + 1 <= _c(faults, 3, "fault.solver.delayed") <= len(slow) + 1 + other
    # the next solve starts when the late result came in (3.5 s after a start in [3, 4)),
    # is on time and is accepted: the previous plan was in force until then (younger than
    # plan_max_age_s), none expired
    t_late0 = next(t0 for t0 in sorted(start.values()) if t0 >= 4.0)
    prev = max(t0 for t0 in start.values() if t0 < 3.0)
    assert 3.0 + 3.5 - 1e-6 <= t_late0 < 4.0 + 3.5, (prev, t_late0)
    assert t_late0 - prev <= MAX_AGE_S
    assert _c(faults, 3, "plan.expired") == 0
    assert all(e[1] in ("running", "degraded", "braking") for e in
               faults["daemon_status"]["3"] if 1.0 <= e[0] < DURATION_S - TS)
