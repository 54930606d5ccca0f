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
  right after the next one;
* ``zenoh-drop:share=0.4,keys=twist|plan,vehicle=3,from=1``: per link, on the receive side:
  vehicle 3 loses 40 % of the leader's twists and plans; vehicle 2 and the observer get
  them all.

The same run checks the run's records (F11): States, Plans, the setpoints each daemon
sent its vehicle and the Status messages, against what was published, received and lost.

The bounds come from the configuration (tests/system/test_faults.py) and the fault plan.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from planner.config import PlanningSection, SafetySection
from sim.faults import check_faults, daemon_spec, fault_spec, parse_fault
from sim.runner import RunConfig, SitlRun

TS = RunConfig().clock_period_s
PLAN_MAX_AGE_S = SafetySection().neighbour_plan_max_age_s
MAX_AGE_S = RunConfig().plan_max_age_s          # own plan: expired when older
DELAY_S, DELAY_AT_S = 3.5, 2.0
RX_SHARE = 0.4
SPECS = ("zenoh-drop:share=0.3,keys=plan|state,vehicle=2",
         f"zenoh-delay:delay={DELAY_S:g},keys=plan,vehicle=3,at={DELAY_AT_S:g}",
         "zenoh-reorder:share=0.3,keys=state,vehicle=3",
         f"zenoh-drop:share={RX_SHARE:g},keys=twist|plan,vehicle=3,from=1")
DURATION_S = 8.0
D_UP_M = PlanningSection().d_up_m
_OUT: dict = {}      # the module's run directory (the fixture's)


@pytest.fixture(scope="module")
def zenoh_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("zenoh_faults")
    cfg = RunConfig(duration_s=DURATION_S, seed=0, out_dir=str(out),
                    faults=tuple(parse_fault(s) for s in SPECS))
    res = SitlRun(cfg).run()
    _OUT["dir"] = out
    return (res, json.loads((out / "faults.json").read_text()),
            json.loads((out / "plans.json").read_text()))


def _true_distance_m(res, a: int, b: int, t_run_s: float) -> float:
    """True distance of vehicles a and b at ``t_run_s`` after the hand-over."""
    rec = np.load(_OUT["dir"] / "recording.npz")
    tt, tq = rec["truth_t"], rec["truth_poses"]
    k = min(int(np.searchsorted(tt, float(rec["t_handover"]) + t_run_s)), len(tt) - 1)
    return float(np.linalg.norm(tq[k, a - 1, :3] - tq[k, b - 1, :3]))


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
        # a row lost (1 s = neighbour_timeout_s), p = 0.3^20; "neighbour": within Du, with
        # 1 m to spare for the estimates (two followers are not kept within Du of each
        # other, only of the leader: the connectivity tree's edges)
        for e in faults["daemon_status"][str(vid)]:
            if e[0] < 0.5:
                continue
            near = {j for j in {1, 2, 3} - {vid}
                    if _true_distance_m(res, vid, j, e[0]) < D_UP_M - 1.0}
            assert near <= set(e[2]), (e, near, faults["daemon_status"][str(vid)])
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
    # setpoints: every one a daemon sent reached its vehicle and is recorded (no MAVLink
    # fault in this run; Zenoh faults do not touch the flight link); Status: every one
    # published is recorded (statuses.jsonl), none of them refused
    out = res.files[0].rsplit("/", 1)[0]
    acc = json.loads(open(f"{out}/records.json").read())
    rec = np.load(recording)
    lines = [json.loads(x) for x in open(f"{out}/statuses.jsonl")]
    for vid in ("1", "2", "3"):
        sp = acc["setpoints"][vid]
        assert sp["sent"] == sp["read"] == sp["forwarded"] == sp["recorded"] == \
            sp["vehicle_received"] == sp["vehicle_accepted"] == \
            rec[f"setpoints_{vid}"].shape[0] + rec[f"setpoints_at_stop_{vid}"].shape[0] > 100, sp
        assert sp["datagrams_lost_to_vehicle"] == 0, sp
        st = acc["status"][vid]
        assert st["published"] == st["recorded"] == \
            sum(1 for x in lines if x["vehicle_id"] == int(vid)) > 10, st
    assert observed["status.received"] == observed["status.accepted"] == len(lines)


