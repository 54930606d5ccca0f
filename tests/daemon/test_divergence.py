"""A follower whose estimate is wrong and confident (its config's take-off prior metres off
the truth, with the paper's P0) is caught by the divergence monitor (planner.consistency):
the range innovations disagree with its covariance, the estimate is declared lost, and the
daemon hovers and fixes it from ranges again, as a daemon joining a flight in progress.

Real parts as in test_rejoin (its scripted neighbours and radio): the daemon in process
against a scripted MAVLink vehicle over UDP loopback, real Zenoh sessions, the real EKF,
the rejoin fix and IPOPT.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.stats import chi2

from planner.daemon import JOIN_MAX_PROBES, JOIN_MAX_WINDOW_S, JOIN_PROBE_S
from tests.daemon.helpers import ScriptedRadio, TrackingVehicle, leader_frame
from tests.daemon.test_failure_paths import config, wait
from tests.daemon.test_rejoin import LEADER_TWIST, POSES, ScriptedNeighbours

#: the prior's error: 3 m along the leader-to-vehicle line (vehicle 3 is at (3.5, -1, -0.8)
#: in the leader's frame), 4.7 sigma of the paper's P0 (0.4 m^2): every range to the leader
#: has an innovation of about 3 m against S ~ 0.42 m^2 (nu^2 / S ~ 21 > the 4-sigma gate's 16)
PRIOR_ERROR = np.array([3.0, 0.0, 0.0, 0.0])


def _run(rig, swarm: str, prior_error: np.ndarray):
    x0 = np.asarray(POSES[3], dtype=float) + prior_error
    cfg = config(swarm={"vehicle_ids": [1, 2, 3]},
                 vehicles={"2": {"x0": list(POSES[2])}, "3": {"x0": x0.tolist()}},
                 safety={"plan_max_age_s": 8.0, "auto_engage": True})
    vehicles = {i: rig.vehicle(TrackingVehicle(i, POSES[i])) for i in (1, 2, 3)}
    with vehicles[1]._plock:
        vehicles[1]._twist_flu = np.array(LEADER_TWIST)
    nbrs = ScriptedNeighbours(rig.bus(swarm, 1, leader_id=1), rig.bus(swarm, 2, leader_id=1),
                              vehicles).start()
    rig.stack.callback(nbrs.stop)
    radio = ScriptedRadio(rig.bus(swarm), vehicles, seed=11).start()
    rig.stack.callback(radio.stop)
    d = rig.daemon(3, cfg, vehicles[3], swarm)
    return d, vehicles


def test_a_confident_wrong_prior_is_declared_lost_and_fixed_from_ranges(rig):
    d, vehicles = _run(rig, "diverge", PRIOR_ERROR)
    # caught: the window (5 s of ranges) fills, its median is far above the limit
    assert wait(lambda: d.counters().get("ekf.inconsistent", 0) >= 1, 30.0), d.counters()
    assert wait(lambda: d.counters().get("ekf.lost", 0) >= 1, 5.0), d.counters()
    # re-joined: a fix from ranges, within the longest window
    assert wait(lambda: d.join_fix is not None,
                JOIN_MAX_WINDOW_S + JOIN_MAX_PROBES * JOIN_PROBE_S + 20.0), d.counters()
    fix, t_est = d.join_fix, d.join_window[1]
    true = leader_frame(vehicles[1].pose_at(t_est), vehicles[3].pose_at(t_est))
    err = fix.x[:3] - true[:3]
    nees = float(err @ np.linalg.solve(fix.P[:3, :3], err))
    print(f"fix error {np.linalg.norm(err):.2f} m, nees {nees:.2f}, counters "
          f"{ {k: v for k, v in d.counters().items() if k.startswith(('ekf.', 'join.'))} }")
    assert np.linalg.norm(err) < 1.0 and nees < chi2.ppf(0.999, 3), (err, nees)
    # and the new estimate is consistent: no second alarm in the next 10 s
    n = d.counters().get("ekf.inconsistent", 0)
    time.sleep(10.0)
    assert d.counters().get("ekf.inconsistent", 0) == n, d.counters()


def test_a_right_prior_raises_no_alarm(rig):
    d, _ = _run(rig, "consistent", np.zeros(4))
    assert wait(lambda: d.counters().get("solve.accepted", 0) >= 3, 60.0), d.counters()
    time.sleep(10.0)
    c = d.counters()
    assert c.get("ekf.inconsistent", 0) == 0 and c.get("ekf.lost", 0) == 0, c
    assert c.get("ekf.nis_median_milli", 10**9) < 1000 * chi2.ppf(0.9, 1), c
