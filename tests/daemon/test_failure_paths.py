"""Each failure path of the daemon, against real parts: a scripted MAVLink vehicle over UDP
loopback, real Zenoh sessions on loopback, the real EKF and the real IPOPT solver.

The table in docs/daemon.md lists what each test pins down.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from flight import protocol
from planner.config import parse_swarm_config
from planner.optimize import LocalPlanner, PlanResult, Role, SolveStatus
from planner.peers import Health, LeaderTwist, Mode, Plan
from planner.spline import InputSpline
from tests.daemon.helpers import ScriptedRadio, TrackingVehicle, WAIT_S


def wait(pred, timeout=WAIT_S, step=0.02):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(step)
    return pred()


def config(**sections):
    base = {"swarm": {"vehicle_ids": [1, 2]},
            "planner": {"n_steps": 12, "horizon_s": 6.0, "replan_period_s": 1.0,
                        "max_solve_s": 3.0, "solve_deadline_s": 4.0},
            "safety": {"plan_max_age_s": 3.0, "brake_s": 0.4, "hold_s": 0.4},
            "daemon": {"status_period_s": 0.2},
            "vehicles": {"2": {"x0": [3.0, 0.0, 0.0, 0.0]}}}
    for name, values in sections.items():
        base[name] = {**base.get(name, {}), **values}
    return parse_swarm_config(base)


class FakeLeader:
    """The leader's side of the wire, published by a real PeerBus of vehicle 1."""

    def __init__(self, bus):
        self.bus = bus
        self.t = None

    def twist(self, v=(0.0, 0.0, 0.0), w=0.0):
        self.bus.publish_twist(LeaderTwist(1, time.time(), v, w))


def pump(fn, seconds, period=0.05):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        fn()
        time.sleep(period)


class InjectedFailures(LocalPlanner):
    """The real planner, with a switch that makes every later solve fail the way IPOPT
    reports a failure (status FAILED, previous plan kept): fault injection, not a mock."""

    failing = False

    def solve(self, *args, **kw):
        if not self.failing:
            return super().solve(*args, **kw)
        time.sleep(0.05)
        return PlanResult(SolveStatus.FAILED, self.current, float("nan"), float("nan"), 0, 0.05,
                          True, "injected failure")


def setpoint_frd(rx):
    m = rx.msg
    return np.array([m.vx, m.vy, m.vz, m.yaw_rate])


# ---------------------------------------------------------------- no vehicle heartbeat
def test_no_heartbeat_waits_reports_init_and_never_commands_or_arms(rig):
    cfg = config()
    veh = TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0))
    veh.paused.set()                 # no heartbeat, no telemetry (commands still answered)
    rig.vehicle(veh)
    observer = rig.bus("nohb")
    d = rig.daemon(2, cfg, veh, "nohb")
    assert observer.wait_until(lambda: 2 in observer.latest_statuses(), WAIT_S)
    time.sleep(1.0)
    st = observer.latest_statuses()[2]
    assert st.mode is Mode.INIT
    assert not st.health & Health.VEHICLE_LINK
    assert st.counters.get("link.not_alive_ticks", 0) > 0
    assert veh.setpoints == []       # nothing is streamed to a vehicle that is not there
    # the vehicle appears: the stream starts (zero velocity, hovering), still never armed
    veh.paused.clear()
    assert veh.wait_for(lambda v: len(v.setpoints) > 10, WAIT_S)
    assert all(np.all(setpoint_frd(s) == 0) for s in veh.setpoints)
    arms = [c for c in veh.commands if c.msg.command in (protocol.MAV_CMD_COMPONENT_ARM_DISARM,
                                                          protocol.MAV_CMD_DO_SET_MODE)]
    assert arms == [] and not veh.armed
    assert wait(lambda: observer.latest_statuses()[2].mode is not Mode.INIT)
    assert observer.latest_statuses()[2].health & Health.VEHICLE_LINK


# ---------------------------------------------------------------- no neighbours
def test_no_neighbours_hovers_and_keeps_publishing_state(rig):
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    observer = rig.bus("alone")
    rig.daemon(2, config(), veh, "alone")
    assert observer.wait_until(lambda: 2 in observer.latest_states(), WAIT_S)
    t1 = observer.latest_state(2).t_s
    time.sleep(1.0)
    st = observer.latest_statuses()[2]
    assert st.mode is Mode.WAITING
    assert not st.health & Health.NEIGHBOURS
    assert st.neighbour_ids == ()
    assert observer.latest_state(2).t_s > t1 + 0.5          # the EKF keeps publishing
    assert len(veh.setpoints) > 10
    assert all(np.all(setpoint_frd(s) == 0) for s in veh.setpoints)   # hover
    assert st.counters.get("solve.submitted", 0) == 0


