"""Zenoh faults in a SITL run (docs/reliability.md F7): a share of what daemons publish is
dropped, delayed beyond the staleness age, or reordered, in the daemons' real publish path
(``cg-planner run --test-fault``, planner.peers.faulty); the receivers' real receive path
(Zenoh over loopback, the Inbox's checks, the daemon's freshness rules) does the rest.

One 8 s lockstep run with three faults at once (~30 s of wall time on the 2-core machine):

* ``zenoh-drop:share=0.3,keys=plan|state,vehicle=2``: 30 % of vehicle 2's plans and states
  are never put on Zenoh;
* ``zenoh-delay:delay=3.5,keys=plan,vehicle=3,at=2``: vehicle 3's plans from 2 s on go out
  3.5 s late, beyond ``safety.neighbour_plan_max_age_s`` (3 s);
* ``zenoh-reorder:share=0.3,keys=state,vehicle=3``: 30 % of vehicle 3's states go out
  right after the next one.

The bounds come from the configuration (tests/system/test_faults.py) and the fault plan.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from planner.config import SafetySection
from sim.faults import parse_fault
from sim.runner import RunConfig, SitlRun

TS = RunConfig().clock_period_s
PLAN_MAX_AGE_S = SafetySection().neighbour_plan_max_age_s
MAX_AGE_S = RunConfig().plan_max_age_s          # own plan: expired when older
DELAY_S, DELAY_AT_S = 3.5, 2.0
SPECS = ("zenoh-drop:share=0.3,keys=plan|state,vehicle=2",
         f"zenoh-delay:delay={DELAY_S:g},keys=plan,vehicle=3,at={DELAY_AT_S:g}",
         "zenoh-reorder:share=0.3,keys=state,vehicle=3")
DURATION_S = 8.0


@pytest.fixture(scope="module")
def zenoh_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("zenoh_faults")
    cfg = RunConfig(duration_s=DURATION_S, seed=0, out_dir=str(out),
                    faults=tuple(parse_fault(s) for s in SPECS))
    res = SitlRun(cfg).run()
    return (res, json.loads((out / "faults.json").read_text()),
            json.loads((out / "plans.json").read_text()))


def _c(faults, vid, name):
    return faults["daemons"][str(vid)]["counters"].get(name, 0)


def test_the_swarm_keeps_planning_with_dropped_delayed_and_reordered_messages(zenoh_run):
    res, faults, plans = zenoh_run
    # the lockstep fences named only what went out: nobody waited for a withheld message
    assert res.record["clock_ticks"] == round(DURATION_S / TS)
    assert res.record["barrier_stalls"] == 0
    assert res.record["daemon_exit_codes"] == {1: 0, 2: 0, 3: 0}
    for vid in (1, 2, 3):
        assert _c(faults, vid, "lockstep.peer_timeout") == 0
        # keeps planning: fixed tf = 8 s, a replan every 1 s while >= 2 s remain, the first
        # one as soon as the neighbours are known (< 1 s): at least 6 solves; IPOPT may
        # find one infeasible (the previous plan is kept), but a new plan follows in time
        n = _c(faults, vid, "solve.submitted")
        pubs = [t for _, t in faults["daemons"][str(vid)]["plan_publications"]]
        assert n >= 6 and len(pubs) == _c(faults, vid, "solve.accepted") >= n - 2, \
            faults["daemons"][str(vid)]["counters"]
        assert pubs[0] < 1.0 and max(np.diff(pubs)) < MAX_AGE_S, pubs
        # ... and never flies on an expired plan of its own
        assert _c(faults, vid, "plan.expired") == 0
        assert all(e[1] in ("running", "degraded", "braking") for e in
                   faults["daemon_status"][str(vid)] if 0.5 <= e[0] < DURATION_S - TS)
        # a neighbour with 30 % of its 20 Hz states lost is never absent: that needs 20 in
        # a row lost (1 s = neighbour_timeout_s), p = 0.3^20
        others = {1, 2, 3} - {vid}
        assert all(set(e[2]) == others for e in faults["daemon_status"][str(vid)]
                   if e[0] >= 0.5), faults["daemon_status"][str(vid)]
    assert res.record["min_distance_m"] >= 1.0


def test_dropped_messages_never_reach_anyone_and_are_counted(zenoh_run):
    _, faults, plans = zenoh_run
    n = d = 0
    for kind in ("plan", "state"):
        elig = _c(faults, 2, f"fault.{kind}.eligible")
        drop = _c(faults, 2, f"fault.{kind}.dropped")
        # what was not dropped went out, nothing else
        assert _c(faults, 2, f"{kind}.published") == elig - drop, kind
        n, d = n + elig, d + drop
    # one draw per message: binomial(n, 0.3), within 3 standard deviations
    assert abs(d - 0.3 * n) <= 3 * math.sqrt(n * 0.3 * 0.7), (d, n)
    # the observer received exactly vehicle 2's plans that were put
    assert sum(1 for p in plans if p["vehicle_id"] == 2) == _c(faults, 2, "plan.published")
    # vehicle 2's own plans: all accepted and flown (its own plan is not what is dropped)
    assert len(faults["daemons"]["2"]["plan_publications"]) == _c(faults, 2, "solve.accepted")


def test_plans_delayed_beyond_the_staleness_age_are_ignored_and_counted(zenoh_run):
    res, faults, plans = zenoh_run
    t0 = {p["seq"]: p["t_start_s"] - res.record["t_handover_s"] for p in plans
          if p["vehicle_id"] == 3}
    pubs3 = faults["daemons"]["3"]["plan_publications"]
    late = [s for s, t in pubs3 if t >= DELAY_AT_S - 1e-6]
    assert late and _c(faults, 3, "fault.plan.delayed") == len(late)
    # the delayed plans that went out before the end did so 3.5 s after their start
    released = [s for s in late if s in t0]
    assert released and _c(faults, 3, "fault.plan.released") == len(released)
    assert all(t0[s] + DELAY_S <= DURATION_S for s in released)
    for vid in (1, 2):
        uses = faults["daemons"][str(vid)]["neighbour_plan_uses"]
        # no plan of vehicle 3 that arrived late was ever used
        assert all(not (nbr == 3 and seq in late) for nbr, seq, *_ in uses), uses
        # every use of a neighbour plan was within neighbour_plan_max_age_s of its start
        assert all(age is not None and age <= PLAN_MAX_AGE_S + 1e-6 for *_, age in uses), uses
        # ... and each solve that found no fresh plan of a neighbour it had heard from
        # counted it (plan.neighbour_stale): computed here from what went out when
        lo, hi = _expected_stale(vid, faults, plans, res.record["t_handover_s"])
        assert lo >= 2      # the solves after ~5 s: vehicle 3's newest plan is > 3 s old
        assert lo <= _c(faults, vid, "plan.neighbour_stale") <= hi


def _expected_stale(vid, faults, plans, th):
    """Bounds on ``plan.neighbour_stale`` of receiver ``vid``: at each of its solves, each
    neighbour it has heard a plan from, with no plan visible (put at least one tick before)
    that started within neighbour_plan_max_age_s.  A plan is put at its start (lockstep:
    a solve takes no simulated time), vehicle 3's delayed ones 3.5 s later; arrival within
    the solve's own tick is a race, and so are ages within 1 ms of the limit: both bounds."""
    put = []
    for p in plans:
        j, t = p["vehicle_id"], p["t_start_s"] - th
        if j == vid:
            continue
        delayed = j == 3 and t >= DELAY_AT_S - 1e-6
        put.append((j, t, t + DELAY_S if delayed else t))
    # the solve instants are those of the accepted plans; one IPOPT refused (counted in
    # solve.submitted, no plan) may add one count per neighbour to the upper bound
    d = faults["daemons"][str(vid)]
    pubs = d["plan_publications"]
    lo, hi = 0, 2 * (d["counters"].get("solve.submitted", 0) - len(pubs))
    for _seq, t in pubs:
        for j in {1, 2, 3} - {vid}:
            vis = [ts for jj, ts, tp in put if jj == j and tp <= t - TS + 1e-6]
            surely_fresh = any(ts >= t - PLAN_MAX_AGE_S + 1e-3 for ts in vis)
            maybe_fresh = any(ts >= t - PLAN_MAX_AGE_S - 1e-3 for ts in vis)
            surely_seen = bool(vis)
            maybe_seen = any(jj == j and tp <= t + 1e-6 for jj, _, tp in put)
            lo += (not maybe_fresh) and surely_seen
            hi += (not surely_fresh) and maybe_seen
    return lo, hi