def test_a_receive_side_drop_loses_only_the_chosen_link(zenoh_run):
    """Vehicle 3 lost 40 % of the leader's twists and plans on its receive path; vehicle 2
    and the observer got every one, and vehicle 3 got every plan of vehicle 2.  Vehicle 3
    never waited for a message it had dropped (its neighbours' acks were rewritten)."""
    res, faults, plans = zenoh_run
    c3 = faults["daemons"]["3"]["counters"]
    c2 = faults["daemons"]["2"]["counters"]
    observed = faults["observer_counters"]
    n = d = 0
    for kind in ("twist", "plan"):
        pub = _c(faults, 1, f"{kind}.published")
        elig = c3.get(f"fault.rx.{kind}.eligible.1", 0)
        drop = c3.get(f"fault.rx.{kind}.dropped.1", 0)
        assert drop == c3.get(f"{kind}.dropped_on_receive", 0)
        n, d = n + elig, d + drop
        # nothing the observer got from the leader was lost on its way (the observer's
        # session is not the faulty one)
        if kind == "twist":
            assert observed["twist.accepted"] == observed["twist.received"] == pub > 100
            # every twist that reached 3 was eligible (the leader's only, the whole run);
            # the one of the last tick (step 159: nobody waits for its ack) races the
            # daemons' SIGINT, at 3 as at 2: one may be missing at each
            assert c3["twist.received"] + drop == elig
            assert pub - 1 <= elig <= pub and pub - 1 <= c2["twist.received"] <= pub
        else:
            # plans end 2 s before the mission (fixed tf): no race; vehicle 2 got every
            # plan of 1 and 3, vehicle 3 every plan of 2 and those of 1 not dropped
            assert elig == pub == sum(1 for p in plans if p["vehicle_id"] == 1)
            assert c2["plan.received"] == pub + _c(faults, 3, "plan.published")
            assert c3["plan.received"] == pub - drop + _c(faults, 2, "plan.published")
    # one draw per eligible message: Binomial(n, 0.4), within 3 standard deviations
    assert abs(d - RX_SHARE * n) <= 3 * math.sqrt(n * RX_SHARE * (1 - RX_SHARE)), (d, n)
    assert d > 0
    # only 3 has the filter: no one else counts a receive-side fault
    for vid in (1, 2):
        c = faults["daemons"][str(vid)]["counters"]
        assert not [k for k in c if k.startswith("fault.rx.") or "dropped_on_receive" in k]
    # the leader's acks that named a dropped twist or plan were rewritten at 3, so 3's
    # lockstep never waited for one (no peer time-out: the first test), and what 3 refused
    # is what it received minus what it accepted, as always
    assert c3.get("fault.rx.tick.rewritten", 0) > 0
    assert _c(faults, 3, "lockstep.peer_timeout") == 0
    for kind in ("twist", "plan"):
        refused = sum(v for k, v in c3.items() if k.startswith(f"{kind}.rejected."))
        assert c3[f"{kind}.received"] == c3[f"{kind}.accepted"] + refused
    # the run's fault record lists what the receiving daemon counted for this fault
    entry = next(f for f in faults["faults"] if f["spec"].endswith("from=1,vehicle=3"))
    assert set(entry["daemons"]) == {"3"}
    assert entry["daemons"]["3"]["fault.rx.plan.eligible.1"] == _c(faults, 1, "plan.published")


@pytest.mark.parametrize("spec, message", [
    ("zenoh-drop:share=0.4,keys=plan,from=1", "from= needs vehicle=, the receiving daemon"),
    ("zenoh-drop:share=0.4,keys=plan,vehicle=2,from=2", "receives nothing from itself"),
    ("zenoh-delay:delay=1,keys=plan,vehicle=2,from=1", "implemented for zenoh-drop only"),
    ("zenoh-drop:share=0.4,keys=plan,vehicle=2,from=1|x", "from must be vehicle ids"),
])
def test_bad_receive_side_specs_are_one_clear_error(spec, message):
    with pytest.raises(ValueError, match=message.replace("|", r"\|")):
        parse_fault(spec)


@pytest.mark.parametrize("specs, message", [
    (["zenoh-drop:share=0.4,keys=plan,vehicle=3,from=4"], "vehicle 4 not in 1..3"),
    (["zenoh-drop:share=0.4,keys=plan,vehicle=3,from=1",
      "zenoh-drop:share=0.1,keys=plan|state,vehicle=3,from=1|2,at=2"], "overlap"),
    (["zenoh-drop:share=0.4,keys=plan,vehicle=3,from=1", "restart:vehicle=3,at=2"],
     "receive-side Zenoh fault on a restarted daemon"),
])
def test_receive_side_specs_are_checked_against_the_run(specs, message):
    with pytest.raises(ValueError, match=message):
        check_faults([parse_fault(s) for s in specs], 3, DURATION_S)


def test_receive_side_and_publish_side_faults_on_one_daemon_coexist():
    specs = ["zenoh-drop:share=0.4,keys=plan,vehicle=3,from=1",
             "zenoh-drop:share=0.4,keys=plan,vehicle=3",          # what 3 publishes
             "zenoh-drop:share=0.4,keys=plan,vehicle=3,from=2"]   # another sender
    faults = [parse_fault(s) for s in specs]
    check_faults(faults, 3, DURATION_S)
    assert [parse_fault(fault_spec(f)) for f in faults] == faults
    assert daemon_spec(faults[0], seed=5) == "zenoh-drop:share=0.4,keys=plan,from=1,seed=5"