# ---------------------------------------------------------------- no ranges
def test_no_ranges_predicts_only_uncertainty_grows_and_status_says_so(rig):
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    leader = FakeLeader(rig.bus("noranges", 1))
    observer = rig.bus("noranges")
    cfg = config(planner={"max_solve_s": 0.001})    # no planning needed here
    rig.daemon(2, cfg, veh, "noranges")
    assert observer.wait_until(lambda: 2 in observer.latest_states(), WAIT_S)
    tr0 = np.trace(observer.latest_state(2).P)
    pump(lambda: leader.twist(v=(0.2, 0.0, 0.0), w=0.1), 2.0)
    tr1 = np.trace(observer.latest_state(2).P)
    st = observer.latest_statuses()[2]
    assert tr1 > tr0                                  # prediction only: P grows
    assert not st.health & Health.RANGES
    assert st.health & Health.NEIGHBOURS               # the leader is there
    assert not any(k.startswith("ekf.accepted") for k in st.counters)


def test_ranges_shrink_uncertainty_and_wrong_ranges_are_counted(rig):
    """The counterpart of the above: with a radio the same daemon's P shrinks, and ranges
    naming vehicles outside the swarm are counted, never used."""
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    lead_veh = rig.vehicle(TrackingVehicle(1, (0.0, 0.0, 0.0, 0.0)))
    leader = FakeLeader(rig.bus("ranges", 1))
    observer = rig.bus("ranges")
    radio_bus = rig.bus("ranges")
    cfg = config(planner={"max_solve_s": 0.001})
    rig.daemon(2, cfg, veh, "ranges")
    assert observer.wait_until(lambda: 2 in observer.latest_states(), WAIT_S)
    radio = ScriptedRadio(radio_bus, {1: lead_veh, 2: veh}).start()
    try:
        from planner.peers import Range
        radio_bus.publish_range(Range(2, 9, time.time(), 3.0, 0.01))   # unknown vehicle 9
        pump(leader.twist, 3.0)
    finally:
        radio.stop()
    st = observer.latest_statuses()[2]
    assert st.health & Health.RANGES
    assert st.counters.get("ekf.accepted", 0) > 20
    assert st.counters.get("range.rejected.unknown_vehicle", 0) >= 1
    assert np.trace(observer.latest_state(2).P) < 0.4 * 3 + 0.3


# ---------------------------------------------------------------- solver: late, failed
def test_late_solves_are_discarded_and_the_vehicle_hovers(rig):
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    leader = FakeLeader(rig.bus("late", 1))
    observer = rig.bus("late")
    d = rig.daemon(2, config(planner={"solve_deadline_s": 0.001}), veh, "late")
    pump(leader.twist, 1.0)
    assert wait(lambda: (leader.twist() or True) and d.counters().get("solve.late", 0) >= 1)
    pump(leader.twist, 0.5)
    c = d.counters()
    assert c.get("solve.accepted", 0) == 0 and d.plan is None
    assert observer.latest_plan(2) is None                 # a late plan is never published
    assert observer.latest_statuses()[2].mode is Mode.WAITING
    assert not observer.latest_statuses()[2].health & Health.SOLVER
    assert all(np.all(setpoint_frd(s) == 0) for s in veh.setpoints)


def flying_with(rig, planner_class, name):
    """Vehicle 2 flying its first plan from ``planner_class`` (a LocalPlanner with a
    fault switch), beside a scripted leader; returns (vehicle, leader, observer, planner,
    daemon)."""
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    leader = FakeLeader(rig.bus(name, 1))
    observer = rig.bus(name)
    cfg = config()
    planner = planner_class(cfg.planner.planner_config(), Role.FOLLOWER, 1,
                            cfg.planner.objective_enum)
    d = rig.daemon(2, cfg, veh, name, planner=planner)
    assert wait(lambda: (leader.twist() or True) and d.plan is not None, 30.0), d.counters()
    return veh, leader, observer, planner, d