def test_reordered_states_are_refused_as_replays_by_every_receiver(zenoh_run):
    _, faults, _ = zenoh_run
    n = _c(faults, 3, "fault.state.reordered")
    elig = _c(faults, 3, "fault.state.eligible")
    assert abs(n - 0.3 * elig) <= 3 * math.sqrt(elig * 0.3 * 0.7), (n, elig)
    # every state went out (a reordered one right after the next one) ...
    assert _c(faults, 3, "state.published") == elig
    # ... and the older one, arriving second, is refused by each receiver's Inbox (vehicle
    # 3 is the only one whose states are reordered; vehicle 1 publishes none)
    for vid in (1, 2):
        assert _c(faults, vid, "state.rejected.stale_replayed") == n
    assert faults["observer_counters"]["state.rejected.stale_replayed"] == n


def test_the_run_records_lose_nothing_that_was_received_under_faults(zenoh_run):
    """What the run's observer accepted is exactly what its records hold, although 30 % of
    one vehicle's plans and states were dropped, plans delayed and states reordered: every
    accepted Plan is in plans.json, every accepted State in recording.npz; what it received
    and refused (the reordered states, as replays) is counted, not recorded."""
    res, faults, plans = zenoh_run
    observed = faults["observer_counters"]
    recording = next(f for f in res.files if f.endswith("recording.npz"))
    n_states = np.load(recording)["state_t"].size
    for kind, recorded in (("state", n_states), ("plan", len(plans))):
        received, accepted = observed.get(f"{kind}.received", 0), observed.get(f"{kind}.accepted", 0)
        refused = sum(v for k, v in observed.items() if k.startswith(f"{kind}.rejected."))
        assert accepted == recorded > 0, (kind, observed, recorded)
        assert received == accepted + refused, (kind, observed)
    # the reordered states, refused as replays
    assert observed.get("state.rejected.stale_replayed", 0) > 0, observed
    assert res.record["n_states"] == n_states and res.record["n_plans"] == len(plans)
