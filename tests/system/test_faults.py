"""Fault injection in `cg-sim run --fault SPEC` (docs/sitl.md, docs/reliability.md F1-F5).

Every run here is a real SITL run: MuJoCo, the PX4-like autopilots over UDP MAVLink, the
radio and the clock over loopback Zenoh, three `cg-planner run` daemons as processes; the
faults are real signals (SIGKILL, SIGSTOP/SIGCONT) and real dropped datagrams.  Short
missions (8-9 s, 3 vehicles; ~20-30 s of wall time each on the loaded 2-core machine).

The bounds come from the configuration, not from the runs:

* Ts = 50 ms (``RunConfig.clock_period_s``: the daemons tick, and the runner samples the
  autopilots' flight modes, once per Ts);
* ``safety.neighbour_timeout_s`` (1 s): a neighbour whose newest State is older is absent;
* ``daemon.status_period_s`` (0.5 s): how late a Status can show it;
* the autopilot's ``offboard_loss_timeout_s`` (1 s, PX4's COM_OF_LOSS_T): OFFBOARD with no
  setpoint for longer -> HOLD;
* the vehicle link's ``link_timeout_s`` (3 s) and the vehicle's 1 Hz heartbeat;
* the HOLD position loop (``sim.control``: P 1/s on position, P 2/s on velocity): a damped
  second-order loop, zeta = 0.71, omega_n = 1.41 rad/s, envelope exp(-t / 1 s), so a speed
  v0 at the switch is below sqrt(2) v0 exp(-t / 1 s) (+ 0.5 s for the attitude loop);
* yl = ``planner.collision_m`` (1 m).
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from flight.link import LinkConfig
from planner.config import DaemonSection, PlanningSection, SafetySection
from planner.model import leader_frame_state
from sim.autopilot import AutopilotConfig
from sim.faults import (ClockJumpFault, FreezeFault, KillFault, MavlinkLossFault,
                        RangeDropoutFault, RangeOutlierFault, SolverFault, ZenohFault,
                        fault_spec, parse_fault)
from sim.runner import RunConfig, RunError, SitlRun

ROOT = Path(__file__).resolve().parents[2]
TS = RunConfig().clock_period_s
NEIGHBOUR_TIMEOUT_S = SafetySection().neighbour_timeout_s
STATUS_PERIOD_S = DaemonSection().status_period_s
OFFBOARD_LOSS_S = AutopilotConfig().offboard_loss_timeout_s
LINK_TIMEOUT_S = LinkConfig(connection="udpout:127.0.0.1:1").link_timeout_s
YL_M = PlanningSection().collision_m
HOLD_TAU_S = 1.0          # 1 / (zeta omega_n) of the HOLD loop (module docstring)


def _first(entries, pred):
    return next((e for e in entries if pred(e)), None)


def _speeds(rec):
    t = rec["truth_t"] - float(rec["t_handover"])
    q = rec["truth_poses"]
    v = np.linalg.norm(np.diff(q[:, :, :3], axis=0), axis=-1) / np.diff(t)[:, None]
    return t[1:], v


def _setpoint_times(rec, vid):
    return rec[f"setpoints_{vid}"][:, 0] - float(rec["t_handover"])


def _assert_hold_after_last_setpoint(faults, rec, vid, t_fault):
    """The autopilot of ``vid`` switched OFFBOARD -> HOLD within its offboard-loss timeout
    of the last setpoint that reached it before ``t_fault``."""
    ts = _setpoint_times(rec, vid)
    t_last = ts[ts < t_fault].max()
    modes = faults["autopilot_modes"][str(vid)]
    hold = _first(modes, lambda e: e[0] > t_last and e[1] == "HOLD")
    assert hold is not None, modes
    assert t_last + OFFBOARD_LOSS_S < hold[0] <= t_last + OFFBOARD_LOSS_S + TS + 1e-6, (t_last, modes)
    return hold[0]


def _drop_time(status, gone, t_fault):
    """Mission time of the first Status after ``t_fault`` whose neighbours lack ``gone``."""
    before = [e for e in status if e[0] < t_fault]
    assert before and gone in before[-1][2], status       # it was a neighbour
    e = _first(status, lambda e: e[0] >= t_fault and gone not in e[2])
    assert e is not None, status
    return e[0]


# ------------------------------------------------------------------------------ grammar
@pytest.mark.parametrize("spec, fault", [
    ("kill:vehicle=3,at=6", KillFault(3, 6.0)),
    ("freeze:vehicle=2,at=5,for=3", FreezeFault(2, 5.0, 3.0)),
    ("mavlink-loss:vehicle=2,at=5,for=2", MavlinkLossFault(2, 5.0, 2.0)),
    ("range-dropout:at=4,for=3", RangeDropoutFault(4.0, 3.0)),
    ("range-dropout:at=4,for=3,pair=2-1", RangeDropoutFault(4.0, 3.0, (1, 2))),
    ("range-outlier:share=0.05,bias=2", RangeOutlierFault(0.05, 2.0)),
    ("zenoh-drop:share=0.3,keys=state|plan,vehicle=2",
     ZenohFault("drop", ("plan", "state"), 0.3, 0.0, 2)),
    ("zenoh-delay:delay=0.4,keys=plan,at=1,for=2", ZenohFault("delay", ("plan",), 1.0, 0.4,
                                                              None, 1.0, 2.0)),
    ("zenoh-reorder:share=0.5,keys=twist,vehicle=1", ZenohFault("reorder", ("twist",), 0.5,
                                                                0.0, 1)),
    ("solver-slow:vehicle=3,delay=0.5,for=3", SolverFault("slow", 3, 0.5, 0.0, 3.0)),
    ("solver-fail:vehicle=2,at=1.5", SolverFault("fail", 2, 0.0, 1.5)),
    ("clock-jump:at=3,by=-1.5", ClockJumpFault(3.0, -1.5)),
])
def test_fault_specs_parse_into_frozen_dataclasses(spec, fault):
    assert parse_fault(spec) == fault
    assert parse_fault(fault_spec(fault)) == fault      # the canonical SPEC round-trips
    with pytest.raises(Exception):
        fault.at_s = 1.0          # frozen


@pytest.mark.parametrize("args, message", [
    (["--fault", "explode:vehicle=1"], "unknown fault kind 'explode'"),
    (["--fault", "kill:vehicle=3"], "kill needs at"),
    (["--fault", "freeze:vehicle=2,at=1,for=-1"], "for must be finite and > 0"),
    (["--fault", "kill:vehicle=x,at=1"], "vehicle must be an integer id"),
    (["--fault", "range-outlier:share=2,bias=1"], "share must be in [0, 1]"),
    (["--fault", "range-dropout:at=1,for=1,pair=1-1"], "pair must be two different ids"),
    (["--fault", "kill:vehicle=3,at=1,for=2"], "kill takes no for"),
    (["--fault", "kill:vehicle=9,at=1"], "vehicle 9 not in 1..3"),
    (["--duration", "5", "--fault", "kill:vehicle=2,at=6"], "is not before the mission's end"),
    (["--fault", "kill:vehicle=2,at=1", "--fault", "freeze:vehicle=2,at=2,for=1"], "overlap"),
    (["--fault", "zenoh-drop:share=0.3,keys=tick"], "keys must be one or more of plan|state"),
    (["--fault", "solver-slow:vehicle=2"], "solver-slow needs delay"),
    (["--fault", "clock-jump:at=1,by=-2"], "the clock would be set before 0"),
    (["--realtime", "--fault", "solver-fail:vehicle=2"], "needs a lockstep run"),
])
def test_bad_fault_specs_are_one_clear_line_and_exit_2(args, message):
    p = subprocess.run([sys.executable, "-m", "sim.cli", "run", *args], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert message in p.stderr and "Traceback" not in p.stderr, p.stderr


# ------------------------------------------------------------------------------ runs
@pytest.fixture(scope="module")
def kill_run(tmp_path_factory):
    """`cg-sim run --fault kill:vehicle=3,at=3`, 8 s (the CLI, --json and faults.json)."""
    out = tmp_path_factory.mktemp("kill")
    p = subprocess.run([sys.executable, "-m", "sim.cli", "run", "--robots", "3", "--duration",
                        "8", "--seed", "0", "--fault", "kill:vehicle=3,at=3", "--out",
                        str(out), "--json", str(out / "run.json")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    return (json.loads((out / "faults.json").read_text()),
            json.loads((out / "run.json").read_text()), np.load(out / "recording.npz"))


def test_a_killed_neighbour_is_dropped_in_time_and_the_others_keep_planning(kill_run):
    faults, js, rec = kill_run
    t_kill = 3.0
    ev = faults["events"]
    assert [e["event"] for e in ev] == ["daemon killed (SIGKILL)"]
    assert t_kill <= ev[0]["t_s"] < t_kill + TS and ev[0]["exit_code"] == -signal.SIGKILL
    assert js["record"]["daemon_exit_codes"]["3"] == -signal.SIGKILL
    assert js["config"]["faults"] == ["kill:vehicle=3,at=3"]
    assert js["record"]["faults"]["events"] == ev
    # the killed daemon's newest State is of its last tick (t_kill - Ts); a survivor drops
    # it at its first tick with a State older than neighbour_timeout_s, its Status shows it
    # within a status period
    lo = t_kill - TS + NEIGHBOUR_TIMEOUT_S
    hi = t_kill + NEIGHBOUR_TIMEOUT_S + TS + STATUS_PERIOD_S
    for vid in ("1", "2"):
        status = faults["daemon_status"][vid]
        t_drop = _drop_time(status, 3, t_kill)
        assert lo <= t_drop <= hi, (vid, t_drop, status)
        # ... and keeps planning: in RUNNING / DEGRADED until the shutdown, plans after the
        # drop; BRAKING only if its range guard tripped (the two survivors coming within
        # the guard's distance is flight, not the fault: a numerically different solve,
        # session 11, took this seed's pair to 1.87 m and braked them at 6 s)
        braked = faults["daemons"][vid]["counters"].get("guard.trips", 0) > 0
        allowed = ("running", "degraded", "braking") if braked else ("running", "degraded")
        assert all(e[1] in allowed for e in status
                   if 0.5 <= e[0] < js["config"]["duration_s"] - TS), status
        plans = faults["faults"][0]["plans_after_start"][vid]
        assert plans >= 3, plans       # replan every 1 s over the 5 s left (the last ~1 s final)
    assert faults["faults"][0]["plans_after_start"]["3"] == 0
    assert js["record"]["min_distance_m"] >= YL_M
    # the killed vehicle's autopilot is not left on the last command
    _assert_hold_after_last_setpoint(faults, rec, 3, t_kill)
    assert faults["offboard_losses_in_mission"]["3"] == 1
    assert js["record"]["min_distance_m"] >= YL_M


@pytest.fixture(scope="module")
def link_loss_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mavlink_loss")
    cfg = RunConfig(duration_s=9.0, seed=0, out_dir=str(out),
                    faults=(parse_fault("mavlink-loss:vehicle=2,at=2,for=6"),))
    res = SitlRun(cfg).run()
    return res, json.loads((out / "faults.json").read_text()), np.load(out / "recording.npz")


def test_a_lost_flight_link_ends_in_hold_and_zero_speed_never_an_old_command(link_loss_run):
    res, faults, rec = link_loss_run
    t0, t1 = 2.0, 8.0
    assert [(e["t_s"], e["event"]) for e in faults["events"]] == [
        (t0, "MAVLink link lost"), (t1, "MAVLink link restored")]
    dropped = faults["tap_fault_dropped"]["2"]
    assert dropped["from_daemon"] > 0 and dropped["to_daemon"] > 0   # real traffic was cut
    ts = _setpoint_times(rec, 2)
    assert not np.any((ts >= t0) & (ts < t1)), "a setpoint reached the autopilot in the loss"
    t_hold = _assert_hold_after_last_setpoint(faults, rec, 2, t0)
    modes = faults["autopilot_modes"]["2"]
    assert not any(t_hold <= e[0] < t1 and e[1] == "OFFBOARD" for e in modes), modes
    # speed to ~0 under HOLD: below 0.1 m/s once sqrt(2) v_hold exp(-t / tau) is
    t, v = _speeds(rec)
    v_hold = float(v[np.searchsorted(t, t_hold), 1])
    t_settle = t_hold + HOLD_TAU_S * math.log(math.sqrt(2) * v_hold / 0.1) + 0.5
    assert t_settle < t1 - 0.3, (t_hold, v_hold, t_settle)   # the test has a window to look at
    window = (t >= t_settle) & (t < t1)
    assert v[window, 1].max() < 0.1, (v_hold, t_settle, v[window, 1].max())
    # the daemon knows: its link goes not alive (no heartbeat for link_timeout_s) -> FAULT
    status = faults["daemon_status"]["2"]
    fault = _first(status, lambda e: e[0] >= t0 and e[1] == "fault")
    assert fault is not None, status
    assert t0 - 1.0 + LINK_TIMEOUT_S <= fault[0] <= t0 + LINK_TIMEOUT_S + TS + STATUS_PERIOD_S
    # the others were not affected
    for vid in ("1", "3"):
        assert [e[1] for e in faults["autopilot_modes"][vid]] == ["HOLD", "OFFBOARD"]
    assert res.record["min_distance_m"] >= YL_M


@pytest.fixture(scope="module")
def freeze_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("freeze")
    cfg = RunConfig(duration_s=8.0, seed=0, out_dir=str(out), faults=tuple(parse_fault(s) for s in (
        "freeze:vehicle=2,at=3,for=2", "range-dropout:at=1.5,for=1",
        "range-outlier:share=0.05,bias=2")))
    res = SitlRun(cfg).run()
    return res, json.loads((out / "faults.json").read_text()), np.load(out / "recording.npz")


def test_a_frozen_daemon_is_not_waited_for_and_rejoins_after_sigcont(freeze_run):
    res, faults, rec = freeze_run
    t0, t1 = 3.0, 5.0
    assert [(e["t_s"], e["event"]) for e in faults["events"]] == [
        (t0, "daemon frozen (SIGSTOP)"), (t1, "daemon resumed (SIGCONT)")]
    # the clock did not wait: every tick of the mission was published, none stalled
    assert res.record["clock_ticks"] == round(8.0 / TS)
    assert res.record["barrier_stalls"] == 0
    assert res.record["daemon_exit_codes"] == {1: 0, 2: 0, 3: 0}
    _assert_hold_after_last_setpoint(faults, rec, 2, t0)
    lo = t0 - TS + NEIGHBOUR_TIMEOUT_S
    hi = t0 + NEIGHBOUR_TIMEOUT_S + TS + STATUS_PERIOD_S
    tt, tq, th = rec["truth_t"], rec["truth_poses"], float(rec["t_handover"])
    relisted = 0
    for vid in ("1", "3"):
        status = faults["daemon_status"][vid]
        drop = _drop_time(status, 2, t0)
        assert drop <= hi, status
        if drop < lo:
            # before the timeout only if vehicle 2's last State (sent at the freeze) had
            # fallen out of Du of this vehicle (its estimate; 1 m to spare for the
            # estimates): the neighbour set is the fresh States within Du.  Seen once (git
            # 05d99ac): vehicle 3 flew away from the frozen one and dropped it at 3.55 s
            d = np.linalg.norm(_leader_frame_at(rec, drop, int(vid))[:3]
                               - _leader_frame_at(rec, t0, 2)[:3]) if vid != "1" else \
                np.linalg.norm(_leader_frame_at(rec, t0, 2)[:3])
            assert d > PlanningSection().d_up_m - 1.0, (drop, d, status)
        back = _first(status, lambda e: e[0] >= t1 and 2 in e[2])
        # the resumed daemon's first State comes with its first tick after SIGCONT, and a
        # vehicle within Du (1 m to spare for the estimates) lists it again at once; one
        # farther away lists it once it comes within Du (the frozen vehicle hovered while
        # the others flew on: 7.2 m from vehicle 3 in one run)
        k = min(int(np.searchsorted(tt, th + t1)), len(tt) - 1)
        if np.linalg.norm(tq[k, int(vid) - 1, :3] - tq[k, 1, :3]) < PlanningSection().d_up_m - 1.0:
            assert back is not None and back[0] <= t1 + 2 * TS + STATUS_PERIOD_S, status
            relisted += 1
    assert relisted >= 1            # at least one of them was near enough to be checked
    assert res.record["min_distance_m"] >= YL_M


def _leader_frame_at(rec, t_mission_s, vid):
    """Vehicle ``vid``'s true leader-frame state at ``t_mission_s`` (the recorded truth)."""
    tt, th = rec["truth_t"], float(rec["t_handover"])
    k = min(int(np.searchsorted(tt, th + t_mission_s)), len(tt) - 1)
    return leader_frame_state(rec["truth_poses"][k])[vid - 2]