def test_failed_solves_keep_the_last_plan_while_valid_then_brake_hold_and_stop(rig):
    veh, leader, observer, planner, d = flying_with(rig, InjectedFailures, "fail")
    assert observer.wait_until(lambda: observer.latest_plan(2) is not None, WAIT_S)
    planner.failing = True     # from now on every solve fails (fault injection)
    # a solve started before the switch may still succeed (replans are on the grid k T_r,
    # so the second can follow the first closely): the last good plan is the one in force
    # once the worker is idle
    assert d.worker.wait_idle(30.0)
    time.sleep(0.2)            # the loop takes the result at its next tick
    first = d.last_accepted_plan   # in force once its start has come (it may be pending)
    ok = wait(lambda: (leader.twist() or True)
              and d.counters().get("solve.failed", 0) >= 1, 30.0)
    assert ok, (d.mode, d.counters(), d.plan, time.time())
    if d.plan is first and d.plan_valid(time.time()):
        assert d.mode is Mode.DEGRADED                     # flying the last feasible plan
    modes = set()
    ok = wait(lambda: (leader.twist() or True, modes.add(d.mode))
              and d.counters().get("stream.stopped_after_hold", 0) == 1, 30.0)
    assert ok, (modes, d.counters(), d.plan, time.time())
    assert d.plan is first                                  # never replaced by a failed solve
    assert {Mode.BRAKING, Mode.HOLDING} <= modes
    assert d.counters()["plan.expired"] == 1
    # the stream stopped (the autopilot failsafe takes over); the last commands were zero
    n = len(veh.setpoints)
    time.sleep(0.5)
    assert len(veh.setpoints) == n
    tail = veh.setpoints[-5:]
    assert all(np.all(setpoint_frd(s) == 0) for s in tail)
    assert d.link.telemetry().stream == "idle"
    st = observer.latest_statuses()[2]
    assert st.mode is Mode.HOLDING and not st.health & Health.PLAN_VALID


class InjectedLatency(LocalPlanner):
    """The real planner, each solve followed by ``delay_s`` of waiting (a slow, loaded
    machine); records when each solve was called, for which start time, from which pose."""

    delay_s = 0.8
    daemon = None            # set by the test: then each call also records its estimate

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.calls: list[tuple[float, float, np.ndarray, tuple | None]] = []

    def solve(self, t0_s, horizon_s, own_pose0, *args, **kw):
        est = None if self.daemon is None else self.daemon._est
        self.calls.append((time.time(), float(t0_s), np.array(own_pose0, dtype=float), est))
        res = super().solve(t0_s, horizon_s, own_pose0, *args, **kw)
        time.sleep(self.delay_s)
        return res


def test_a_slow_solve_plans_from_where_the_vehicle_will_be_when_its_plan_starts(rig):
    """Solves take ~1 s: each plan starts when its solve is expected back, and is made from
    the pose the plan in force reaches by then.  The leader hovers at the origin, so the
    leader frame is the world frame and the follower's estimate is dead reckoning from the
    true start: the pose handed to the planner is the truth at the plan's start up to the
    estimate's own error then (its position error, plus its yaw error turning the path
    flown since: |e_yaw| x the distance) and the top speed sqrt(3) m/s over one tick (the
    command and telemetry timing) and over the EKF's lag (the look-ahead flies the plan
    in force from the estimate's time, a lag back, and that plan may have taken over
    within the lag); without the look-ahead it would miss by the ~1 m the vehicle flies
    during the solve."""
    veh, leader, observer, planner, d = flying_with(rig, InjectedLatency, "latency")
    planner.daemon = d
    n0 = len(planner.calls)
    assert wait(lambda: (leader.twist() or True) and len(planner.calls) >= n0 + 4
                and time.time() > planner.calls[n0 + 2][1] + 0.2, 40.0), planner.calls
    called0, t00, _, _ = planner.calls[0]
    assert abs(t00 - called0) < 0.1          # no latency measured yet: the first starts at once
    tick = 3 ** 0.5 * (d.config.estimation.ts_s + d.config.estimation.lag_s)
    moved = []
    for called, t0, pose0, (t_est, x_hat, _) in planner.calls[n0:n0 + 3]:
        assert t0 - called >= planner.delay_s, (t0, called)   # starts after the latency
        truth = veh.pose_at(t0)
        e = x_hat - veh.pose_at(t_est)
        yaw_error = abs(np.angle(np.exp(1j * e[3])))
        bound = (np.linalg.norm(e[:3]) + yaw_error * np.linalg.norm(pose0[:3] - x_hat[:3])
                 + tick)
        assert np.linalg.norm(pose0[:3] - truth[:3]) < bound, (pose0, truth, e)
        moved.append(float(np.linalg.norm(veh.pose_at(called)[:3] - truth[:3])))
    # without the look-ahead the planner would have started from where the vehicle was
    assert min(moved) > 0.5, moved


