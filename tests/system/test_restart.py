"""A daemon restarted mid-flight rejoins (`cg-sim run --fault restart:...`,
docs/reliability.md F8).

A real SITL run (MuJoCo, PX4-like autopilots over UDP MAVLink, loopback Zenoh, three
`cg-planner run` processes): daemon 3 is SIGKILLed at 2 s and a fresh process for it is
started 0.5 s later.  The new daemon finds its vehicle armed and its neighbours' estimates
converged, hovers, fixes its estimate from a window of ranges, re-enters the lockstep
barrier and the planning.  The bounds:

* the fix is accepted with a position sigma <= JOIN_MAX_SIGMA_M (1 m) (or after the longest
  window); its own covariance must hold its error (the 99.9 % point of chi2(3), 16.3);
* at the mission's end the restarted vehicle's EKF error is below 3 sigma of its own
  covariance plus the 0.1 m of an anchor's error (the neighbours' estimates are ~0.1 m
  off: their trace(P) is ~0.03), and below 1 m outright (the fix's bound: the EKF only
  adds information);
* commands: the first setpoint after the restart is the vehicle's own velocity (within
  0.05 m/s: the telemetry is one 20 Hz sample old, the HOLD loop decelerates at
  <= 1.4 m/s^2 from the <= 0.2 m/s seen in HOLD); from then on consecutive setpoints (one per
  50 ms of simulation time) differ horizontally by at most SLEW_ACCEL x 50 ms = 0.05 m/s
  until the limiter has caught up with the plan (it is off after that, as before the
  kill), brakes (a step to zero) excepted (the vertical: the altitude floor clips it last);
* no pair of vehicles closer than yl (1 m).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.stats import chi2

from planner.config import PlanningSection
from planner.daemon import JOIN_MAX_PROBES, JOIN_MAX_SIGMA_M, SLEW_ACCEL_M_S2
from planner.rejoin import YAW_UNINFORMED_VAR
from sim.faults import RestartFault, check_faults, fault_spec, parse_fault
from sim.runner import RunConfig, SitlRun

TS = RunConfig().clock_period_s
YL_M = PlanningSection().collision_m
T_KILL, AFTER = 2.0, 0.5
DURATION = 20.0   # the join: 2 s of hover, up to two 3 s probes, then plans


def _leader_frame(tt, tq, t, vid):
    k = min(int(np.searchsorted(tt, t)), len(tt) - 1)
    p1, pi = tq[k, 0], tq[k, vid - 1]
    d = pi[:3] - p1[:3]
    c, s = math.cos(p1[3]), math.sin(p1[3])
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2],
                     (pi[3] - p1[3] + math.pi) % (2 * math.pi) - math.pi])


@pytest.fixture(scope="module")
def restart_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("restart")
    spec = f"restart:vehicle=3,at={T_KILL:g},after={AFTER:g}"
    cfg = RunConfig(duration_s=DURATION, seed=0, out_dir=str(out), faults=(parse_fault(spec),))
    res = SitlRun(cfg).run()
    return (res, json.loads((out / "faults.json").read_text()), np.load(out / "recording.npz"),
            out)


def test_restart_specs_parse_and_check():
    f = parse_fault("restart:vehicle=3,at=2,after=0.5")
    assert f == RestartFault(3, 2.0, 0.5) and parse_fault(fault_spec(f)) == f
    assert parse_fault("restart:vehicle=2,at=4").after_s == 1.0
    with pytest.raises(ValueError, match="after must be finite and > 0"):
        parse_fault("restart:vehicle=2,at=4,after=0")
    with pytest.raises(ValueError, match="the restart must come before the mission ends"):
        check_faults([RestartFault(2, 4.0, 2.0)], 3, 5.0)
    with pytest.raises(ValueError, match="overlap"):
        check_faults([RestartFault(2, 1.0, 2.0), parse_fault("freeze:vehicle=2,at=2,for=1")],
                     3, 10.0)


def test_a_restarted_daemon_rejoins_with_an_honest_estimate_and_no_command_jump(restart_run):
    res, faults, rec, out = restart_run
    ev = [(e["t_s"], e["event"]) for e in faults["events"]]
    assert ev[0] == (T_KILL, "daemon killed (SIGKILL)")
    assert ev[1] == (T_KILL + AFTER, "daemon restarted")
    assert ev[2][1] == "restarted daemon back in the barrier" and ev[2][0] > ev[1][0]
    assert res.record["daemon_exit_codes"][3] == 0          # the new process, shut down cleanly
    # it knew: joined, not the take-off prior
    stats = json.loads((out / "daemon3.json").read_text())["counters"]
    assert stats.get("join.started") == 1 and stats.get("join.fixed") == 1, stats
    # the others list it again, and it plans again
    st1 = faults["daemon_status"]["1"]
    assert any(e[0] > ev[2][0] and 3 in e[2] for e in st1), st1
    assert faults["faults"][0]["plans_after_start"]["3"] >= 2
    st3 = faults["daemon_status"]["3"]
    assert any(e[0] > ev[1][0] and e[1] in ("running", "degraded") for e in st3), st3
    # its estimate: the first State after the restart is the fix
    th = float(rec["t_handover"])
    tt, tq = rec["truth_t"], rec["truth_poses"]
    m = rec["state_vehicle"] == 3
    t_s, xs, Ps = rec["state_t"][m] - th, rec["state_x_hat"][m], rec["state_P"][m]
    after = t_s > T_KILL + AFTER
    t0, x0, P0 = t_s[after][0], xs[after][0], Ps[after][0]
    e0 = x0 - _leader_frame(tt, tq, t0 + th, 3)
    assert e0[:3] @ np.linalg.solve(P0[:3, :3], e0[:3]) < chi2.ppf(0.999, 3), (e0, P0)
    assert math.sqrt(max(np.linalg.eigvalsh(P0[:3, :3]))) <= JOIN_MAX_SIGMA_M + 0.05
    # a hovering vehicle's yaw is observable from ranges only if its neighbours move
    # enough during the window; otherwise the daemon probed (0.5 m/s forward and back, at
    # most JOIN_MAX_PROBES times): either way the fix's yaw is inside its own sigma
    assert stats.get("join.probes", 0) <= JOIN_MAX_PROBES, {k: v for k, v in stats.items()
                                                            if k.startswith("join")}
    assert P0[3, 3] < YAW_UNINFORMED_VAR                  # the probe said something
    assert abs(e0[3]) < 3.5 * math.sqrt(P0[3, 3]), (e0, P0[3, 3])
    # at the end: consistent and below 1 m
    t1, x1, P1 = t_s[-1], xs[-1], Ps[-1]
    e1 = x1 - _leader_frame(tt, tq, t1 + th, 3)
    sig1 = math.sqrt(max(np.linalg.eigvalsh(P1[:3, :3])))
    assert np.linalg.norm(e1[:3]) <= min(3 * sig1 + 0.1, 1.0), (e1, sig1)
    # commands: continue from the vehicle's velocity, then rate-limited
    sp = rec["setpoints_3"]
    ts = sp[:, 0] - th
    k = int(np.searchsorted(ts, T_KILL + AFTER))
    first = sp[k, 1:4]
    kt = min(int(np.searchsorted(tt, sp[k, 0])), len(tt) - 1)
    v_world = (tq[kt, 2, :3] - tq[kt - 1, 2, :3]) / (tt[kt] - tt[kt - 1])
    c, s = math.cos(tq[kt, 2, 3]), math.sin(tq[kt, 2, 3])
    v_body = np.array([c * v_world[0] + s * v_world[1], -s * v_world[0] + c * v_world[1],
                       v_world[2]])
    assert np.linalg.norm(first - v_body) < 0.05, (
        first, v_body, ts[k], {c: v for c, v in stats.items()
                               if c.startswith(("join", "lockstep", "solve", "link"))},
        [e[:2] for e in st3 if ev[1][0] <= e[0] <= ev[2][0] + 3.0])
    # horizontal: the altitude floor has the last word on a descent (it clips the vertical
    # command after the limiter: in a 20 s mission vehicle 3 descended towards it at the
    # end, and the floor's steps exceeded the limiter's)
    du = np.linalg.norm(np.diff(sp[k:, 1:3], axis=0), axis=1)
    # a step to zero is a brake (the range guard's, a plan's expiry): never delayed, by
    # design, and the limiter goes on from it; so it is not counted (in one CI run the
    # guard tripped on a pair 13.6 s in, before the limiter had caught up)
    brake = np.all(sp[k + 1:, 1:5] == 0, axis=1)
    jump = (du > SLEW_ACCEL_M_S2 * TS + 1e-6) & ~brake
    stop = int(np.argmax(jump)) if np.any(jump) else len(du)
    # the limiter was active until at least the vehicle flew its plan (caught up)
    assert stats.get("slew.caught_up", 0) >= 1 or stop == len(du), stats
    n_limited = stats.get("slew.limited_ticks", 0)
    assert stop >= min(n_limited, len(du)) - 1, (stop, n_limited, du[:stop + 3])
    assert np.max(np.abs(sp[k:, 1:4])) > 0.1              # it flew again
    assert res.record["min_distance_m"] >= YL_M
    print(f"fix at {t0:.2f} s: error {np.linalg.norm(e0[:3]):.2f} m (sigma "
          f"{math.sqrt(max(np.linalg.eigvalsh(P0[:3, :3]))):.2f}); end error "
          f"{np.linalg.norm(e1[:3]):.2f} m (sigma {sig1:.2f}); first setpoint {first}, truth "
          f"{v_body}; limited for {stop} setpoints; min distance "
          f"{res.record['min_distance_m']:.2f} m; wall {res.wall_s:.0f} s")
