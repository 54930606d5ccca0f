"""Clock jumps in a SITL run (docs/reliability.md F9).

One 8 s lockstep run (~30 s of wall time on the 2-core machine): the simulation clock the
daemons follow (the Clock messages, and with them the radio's range stamps) jumps forward
by 1.5 s at 2 s and backward by 1 s at 5 s of mission time (``clock-jump:at=T,by=S``).

Bounds from the configuration: Ts = 50 ms (one Clock step), the EKF's catch-up limit
(``planner.daemon._MAX_CATCHUP_STEPS`` = 20 steps: a longer gap is one long prediction, as
after a stall), the ideal radio (10 Hz TDMA frames, 3 pairs, no loss).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from planner.config import EstimationSection
from planner.daemon import _MAX_CATCHUP_STEPS
from sim.faults import parse_fault
from sim.runner import RunConfig, SitlRun

TS = RunConfig().clock_period_s
LAG_S = EstimationSection().lag_s      # the EKF runs this far behind the daemon's clock
FWD_AT, FWD_BY = 2.0, 1.5
BACK_AT, BACK_BY = 5.0, -1.0
DURATION_S = 8.0


@pytest.fixture(scope="module")
def clock_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("clock_jumps")
    cfg = RunConfig(duration_s=DURATION_S, seed=0, out_dir=str(out), faults=(
        parse_fault(f"clock-jump:at={FWD_AT:g},by={FWD_BY:g}"),
        parse_fault(f"clock-jump:at={BACK_AT:g},by={BACK_BY:g}")))
    res = SitlRun(cfg).run()
    return res, json.loads((out / "faults.json").read_text()), np.load(out / "recording.npz")


def _c(faults, vid, name):
    return faults["daemons"][str(vid)]["counters"].get(name, 0)


def test_clock_jumps_are_applied_and_recorded(clock_run):
    res, faults, _ = clock_run
    ev = [(e["t_s"], e["event"], e.get("daemon_time_before_s"), e.get("daemon_time_after_s"))
          for e in faults["events"]]
    assert ev == [(FWD_AT, "clock jumped by +1.5 s", FWD_AT, FWD_AT + FWD_BY),
                  (BACK_AT, "clock jumped by -1 s", BACK_AT + FWD_BY,
                   BACK_AT + FWD_BY + BACK_BY),
                  (BACK_AT - BACK_BY, "clock caught up with the time before the jump", None,
                   None)]
    # the simulation did not wait and nobody stalled or failed a tick
    assert res.record["clock_ticks"] == round(DURATION_S / TS)
    assert res.record["barrier_stalls"] == 0
    assert res.record["daemon_exit_codes"] == {1: 0, 2: 0, 3: 0}
    for vid in (1, 2, 3):
        assert _c(faults, vid, "tick.errors") == 0
        assert _c(faults, vid, "lockstep.peer_timeout") == 0
    assert res.record["min_distance_m"] >= 1.0


def test_a_forward_jump_beyond_the_catch_up_limit_is_handled_like_a_stall(clock_run):
    _, faults, rec = clock_run
    assert FWD_BY / TS > _MAX_CATCHUP_STEPS
    th = float(rec["t_handover"])
    st, sv, sp = rec["state_t"] - th, rec["state_vehicle"], rec["state_P"]
    for vid in (2, 3):
        # one long prediction over the gap, not 30 steps with inputs nobody measured
        assert _c(faults, vid, "ekf.catchup_jumps") == 1
        t = st[sv == vid]
        P = sp[sv == vid]
        gaps = np.diff(t)
        k = int(np.argmax(gaps))
        # the States (daemon time) jump once by the jump + one step, at the jump
        assert abs(gaps[k] - (FWD_BY + TS)) < 1e-6, gaps[k]
        assert abs(t[k] - (FWD_AT - TS - LAG_S)) < 1e-5   # the Clock stamps carry +1 us
        assert np.sum(gaps > 2 * TS) == 1
        # ... over which the covariance grew (1.5 s of process noise)
        assert np.trace(P[k + 1]) > np.trace(P[k])


def test_a_backward_jump_holds_the_clock_brakes_and_never_rewinds_the_ekf(clock_run):
    res, faults, rec = clock_run
    th = float(rec["t_handover"])
    n_held = round(-BACK_BY / TS)
    for vid in (1, 2, 3):
        # the daemon's clock never goes back: it holds for the ticks until the simulation
        # clock is past the last one it committed to, and counts them
        assert _c(faults, vid, "clock.not_advancing") == n_held
        # ... and commands zero velocity in exactly those ticks, not the plan at a frozen
        # time (which is a constant velocity flown blind)
        sp = rec[f"setpoints_{vid}"]
        t = sp[:, 0] - th
        held = (t >= BACK_AT - 1e-6) & (t < BACK_AT - BACK_BY - 1e-6)
        assert held.sum() == n_held
        assert np.all(sp[held, 1:] == 0.0)
        assert np.any(sp[(t >= BACK_AT - 1.0) & (t < BACK_AT), 1:] != 0.0), \
            (vid, {k: v for k, v in faults["daemons"][str(vid)]["counters"].items()
                   if k.startswith(("guard", "solve", "plan"))},
             [e for e in faults["daemon_status"][str(vid)] if 3.5 <= e[0] <= 5.0])  # flying
    # the EKFs never went back: every follower's State times strictly increase
    st, sv = rec["state_t"], rec["state_vehicle"]
    for vid in (2, 3):
        assert np.all(np.diff(st[sv == vid]) > 0)
    # the ranges stamped in the repeated second are refused on receipt as replays (each is
    # older than its pair's last one; those of the last TDMA frame equal it up to rounding,
    # at most one per pair may pass); each daemon hears every range
    n_rep = faults["events"][2]["ranges_published_in_repeated_time"]
    assert n_rep >= 3 * 10 * (-BACK_BY) * 0.6        # 3 pairs x 10 Hz x 1 s, less losses
    for vid in (1, 2, 3):
        n = _c(faults, vid, "range.rejected.stale_replayed")
        assert n_rep - 3 <= n <= n_rep, (n, n_rep)