def test_a_faster_solve_supersedes_pending_plans_that_would_start_after_it(rig):
    """Solves slow (1 s), then fast: the look-ahead shrinks, so a new plan can start before
    one still pending; it supersedes it (a pending list out of start order raised in
    every tick of a loaded CI run: 23 tick errors)."""
    veh, leader, observer, planner, d = flying_with(rig, InjectedLatency, "faster")
    n0 = len(planner.calls)
    assert wait(lambda: (leader.twist() or True) and len(planner.calls) >= n0 + 2, 30.0)
    planner.delay_s = 0.0
    n1 = len(planner.calls)
    starts = []
    assert wait(lambda: (leader.twist() or True, starts.append(
        [p.t_start_s for p in d._pending_plans])) and len(planner.calls) >= n1 + 6, 30.0)
    assert all(s == sorted(s) for s in starts)
    assert d.counters().get("tick.errors", 0) == 0


class InjectedBraking(LocalPlanner):
    """The real planner, with a switch that makes every later solve come back the way
    LocalPlanner.solve reports a failed solve whose plan in force was unsafe (a collision or
    a stretched tree edge): not accepted, a zero-input plan instead of the kept one, after
    ``delay_s`` (longer than the solve deadline: a late result)."""

    braking = False
    delay_s = 0.05

    def solve(self, t0_s, horizon_s, *args, **kw):
        if not self.braking:
            return super().solve(t0_s, horizon_s, *args, **kw)
        time.sleep(self.delay_s)
        self.current = InputSpline(t0_s, horizon_s, np.zeros((4, self.cfg.n_ctrl)), self.cfg.degree)
        return PlanResult(SolveStatus.TIMEOUT, self.current, float("nan"), float("nan"), 0,
                          self.delay_s, False,
                          "injected; previous plan stretches a tree edge: braking")


def test_a_braking_plan_from_a_failed_solve_is_flown_and_published(rig):
    veh, leader, observer, planner, d = flying_with(rig, InjectedBraking, "brk")
    planner.braking = True
    assert wait(lambda: (leader.twist() or True)
                and d.counters().get("solve.braking_plan", 0) >= 1, 30.0), d.counters()
    t_first_brake = d.clock.now_s()
    assert np.all(d.plan.control_points == 0.0)
    assert d.counters().get("solve.timeout", 0) >= 1
    assert observer.wait_until(lambda: (p := observer.latest_plan(2)) is not None
                               and np.all(np.asarray(p.control_points) == 0.0), WAIT_S)
    # the commands follow the zero plan: after the slew limiter (1 m/s^2 from at most
    # 1.7 m/s), within 2 s every setpoint is zero
    pump(leader.twist, 2.0)
    tail = veh.setpoints[-5:]
    assert tail and all(np.all(setpoint_frd(s) == 0) for s in tail), [setpoint_frd(s) for s in tail]
    # braking plans keep the age clock of the plan they replace, so failing solves still
    # end in brake, hold and the stream stop (ARCHITECTURE: never fly on a stale command):
    # a later braking result (its solve started after the first brake) does not restart it
    assert wait(lambda: (leader.twist() or True)
                and d.counters().get("solve.braking_plan", 0) >= 2, 30.0), d.counters()
    assert d.plan.t_start_s < t_first_brake
    modes = set()
    ok = wait(lambda: (leader.twist() or True, modes.add(d.mode))
              and d.counters().get("stream.stopped_after_hold", 0) == 1, 30.0)
    assert ok, (modes, d.counters())
    assert Mode.HOLDING in modes


def test_a_late_braking_plan_is_still_flown(rig):
    # a zero plan cannot be stale: a braking result after the solve deadline (4 s) brakes
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    leader = FakeLeader(rig.bus("lbrk", 1))
    cfg = config(safety={"plan_max_age_s": 8.0})
    planner = InjectedBraking(cfg.planner.planner_config(), Role.FOLLOWER, 1,
                              cfg.planner.objective_enum)
    d = rig.daemon(2, cfg, veh, "lbrk", planner=planner)
    assert wait(lambda: (leader.twist() or True) and d.plan is not None, 30.0), d.counters()
    planner.delay_s = cfg.planner.deadline_s + 0.3
    planner.braking = True
    assert wait(lambda: (leader.twist() or True)
                and d.counters().get("solve.braking_plan", 0) >= 1, 30.0), d.counters()
    assert d.counters().get("solve.late", 0) >= 1
    assert np.all(d.plan.control_points == 0.0) and d.plan_valid(d.clock.now_s())


