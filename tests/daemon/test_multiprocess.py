"""Two and three daemons as separate `cg-planner run` processes on loopback Zenoh, each
against its own scripted MAVLink vehicle (perfect tracking), with a scripted ranging radio
publishing ranges computed from the vehicles' true trajectories: they exchange plans,
their EKFs converge, `cg-planner status` shows them, and SIGTERM shuts each down cleanly.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from planner.peers import Mode
from tests.daemon.helpers import (ScriptedRadio, TrackingVehicle, WAIT_S, leader_frame,
                                  write_config)

ROOT = Path(__file__).resolve().parents[2]
CG_PLANNER = ROOT / ".venv" / "bin" / "cg-planner"

TRUE_POSES = {1: (0.0, 0.0, 0.0, 0.0), 2: (3.0, 0.5, 0.0, 0.3), 3: (-0.5, 3.5, 0.2, -0.2)}
# initial estimates: the truth plus an error of ~0.4-0.6 m and 0.2-0.3 rad (P0: 0.63 m, 0.55 rad)
X0 = {2: (3.4, 0.1, 0.2, 0.0), 3: (0.0, 3.1, -0.2, 0.1)}


def _command():
    if CG_PLANNER.exists():
        return [str(CG_PLANNER)]
    return [sys.executable, "-m", "planner.cli"]


def start_daemon(vid, cfg_path, vehicle, swarm, hub, tmp_path):
    host, port = vehicle.address
    stats = tmp_path / f"stats{vid}.json"
    log = open(tmp_path / f"daemon{vid}.log", "w")
    proc = subprocess.Popen(
        _command() + ["run", "--id", str(vid), "--swarm", swarm, "--config", str(cfg_path),
                      "--mavlink", f"udpout:{host}:{port}", "--stats-out", str(stats),
                      "--log-level", "WARNING"] + hub.cli_args(),
        stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return proc, stats


def _modes_and_counters(observer) -> str:
    """What a failure message needs to tell why a vehicle was not flying its plan."""
    return json.dumps({v: {"mode": st.mode.value,
                           **{k: c for k, c in st.counters.items()
                              if k.startswith(("guard", "plan", "solve", "clock", "stream"))}}
                       for v, st in observer.latest_statuses().items()})


def estimate_errors(observer, vehicles):
    out = {}
    for vid, st in observer.latest_states().items():
        true = leader_frame(vehicles[1].pose_at(st.t_s), vehicles[vid].pose_at(st.t_s))
        out[vid] = (float(np.linalg.norm(st.x_hat[:3] - true[:3])), float(np.trace(st.P)))
    return out


# Once an intermittent failure (2 of 4 full-suite runs, session 1; 2 of 3 runs of this file
# at load 13-16, this session): (a) a vehicle was still HOLDING when the check ran: under load
# solves time out, the plan expired and the default after_hold = "stop_stream" latched
# HOLDING for good; the test now holds zero velocity after a hold (after_hold = "hold"), so
# the next accepted plan flies again; (b) the followers' EKFs diverged together (1.6-2.4 m
# with trace(P) 0.2-0.27): the leader's twist arrived late and was replaced by zero; it is
# now held while the leader is a neighbour (planner.daemon._twist_for, twist.held).
@pytest.mark.parametrize("n", [2, 3])
def test_daemons_exchange_plans_converge_and_shut_down_cleanly(n, tmp_path, rig):
    ids = tuple(range(1, n + 1))
    swarm = f"mp{n}"
    hub = rig.hub
    observer = rig.bus(swarm)              # listens on the hub endpoint (first config)
    radio_bus = rig.bus(swarm)
    cfg_path = write_config(tmp_path / "swarm.toml", {i: X0[i] for i in ids if i != 1}, ids,
                            after_hold="hold")
    vehicles = {i: rig.vehicle(TrackingVehicle(i, TRUE_POSES[i])) for i in ids}
    radio = ScriptedRadio(radio_bus, vehicles, seed=n).start()
    rig.stack.callback(radio.stop)
    procs = {}
    try:
        for i in ids:
            procs[i] = start_daemon(i, cfg_path, vehicles[i], swarm, hub, tmp_path)
        assert observer.wait_until(lambda: set(ids) <= observer.alive(), 60.0), observer.alive()
        errors0 = None
        # plans flow both ways, and every follower's estimate converges
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            sts = observer.latest_statuses()
            plans = observer.latest_plans()
            used = all(sts.get(i) is not None and
                       sts[i].counters.get("plan.accepted", 0) >= 2 for i in ids)
            if errors0 is None and len(observer.latest_states()) == n - 1:
                errors0 = estimate_errors(observer, vehicles)
            if used and set(ids) <= set(plans) and all(p.seq >= 3 for p in plans.values()):
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"plans not exchanged: {observer.latest_statuses()}")
        # the EKFs converge: every follower's estimate near its true leader-frame pose
        # (compared at the estimate's own time stamp) and P far below P0
        p0_trace = 0.4 * 3 + 0.3
        history = []
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            errors = estimate_errors(observer, vehicles)
            history.append(errors)
            if len(errors) == n - 1 and all(err < 0.35 and tr < 0.25 * p0_trace
                                            for err, tr in errors.values()):
                break
            time.sleep(0.25)
        else:
            counters = {v: {k: c for k, c in st.counters.items() if k.startswith(("ekf", "range"))}
                        for v, st in observer.latest_statuses().items()}
            pytest.fail(f"EKFs did not converge: start {errors0}, last {history[-3:]}, "
                        f"counters {counters}")
        # the start was far off: x0 errors of 0.45-0.6 m (and 0.2-0.3 rad) against the truth
        for v in ids[1:]:
            true0 = leader_frame(TRUE_POSES[1], TRUE_POSES[v])
            assert np.linalg.norm(np.asarray(X0[v][:3]) - true0[:3]) > 0.4
        # all flying their plans at one instant: the pairs start 3.0-3.5 m apart, inside
        # what plans keep (yl + the guard's margin + a clearance of up to 1 m for P0), with
        # estimates 0.5 m off: until the EKFs converge the range guard may brake a pair and
        # its solves fail (holding) for a few seconds at a time (docs/daemon.md)
        flying = (Mode.RUNNING, Mode.DEGRADED)
        if not observer.wait_until(lambda: all(observer.latest_statuses()[v].mode in flying
                                               for v in ids), 60.0):
            pytest.fail(f"not flying: {_modes_and_counters(observer)}")
        for vid in ids:
            st = observer.latest_statuses()[vid]
            # neighbours: fresh and within Du of the estimate (vehicles move: a subset)
            assert st.neighbour_ids and set(st.neighbour_ids) <= set(ids) - {vid}, st
        # cg-planner status sees every vehicle
        status = subprocess.run(_command() + ["status", "--swarm", swarm, "--once", "--json",
                                               "--interval", "1.0"] + hub.cli_args(),
                                capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert status.returncode == 0, status.stderr
        rows = {r["vehicle_id"]: r for r in json.loads(status.stdout)["vehicles"]}
        assert set(ids) <= set(rows)
        # planning (not starting, failed or stopped); braking and holding are the range
        # guard's and the failure paths' transient answers, which the status shows as such
        up = ("running", "degraded", "waiting", "braking", "holding")
        if not all(rows[i]["alive"] and rows[i]["mode"] in up for i in ids):
            pytest.fail(f"modes: {json.dumps(rows)}\n{_modes_and_counters(observer)}")
        assert all(rows[i]["rates_hz"]["state"] > 5 for i in ids if i != 1), rows
        # SIGTERM (SIGINT for vehicle 2): zero velocity, stream stopped, token withdrawn, exit 0
        for i in ids:
            procs[i][0].send_signal(signal.SIGINT if i == 2 else signal.SIGTERM)
        for i in ids:
            assert procs[i][0].wait(timeout=30) == 0, (tmp_path / f"daemon{i}.log").read_text()
        assert observer.wait_until(lambda: not (set(ids) & observer.alive()), WAIT_S)
        for i in ids:
            tail = vehicles[i].last_setpoints(2)
            assert all(s.msg.vx == 0 and s.msg.vy == 0 and s.msg.vz == 0 and s.msg.yaw_rate == 0
                       for s in tail), (i, [s.msg for s in tail])
            n_sp = len(vehicles[i].setpoints)
            time.sleep(0.3)
            assert len(vehicles[i].setpoints) == n_sp               # stream stopped
            stats = json.loads(procs[i][1].read_text())
            assert stats["counters"].get("tick.errors", 0) == 0
    finally:
        for proc, _ in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()