def test_a_frozen_followers_estimate_after_sigcont_holds_its_error(freeze_run):
    """After the 2 s SIGSTOP the EKF catches up step by step with the leader's twists that
    arrived meanwhile (not one long prediction with the last twist held: the leader turned
    at up to 0.8 rad/s; that put the first State 3.9 m and 2.4 rad off, NEES 2700), and the
    steps whose own velocity was not measured carry its uncertainty (without it: 2.7 m off
    with a 0.2 m sigma, NEES 136).  So the first State after SIGCONT holds its error: NEES
    below the 99.9 % point of chi2(4) (18.5), and so does the State 1 s later."""
    _, faults, rec = freeze_run
    c = faults["daemons"]["2"]["counters"]
    assert c.get("ekf.catchup_jumps", 0) == 0 and c.get("ekf.catchup_steps", 0) >= 30, c
    assert c.get("ekf.own_input_missing_steps", 0) > 0, c
    m = rec["state_vehicle"] == 2
    t_s = rec["state_t"][m] - float(rec["t_handover"])
    xs, Ps = rec["state_x_hat"][m], rec["state_P"][m]
    for t_check in (5.0, 6.0):
        k = int(np.argmax(t_s >= t_check - 0.1))
        e = xs[k] - _leader_frame_at(rec, t_s[k], 2)
        e[3] = (e[3] + math.pi) % (2 * math.pi) - math.pi
        assert e @ np.linalg.solve(Ps[k], e) < chi2.ppf(0.999, 4), (t_s[k], e,
                                                                   np.sqrt(np.diag(Ps[k])))