# ---------------------------------------------------------------- stale neighbour plans
def test_stale_neighbour_plans_are_ignored_and_counted(rig):
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    lead_bus = rig.bus("stale", 1)
    leader = FakeLeader(lead_bus)
    cfg = config(planner={"max_solve_s": 0.001}, safety={"neighbour_plan_max_age_s": 1.0})
    d = rig.daemon(2, cfg, veh, "stale")
    seq = iter(range(1, 10 ** 6))

    def publish_old_plan():
        # 5 s old (> neighbour_plan_max_age_s); published until counted, since a single
        # message can go out before the daemon's subscriber is up on a loaded machine
        lead_bus.publish_plan(Plan(1, next(seq), time.time() - 5.0, 6.0, np.full((4, 6), 0.5),
                                   np.zeros(4), np.zeros((4, 4))))
        return True
    assert wait(lambda: (leader.twist() or True) and publish_old_plan()
                and d.counters().get("plan.neighbour_stale", 0) >= 1, 20.0)
    # and malformed or foreign messages on the plan key are counted, never used
    sess = lead_bus.session
    sess.put("cg/stale/plan/1", b"CG\x01\x01garbage")
    sess.put("cg/stale/plan/3", Plan(1, 5, time.time(), 6.0, np.zeros((4, 6)), np.zeros(4),
                                     np.zeros((4, 4))).encode())
    assert wait(lambda: (leader.twist() or True)
                and d.counters().get("plan.rejected.truncated", 0) >= 1
                and d.counters().get("plan.rejected.wrong_sender", 0) >= 1)
    observer = rig.bus("stale")
    assert observer.wait_until(
        lambda: 2 in observer.latest_statuses()
        and observer.latest_statuses()[2].counters.get("plan.rejected.wrong_sender", 0) >= 1,
        WAIT_S)


# ---------------------------------------------------------------- flight link lost
def test_lost_flight_link_stops_commanding_stream_brakes_and_stops(rig):
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    observer = rig.bus("lost")
    d = rig.daemon(2, config(), veh, "lost")
    assert veh.wait_for(lambda v: len(v.setpoints) > 10, WAIT_S)
    veh.paused.set()                   # the vehicle goes silent (link lost for the daemon)
    assert wait(lambda: d.mode is Mode.FAULT, 10.0)
    assert wait(lambda: d.link.telemetry().stream == "stopped_stale", 10.0)
    n = len(veh.setpoints)
    time.sleep(0.5)
    assert len(veh.setpoints) == n     # nothing is sent any more: the autopilot's failsafe
    assert all(np.all(setpoint_frd(s) == 0) for s in veh.setpoints[-5:])
    assert observer.wait_until(lambda: 2 in observer.latest_statuses()
                               and observer.latest_statuses()[2].mode is Mode.FAULT, WAIT_S)
    assert not observer.latest_statuses()[2].health & Health.VEHICLE_LINK
    veh.paused.clear()                 # back: the stream is not restarted on its own
    time.sleep(1.0)
    assert len(veh.setpoints) == n


# ---------------------------------------------------------------- fixed final time
def test_fixed_tf_stops_replanning_flies_the_final_plan_to_tf_then_brakes(rig):
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    leader = FakeLeader(rig.bus("fixedtf", 1))
    cfg = config(planner={"horizon_mode": "fixed_tf", "horizon_s": 6.0, "min_horizon_s": 3.0,
                          "replan_period_s": 1.0})
    d = rig.daemon(2, cfg, veh, "fixedtf")
    assert wait(lambda: (leader.twist() or True) and d._plan_is_final, 30.0)
    final = d.last_accepted_plan     # it may not have started yet
    t_f = d._mission_start_s + 6.0
    assert final is not None and abs(final.t_end_s - t_f) < 1e-6   # every plan ends at tf
    pump(leader.twist, 0.5)
    submitted = d.counters()["solve.submitted"]
    assert wait(lambda: (leader.twist() or True) and d.counters().get("plan.expired", 0) == 1,
                30.0)
    assert time.time() >= t_f - 0.1
    assert d.plan is final and d.counters()["solve.submitted"] == submitted  # no replans
    assert wait(lambda: (leader.twist() or True) and d.mode in (Mode.BRAKING, Mode.HOLDING), 5.0)


