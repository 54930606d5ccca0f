"""After a lost MAVLink link returns with the autopilot in HOLD (its offboard-loss
failsafe), the daemon does not report RUNNING: it reports HOLDING and, with
``safety.auto_engage``, re-engages OFFBOARD (zero velocity first, warm-up, mode, arm) and
continues its plan rate-limited from the hover; without it, it never switches the mode.

Real parts: a scripted PX4 vehicle over UDP loopback that goes silent (the link is lost for
the daemon) and is put in HOLD meanwhile, real Zenoh sessions, the real EKF and IPOPT.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from flight import protocol
from flight.protocol import Autopilot
from planner.daemon import SLEW_ACCEL_M_S2
from planner.peers import Mode
from tests.daemon.helpers import TrackingVehicle, WAIT_S
from tests.daemon.test_failure_paths import FakeLeader, config, setpoint_frd, wait

HOLD = protocol.custom_mode_of(Autopilot.PX4, "HOLD")
FLYING = (Mode.RUNNING, Mode.DEGRADED)


def _pump_leader(rig, swarm):
    leader = FakeLeader(rig.bus(swarm, 1))
    stop = threading.Event()

    def run():
        while not stop.is_set():
            leader.twist()
            stop.wait(0.05)
    th = threading.Thread(target=run, daemon=True)
    th.start()
    rig.stack.callback(lambda: (stop.set(), th.join(2.0)))


def _lose_link_into_hold(veh, d):
    veh.paused.set()                              # silent: the daemon loses the link
    assert wait(lambda: d.mode is Mode.FAULT, 10.0), d.mode
    assert wait(lambda: d.link.telemetry().stream == "stopped_stale", 10.0)
    veh.custom_mode = HOLD                        # the autopilot's offboard-loss failsafe
    n_lost = len(veh.setpoints)
    n_cmds = len(veh.commands)
    t_back = time.monotonic()
    veh.paused.clear()                            # the link returns
    return n_lost, n_cmds, t_back


def test_a_vehicle_left_in_hold_is_reported_and_re_engaged_smoothly(rig):
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    _pump_leader(rig, "regain")
    d = rig.daemon(2, config(safety={"auto_engage": True}), veh, "regain")
    assert wait(lambda: veh.mode() == "OFFBOARD" and veh.armed and d.mode in FLYING
                and d.link.telemetry().mode == "OFFBOARD", 60.0), (veh.mode(), d.mode, d.counters())
    time.sleep(0.3)                               # a few ticks see it in OFFBOARD
    n_lost, n_cmds, t_back = _lose_link_into_hold(veh, d)
    # noticed from the heartbeat: HOLDING, not RUNNING, while the autopilot holds
    assert wait(lambda: d.counters().get("vehicle.control_lost", 0) == 1, 5.0), d.counters()
    assert wait(lambda: d.mode is Mode.HOLDING, 1.0), d.mode      # the tick's command stage
    # re-engaged: zero velocity streamed again, then OFFBOARD requested and granted
    assert wait(lambda: veh.mode() == "OFFBOARD", 20.0), (veh.mode(), d.counters())
    mode_cmds = [c for c in veh.commands[n_cmds:] if c.msg.command == protocol.MAV_CMD_DO_SET_MODE]
    assert mode_cmds, veh.commands[n_cmds:]
    back = veh.setpoints[n_lost:]
    assert back and all(np.all(setpoint_frd(s) == 0) for s in back
                        if s.t <= mode_cmds[0].t)          # hover until OFFBOARD
    assert wait(lambda: d.mode in FLYING, 20.0), d.mode
    assert d.counters().get("vehicle.control_regained", 0) == 1
    # the commands continue from the hover rate-limited (1 m/s^2; arrival gap + 0.1 s of
    # stream and loopback slack, as in test_rejoin) until the limiter has caught up with
    # the plan (then it is off: later plan switches are the daemon's usual behaviour);
    # steps to zero are brakes, not counted
    assert wait(lambda: d.counters().get("slew.caught_up", 0) >= 1, 20.0), d.counters()
    rx = veh.setpoints[n_lost:]
    sps = np.array([setpoint_frd(s) for s in rx])
    t_rx = np.array([s.t for s in rx])
    steps = np.linalg.norm(np.diff(sps[:, :3], axis=0), axis=1)
    excess = steps - SLEW_ACCEL_M_S2 * (np.diff(t_rx) + 0.1)
    excess[np.all(sps[1:] == 0, axis=1)] = -1.0
    assert excess.max() <= 1e-6, (steps.max(), d.counters())
    assert np.abs(sps[:, :3]).max() > 0.05, "it flies its plan again"


def test_without_auto_engage_it_reports_holding_and_never_switches_the_mode(rig):
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    _pump_leader(rig, "regain2")
    d = rig.daemon(2, config(), veh, "regain2")
    # the operator engages: stream running, OFFBOARD, armed
    assert wait(lambda: d.mode in FLYING, 60.0), d.mode
    veh.custom_mode = protocol.custom_mode_of(Autopilot.PX4, "OFFBOARD")
    veh.armed = True
    assert wait(lambda: d.link.telemetry().mode == "OFFBOARD", 5.0)
    time.sleep(0.3)
    n_lost, n_cmds, _ = _lose_link_into_hold(veh, d)
    assert wait(lambda: d.counters().get("vehicle.control_lost", 0) == 1, 5.0), d.counters()
    time.sleep(1.5)
    assert d.mode is Mode.HOLDING and veh.mode() == "HOLD"
    assert [c for c in veh.commands[n_cmds:]
            if c.msg.command in (protocol.MAV_CMD_DO_SET_MODE,
                                 protocol.MAV_CMD_COMPONENT_ARM_DISARM)] == []
    # zero velocity streams again, so that the operator can switch to OFFBOARD
    back = veh.setpoints[n_lost:]
    assert len(back) > 10 and all(np.all(setpoint_frd(s) == 0) for s in back)
    veh.custom_mode = protocol.custom_mode_of(Autopilot.PX4, "OFFBOARD")   # the operator
    assert wait(lambda: d.mode in FLYING, WAIT_S), d.mode