def test_range_dropouts_and_outliers_are_injected_and_counted(freeze_run):
    res, faults, _ = freeze_run
    by = {f["kind"]: f for f in faults["faults"]}
    d = by["range-dropout"]["counts"]
    # ideal radio (no loss, all pairs within Du): 10 Hz x 3 pairs x 1 s of TDMA slots
    assert d["dropped"] == d["eligible"] == 30
    o = by["range-outlier"]["counts"]
    assert o["eligible"] == res.record["ranges_published"]
    n, p = o["eligible"], 0.05
    assert abs(o["outliers"] - n * p) <= 3 * math.sqrt(n * p * (1 - p)), o


def test_an_unplanned_death_in_a_fault_run_is_still_an_error(tmp_path):
    done = {}

    def progress(phase, t, run):
        if phase == "mission" and not done and t - run.t_handover > 2.0:
            os.kill(run.daemons[1].proc.pid, signal.SIGKILL)
            done["yes"] = True

    run = SitlRun(RunConfig(duration_s=5.0, seed=1, out_dir=str(tmp_path),
                            faults=(parse_fault("kill:vehicle=3,at=1"),)), progress)
    with pytest.raises(RunError, match=r"planner daemon 2 exited with status -9 during mission"):
        run.run()
    assert done


def test_the_barrier_waits_for_all_but_the_released_and_again_after_rejoin():
    from planner.peers import TickAck
    from sim.clock import TickBarrier
    b = TickBarrier((1, 2, 3))
    for v in (1, 2, 3):
        b.on_message(TickAck(v, 4, 0.2, 0.15, -1.0, 2))
    b.release(3)                                   # planned kill / freeze
    for v in (1, 2):
        b.on_message(TickAck(v, 5, 0.25))
    assert b.wait_all(5, 0.5)                      # 3 is not waited for
    b.on_message(TickAck(3, 9, 0.45))              # a stand-in or a stray ack: ignored
    assert b.last_ack(3) == TickAck(3, 4, 0.2, 0.15, -1.0, 2) and b.steps()[3] == 4
    b.rejoin(3)
    for v in (1, 2):
        b.on_message(TickAck(v, 6, 0.3))
    assert b.behind(6) == [3] and not b.wait_all(6, 0.2)   # waited for again
    assert b.stalls == 1
    b.on_message(TickAck(3, 6, 0.3))
    assert b.wait_all(6, 0.5)
    # not released: a dead daemon ends the wait at once (alive() false), counted
    assert not b.wait_all(7, 5.0, alive=lambda: False) and b.stalls == 2