# ---------------------------------------------------------------- range guard
class ScriptedPlans(LocalPlanner):
    """A planner whose every solve returns a constant body velocity (``velocity``): the
    test decides whether the plan approaches the leader or leaves it."""

    velocity = np.array([-0.5, 0.0, 0.0, 0.0])

    def solve(self, t0_s, horizon_s, *args, **kw):
        ctrl = np.tile(np.asarray(self.velocity, dtype=float)[:, None], (1, self.cfg.n_ctrl))
        self.current = InputSpline(t0_s, horizon_s, ctrl, self.cfg.degree)
        return PlanResult(SolveStatus.OPTIMAL, self.current, 0.0, 0.0, 1, 1e-3, False,
                          "scripted")


@pytest.mark.parametrize("measurers", [None, (1,)], ids=["both_ends", "leader_measures"])
def test_range_guard_brakes_while_a_measured_range_is_below_its_threshold(rig, measurers):
    """Vehicle 2 starts 1.2 m from the leader, inside yl + 3 sigma_r + L latency (1.0 +
    0.37 + 0.87 = 2.2 m with the defaults): while its plan heads for the leader every
    setpoint is zero; a plan that leaves the leader (within 60 degrees of the line of
    sight away) flies even below the threshold (a pair parked there stayed braked for
    good), and the plan flies normally once the range is clear.  The same when only the
    leader measures the pair (two-way ranging: the initiator gets the distance)."""
    veh = rig.vehicle(TrackingVehicle(2, (1.2, 0.0, 0.0, 0.0)))
    lead_veh = rig.vehicle(TrackingVehicle(1, (0.0, 0.0, 0.0, 0.0)))
    leader = FakeLeader(rig.bus("guard", 1))
    radio_bus = rig.bus("guard")
    cfg = config(vehicles={"2": {"x0": [1.2, 0.0, 0.0, 0.0]}})
    planner = ScriptedPlans(cfg.planner.planner_config(), Role.FOLLOWER, 1,
                            cfg.planner.objective_enum)
    d = rig.daemon(2, cfg, veh, "guard", planner=planner)
    radio = ScriptedRadio(radio_bus, {1: lead_veh, 2: veh}, measurers=measurers).start()
    try:
        assert wait(lambda: (leader.twist() or True) and d.plan is not None
                    and d.counters().get("guard.brake_ticks", 0) >= 20, 30.0), d.counters()
        n = len(veh.setpoints)
        pump(leader.twist, 1.0)
        held = veh.setpoints[n:]
        assert held and all(np.all(setpoint_frd(s) == 0) for s in held)
        assert d.counters()["guard.trips"] >= 1 and d.counters()["guard.replans"] >= 1
        assert d.mode is Mode.BRAKING
        assert d.counters().get("guard.separating_ticks", 0) == 0
        threshold = d._guard.guard.threshold_m
        planner.velocity = np.array([0.5, 0.0, 0.0, 0.0])     # away from the leader (+x)
        assert wait(lambda: (leader.twist() or True)
                    and d.counters().get("guard.separating_ticks", 0) >= 5, 20.0), d.counters()
        assert np.linalg.norm(veh.pose()[:3]) < threshold + 0.5   # it left from below
        frd = [setpoint_frd(s) for s in veh.setpoints[n:]]
        assert all(v[0] >= 0 and v[1] == 0 and v[2] == 0 for v in frd)   # never towards it
        assert wait(lambda: (leader.twist() or True) and d.mode is Mode.RUNNING
                    and np.linalg.norm(veh.pose()[:3]) > threshold, 20.0), d.counters()
    finally:
        radio.stop()


# ---------------------------------------------------------------- link counters in Status
def test_mavlink_receive_counters_reach_the_daemon_and_its_status(rig):
    veh = rig.vehicle(TrackingVehicle(2, (3.0, 0.0, 0.0, 0.0)))
    observer = rig.bus("linkc")
    d = rig.daemon(2, config(), veh, "linkc")
    assert wait(lambda: d.counters().get("mavlink.received", 0) > 10)
    assert d.counters()["mavlink.sent"] > 0
    assert observer.wait_until(
        lambda: 2 in observer.latest_statuses()
        and observer.latest_statuses()[2].counters.get("mavlink.received", 0) > 10, WAIT_S)
