"""The per-vehicle planner daemon: EKF at Ts, CG replanning every T_r, setpoints, status.

The daemon talks to the world through the ports of :mod:`planner.ports` only (a vehicle
link, a peer bus, a range source, a clock): no pymavlink, no zenoh here.  One control loop
(:meth:`Daemon.run`, one :meth:`Daemon.tick` every Ts on the injected clock) does, in order:

1. read the vehicle telemetry (own body velocity, yaw rate, link state);
2. EKF (followers; on its own thread in :meth:`Daemon.run`): predict to ``now - lag`` with the own twist and the leader's twist
   (Remark 1), update with the buffered ranges of that step that involve this vehicle
   (own ``d_ij`` and received ``d_ji``, neighbours' broadcast estimates), publish State;
   the leader publishes its twist instead (it has no EKF: it is the frame's origin);
3. take a finished solve from the worker thread (accept it unless it failed or came back
   later than ``planner.solve_deadline_s`` after its start), publish the new Plan;
4. every T_r, hand a new problem to the worker (the optimizer runs there, 20-500 ms, so
   the loop and the setpoint stream never wait for it);
5. decide the command (the failure-path table of ``docs/daemon.md``) and update the
   setpoint stream;
6. every ``daemon.status_period_s``, publish Status (mode, health, neighbours, counters).

Every rejected input is counted: the bus's ``<kind>.rejected.<reason>`` counters, and the
daemon's own (``range.unknown_vehicle``, ``ekf.<status>``, ``plan.neighbour_stale``, ...),
all visible in :meth:`Daemon.counters` and the Status message.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from planner.config import SwarmConfig
from planner.estimation import DecentralizedEKF, RangeMeasurement
from planner.gramian import inverse_noise_pairs, prior_info_z
from planner.optimize import (LocalPlanner, NeighbourInfo, PlanResult, Role, advance_pose,
                              clearance_m, position_sigma_m)
from planner.peers.wire import (Health, Kind, LeaderTwist, Mode, Plan, State, Status, TickAck,
                                WireError, is_fresh)
from planner.rejoin import YAW_UNINFORMED_VAR, WindowRange, fix_from_ranges
from planner.ports import (AckedStep, Clock, PeerBusPort, RangeSourcePort, VehicleLinkPort,
                           VehicleTelemetry)
from planner.consistency import InnovationMonitor
from planner.safety import RangeGuard, RangeGuardMonitor, SlewLimiter
from planner.spline import InputSpline, PlanSequence

__all__ = ["Daemon", "DaemonSnapshot", "SolveJob", "SolverWorker", "select_parent"]

log = logging.getLogger(__name__)

_MAX_STATUS_COUNTERS = 48
#: EKF steps a follower catches up one by one after a stall when the leader's twists of the
#: gap are not in its history (a clock jump: no time passed for the leader); more is one
#: long prediction (``ekf.catchup_jumps``).  With them (a frozen process, a long fix) it
#: steps through up to the history's length (``_INPUT_HIST_LEN``)
_MAX_CATCHUP_STEPS = 20
#: lockstep: wall time a tick waits for a neighbour's acknowledgement of the previous step
#: (and the messages it names) before it goes on without them (counted)
LOCKSTEP_PEER_TIMEOUT_S = 30.0
#: ranges kept for the EKF ahead of its time (the newest; more are counted as dropped)
RANGE_BUFFER_MAX = 1000
#: lockstep: wall time the first tick, at step 0, waits for every configured peer's
#: liveliness token (the swarm's start; docs/sitl.md)
LOCKSTEP_START_WAIT_S = 10.0
#: lockstep: and then this long more (wall) before its step-0 acknowledgement goes out.
#: A peer's token and its subscriptions reach this session over the same new direct link,
#: in an order Zenoh does not promise: an acknowledgement published on the token alone can
#: miss a peer whose subscription is a moment behind (a seeded run differed from its twin
#: because daemon 3 had missed both peers' step-0 acks: ``lockstep.fence_newer`` 2)
LOCKSTEP_START_SETTLE_S = 0.5
#: range guard: while it brakes, a plan whose velocity is within this angle of the line of
#: sight away from every neighbour that tripped it flies (Daemon._separating)
SEPARATING_CONE_DEG = 60.0
#: lockstep: acknowledgements kept per neighbour (the newest steps)
_ACKS_KEPT = 64
#: lockstep: wall time a tick waits for the solve it submitted (the IPOPT cap bounds it)
LOCKSTEP_SOLVE_TIMEOUT_S = 120.0
#: lockstep: for this long (wall) after a neighbour's token came back, a daemon that waits
#: planner.ports.LOCKSTEP_RESYNC_S for the next step repeats its last ack (a session was
#: re-established: the ack may be lost); never otherwise (a copy is rejected as a replay)
LOCKSTEP_ACK_REPEAT_WINDOW_S = 60.0
#: lockstep: a message a neighbour's acknowledgement names and that has not arrived this
#: long (wall) after the acknowledgement is taken as lost (``lockstep.named_lost``; the
#: ack is then that neighbour's floor, as after its token came back).  A publisher sends
#: the messages of a tick before its ack, over the same session, so in a healthy run they
#: arrive within milliseconds of each other; only a session re-established in between loses
#: them, and this daemon need not see the tokens go (its own freeze past the Zenoh lease
#: in an 8-vehicle soak: 30 s waits at nearly every step, docs/reliability.md)
LOCKSTEP_NAMED_LOST_S = 5.0

# --- joining a flight in progress (docs/daemon.md, "Restart and rejoin")
#: a neighbour's State within this long of the first tick whose trace(P) is below this share
#: of trace(P0) means the swarm's estimators have been running for a while
JOIN_EVIDENCE_S = 1.0
JOIN_CONVERGED_TRACE_SHARE = 0.25
#: the window of ranges the pose is fixed from: at least / at most this long (s); a fix is
#: tried every JOIN_RETRY_S and accepted once its largest position sigma is below
#: JOIN_MAX_SIGMA_M (at the longest window: whatever it is, with its honest covariance)
JOIN_MIN_WINDOW_S = 2.0
JOIN_MAX_WINDOW_S = 8.0
JOIN_RETRY_S = 1.0
JOIN_MAX_SIGMA_M = 1.0
#: a hovering vehicle's yaw is not observable from ranges: after the first hover fix, the
#: joining daemon flies a short probe in its body frame, JOIN_PROBE_SPEED_M_S forward for
#: half of JOIN_PROBE_S, back for the other half (rate-limited; the range guard applies),
#: and fixes position and yaw from the whole window
JOIN_PROBE_S = 3.0
#: ... flown also when the hover window's fix has a yaw sigma above this (rad): a vehicle
#: drifting a few centimetres "observes" its yaw to ~1.2 rad, and such a fix (27 ranges
#: over 2 s, position sigma 0.6 m) was 15.7 m off in an 8-vehicle soak
JOIN_PROBE_YAW_SIGMA_RAD = 0.3
#: ... and again, up to this many probes in all, while the fix's yaw sigma stays above it
#: (the longest window grows by JOIN_PROBE_S per probe; the second one goes left).  Two:
#: in the daemon rejoin test's leader-only geometry one probe left a yaw sigma of
#: 0.35-1.7 rad, two leave 0.06-0.08 rad (docs/daemon.md)
JOIN_MAX_PROBES = 2
#: a follower whose catch-up over a stall (leader twists lost) leaves its yaw variance
#: above this share of an unknown angle's (YAW_UNINFORMED_VAR: sigma 1.62 rad) knows nothing
#: of its yaw any more: it hovers and fixes its estimate from ranges again, as a daemon
#: joining a flight in progress does (``ekf.lost``; docs/daemon.md)
ESTIMATE_LOST_YAW_VAR_SHARE = 0.8
JOIN_PROBE_SPEED_M_S = 0.5
#: the probe also climbs at this speed in its first half and descends in its second (back to
#: its height): with everyone near one height the ranges cannot tell z from -z (the mirror
#: image about the neighbours' plane), and the own height change can
JOIN_PROBE_CLIMB_M_S = 0.3
#: EKF steps without a measured own twist (the whole process stopped, its setpoint stream
#: too): the vehicle is taken to fly on at its last measured twist for this long (PX4's
#: COM_OF_LOSS_T default, REFERENCE.md), then to be stopped by its failsafe
BLIND_FLY_ON_S = 1.0
#: ... with an unknown input of this sigma floor per component (m/s, rad/s), beside half the
#: last measured twist (Daemon._blind_q)
BLIND_SIGMA_FLOOR = 0.1
#: samples of the own and leader twists kept (at the loop's 20 Hz: 10 s)
_INPUT_HIST_LEN = 200
#: commands after a (re)join or a re-engagement change by at most this per second
#: (linear m/s^2, yaw rad/s^2): the first setpoints continue from the vehicle's velocity
SLEW_ACCEL_M_S2 = 1.0
SLEW_YAW_ACCEL_RAD_S2 = 1.0
#: the autopilot modes (HEARTBEAT) in which it follows this daemon's setpoints
EXTERNAL_CONTROL_MODES = frozenset({"OFFBOARD", "GUIDED"})


@dataclass(frozen=True)
class SolveJob:
    """One planning problem handed to the worker (everything already validated)."""

    t0_s: float
    horizon_s: float
    own_pose0: np.ndarray
    own_prior_info_z: np.ndarray | None
    neighbours: tuple[NeighbourInfo, ...]
    x_hat: np.ndarray
    P: np.ndarray
    initial: InputSpline | None = None
    #: the vehicle's own motion as the neighbours know it (the plan in force, then any
    #: pending ones; None: hovering), from which the half-space collision rows are built
    own_plan: InputSpline | PlanSequence | None = None
    #: when the job was handed over (``t0_s`` is later by the commit time, see
    #: :meth:`Daemon._submit_solve`); a result later than this plus the deadline is late
    submitted_s: float | None = None


class SolverWorker:
    """Runs :meth:`LocalPlanner.solve` on its own thread, one job at a time.

    ``submit`` returns False while a job is running (the loop never queues behind a slow
    solve); ``take`` returns ``(job, result_or_exception, finished_at_s)`` once.
    """

    def __init__(self, planner: LocalPlanner, clock: Clock) -> None:
        self.planner = planner
        self.clock = clock
        self._cond = threading.Condition()
        self._job: SolveJob | None = None
        self._result: tuple | None = None
        self._busy = False
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="cg-solver", daemon=True)
        self.ready = threading.Event()
        self.cpu_s = 0.0   # CPU time spent in solves (this thread)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout=5.0)

    @property
    def busy(self) -> bool:
        with self._cond:
            return self._busy

    def submit(self, job: SolveJob) -> bool:
        with self._cond:
            if self._busy or self._stop:
                return False
            self._job, self._busy = job, True
            self._cond.notify_all()
            return True

    def take(self) -> tuple | None:
        with self._cond:
            r, self._result = self._result, None
            return r

    def wait_idle(self, timeout_s: float) -> bool:
        """Block until no job is running (tests, shutdown)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def _run(self) -> None:
        try:
            # build the CasADi problem and its IPOPT instances once, before the first deadline
            self.planner.prepare()
        except Exception:  # pragma: no cover - a build failure shows on every solve
            log.exception("building the planning problem failed")
        self.ready.set()
        while True:
            with self._cond:
                while self._job is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                job = self._job
                self._job = None
            cpu0 = time.thread_time()
            try:
                res: PlanResult | Exception = self.planner.solve(
                    job.t0_s, job.horizon_s, job.own_pose0, job.own_prior_info_z,
                    list(job.neighbours), initial=job.initial, own_plan=job.own_plan)
            except Exception as exc:  # a solver bug must not kill the daemon
                log.exception("solve raised")
                res = exc
            self.cpu_s += time.thread_time() - cpu0
            with self._cond:
                self._result = (job, res, self.clock.now_s())
                self._busy = False
                self._cond.notify_all()


def select_parent(own_id: int, leader_id: int, positions: dict[int, np.ndarray],
                  d_up_m: float) -> int | None:
    """The connectivity-tree parent rule (docs/daemon.md).

    ``positions``: leader-frame positions of the vehicles this vehicle knows (fresh), own
    included; the leader is at the origin.  The parent of a follower is the leader if it is
    within ``d_up_m``, else the known vehicle within ``d_up_m`` of this one that is itself
    within ``d_up_m`` of the leader and nearest to it; None if there is no such vehicle.
    """
    if own_id == leader_id:
        return None
    p = positions[own_id]
    if np.linalg.norm(p) <= d_up_m:
        return leader_id
    best, best_d = None, math.inf
    for j, pj in positions.items():
        if j in (own_id, leader_id):
            continue
        dl = float(np.linalg.norm(pj))
        if dl <= d_up_m and np.linalg.norm(pj - p) <= d_up_m and dl < best_d:
            best, best_d = j, dl
    return best


@dataclass(frozen=True)
class DaemonSnapshot:
    """What the daemon reports (also the content of its Status message)."""

    t_s: float
    mode: Mode
    health: Health
    neighbour_ids: tuple[int, ...]
    last_solve_duration_s: float
    x_hat: np.ndarray
    P: np.ndarray
    plan_seq: int
    stream: str
    counters: dict[str, int] = field(default_factory=dict)


class Daemon:
    """One vehicle's planner daemon.

    Parameters
    ----------
    vehicle_id : this vehicle's wire id (1-based; ``config.swarm.leader_id`` is the leader).
    config : the swarm config.
    link, bus, ranges, clock : the ports (:mod:`planner.ports`).
    planner : optional pre-built :class:`LocalPlanner` (default: built from the config).

    lockstep : the lockstep simulation mode (``cg-planner run --clock sim``; ``clock`` must
        be a :class:`planner.ports.LockstepClock`): one tick per Clock step, the EKF in the
        tick, each solve waited for (it takes no simulation time), neighbours' messages
        used as of the previous step (:meth:`_sync_peers`), and a :class:`TickAck` after
        every tick; see ``docs/daemon.md``.

    Use :meth:`run` (blocks until ``stop`` is set, then shuts down cleanly), or
    :meth:`start` / :meth:`tick` / :meth:`shutdown` to drive it step by step.
    """

    def __init__(self, vehicle_id: int, config: SwarmConfig, *, link: VehicleLinkPort,
                 bus: PeerBusPort, ranges: RangeSourcePort, clock: Clock,
                 planner: LocalPlanner | None = None, lockstep: bool = False) -> None:
        sw = config.swarm
        if vehicle_id not in sw.vehicle_ids:
            raise ValueError(f"vehicle id {vehicle_id} is not in swarm.vehicle_ids "
                             f"{list(sw.vehicle_ids)}")
        self.vehicle_id = vehicle_id
        self.config = config
        self.link, self.bus, self.ranges, self.clock = link, bus, ranges, clock
        self.is_leader = vehicle_id == sw.leader_id
        self.index = sw.index_of(vehicle_id)
        self._est_cfg = config.estimation_config()
        self._x0 = config.initial_estimate(vehicle_id)   # raises if a follower lacks x0
        pc = config.planner
        n_slots = len(sw.vehicle_ids) - 1
        self.planner = planner if planner is not None else LocalPlanner(
            pc.planner_config(), Role.LEADER if self.is_leader else Role.FOLLOWER, n_slots,
            pc.objective_enum)
        self.worker = SolverWorker(self.planner, clock)
        self._inv_noise = float(inverse_noise_pairs(config.range_intensity_m2_s, 2)[0, 1])
        sf = config.safety
        pcfg = self.planner.cfg
        guard = RangeGuard(pcfg.collision_m, math.sqrt(config.estimation.r_m2),
                           pcfg.max_closing_speed_m_s, sf.guard_latency_s)
        self._guard = RangeGuardMonitor(guard) if sf.range_guard else None
        self._guard_margin_m = guard.plan_margin_m if sf.range_guard else 0.0
        self._guard_brake = False
        # the guard's separating release (_separating): who tripped it, their estimated
        # positions, and the ranges when the release began
        self._guard_tripped: tuple[int, ...] = ()
        self._guard_fresh: dict[int, float] = {}
        self._nbr_positions: dict[int, np.ndarray] = {}
        self._release_ranges: dict[int, float] | None = None
        self._release_blocked = False
        self._floor = sf.altitude_floor()          # None: off (safety.floor_m = 0)
        self._floor_alt_m: float | None = None     # own height above home this tick (fresh)
        self._own_ranges: dict[int, tuple[float, float]] = {}   # peer id -> (t, range m)
        self.ekf: DecentralizedEKF | None = None
        self._counters: collections.Counter[str] = collections.Counter()
        self._range_buf: list = []
        self._last_range_ok_s = -math.inf
        self.plan: InputSpline | None = None
        # accepted plans that start later (when their solve was expected back,
        # _commit_s), by start time: each takes over from self.plan at its start
        # (_promote_pending)
        self._pending_plans: list[InputSpline] = []
        self._solve_latencies_s: collections.deque = collections.deque(maxlen=5)
        # neighbours' recent plans (a plan published before it starts needs the one it
        # replaces to predict the neighbour up to its start)
        self._nbr_plans: dict[int, collections.deque] = {}
        self._plan_seq = 0
        self._plan_is_final = False       # fixed-tf: no more replanning
        self._final_plan: InputSpline | None = None   # the plan accepted as the last one
        self._last_solve_s = 0.0
        self._solver_ok = False
        self._next_replan_s = -math.inf
        self._expired_since: float | None = None
        self._stream_started = False
        self._stream_stopped_by_us = False
        self._engaging = False
        self._engaged = False
        self._mode = Mode.INIT
        self._health = Health.NONE
        self._neighbours: tuple[int, ...] = ()
        self._next_status_s = -math.inf
        self._last_status_t = -math.inf
        self._last_now: float | None = None
        self._clock_stuck = False
        self._mission_start_s: float | None = None
        self._last_cmd = np.zeros(4)
        self._plan_seen: dict[int, tuple[int, float]] = {}   # neighbour -> (seq, first seen)
        self.plan_publications: list[tuple[int, float]] = []  # (seq, t) of own plans
        self.plan_uses: list[tuple[int, int, float, float]] = []  # (nbr, seq, seen, used)
        self._plan_used: dict[int, int] = {}
        # (t, u own) and (t, u leader), sampled by the loop (tick): 10 s at 20 Hz, enough for a
        # join window to catch up after the EKF thread was busy with a fix for seconds
        self._own_hist: collections.deque = collections.deque(maxlen=_INPUT_HIST_LEN)
        self._twist_hist: collections.deque = collections.deque(maxlen=_INPUT_HIST_LEN)
        self._twist_inbox: collections.deque = collections.deque(maxlen=_INPUT_HIST_LEN)
        self._twist_lock = threading.Lock()
        self._own_blind_s = 0.0          # EKF time since the last step with a measured own twist
        self._held_twist: tuple[float, np.ndarray] | None = None   # (sample time, twist) held
        self._held_var_age_s = 0.0       # the held twist's age its process noise has covered
        self._held_var_t_s = math.nan    # ... that held twist's sample time
        self._own_ref: np.ndarray | None = None   # the last measured own twist before it
        self._last_twist_t = -math.inf
        self._state_hist: dict[int, collections.deque] = {}
        self._rng = np.random.default_rng(config.planner.seed + vehicle_id)
        self.loop_cpu_s = 0.0   # CPU time of the control loop's ticks
        self.ekf_cpu_s = 0.0    # CPU time of the estimation thread
        self._ekf_threaded = False
        self._est: tuple[float, np.ndarray, np.ndarray] | None = None   # (t, x_hat, P)
        self._lock = threading.Lock()
        self._started = False
        self.lockstep = bool(lockstep)
        # lockstep: what the neighbours published, in arrival order, and their tick acks
        self._peer_lock = threading.Lock()
        self._peer_cond = threading.Condition(self._peer_lock)
        self._peer_hist: dict[Kind, dict[int, collections.deque]] = {
            Kind.STATE: {}, Kind.PLAN: {}, Kind.TWIST: {}}
        self._peer_acks: dict[int, dict[int, TickAck]] = {}
        self._fences: dict[int, TickAck] = {}      # per neighbour: its ack of the last step
        # which neighbours a tick waits for (docs/daemon.md, "Lockstep"): those whose token
        # is up and that acknowledged since it (re)appeared, or were up at this daemon's
        # first step and never went; one that times out is waited for after its next ack
        self._present_at_start: frozenset[int] | None = None
        self._first_step: int | None = None
        self._first_ack: dict[int, TickAck] = {}   # the first ack received from each
        self._reappeared: set[int] = set()         # token went (and came): floors in _first_ack
        self._came_back_mono = -math.inf           # monotonic time a gone token last came back
        self._ack_rx_mono: dict[int, dict[int, float]] = {}   # when each kept ack arrived
        self._lost_floor: dict[int, TickAck] = {}  # acks whose named messages were lost
        self._first_sync_mono = math.inf           # monotonic time of the first lockstep sync
        self._acked_since_up: set[int] = set()
        self._went_away: set[int] = set()
        self._fence_state_t = -1.0                 # what this daemon published (own fences)
        self._fence_twist_t = -1.0
        self._fence_plan_seq = 0
        self._engagement_ok = False
        # joining a flight in progress: "undecided" until the first ticks say (followers)
        self._join_state = "normal" if self.is_leader else "undecided"
        self._undecided_slew = False    # the limiter engaged while undecided (_join_decide)
        self._lost_request: str | None = None     # set by the EKF: re-join (the loop acts)
        self._consistency = InnovationMonitor()   # range innovations vs the covariance
        self._nis_median = math.nan
        self._t_first: float | None = None
        self._join_evidence: str | None = None
        self._nbr_planning_since: dict[int, float] = {}   # neighbour -> its first plan (est.)
        self._nbr_plan_end = -math.inf                    # latest end of a neighbour's plan
        self._join_win: dict | None = None
        self._join_probe_t0: float | None = None          # daemon time the probe started
        self._join_probe_axis = 0                          # 0: forward, 1: left (body)
        self.join_fix = None                              # the accepted planner.rejoin.RangeFix
        # what it was computed from, kept for a post-mortem: (t0_s, t_s, inputs (K, 2, 4),
        # the WindowRanges)
        self.join_window: tuple | None = None
        self._slew = SlewLimiter(SLEW_ACCEL_M_S2, SLEW_YAW_ACCEL_RAD_S2,
                                 self.config.estimation.ts_s)     # after a join, re-engagement
        # the autopilot left external control (e.g. HOLD after a lost link): docs/daemon.md
        self._seen_external = False
        self._control_lost = False
        on_message = getattr(bus, "on_message", None)
        if callable(on_message):
            on_message(self._on_plan_received, kinds=[Kind.PLAN])
            if not self.lockstep:
                on_message(self._on_twist, kinds=[Kind.TWIST])
            if self.lockstep:
                on_message(self._on_peer_message,
                           kinds=[Kind.STATE, Kind.PLAN, Kind.TWIST, Kind.TICK])
                on_presence = getattr(bus, "on_presence", None)
                if callable(on_presence):
                    on_presence(self._on_peer_join, self._on_peer_leave)
        elif self.lockstep:
            raise ValueError("lockstep needs a bus with on_message")

    # ------------------------------------------------------------------ lifecycle
    def start(self, wait_ready_s: float = 0.0) -> None:
        """Start the solver worker (it builds the problem first)."""
        if not self._started:
            self.worker.start()
            self._started = True
        if wait_ready_s > 0:
            self.worker.ready.wait(wait_ready_s)

    def run(self, stop: threading.Event) -> None:
        """Tick every Ts until ``stop`` is set, then :meth:`shutdown`."""
        if self.lockstep:
            self._run_lockstep(stop)
            return
        self.start()
        ts = self.config.estimation.ts_s
        next_t = self.clock.now_s()
        ekf_thread = None
        if not self.is_leader:
            self._ekf_threaded = True
            ekf_thread = threading.Thread(target=self._estimation_loop, args=(stop,),
                                          name="cg-ekf", daemon=True)
            ekf_thread.start()
        try:
            while not stop.is_set():
                t_begin = time.perf_counter()
                cpu_begin = time.thread_time()
                self._tick_counted()
                self._counters["tick.count"] += 1
                spent = time.perf_counter() - t_begin
                self.loop_cpu_s += time.thread_time() - cpu_begin
                if spent > ts:
                    self._counters["tick.overruns"] += 1
                next_t += ts
                now = self.clock.now_s()
                if next_t < now - ts:       # fell behind by more than a period: resync
                    next_t = now
                if self.clock.sleep_until(next_t, stop):
                    break
        finally:
            stop.set()
            if ekf_thread is not None:
                ekf_thread.join(timeout=5.0)
            self.shutdown()

    def _tick_counted(self) -> None:
        """One tick; the loop must survive a bug in one step, so an exception is logged and
        counted (``tick.errors``) instead of ending the loop."""
        try:
            self.tick()
        except Exception:
            log.exception("daemon tick failed")
            self.count("tick.errors")

    # ------------------------------------------------------------------ lockstep
    def _run_lockstep(self, stop: threading.Event) -> None:
        """One tick per Clock step, acknowledged: wait for the step's Clock message, for the
        neighbours' acknowledgements of the previous step (and the messages they name), for
        the vehicle link to have handled every packet sent before the step; commit the
        clock to the step; tick; let the link send what the tick decided; publish TickAck.

        Every input of a tick is then a function of simulation time only, which makes a
        seeded lockstep run reproducible (``docs/sitl.md``)."""
        self.start()
        clock = self.clock
        last: int | None = None
        sync = getattr(self.link, "sync", None)
        done = getattr(self.link, "tick_done", None)
        sent: list[TickAck] = []

        def repeat_ack() -> None:    # waited LOCKSTEP_RESYNC_S for a step: the ack may be lost
            self._counters["lockstep.resync_waits"] += 1
            with self._peer_lock:
                recent = time.monotonic() - self._came_back_mono <= LOCKSTEP_ACK_REPEAT_WINDOW_S
            if sent and recent and self._publish(self.bus.publish_tick, sent[0]):
                self._counters["lockstep.ack_repeated"] += 1
        try:
            while not stop.is_set():
                c = clock.next_step(last, stop, idle=repeat_ack)
                if c is None:
                    break
                if isinstance(c, AckedStep):
                    self._counters["lockstep.step_from_ack"] += 1
                    log.info("lockstep: step %d taken from vehicle %d's acknowledgement "
                             "(no Clock of it yet after a resync wait)", c.step, c.acked_by)
                if last is not None and c.step > last + 1:
                    self._counters["lockstep.steps_skipped"] += c.step - last - 1
                self._sync_peers(c.step, stop)
                if stop.is_set():
                    break
                if callable(sync):
                    sync(c.step)
                clock.commit(c.t_s)
                cpu_begin = time.thread_time()
                self._tick_counted()
                if callable(done):
                    try:
                        done(step=c.step)
                    except Exception:
                        log.exception("link tick_done failed")
                        self.count("link.tick_errors")
                self._counters["tick.count"] += 1
                self.loop_cpu_s += time.thread_time() - cpu_begin
                sent[:] = [TickAck(self.vehicle_id, c.step, max(c.t_s, 0.0),
                                   self._fence_state_t, self._fence_twist_t,
                                   self._fence_plan_seq)]
                self._publish(self.bus.publish_tick, sent[0])
                last = c.step
        finally:
            stop.set()
            self.shutdown()

    def _on_peer_message(self, msg) -> None:
        """Lockstep: keep what the neighbours publish (Zenoh thread)."""
        vid = msg.vehicle_id
        if vid == self.vehicle_id or vid not in self.config.swarm.vehicle_ids:
            return
        with self._peer_lock:
            if isinstance(msg, TickAck):
                acks = self._peer_acks.setdefault(vid, {})
                acks[msg.step] = msg
                rx = self._ack_rx_mono.setdefault(vid, {})
                rx[msg.step] = time.monotonic()
                self._acked_since_up.add(vid)
                self._first_ack.setdefault(vid, msg)
                for k in [k for k in acks if k < msg.step - _ACKS_KEPT]:
                    del acks[k]
                    rx.pop(k, None)
            else:
                self._peer_hist[msg.kind].setdefault(
                    vid, collections.deque(maxlen=64)).append(msg)
            self._peer_cond.notify_all()

    def _on_peer_leave(self, vid: int) -> None:
        """Lockstep: a neighbour's token went (Zenoh thread).  Either side's session may be
        re-established later (this daemon's, after a freeze longer than the Zenoh lease:
        every neighbour goes and comes back): what the neighbour published meanwhile never
        arrives, so the first ack received from it after its token is back is its new floor
        (:meth:`_have_fenced`; a neighbour up since this daemon started has none)."""
        with self._peer_lock:
            self._first_ack.pop(vid, None)
            self._reappeared.add(vid)
            self._peer_cond.notify_all()

    def _on_peer_join(self, vid: int) -> None:
        """Lockstep: a neighbour's token came back (Zenoh thread): see :meth:`_on_peer_leave`
        (the acks received while it was away, e.g. the simulator's stand-ins, are no floor)."""
        with self._peer_lock:
            if vid in self._reappeared:
                self._first_ack.pop(vid, None)
                self._came_back_mono = time.monotonic()
                self._peer_cond.notify_all()

    def _have_fenced(self, vid: int, ack: TickAck) -> bool:
        """Every message ``ack`` names has arrived from ``vid`` (caller holds the lock).

        A daemon that started after step 0 (late, or restarted mid-flight) may have
        subscribed after a named message was published: what the first acknowledgement it
        received from ``vid`` names (and anything older) is not waited for, it can never
        arrive (one publisher's messages on a key arrive in order); newer ones were
        published after it subscribed.  The same once ``vid``'s token has gone (a session
        re-established: :meth:`_on_peer_leave`), from the first ack since it came back, and
        up to an ack whose messages were taken as lost (``LOCKSTEP_NAMED_LOST_S``)."""
        h = self._peer_hist
        late = (self._first_step or 0) > 0 or vid in self._reappeared
        floors = [f for f in (self._first_ack.get(vid) if late else None,
                              self._lost_floor.get(vid)) if f is not None]
        state_floor = max((f.state_t_s for f in floors), default=-math.inf)
        twist_floor = max((f.twist_t_s for f in floors), default=-math.inf)
        plan_floor = max((f.plan_seq for f in floors), default=-1)
        need_state = ack.state_t_s >= 0 and ack.state_t_s > state_floor
        need_twist = ack.twist_t_s >= 0 and ack.twist_t_s > twist_floor
        need_plan = ack.plan_seq > 0 and ack.plan_seq > plan_floor
        if need_state and not any(m.t_s >= ack.state_t_s for m in h[Kind.STATE].get(vid, ())):
            return False
        if need_twist and not any(m.t_s >= ack.twist_t_s for m in h[Kind.TWIST].get(vid, ())):
            return False
        if need_plan and not any(m.seq >= ack.plan_seq for m in h[Kind.PLAN].get(vid, ())):
            return False
        return True

    def _sync_peers(self, step: int, stop: threading.Event) -> None:
        """Lockstep: before the tick of ``step``, wait for every neighbour's TickAck of
        ``step - 1`` and the messages it names; the tick then uses exactly those (nothing a
        faster neighbour has published since: :meth:`_peer_latest`).

        Waited for: a neighbour whose liveliness token is up and that has acknowledged a
        step since its token (re)appeared, or that was up at this daemon's first step and
        never went away (the swarm's start, before anyone acknowledged).  A neighbour whose
        token goes is no longer waited for; one that comes back, or that stalled past
        ``LOCKSTEP_PEER_TIMEOUT_S`` (counted, once), is waited for again after its next
        acknowledgement.  A neighbour that has acknowledged a later step is past this one
        (this daemon is catching up, e.g. after SIGCONT): not waited for; its fence is its
        newest acknowledgement not after ``step - 1``, else its oldest one kept."""
        if step == 0 and self._present_at_start is not None:
            return
        if self._first_sync_mono == math.inf:
            self._first_sync_mono = time.monotonic()
        peers = [v for v in self.config.swarm.vehicle_ids if v != self.vehicle_id]
        has_alive = hasattr(self.bus, "alive")

        def alive_now() -> frozenset:
            return frozenset(self.bus.alive()) if has_alive else frozenset(peers)
        with self._peer_cond:
            if self._present_at_start is None:
                if step == 0:
                    # the swarm's start: the simulator hands over once every daemon's token
                    # is up on its own session, but this session may not have seen them all
                    # yet (a loaded machine); a peer missing here would not be waited for
                    # at step 1, and its step-0 messages would be used or not by chance
                    deadline = time.monotonic() + LOCKSTEP_START_WAIT_S
                    while not stop.is_set() and not set(peers) <= alive_now():
                        left = deadline - time.monotonic()
                        if left <= 0:
                            self._counters["lockstep.start_peers_missing"] += 1
                            log.warning("lockstep: at step 0, peers %s not seen after %.0f s; "
                                        "going on without waiting for them",
                                        sorted(set(peers) - alive_now()), LOCKSTEP_START_WAIT_S)
                            break
                        self._peer_cond.wait(min(left, 0.02))
                    settle_end = time.monotonic() + LOCKSTEP_START_SETTLE_S
                    while not stop.is_set() and time.monotonic() < settle_end:
                        self._peer_cond.wait(0.02)        # releases the lock: messages go on
                self._present_at_start = alive_now()
                self._first_step = step
            if step == 0:
                return

        def waited(v, alive) -> bool:    # caller holds the lock
            if v not in alive:
                if v in self._acked_since_up or v in (self._present_at_start or ()):
                    self._went_away.add(v)
                self._acked_since_up.discard(v)
                return False
            return v in self._acked_since_up or (
                v in self._present_at_start and v not in self._went_away)

        def missing(alive) -> list[int]:   # caller holds the lock
            out = []
            for v in peers:
                if not waited(v, alive):
                    continue
                acks = self._peer_acks.get(v, {})
                ack = acks.get(step - 1)
                if ack is None:
                    if not acks or max(acks) < step - 1:
                        out.append(v)
                elif not self._have_fenced(v, ack):
                    rx = self._ack_rx_mono.get(v, {}).get(step - 1, math.inf)
                    # only for an ack received since this daemon's first tick: before it
                    # (a restarted daemon starting up) its messages may still be on the way
                    # to a session that was not reading yet; the first-ack floor covers those
                    if rx < self._first_sync_mono or \
                            time.monotonic() - rx < LOCKSTEP_NAMED_LOST_S:
                        out.append(v)
                        continue
                    # its messages should have come with it: lost across a session
                    # re-established (LOCKSTEP_NAMED_LOST_S); not waited for, nor older ones
                    self._lost_floor[v] = ack
                    self._counters["lockstep.named_lost"] += 1
                    log.warning("lockstep step %d: messages vehicle %d's acknowledgement of "
                                "step %d names (state t %.2f s, twist t %.2f s, plan %d) did "
                                "not arrive within %.0f s of it: taken as lost", step, v,
                                step - 1, ack.state_t_s, ack.twist_t_s, ack.plan_seq,
                                LOCKSTEP_NAMED_LOST_S)
            return out
        deadline = time.monotonic() + LOCKSTEP_PEER_TIMEOUT_S
        with self._peer_cond:
            while not stop.is_set():
                late = missing(alive_now())
                if not late:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    self._counters["lockstep.peer_timeout"] += 1
                    for v in late:       # not waited for again until it acknowledges
                        self._acked_since_up.discard(v)
                        self._went_away.add(v)
                    log.warning("lockstep step %d: no acknowledgement of step %d (or its "
                                "messages) from %s after %.0f s; going on without them until "
                                "they acknowledge again", step, step - 1, late,
                                LOCKSTEP_PEER_TIMEOUT_S)
                    break
                self._peer_cond.wait(min(left, 0.05))
            for v in peers:
                acks = self._peer_acks.get(v, {})
                older = [k for k in acks if k <= step - 1]
                if older:
                    self._fences[v] = acks[max(older)]
                elif acks and v not in self._fences:
                    self._fences[v] = acks[min(acks)]
                    self._counters["lockstep.fence_newer"] += 1

    @staticmethod
    def _order(m) -> float:
        return float(m.seq) if isinstance(m, Plan) else m.t_s

    def _fenced_latest(self, kind: Kind, vid: int):
        """Lockstep: neighbour ``vid``'s newest message of ``kind`` that its fence admits
        (caller holds the lock); None if none or no fence yet."""
        fence = self._fences.get(vid)
        if fence is None:
            return None
        limit = {Kind.PLAN: float(fence.plan_seq), Kind.STATE: fence.state_t_s,
                 Kind.TWIST: fence.twist_t_s}[kind]
        best = None
        for m in self._peer_hist[kind].get(vid, ()):
            o = self._order(m)
            if o <= limit and (best is None or o > self._order(best)):
                best = m
        return best

    def _peer_latest(self, kind: Kind, now: float, max_age_s: float,
                     max_lead_s: float | None = None) -> dict:
        """Neighbours' latest fresh message of ``kind`` (the bus's, or in lockstep the
        newest one each neighbour's fence admits)."""
        if not self.lockstep:
            return self.bus.latest_fresh(kind, now, max_age_s, max_lead_s)
        out = {}
        with self._peer_lock:
            for vid in list(self._peer_hist[kind]):
                m = self._fenced_latest(kind, vid)
                if m is not None and is_fresh(m, now, max_age_s, max_lead_s):
                    out[vid] = m
        return out

    def _latest_twist(self):
        """The leader's twist (in lockstep: the newest its fence admits)."""
        if not self.lockstep:
            return self.bus.latest_twist()
        with self._peer_lock:
            return self._fenced_latest(Kind.TWIST, self.config.swarm.leader_id)

    def _estimation_loop(self, stop: threading.Event) -> None:
        """Followers: the EKF at Ts on its own thread, so that a slow step (the EKF's batch
        re-solves take up to ~0.3 s) never delays the setpoint updates of the main loop."""
        ts = self.config.estimation.ts_s
        next_t = self.clock.now_s()
        while not stop.is_set():
            cpu_begin = time.thread_time()
            try:
                now = self.clock.now_s()
                tel = self.link.telemetry()
                u_own = self._own_twist(tel)
                self._estimate(now, u_own)
            except Exception:
                log.exception("estimation step failed")
                self.count("ekf.step_errors")
            self.ekf_cpu_s += time.thread_time() - cpu_begin
            next_t += ts
            now = self.clock.now_s()
            if next_t < now - ts:
                next_t = now
            if self.clock.sleep_until(next_t, stop):
                return

    def shutdown(self) -> None:
        """Zero velocity, stream stopped, STOPPED status published, worker stopped."""
        now = self.clock.now_s()
        try:
            self.link.update_setpoint((0.0, 0.0, 0.0), 0.0, now)
            final = getattr(self.link, "tick_done", None) if self.lockstep else None
            if callable(final):
                final(final=True)   # tick-driven stream: the zero setpoint goes out now
            else:
                time.sleep(0.15)   # a few zero setpoints reach the vehicle before the stream stops
        except Exception:
            log.exception("zero setpoint at shutdown failed")
        try:
            self.link.stop_stream()
        except Exception:
            log.exception("stopping the stream failed")
        self._mode = Mode.STOPPED
        try:
            self.bus.publish_status(self._status_message(
                max(self.clock.now_s(), self._last_status_t + 1e-6)))
        except Exception:
            log.exception("publishing the final status failed")
        if self._started:
            self.worker.stop()
        log.info("daemon %d stopped", self.vehicle_id)

    # ------------------------------------------------------------------ counters
    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counters[name] += n

    def counters(self) -> dict[str, int]:
        """The daemon's counters merged with the bus's and the flight link's (``mavlink.*``)."""
        with self._lock:
            own = dict(self._counters)
        try:
            bus = self.bus.counters()
        except Exception:
            bus = {}
        link_counters = getattr(self.link, "counters", None)   # optional on the port
        if callable(link_counters):
            try:
                own.update(link_counters())        # mavlink.* (flight.link receive path)
            except Exception:
                own["link.counters_unavailable"] = 1
        own["cpu.loop_ms"] = int(1e3 * self.loop_cpu_s)
        own["cpu.solver_ms"] = int(1e3 * self.worker.cpu_s)
        own["cpu.ekf_ms"] = int(1e3 * self.ekf_cpu_s)
        if math.isfinite(self._nis_median):   # the divergence monitor's window (x 1000)
            own["ekf.nis_median_milli"] = int(round(1e3 * min(self._nis_median, 1e6)))
        return {**bus, **own}

    def _on_plan_received(self, msg) -> None:
        if isinstance(msg, Plan):
            self._plan_seen[msg.vehicle_id] = (msg.seq, self.clock.now_s())
            with self._peer_lock:
                self._nbr_plans.setdefault(msg.vehicle_id,
                                           collections.deque(maxlen=4)).append(msg)
            # when it started planning, from the first of its plans received (a replan
            # every T_r): a later one's seq also counts the braking plans of failed solves
            # and their retries (seven within 0.6 s at an 8-vehicle soak's start, which
            # made three followers "join" a flight that was only starting)
            if msg.vehicle_id not in self._nbr_planning_since:
                self._nbr_planning_since[msg.vehicle_id] = \
                    msg.t_start_s - (msg.seq - 1) * self.config.planner.replan_period_s
            self._nbr_plan_end = max(self._nbr_plan_end, msg.t_start_s + msg.duration_s)

    # ------------------------------------------------------------------ one step
    def tick(self) -> DaemonSnapshot:
        """One iteration of the loop at ``clock.now_s()`` (see the module docstring)."""
        now = self.clock.now_s()
        clock_ok = self._last_now is None or now > self._last_now
        self._last_now = now
        self._clock_stuck = not clock_ok     # time did not advance (e.g. a backward jump)
        if not clock_ok:
            self._counters["clock.not_advancing"] += 1
        tel = self.link.telemetry()
        u_own = self._own_twist(tel)
        t_sample = now - (tel.velocity_age_s if math.isfinite(tel.velocity_age_s) else 0.0)
        # the inputs' history is sampled here, at the loop's rate, in either mode: the EKF
        # thread can be busy for seconds (a rejoin fix), and a join window that catches up
        # afterwards needs the own and leader twists of that time (docs/daemon.md)
        if not self._own_hist or t_sample > self._own_hist[-1][0]:
            self._own_hist.append((min(t_sample, now), u_own))
        if not self.is_leader:
            self._record_twist()
        if self._t_first is None:
            self._t_first = now
        if self._join_state == "undecided":
            self._join_decide(now, tel)
        elif self._lost_request is not None and self._join_state != "joining":
            self._rejoin(now, tel, self._lost_request)
        if not tel.link_alive:
            self._counters["link.not_alive_ticks"] += 1
        elif not self._stream_started:
            self.link.start_stream()
            self._stream_started = True
            log.info("vehicle link alive: setpoint stream started")
        self._watch_control(now, tel)
        if tel.link_alive and self.config.safety.auto_engage and not (self._engaged or self._engaging):
            if self.lockstep:
                self._engage_tick()
            else:
                self._engage()
        # estimation (followers) / leader twist
        if self.is_leader:
            t_tw = max(self._last_twist_t + 1e-6, min(t_sample, now))
            self._last_twist_t = t_tw
            if self._publish(self.bus.publish_twist, LeaderTwist(
                    self.vehicle_id, t_tw, tuple(float(v) for v in u_own[:3]), float(u_own[3]))):
                self._fence_twist_t = t_tw
            self._drain_ranges_leader(now)
        elif not self._ekf_threaded:
            self._estimate(now, u_own)
        nbr_states = self._fresh_states(now)
        neighbours = self._neighbour_set(now, nbr_states)
        self._nbr_positions = {j: np.asarray(st.x_hat[:3], dtype=float)
                               for j, st in nbr_states.items()}
        if not self.is_leader:
            self._nbr_positions[self.config.swarm.leader_id] = np.zeros(3)
        self._neighbours = tuple(sorted(neighbours))
        self._collect_solve(now)
        self._promote_pending(now)
        self._guard_step(now)
        if tel.link_alive and neighbours and now >= self._next_replan_s and not self._plan_is_final \
                and self._join_state != "joining" and not self._undecided_blind(nbr_states):
            self._submit_solve(now, nbr_states, neighbours)
        self._command(now, tel, bool(neighbours))
        self._health = self._compute_health(now, tel, bool(neighbours), clock_ok)
        if now >= self._next_status_s and now > self._last_status_t:
            self._next_status_s = now + self.config.daemon.status_period_s
            self._last_status_t = now
            self._publish(self.bus.publish_status, self._status_message(now))
        return self.snapshot()

    # -- inputs
    def _own_twist(self, tel: VehicleTelemetry) -> np.ndarray:
        if (tel.vel_body_flu_m_s is not None and tel.yaw_rate_flu_rad_s is not None
                and tel.velocity_age_s <= self.config.safety.telemetry_max_age_s):
            u = np.array([*tel.vel_body_flu_m_s, tel.yaw_rate_flu_rad_s], dtype=float)
            if np.all(np.isfinite(u)):
                return u
            self._counters["telemetry.rejected.non_finite"] += 1
        self._counters["telemetry.velocity_stale"] += 1
        return self._last_cmd.copy()   # best knowledge: what we command

    def _record_twist(self) -> None:
        """Add the leader's twists received since the last call to the history, in time
        order: every one, not just the newest, so that a stalled loop or EKF thread (a
        frozen process, a long fix) still integrates what the leader did meanwhile (one
        held twist over a 3 s freeze put an 8-vehicle soak's vehicle 3 89 degrees off).
        In lockstep: those its fence admits; on the wall clock: those the bus delivered
        (``_on_twist``), or the bus's newest if it has no callbacks."""
        if self.lockstep:
            leader = self.config.swarm.leader_id
            with self._peer_lock:
                newest = self._fenced_latest(Kind.TWIST, leader)
                new = [] if newest is None else \
                    [m for m in self._peer_hist[Kind.TWIST].get(leader, ()) if m.t_s <= newest.t_s]
        else:
            new = []
            while self._twist_inbox:
                new.append(self._twist_inbox.popleft())
            tw = self.bus.latest_twist()
            if tw is not None:
                new.append(tw)
        with self._twist_lock:          # the loop and the EKF thread both record
            for tw in sorted(new, key=lambda m: m.t_s):
                if not self._twist_hist or tw.t_s > self._twist_hist[-1][0]:
                    self._twist_hist.append((tw.t_s, np.array(
                        [*tw.v_body_flu_m_s, tw.yaw_rate_rad_s], dtype=float)))

    def _blind_q(self, blind_s: float, ts: float, ref: np.ndarray) -> np.ndarray:
        """Extra process noise of one step ``blind_s`` into a stretch without own velocity
        measurements.  The vehicle flew on at its last measured twist ``ref`` and then its
        failsafe braked it to zero (the step's input: ``ref`` for BLIND_FLY_ON_S, then
        zero); the error of that is an unknown constant with one sigma
        ``|ref| / 2 + BLIND_SIGMA_FLOOR`` per component over the stretch, so the variance
        grows as (sigma t)^2."""
        sigma = Daemon._unknown_input_sigma(ref)
        inc = blind_s ** 2 - max(blind_s - ts, 0.0) ** 2
        return np.diag(sigma ** 2 * inc)

    @staticmethod
    def _unknown_input_sigma(ref) -> np.ndarray:
        """Per-component sigma of a twist known only as "about ``ref``": |ref| / 2 +
        BLIND_SIGMA_FLOOR (:meth:`_blind_q`, :meth:`_gap_q`)."""
        return 0.5 * np.abs(np.asarray(ref, dtype=float)) + BLIND_SIGMA_FLOOR

    @staticmethod
    def _gap_q(gap_s: float, own_ref: np.ndarray, lead_ref: np.ndarray,
               x_hat: np.ndarray, yaw_var: float = 0.0) -> np.ndarray:
        """Extra process noise of one prediction over ``gap_s`` in which neither twist is
        known (a catch-up jump: a freeze whose leader twists were lost with the session).
        Each twist is an unknown constant about the one assumed, sigma |ref| / 2 +
        BLIND_SIGMA_FLOOR per component (as in :meth:`_blind_q`); the position's error
        grows with both velocities' and with the leader's yaw-rate error turning the
        frame about the leader (times the distance), the yaw's with both yaw rates'.
        Without it a follower frozen 3 s in an 8-vehicle soak came back 3.4 m and 0.8 rad
        off with NEES 260.  The yaw's variance is not grown past an angle's uniform
        (``YAW_UNINFORMED_VAR``, given the current ``yaw_var``): beyond it means nothing."""
        s_own = Daemon._unknown_input_sigma(own_ref)
        s_lead = Daemon._unknown_input_sigma(lead_ref)
        dist_xy = float(np.hypot(x_hat[0], x_hat[1]))
        # body-frame sigmas in the leader's frame: the larger horizontal one on both axes
        s_xy = s_own[:2].max() + s_lead[:2].max() + s_lead[3] * dist_xy
        rate = np.array([s_xy, s_xy, s_own[2] + s_lead[2], s_own[3] + s_lead[3]])
        q = (rate * gap_s) ** 2
        q[3] = min(q[3], max(YAW_UNINFORMED_VAR - float(yaw_var), 0.0))
        return np.diag(q)

    def _twists_cover(self, t_from: float, t_to: float, max_gap_s: float) -> bool:
        """The leader's twist history has samples over [t_from, t_to], none more than
        ``max_gap_s`` apart (nor from either end)."""
        with self._twist_lock:
            ts = [t for t, _ in self._twist_hist if t_from - max_gap_s <= t <= t_to]
        if not ts or ts[0] > t_from + max_gap_s or ts[-1] < t_to - max_gap_s:
            return False
        return all(b - a <= max_gap_s for a, b in zip(ts, ts[1:]))

    def _on_twist(self, msg) -> None:
        """Wall clock: keep every leader twist the bus accepts (Zenoh thread)."""
        if isinstance(msg, LeaderTwist) and msg.vehicle_id == self.config.swarm.leader_id:
            self._twist_inbox.append(msg)

    @staticmethod
    def _sample_at(hist, t_s: float, max_age_s: float) -> tuple[float, np.ndarray] | None:
        """(time, value) of the sample in force at ``t_s`` (the latest one not after it;
        else the earliest one), if it is within ``max_age_s`` of ``t_s``."""
        best = None
        for t, u in list(hist):     # a snapshot: the loop appends while the EKF thread reads
            if t <= t_s + 1e-9:
                best = (t, u)
            elif best is None:
                best = (t, u)
                break
            else:
                break
        if best is None or abs(best[0] - t_s) > max_age_s:
            return None
        return best

    @staticmethod
    def _input_at(hist, t_s: float, max_age_s: float) -> np.ndarray | None:
        """The value of :meth:`_sample_at`."""
        best = Daemon._sample_at(hist, t_s, max_age_s)
        return None if best is None else best[1]

    def _held_twist_q(self, t_end_s: float, x_hat: np.ndarray,
                      yaw_var: float) -> np.ndarray | None:
        """Extra process noise (:meth:`held_twist_q`) of an EKF step ending at ``t_end_s``
        whose leader twist is a held one (set by :meth:`_twist_for`: ``twist.held``): the
        increment of the held sample's age not yet covered, so each age interval of a
        stretch is added once.  None when the twist in force is not a held one (docs/daemon.md:
        a 0.5 s clock jump stepped through without it left followers 3-5 m off, confident)."""
        held = self._held_twist
        if held is None:
            self._held_var_t_s, self._held_var_age_s = math.nan, 0.0
            return None
        t_twist, ref = held
        if t_twist != self._held_var_t_s:          # another held sample: its own stretch
            self._held_var_t_s, self._held_var_age_s = t_twist, 0.0
        age, covered = max(t_end_s - t_twist, 0.0), self._held_var_age_s
        if age <= covered:
            return None
        self._held_var_age_s = age
        return self.held_twist_q(covered, age, ref, x_hat, yaw_var)

    @staticmethod
    def held_twist_q(age_from_s: float, age_to_s: float, lead_ref, x_hat,
                     yaw_var: float = 0.0) -> np.ndarray:
        """Process noise (4 x 4, leader frame) of a follower's prediction from
        ``age_from_s`` to ``age_to_s`` after a held leader twist ``lead_ref`` was sampled.
        The leader's true twist is an unknown constant about it, sigma |ref| / 2 +
        BLIND_SIGMA_FLOOR per component.  To first order (eq. 2) its error du moves the
        follower's leader-frame state by ``B du a`` at age ``a``, with B = d(rate)/d(u_1):
        -I on the position for the linear part; (y, -x, 0, -1) for the yaw rate (the frame
        turns about the leader, position and yaw together: a diagonal bound of that rank-1
        term missed the 99.9 % point of chi2(4) in 1 of 200 draws).  So the covariance
        grows as ``B S B^T a^2``; this returns its increment over [age_from, age_to].  The
        yaw-rate term is scaled down so that the yaw's variance does not grow past an
        angle's uniform (``YAW_UNINFORMED_VAR``, given the current ``yaw_var``)."""
        s = Daemon._unknown_input_sigma(lead_ref)
        inc = age_to_s ** 2 - age_from_s ** 2
        q = np.zeros((4, 4))
        q[:3, :3] = np.diag(s[:3] ** 2 * inc)
        b_w = np.array([float(x_hat[1]), -float(x_hat[0]), 0.0, -1.0])
        var_w = s[3] ** 2 * inc
        var_w = min(var_w, max(YAW_UNINFORMED_VAR - float(yaw_var), 0.0))
        return q + var_w * np.outer(b_w, b_w)

    def _twist_for(self, t_s: float, est) -> np.ndarray:
        self._held_twist = None
        u = self._input_at(self._twist_hist, t_s, est.twist_max_age_s)
        if u is None:
            # late (a loaded machine, a lost message): the last twist, held while the leader
            # is still a neighbour (its plan is smooth; zero was metres off within seconds
            # of a turn), zero after that
            held = self._sample_at(self._twist_hist, t_s, self.config.safety.neighbour_timeout_s)
            if held is not None:
                self._counters["twist.held"] += 1
                self._held_twist = (float(held[0]), held[1])
                return held[1]
            self._counters["twist.stale"] += 1
            return np.zeros(4)
        return u

    # -- estimation
    def _drain_ranges_leader(self, now: float) -> None:
        for r in self.ranges.drain_ranges():
            if self.vehicle_id in (r.measurer_id, r.peer_id):
                self._last_range_ok_s = now
                self._note_own_range(r)

    def _note_own_range(self, r) -> None:
        """Keep the latest range of each pair this vehicle is part of (for the guard),
        whichever end measured it: a two-way ranging radio gives the distance to the
        initiator only, which publishes it (sim.radio_model: the lower id), and a guard on
        the vehicle's own measurements left the other end of every pair without one (in
        the 8-vehicle soak the higher-id vehicle of each pair flew on at 0.6-1.5 m/s while
        only the lower one braked; closest approach 0.48 m)."""
        if self.vehicle_id == r.measurer_id:
            other = r.peer_id
        elif self.vehicle_id == r.peer_id:
            other = r.measurer_id
        else:
            return
        if other in self.config.swarm.vehicle_ids and other != self.vehicle_id:
            old = self._own_ranges.get(other)
            if old is None or r.t_s >= old[0]:
                self._own_ranges[other] = (float(r.t_s), float(r.distance_m))

    def _estimate(self, now: float, u_own: np.ndarray) -> None:
        ts = self.config.estimation.ts_s
        target = now - self.config.estimation.lag
        joining = self._join_state == "joining"
        if joining and self._join_win is None:
            # joining a flight in progress: forget the take-off prior, collect a window
            self.ekf, self._est = None, None
            self._join_win = {"t0": target, "t": target, "inputs": [], "ranges": [],
                              "next_try": target + JOIN_MIN_WINDOW_S}
            self._range_buf = [r for r in self._range_buf if r.t_s >= target]
        if self.ekf is None and not joining:
            self.ekf = DecentralizedEKF(self.index, self._x0, None, self._est_cfg, t0_s=target)
        # buffer the ranges that involve us
        for r in self.ranges.drain_ranges():
            if self.vehicle_id not in (r.measurer_id, r.peer_id):
                continue
            other = r.peer_id if r.measurer_id == self.vehicle_id else r.measurer_id
            if other not in self.config.swarm.vehicle_ids:
                self._counters["range.rejected.unknown_vehicle"] += 1
                continue
            self._note_own_range(r)
            self._range_buf.append(r)
        self._record_states(now)
        if joining:
            self._join_step(now, u_own)
            return
        ekf = self.ekf
        steps = int(math.floor((target - ekf.t_s) / ts + 1e-9))
        if steps <= 0:
            return
        self._record_twist()
        est = self.config.estimation
        if steps > _MAX_CATCHUP_STEPS and (steps > _INPUT_HIST_LEN or not self._twists_cover(
                ekf.t_s, ekf.t_s + steps * ts, est.twist_max_age_s)):
            # stalled, and what the leader did meanwhile is not known: one long prediction,
            # with the leader's last twist held and the own input flown on for
            # BLIND_FLY_ON_S (then the failsafe's zero), both unknown (_gap_q)
            self._counters["ekf.catchup_jumps"] += 1
            gap = (steps - 1) * ts
            u_lead = self._twist_for(ekf.t_s, est)
            ref = self._input_at(self._own_hist, ekf.t_s, math.inf)
            ref = u_own if ref is None else ref
            u_gap = ref * min(gap, BLIND_FLY_ON_S) / gap
            ekf.predict(u_gap, u_lead, dt_s=gap,
                        q_extra=self._gap_q(gap, ref, u_lead, ekf.x_hat_i, ekf.P_i[3, 3]))
            steps = 1
            yaw_var = float(ekf.P_i[3, 3])
            if yaw_var > ESTIMATE_LOST_YAW_VAR_SHARE * YAW_UNINFORMED_VAR:
                self._lost_request = (f"a {gap:.1f} s stall without the leader's twists "
                                      f"left the yaw sigma at {math.sqrt(yaw_var):.2f} rad")
        elif steps > 2:                  # behind by more than a tick's jitter
            self._counters["ekf.catchup_steps"] += steps - 1
        for _ in range(steps):
            mid = ekf.t_s + 0.5 * ts     # ZOH over the step: the inputs in force at its middle
            u_i = self._input_at(self._own_hist, mid, self.config.safety.telemetry_max_age_s)
            q_extra = None
            if u_i is None:
                # the own velocity of this step was not measured (the process was stopped,
                # its setpoint stream too): the last measured twist, then zero, with the
                # variance of that guess (_blind_q; without it a frozen follower's State
                # was 2.7 m off with a 0.2 m sigma after a 2 s SIGSTOP)
                if self._own_blind_s == 0.0:
                    self._own_ref = self._input_at(self._own_hist, mid, math.inf)
                ref = u_own if self._own_ref is None else self._own_ref
                u_i = ref if self._own_blind_s < BLIND_FLY_ON_S else np.zeros(4)
                self._own_blind_s += ts
                q_extra = self._blind_q(self._own_blind_s, ts, ref)
                self._counters["ekf.own_input_missing_steps"] += 1
            else:
                self._own_blind_s = 0.0
            u_lead = self._twist_for(mid, est)
            q_held = self._held_twist_q(ekf.t_s + ts, ekf.x_hat_i, ekf.P_i[3, 3])
            if q_held is not None:
                self._counters["ekf.held_twist_steps"] += 1
                q_extra = q_held if q_extra is None else q_extra + q_held
            if not ekf.predict(u_i, u_lead, q_extra=q_extra):
                self._counters["ekf.predict_failed"] += 1
                return
            self._update_ranges(ekf, now)
        x_hat, P = ekf.x_hat_i, _sym(ekf.P_i)
        self._est = (ekf.t_s, x_hat, P)      # one atomic assignment: what the loop reads
        if self._lost_request is not None:
            return                       # lost: not for neighbours to use (the loop re-joins)
        if self._join_state == "undecided" and self._join_evidence is not None:
            # a flight may be in progress (the vehicle's armed state is not known yet):
            # the take-off prior is not published for neighbours to use
            self._counters["join.state_withheld"] += 1
            return
        if self._publish(self.bus.publish_state, State(self.vehicle_id, ekf.t_s, x_hat, P)):
            self._fence_state_t = ekf.t_s

    # -- the autopilot's mode
    def _watch_control(self, now: float, tel: VehicleTelemetry) -> None:
        """Notice the autopilot leaving external control (OFFBOARD / GUIDED, from its
        HEARTBEAT) after it had been in it, e.g. its offboard-loss failsafe (HOLD) while
        the MAVLink link was lost: the daemon then reports HOLDING (not RUNNING), streams
        zero velocity again, and with ``safety.auto_engage`` re-engages (warm-up, OFFBOARD,
        arm); its commands continue rate-limited from the vehicle's velocity.  Without
        auto_engage it never switches the mode itself: the operator does."""
        if not tel.link_alive or tel.mode is None:
            return
        if tel.mode in EXTERNAL_CONTROL_MODES:
            if self._control_lost:
                self._counters["vehicle.control_regained"] += 1
                log.warning("vehicle back in %s: flying the plan again", tel.mode)
            self._seen_external, self._control_lost = True, False
            return
        if not self._seen_external or self._stream_stopped_by_us:
            return
        if not self._control_lost:
            self._control_lost = True
            self._counters["vehicle.control_lost"] += 1
            self._slew.engage(self._own_twist(tel), now)
            if self.config.safety.auto_engage and not self._engaging:
                self._engaged = False          # the tick's engagement runs again
                self._counters["engage.reengage"] += 1
            log.warning("vehicle in %s, no longer following the setpoints: HOLDING%s", tel.mode,
                        "; re-engaging" if self.config.safety.auto_engage else
                        " until the operator switches it back")
        self._counters["vehicle.not_external_ticks"] += 1
        if tel.stream in ("stopped_stale", "idle"):
            self.link.start_stream()           # zero velocity: what the autopilot holds
            self._counters["stream.restarted"] += 1

    def _following_setpoints(self) -> bool:
        """Does the vehicle fly this daemon's setpoints?  Not once the daemon has stopped
        its stream (latched HOLDING) nor while the autopilot is out of external control
        after having been in it (its failsafe): then the autopilot holds it."""
        return not (self._stream_stopped_by_us or self._control_lost)

    # -- joining a flight in progress
    def _undecided_blind(self, nbr_states: dict[int, State]) -> bool:
        """Undecided, and no other follower's State yet (in a swarm that has others): no
        solve (its plan would be flown from the take-off prior if the evidence of a flight
        in progress, a converged neighbour State, is still on its way).  A CI run's
        restarted daemon had the leader's twist at its first live tick and planned; the
        other follower's converged State came a few ticks later (tests/system/test_restart.py).
        At a normal start the others' States (at P0) are there within a tick or two."""
        if self._join_state != "undecided":
            return False
        others = [v for v in self.config.swarm.vehicle_ids
                  if v not in (self.vehicle_id, self.config.swarm.leader_id)]
        if not others:
            return False
        if not any(j in others for j in nbr_states):
            self._counters["join.undecided_no_state_ticks"] += 1
            return True
        return False

    def _join_decide(self, now: float, tel: VehicleTelemetry) -> None:
        """Is this follower joining a flight in progress (docs/daemon.md, "Restart and
        rejoin")?  Yes if its vehicle reports armed and either a neighbour's State within
        JOIN_EVIDENCE_S of the first tick shows a converged estimate (trace(P) below JOIN_CONVERGED_TRACE_SHARE of trace(P0)) or a
        neighbour has been planning since T_r before the first tick (from its first Plan
        received).  No if the vehicle reports disarmed, or no evidence came
        within 2 T_r + a status period of the first tick."""
        t_first = self._t_first
        t_r = self.config.planner.replan_period_s
        if self._join_evidence is None and now <= t_first + JOIN_EVIDENCE_S:
            p0_tr = float(np.trace(self._est_cfg.p0()))
            for j, st in sorted(self._fresh_states(now).items()):
                tr = float(np.trace(np.asarray(st.P, dtype=float)))
                if j != self.vehicle_id and tr < JOIN_CONVERGED_TRACE_SHARE * p0_tr:
                    self._join_evidence = f"neighbour {j}'s estimate has converged (trace(P) {tr:.3f})"
                    break
        if self._join_evidence is None:
            for j, since in sorted(self._nbr_planning_since.items()):
                if since < t_first - t_r:
                    self._join_evidence = f"neighbour {j} has been planning since t = {since:.2f} s"
                    break
        if not tel.link_alive:
            return                      # the armed state is not known yet
        if tel.armed is False:
            self._join_state = "normal"
            return
        if tel.armed and self._join_evidence is not None:
            self._join_state = "joining"
            self._counters["join.started"] += 1
            # the setpoints continue from what the vehicle does now (or from the ramp to
            # the hover begun while undecided) and go to the hover
            if self._undecided_slew:
                self._undecided_slew = False
                self._slew.hold()
            else:
                self._slew.engage(self._own_twist(tel), now, hold=True)
            log.warning("joining a flight in progress (vehicle armed; %s): hovering while the "
                        "estimate is fixed from ranges", self._join_evidence)
            return
        if tel.armed and not self._slew.active:
            # the vehicle is flying, perhaps a flight in progress this daemon joins late:
            # until it flies a plan, its hover command continues from what the vehicle
            # does now (a restarted daemon's vehicle is decelerating in its autopilot's
            # HOLD); dropped when a plan is flown at a normal start (_command)
            self._undecided_slew = True
            self._counters["join.undecided_slew"] += 1
            self._slew.engage(self._own_twist(tel), now, hold=True)
        if now > t_first + 2.0 * t_r + self.config.daemon.status_period_s:
            self._join_state = "normal"

    def _rejoin(self, now: float, tel: VehicleTelemetry, reason: str) -> None:
        """The estimate is lost (:data:`ESTIMATE_LOST_YAW_VAR_SHARE`): hover and fix it from
        ranges again, as when joining a flight in progress; no State is published until
        then (neighbours stop using this vehicle's estimate), no plan is flown."""
        self._lost_request = None
        self._counters["ekf.lost"] += 1
        self._counters["join.started"] += 1
        self._join_state = "joining"
        self._join_win = None
        self._join_probe_t0 = None
        self._undecided_slew = False
        self._slew.engage(self._own_twist(tel), now, hold=True)
        log.warning("estimate lost (%s): hovering while it is fixed from ranges again", reason)

    def _join_step(self, now: float, u_own: np.ndarray) -> None:
        """Joining: extend the window of inputs and ranges to the EKF's grid time, and try
        a fix (planner.rejoin) every JOIN_RETRY_S once it is JOIN_MIN_WINDOW_S long; the
        EKF starts from the accepted fix with its covariance."""
        w = self._join_win
        ts = self.config.estimation.ts_s
        target = now - self.config.estimation.lag
        steps = int(math.floor((target - w["t"]) / ts + 1e-9))
        if steps <= 0:
            return
        self._record_twist()
        est = self.config.estimation
        tol = self._est_cfg.tolerance_s
        r_var = float(self._est_cfg.r_m2)
        for _ in range(steps):
            mid = w["t"] + 0.5 * ts
            if self._input_at(self._twist_hist, mid, self.config.safety.neighbour_timeout_s) is None:
                # the leader's motion over this step is unknown (no twist within the
                # neighbour timeout: zero would be used): a fix through it would be wrong
                # with a covariance that does not know it, so the window starts again
                self._counters["join.window_input_gaps"] += 1
                self._join_win = None
                self._join_probe_t0 = None
                return
            u_i = self._input_at(self._own_hist, mid, self.config.safety.telemetry_max_age_s)
            w["inputs"].append(np.stack([self._twist_for(mid, est), u_own if u_i is None else u_i]))
            w["t"] += ts
            k = len(w["inputs"])
            use, keep = [], []
            for r in self._range_buf:
                if r.t_s < w["t"] - tol:
                    self._counters["range.rejected.too_old"] += 1
                elif r.t_s <= w["t"] + tol:
                    use.append(r)
                else:
                    keep.append(r)
            if len(keep) > RANGE_BUFFER_MAX:
                self._counters["range.dropped.buffer_full"] += len(keep) - RANGE_BUFFER_MAX
            self._range_buf = keep[-RANGE_BUFFER_MAX:]
            for r in sorted(use, key=lambda r: (r.t_s, r.measurer_id, r.peer_id)):
                other = r.peer_id if r.measurer_id == self.vehicle_id else r.measurer_id
                j = self.config.swarm.index_of(other)
                d = float(r.distance_m)
                if not math.isfinite(d):
                    self._counters["range.rejected.non_finite"] += 1
                    continue
                if j == 0:
                    w["ranges"].append(WindowRange(k, d, r_var, 0))
                    continue
                st = self._state_near(other, w["t"])
                if st is None:
                    self._counters["range.rejected.no_neighbour_state"] += 1
                    continue
                w["ranges"].append(WindowRange(k, d, r_var, j, np.asarray(st.x_hat, float)[:3],
                                               np.asarray(st.P, float)[:3, :3]))
        dur = w["t"] - w["t0"]
        if dur + 1e-9 < JOIN_MIN_WINDOW_S or w["t"] + 1e-9 < w["next_try"]:
            return
        w["next_try"] = w["t"] + JOIN_RETRY_S
        self._counters["join.attempts"] += 1
        try:
            # the whole window: the hover and, once flown, the probe (its own motion shows
            # the yaw, its climb the side of the neighbours' plane)
            fix = fix_from_ranges(np.asarray(w["inputs"]), ts, w["ranges"],
                                  Q_step=self._est_cfg.q_robot(ts), seed=self.vehicle_id)
        except (ValueError, np.linalg.LinAlgError):
            log.exception("join: fix from ranges failed")
            fix = None
        probes = w.get("probes", 0)
        longest = dur + 1e-9 >= JOIN_MAX_WINDOW_S + JOIN_PROBE_S * probes
        if fix is None:
            if longest:      # nothing usable in the longest window: start a new one
                self._counters["join.window_restarts"] += 1
                self._join_win = None
                self._join_probe_t0 = None
            return
        yaw_weak = not fix.yaw_observed or fix.P[3, 3] > JOIN_PROBE_YAW_SIGMA_RAD ** 2
        if yaw_weak and not self._following_setpoints():
            # the autopilot holds the vehicle (its failsafe, or our stream stopped): a probe
            # would not be flown, and a fix from a window "with a probe" took a hover for
            # motion (an 8-vehicle soak: yaw sigma 1.81 rad after two such probes).  The fix
            # is taken as the ranges give it, with its honest yaw covariance
            self._counters["join.probe_skipped_no_control"] += 1
        elif probes < JOIN_MAX_PROBES and (probes == 0 or not longest) and yaw_weak:
            # the ranges are usable, the yaw is not (well) observed: a probe, then a fix
            # from the whole window (the position sigma is not waited for: with everyone
            # near one height it stays above JOIN_MAX_SIGMA_M, the mirror pair).  Another
            # after it if the yaw is still that uncertain (a probe the range guard cut
            # short, a leader-only geometry), across the first one's direction
            w["probes"] = probes + 1
            self._join_probe_axis = probes % 2
            # the probe starts now, after the fix's computation (not at this step's start):
            # the window is tried once it holds the whole probe
            t_probe = self.clock.now_s()
            self._join_probe_t0 = t_probe
            w["next_try"] = max(w["t"], t_probe - self.config.estimation.lag) + JOIN_PROBE_S + 0.5
            self._counters["join.probes"] += 1
            log.info("join: fix (sigma %.2f m), yaw sigma %.2f rad: probe %d",
                     fix.pos_sigma_max_m, math.sqrt(fix.P[3, 3]), probes + 1)
            return
        if fix.pos_sigma_max_m > JOIN_MAX_SIGMA_M and not longest:
            return
        self.join_window = (w["t0"], w["t"], np.asarray(w["inputs"]), list(w["ranges"]))
        self.ekf = DecentralizedEKF(self.index, fix.x, fix.P, self._est_cfg, t0_s=w["t"])
        self._consistency.reset()   # a new estimate: its own innovations
        self.join_fix = fix         # last: a reader that sees it sees the window and the EKF
        x_hat, P = self.ekf.x_hat_i, _sym(self.ekf.P_i)
        self._est = (w["t"], x_hat, P)
        pc = self.config.planner
        if pc.horizon_mode == "fixed_tf" and math.isfinite(self._nbr_plan_end):
            self._mission_start_s = self._nbr_plan_end - pc.horizon_s   # the swarm's end
        self._join_win = None
        self._join_probe_t0 = None
        self._slew.clear_hold()
        self._join_state = "joined"
        self._counters["join.fixed"] += 1
        log.warning("joined: estimate fixed from %d ranges over %.1f s: x %s, position sigma "
                    "<= %.2f m, yaw sigma %.2f rad (%d mode(s))", fix.n_ranges, dur,
                    np.round(fix.x, 2).tolist(), fix.pos_sigma_max_m, math.sqrt(fix.P[3, 3]),
                    fix.n_modes)
        if self._publish(self.bus.publish_state, State(self.vehicle_id, w["t"], x_hat, P)):
            self._fence_state_t = w["t"]

    def _update_ranges(self, ekf: DecentralizedEKF, now: float) -> None:
        tol = self._est_cfg.tolerance_s
        use, keep = [], []
        for r in self._range_buf:
            if r.t_s < ekf.t_s - tol:
                self._counters["range.rejected.too_old"] += 1
            elif r.t_s <= ekf.t_s + tol:
                use.append(r)
            else:
                keep.append(r)
        if len(keep) > RANGE_BUFFER_MAX:     # ahead of the filter for long: counted, not silent
            self._counters["range.dropped.buffer_full"] += len(keep) - RANGE_BUFFER_MAX
        self._range_buf = keep[-RANGE_BUFFER_MAX:]
        if not use:
            return
        use.sort(key=lambda r: (r.t_s, r.measurer_id, r.peer_id))   # arrival order is not ours
        meas = []
        states = {j: self._state_near(j, ekf.t_s) for j in self._state_hist}
        for r in use:
            other = r.peer_id if r.measurer_id == self.vehicle_id else r.measurer_id
            j = self.config.swarm.index_of(other)
            if j == 0:
                meas.append(RangeMeasurement(r.distance_m, 0, t_s=r.t_s))
                continue
            st = states.get(other)
            if st is None:
                self._counters["range.rejected.no_neighbour_state"] += 1
                continue
            meas.append(RangeMeasurement(r.distance_m, j, st.x_hat, st.P, r.t_s, st.t_s))
        if not meas:
            return
        result = ekf.update(meas)
        for s in result.statuses:
            self._counters[f"ekf.{s.value}"] += 1
        if result.n_accepted:
            self._last_range_ok_s = now
        verdict = self._consistency.add(ekf.t_s, result.mahalanobis2)
        self._nis_median = verdict.median
        if verdict.alarm and self._lost_request is None:
            # the ranges disagree with an estimate that believes itself precise (gated,
            # they would never correct it): lost, re-joined from ranges (planner.consistency)
            self._counters["ekf.inconsistent"] += 1
            self._lost_request = (
                f"range innovations inconsistent with the covariance: median nu^2/S "
                f"{verdict.median:.1f} over {verdict.count} ranges in "
                f"{self._consistency.config.window_s:g} s (limit "
                f"{self._consistency.config.median_limit:.2f})")

    def _record_states(self, now: float) -> None:
        """Keep the last few states of each neighbour, so that a range update uses the
        neighbour estimate of its own step (not one that is ahead of the filter)."""
        age = self.config.estimation.neighbour_state_max_age_s + self.config.estimation.lag
        for j, st in self._peer_latest(Kind.STATE, now, age + 1.0).items():
            h = self._state_hist.setdefault(j, collections.deque(maxlen=16))
            if not h or st.t_s > h[-1].t_s:
                h.append(st)

    def _state_near(self, j: int, t_s: float) -> State | None:
        """Neighbour j's latest state not after ``t_s`` (+ tolerance) and not older than
        ``estimation.neighbour_state_max_age_s``; None if there is none."""
        tol, age = self._est_cfg.tolerance_s, self.config.estimation.neighbour_state_max_age_s
        best = None
        for st in self._state_hist.get(j, ()):
            if st.t_s <= t_s + tol:
                best = st
        if best is None or best.t_s < t_s - age:
            return None
        return best

    # -- neighbours
    def _fresh_states(self, now: float) -> dict[int, State]:
        age = self.config.safety.neighbour_timeout_s
        return {j: s for j, s in self._peer_latest(Kind.STATE, now, age).items()
                if j in self.config.swarm.vehicle_ids and j != self.config.swarm.leader_id}

    def _own_position(self) -> np.ndarray:
        if self.is_leader:
            return np.zeros(3)
        est = self._est
        return self._x0[:3].copy() if est is None else est[1][:3]

    def _neighbour_set(self, now: float, states: dict[int, State]) -> set[int]:
        """Fresh neighbours within communication range (Du) of this vehicle's estimate."""
        d_up = self.config.planner.d_up_m
        me = self._own_position()
        out = set()
        if not self.is_leader:
            tw = self._latest_twist()
            age = self.config.safety.neighbour_timeout_s
            if tw is not None and now - age <= tw.t_s <= now + age and np.linalg.norm(me) <= d_up:
                out.add(self.config.swarm.leader_id)
        for j, st in states.items():
            if j != self.vehicle_id and np.linalg.norm(st.x_hat[:3] - me) <= d_up:
                out.add(j)
        return out

    # -- planning
    def _horizon(self, now: float) -> float | None:
        pc = self.config.planner
        if pc.horizon_mode == "receding":
            return pc.horizon_s
        if self._mission_start_s is None:
            self._mission_start_s = now
        remaining = self._mission_start_s + pc.horizon_s - now
        if remaining < pc.min_horizon_s:
            self._plan_is_final = True
            return None
        return remaining

    def _submit_solve(self, now: float, states: dict[int, State], neighbours: set[int]) -> None:
        if self.worker.busy:
            self._counters["solve.skipped_busy"] += 1
            return
        horizon = self._horizon(now)
        if horizon is None:
            return
        sw, sf, pc = self.config.swarm, self.config.safety, self.config.planner
        # the new plan starts when the solve is expected back (_commit_s), from where the
        # plan in force takes the vehicle by then: a plan made from the pose at
        # submission, flown from when it comes back, misses by what the two plans differ
        # over the solve (metres when solves take seconds)
        commit = self._commit_s()
        t_plan = now + commit
        if commit > 0 and pc.horizon_mode == "fixed_tf":
            horizon = self._horizon(t_plan)
            if horizon is None:
                return
        plans = self._peer_latest(Kind.PLAN, now, sf.neighbour_plan_max_age_s,
                                      max_lead_s=self._plan_max_lead_s())
        positions = {self.vehicle_id: self._own_position()}
        positions.update({j: st.x_hat[:3] for j, st in states.items()})
        parent = select_parent(self.vehicle_id, sw.leader_id, positions, pc.d_up_m)
        own_sigma = 0.0
        if not self.is_leader and self._est is not None:
            try:
                own_sigma = position_sigma_m(prior_info_z(self._est[2], float(self._est[1][3])))
            except (np.linalg.LinAlgError, ValueError):
                own_sigma = 0.0
        infos = []
        for j in sorted(neighbours):
            plan_msg = plans.get(j)
            if plan_msg is None and j in self._plan_seen:
                self._counters["plan.neighbour_stale"] += 1
            spline = None
            if plan_msg is not None:
                try:
                    spline = InputSpline(plan_msg.t_start_s, plan_msg.duration_s,
                                         np.asarray(plan_msg.control_points), plan_msg.degree)
                except ValueError:
                    self._counters["plan.rejected.spline"] += 1
                    spline = None
                else:
                    seen = self._plan_seen.get(j)
                    if seen is not None and seen[0] == plan_msg.seq and \
                            self._plan_used.get(j) != plan_msg.seq:   # first use only
                        self._plan_used[j] = plan_msg.seq
                        self.plan_uses.append((j, plan_msg.seq, seen[1], now))
                        del self.plan_uses[:-1000]
            if spline is not None:
                spline = self._with_predecessor(j, plan_msg, spline, now)
            if j == sw.leader_id:
                pose0, prior, t_pose = np.zeros(4), None, now
            else:
                st = states[j]
                pose0, t_pose = np.asarray(st.x_hat, dtype=float), min(float(st.t_s), now)
                try:
                    prior = prior_info_z(np.asarray(st.P, dtype=float), float(st.x_hat[3]))
                except (np.linalg.LinAlgError, ValueError):
                    self._counters["state.rejected.singular_p"] += 1
                    continue
                if not np.all(np.isfinite(prior)):
                    self._counters["state.rejected.singular_p"] += 1
                    continue
            tree = parent == j or (j != sw.leader_id and select_parent(
                j, sw.leader_id, {**positions, j: pose0[:3]}, pc.d_up_m) == self.vehicle_id)
            if self.is_leader:
                tree = True   # every follower in range is a child of the leader
            infos.append(NeighbourInfo(self.config.swarm.index_of(j),
                                       advance_pose(pose0, spline, t_pose, t_plan), spline,
                                       self._inv_noise, bool(tree), prior,
                                       self._guard_margin_m + clearance_m(
                                           own_sigma, position_sigma_m(prior))))
        if self.is_leader:
            pose0, own_prior, x_hat, P = np.zeros(4), None, np.zeros(4), np.zeros((4, 4))
            t_pose = now
        else:
            est = self._est
            if est is None:
                return
            t_pose, x_hat, P = est
            t_pose = min(float(t_pose), now)
            pose0, own_prior = x_hat, prior_info_z(P, float(x_hat[3]))
        # from the estimate's own time (the EKF runs a lag behind) to the plan's start
        in_force = self._own_plans(t_pose)
        pose0 = advance_pose(pose0, in_force, t_pose, t_plan)
        initial = None
        if self.planner.current is None and pc.initial_guess == "random":
            # zero inputs are a stationary point of the objective when everyone hovers:
            # the first solve starts from a random path (the paper's protocol)
            lo, hi = pc.u_low, pc.u_up
            ctrl = self._rng.uniform(0.5 * lo, 0.5 * hi, (4, pc.n_ctrl))
            initial = InputSpline(t_plan, horizon, ctrl, pc.degree)
        job = SolveJob(t_plan, horizon, pose0, own_prior, tuple(infos), x_hat, P, initial,
                       in_force, now)
        if self.worker.submit(job):
            self._counters["solve.submitted"] += 1
            # lockstep: the next replan on the swarm's common grid k T_r of simulation time
            # (the paper's and sim.kinematic's synchronous replanning), so that every
            # daemon's solve falls in the same tick and they run in parallel
            # (docs/performance.md); on wall clocks T_r after this submission, as before
            self._next_replan_s = ((math.floor(now / pc.replan_period_s + 1e-6) + 1)
                                   * pc.replan_period_s if self.lockstep
                                   else now + pc.replan_period_s)
            if self.lockstep:
                # the solve takes no simulation time: the tick waits for it (docs/daemon.md)
                if not self.worker.wait_idle(LOCKSTEP_SOLVE_TIMEOUT_S):
                    self._counters["solve.lockstep_timeout"] += 1
                    log.error("lockstep: solve not done after %.0f s of wall time",
                              LOCKSTEP_SOLVE_TIMEOUT_S)
                self._collect_solve(now)

    def _commit_s(self) -> float:
        """Time from a submission to its plan's start: the solve's expected latency, 1.25
        times the longest of the last few (from submission to collection) plus a tick,
        at most ``planner.solve_deadline_s``; 0 in lockstep (a solve takes no simulation
        time) and before the first result (hovering: the pose cannot drift)."""
        if self.lockstep or not self._solve_latencies_s:
            return 0.0
        expected = 1.25 * max(self._solve_latencies_s) + self.config.estimation.ts_s
        return min(self.config.planner.deadline_s, expected)

    def _plan_max_lead_s(self) -> float:
        """How far in the future a neighbour's plan may start and still be used: its solve's
        commit time (``planner.solve_deadline_s``) plus a replanning period of clock
        offset."""
        pc = self.config.planner
        return pc.replan_period_s + (0.0 if self.lockstep else pc.deadline_s)

    def _with_predecessor(self, j: int, msg: Plan, spline: InputSpline, now: float):
        """Neighbour j's motion from ``now`` on: ``spline``, preceded, if it starts later
        than ``now``, by the plans it takes over from (those of j's recent plans that
        start before it: the last one started by ``now`` and any still pending), as a
        PlanSequence."""
        if spline.t_start_s <= now:
            return spline
        with self._peer_lock:
            older = sorted((m for m in self._nbr_plans.get(j, ())
                            if m.seq < msg.seq and m.t_start_s < msg.t_start_s),
                           key=lambda m: m.seq)
        # in publication order, each plan supersedes the earlier ones that would start at
        # or after it (as the publisher's own pending plans do)
        kept: list = []
        for m in older:
            kept = [k for k in kept if k.t_start_s < m.t_start_s] + [m]
        started = [m for m in kept if m.t_start_s <= now]
        chain = ([started[-1]] if started else []) + [m for m in kept if m.t_start_s > now]
        before = []
        for m in chain:              # in start order (each kept one starts after the rest)
            try:
                before.append(InputSpline(m.t_start_s, m.duration_s,
                                          np.asarray(m.control_points), m.degree))
            except ValueError:
                return spline
        return PlanSequence((*before, spline)) if before else spline

    def _own_plans(self, t_from_s: float):
        """The vehicle's own motion from ``t_from_s`` on as the neighbours know it: the plan
        in force (hovering if none is), then the pending ones from their starts."""
        in_force = self.plan if self.plan is not None and self.plan_valid(t_from_s) else None
        pending = self._pending_plans
        if not pending:
            return in_force
        if in_force is None:
            span = max(pending[0].t_start_s - t_from_s, 1e-3)
            in_force = InputSpline(t_from_s, span, np.zeros_like(pending[0].control_points),
                                   pending[0].degree)
        return PlanSequence((in_force, *pending))

    @property
    def last_accepted_plan(self) -> InputSpline | None:
        """The newest plan accepted: the last pending one, else the plan in force."""
        return self._pending_plans[-1] if self._pending_plans else self.plan

    def _promote_pending(self, now: float) -> None:
        """Pending plans take over once their start has come (the latest started one)."""
        while self._pending_plans and now >= self._pending_plans[0].t_start_s:
            self.plan = self._pending_plans.pop(0)

    def _collect_solve(self, now: float) -> None:
        got = self.worker.take()
        if got is None:
            return
        job, res, finished_s = got
        if isinstance(res, Exception):
            self._counters["solve.errors"] += 1
            self._solver_ok = False
            return
        self._last_solve_s = float(res.solve_time_s)
        submitted = job.t0_s if job.submitted_s is None else job.submitted_s
        self._solve_latencies_s.append(max(0.0, now - submitted))
        late = finished_s - submitted > self.config.planner.deadline_s
        # a failed solve whose plan in force was unsafe comes back with a braking plan
        # (zero inputs, planner.optimize.LocalPlanner.solve): fly and publish that one
        braking = not res.status.accepted and not res.kept_previous and res.plan is not None
        if (not res.status.accepted or res.kept_previous) and not braking:
            self._counters[f"solve.{res.status.value}"] += 1
            self._solver_ok = False
            return
        if late:
            self._counters["solve.late"] += 1
            self._solver_ok = False
            if not braking:        # zero inputs cannot be stale: a late brake still brakes
                return
        plan = res.plan
        if braking:
            self._counters[f"solve.{res.status.value}"] += 1
            self._counters["solve.braking_plan"] += 1
            self._solver_ok = False
            old = self.plan
            if old is not None:
                # zero inputs over the plan it replaces, so its age clock runs on: a run of
                # failed solves still ends in hold and the stream stop (plan_valid)
                plan = InputSpline(old.t_start_s, old.duration_s,
                                   np.zeros_like(old.control_points), old.degree)
        else:
            self._counters["solve.accepted"] += 1
            if not res.status.converged:      # a capped solve's feasible iterate (FEASIBLE)
                self._counters[f"solve.accepted_{res.status.value}"] += 1
            self._solver_ok = True
        if braking or plan.t_start_s <= now:
            self.plan = plan
            self._pending_plans = []
        else:
            # flown from its start (_promote_pending); it supersedes any pending plan that
            # would start at or after it (the look-ahead shrinks when solves get faster)
            self._pending_plans = [p for p in self._pending_plans
                                   if p.t_start_s < plan.t_start_s] + [plan]
        self._plan_seq += 1
        if not braking and self.config.planner.horizon_mode == "fixed_tf" and \
                job.horizon_s - self.config.planner.replan_period_s < self.config.planner.min_horizon_s:
            self._plan_is_final = True
            self._final_plan = plan
        try:
            msg = Plan(self.vehicle_id, self._plan_seq, plan.t_start_s, plan.duration_s,
                       np.asarray(plan.control_points), job.x_hat, job.P, plan.degree)
        except WireError as exc:
            self._counters[f"plan.not_published.{exc.reason.value}"] += 1
            return
        if self._publish(self.bus.publish_plan, msg):
            self._fence_plan_seq = msg.seq
        self.plan_publications.append((self._plan_seq, self.clock.now_s()))
        del self.plan_publications[:-1000]

    def _guard_step(self, now: float) -> None:
        """The range guard (planner.safety): brake while a fresh measured range is below
        its threshold, and bring the next replan forward."""
        if self._guard is None:
            return
        max_age = self.config.safety.guard_range_max_age_s
        fresh = {j: d for j, (t, d) in list(self._own_ranges.items()) if now - t <= max_age}
        trips = self._guard.n_trips
        action = self._guard.step(now, fresh)
        self._counters["guard.trips"] += self._guard.n_trips - trips
        self._guard_brake = action.brake
        self._guard_tripped, self._guard_fresh = action.tripped, fresh
        if not action.brake:
            self._release_ranges, self._release_blocked = None, False
        if action.replan and not self._plan_is_final:
            self._counters["guard.replans"] += 1
            self._next_replan_s = min(self._next_replan_s, now)
            self._guard.plan_replaced(now)

    def _separating(self, u_body: np.ndarray) -> bool:
        """While the guard brakes: may the plan's command ``u_body`` fly?  Only if it moves
        this vehicle away from every neighbour that tripped the guard: the velocity, turned
        into the leader frame by the estimated yaw, within SEPARATING_CONE_DEG of the
        estimated line of sight away from it, and no such neighbour's range has shrunk by
        more than 3 sigma_r since the release began (then the estimates' bearing is wrong:
        braked until the guard clears)."""
        if self._release_blocked or not self._guard_tripped:
            return False
        if self.is_leader:
            me, yaw = np.zeros(3), 0.0
        else:
            est = self._est
            if est is None:
                return False
            me, yaw = np.asarray(est[1][:3], dtype=float), float(est[1][3])
        c, s = math.cos(yaw), math.sin(yaw)
        v = np.array([c * u_body[0] - s * u_body[1], s * u_body[0] + c * u_body[1], u_body[2]])
        speed = float(np.linalg.norm(v))
        if speed < 1e-3:
            return False
        if self._release_ranges is None:
            self._release_ranges = {j: self._guard_fresh.get(j, math.nan)
                                    for j in self._guard_tripped}
        sigma = math.sqrt(self.config.estimation.r_m2)
        cos_cone = math.cos(math.radians(SEPARATING_CONE_DEG))
        for j in self._guard_tripped:
            start, latest = self._release_ranges.get(j, math.nan), self._guard_fresh.get(j)
            if latest is not None and math.isfinite(start) and latest < start - 3.0 * sigma:
                self._release_blocked = True
                self._counters["guard.release_blocked"] += 1
                return False
            other = self._nbr_positions.get(j)
            if other is None:
                return False
            los = me - other
            dist = float(np.linalg.norm(los))
            if dist < 1e-6 or float(v @ los) < cos_cone * speed * dist:
                return False
        return True

    def plan_valid(self, now: float) -> bool:
        """Own plan in force at ``now``: inside its domain and, unless it is the final plan
        of a fixed-tf run, younger than ``safety.plan_max_age_s``."""
        p = self.plan
        if p is None or not p.covers(now) or now < p.t_start_s:
            return False
        # only the plan accepted as the final one is exempt from the age rule: when the
        # replanning ends with an older plan in force (the last solves failed or were late),
        # that plan still expires (it was resurrected once the horizon ran short)
        final = self._plan_is_final and p is self._final_plan
        return final or now - p.t_start_s <= self.config.safety.plan_max_age_s

    # -- command
    def _command(self, now: float, tel: VehicleTelemetry, have_neighbours: bool) -> None:
        self._promote_pending(now)
        sf = self.config.safety
        fresh = tel.alt_above_home_m is not None and tel.altitude_age_s <= sf.telemetry_max_age_s
        self._floor_alt_m = tel.alt_above_home_m if fresh else None
        if not tel.link_alive:
            # waiting for the vehicle (init), or lost it (fault): no command is sent, so a
            # running stream brakes and stops on its own (flight.link.SetpointStreamer) and
            # is not restarted: the autopilot's failsafe has the vehicle
            self._mode = Mode.FAULT if self._stream_started else Mode.INIT
            return
        if self._stream_stopped_by_us:
            self._mode = Mode.HOLDING   # latched: the autopilot's failsafe has the vehicle
            return
        zero = np.zeros(4)
        if self._control_lost:
            # the autopilot holds the vehicle, not our plan: zero on the wire (not a ramp
            # down from the last measured twist, which a CI run put on the wire before
            # OFFBOARD was regained); the limiter follows it, so the plan is ramped up
            # from the hover once OFFBOARD is back
            self._mode = Mode.HOLDING
            self._send(zero, now, slew=False)
            return
        if self._join_state == "joining":
            self._mode = Mode.INIT      # starting: no estimate yet (docs/daemon.md)
            t0 = self._join_probe_t0
            if t0 is not None and now < t0 + JOIN_PROBE_S and not self._guard_brake:
                sign = 1.0 if now < t0 + 0.5 * JOIN_PROBE_S else -1.0
                self._counters["join.probe_ticks"] += 1
                u = np.array([0.0, 0.0, sign * JOIN_PROBE_CLIMB_M_S, 0.0])
                u[self._join_probe_axis] = sign * JOIN_PROBE_SPEED_M_S   # forward, left
                self._send(u, now)
            else:
                self._counters["join.hover_ticks"] += 1
                self._send(zero, now, slew=not self._guard_brake)
            return
        if self._undecided_slew and self._join_state != "joining" and self.plan is not None:
            # a normal start after all (no evidence of a flight in progress): the plan is
            # flown as at any start, the ramp begun while undecided is dropped
            self._undecided_slew = False
            self._slew.disengage()
        if self._clock_stuck:
            # no time has passed that we can tell: no plan can be evaluated for it (the
            # vehicle would fly its last velocity blind), so zero velocity until it does:
            # a brake, not rate-limited (a limiter's step over no time is no step at all:
            # it would hold the last command)
            self._mode = Mode.BRAKING
            self._send(zero, now, slew=False)
            return
        if self.plan_valid(now):
            self._expired_since = None
            if self._guard_brake and have_neighbours:
                u = np.clip(self.plan.evaluate(now)[0], self.config.planner.u_low,
                            self.config.planner.u_up)
                if self._separating(u):
                    # the plan takes this vehicle away from whoever tripped the guard: fly
                    # it (a pair parked below the threshold stayed braked for good)
                    self._counters["guard.separating_ticks"] += 1
                    self._mode = Mode.DEGRADED
                    self._send(u, now)
                    return
            if self._guard_brake:
                # a measured range below the guard's threshold: zero velocity, whatever the
                # plan says, until the range clears (a replan has been brought forward)
                self._counters["guard.brake_ticks"] += 1
                self._mode = Mode.BRAKING
                self._send(zero, now, slew=False)
                return
            if have_neighbours:
                u = self.plan.evaluate(now)[0]
                lo, hi = self.config.planner.u_low, self.config.planner.u_up
                u = np.clip(u, lo, hi)
                degraded = not self._solver_ok or (not self.is_leader and not self._ranges_ok(now))
                self._mode = Mode.DEGRADED if degraded else Mode.RUNNING
                self._send(u, now, release=True)
            else:
                self._counters["command.no_neighbours_ticks"] += 1
                self._mode = Mode.WAITING
                self._send(zero, now)
            return
        if self.plan is None:
            self._mode = Mode.WAITING   # no plan yet: hover
            self._send(zero, now)
            return
        if self._expired_since is None:
            self._expired_since = now
            self._counters["plan.expired"] += 1
            log.warning("own plan past its validity: braking")
        dt = now - self._expired_since
        if dt < sf.brake_s:
            self._mode = Mode.BRAKING
            self._send(zero, now, slew=False)
        elif dt < sf.brake_s + sf.hold_s or sf.after_hold == "hold":
            self._mode = Mode.HOLDING
            self._send(zero, now, slew=False)
        else:
            self._mode = Mode.HOLDING
            self.link.stop_stream()
            self._stream_stopped_by_us = True
            self._counters["stream.stopped_after_hold"] += 1
            log.error("plan expired for %.1f s: setpoint stream stopped; autopilot failsafe "
                      "takes over", dt)

    def _send(self, u: np.ndarray, now: float, slew: bool = True, release: bool = False) -> None:
        u = np.asarray(u, dtype=float)
        clipped = False
        if self._slew.active:
            if slew:
                # the limiter chases the command that will be flown, the floor's clip of the
                # plan's: chasing a descent the floor held back, it never caught up (the
                # daemon rejoin test's slew check, 30 s; planner.safety.SlewLimiter)
                target, clipped = self._floor_clipped(u)
                st = self._slew.step(target, now, release)
                u = st.u
                if st.released:
                    self._counters["slew.caught_up"] += 1
                else:
                    self._counters["slew.limited_ticks"] += 1
            else:                      # a brake is never delayed; the limiter follows it
                self._slew.follow(u, now)
        u, clipped_now = self._floor_clipped(u)    # the last word on a descent
        if clipped or clipped_now:
            self._counters["floor.clipped_ticks"] += 1
            if self._floor_alt_m is None:
                self._counters["floor.no_altitude_ticks"] += 1
        if clipped_now:                            # the limiter follows the clipped command
            self._slew.follow(u, now)
        self._last_cmd = u
        try:
            self.link.update_setpoint(tuple(float(v) for v in u[:3]), float(u[3]), now)
        except ValueError:
            self._counters["command.rejected"] += 1

    def _floor_clipped(self, u: np.ndarray) -> tuple[np.ndarray, bool]:
        """``u`` with its vertical command clipped by the altitude floor (planner.safety) at
        the vehicle's last fresh altitude, and whether it was clipped."""
        if self._floor is None:
            return u, False
        fc = self._floor.clip(float(u[2]), self._floor_alt_m)
        if not fc.clipped:
            return u, False
        u = u.copy()
        u[2] = fc.vz_up_m_s
        return u, True

    def _engage_tick(self) -> None:
        """Lockstep: one step of the engagement (stream warm-up, OFFBOARD, arm), sent in
        this tick (``link.engage_poll``; a blocking engage would hold the simulation up)."""
        try:
            if self.link.engage_poll():
                self._engaged = True
                log.info("engaged (lockstep)")
        except Exception as exc:
            log.error("engage failed: %s", exc)
            self.count("engage.failed")

    def _engage(self) -> None:
        self._engaging = True

        def run():
            try:
                self.link.engage()
                self._engaged = True
            except Exception as exc:
                log.error("engage failed: %s", exc)
                self.count("engage.failed")
            finally:
                self._engaging = False
        threading.Thread(target=run, name="cg-engage", daemon=True).start()

    # -- status
    def _ranges_ok(self, now: float) -> bool:
        return now - self._last_range_ok_s <= self.config.estimation.range_timeout_s

    def _compute_health(self, now: float, tel: VehicleTelemetry, have_nbrs: bool,
                        clock_ok: bool) -> Health:
        h = Health.NONE
        if tel.link_alive:
            h |= Health.VEHICLE_LINK
        if self._ranges_ok(now):
            h |= Health.RANGES
        if have_nbrs:
            h |= Health.NEIGHBOURS
        if self._solver_ok:
            h |= Health.SOLVER
        if self.plan_valid(now):
            h |= Health.PLAN_VALID
        if clock_ok:
            h |= Health.CLOCK
        est = self._est
        if self.is_leader or (est is not None and np.all(np.isfinite(est[2]))
                              and float(np.max(np.diag(est[2]))) < 1e3):
            h |= Health.ESTIMATE
        return h

    def _status_counters(self) -> dict[str, int]:
        all_c = {k: int(v) for k, v in self.counters().items() if v > 0}
        rejected = sorted(k for k in all_c if ".rejected." in k or k.startswith("ekf.")
                          or k.startswith("solve.") or k.startswith("plan.") or
                          k.startswith("range.") or k.startswith("stream.") or
                          k.startswith("command.") or k.startswith("telemetry."))
        rest = sorted(k for k in all_c if k not in rejected)
        names = (rejected + rest)[:_MAX_STATUS_COUNTERS]
        return {k: min(all_c[k], 2**64 - 1) for k in names if len(k) <= 48}

    def _status_message(self, now: float) -> Status:
        nbrs = tuple(j for j in self._neighbours if j != self.vehicle_id)
        return Status(self.vehicle_id, max(now, 0.0), self._mode, self._health,
                      min(self._last_solve_s, 3600.0), nbrs, self._status_counters())

    def snapshot(self) -> DaemonSnapshot:
        est = self._est
        if self.is_leader or est is None:
            x, P = (np.zeros(4), np.zeros((4, 4))) if self.is_leader else \
                (self._x0.copy(), self._est_cfg.p0())
        else:
            x, P = est[1].copy(), est[2].copy()
        try:
            stream = self.link.telemetry().stream
        except Exception:
            stream = "unknown"
        return DaemonSnapshot(self.clock.now_s(), self._mode, self._health, self._neighbours,
                              self._last_solve_s, x, P, self._plan_seq, stream, self.counters())

    @property
    def mode(self) -> Mode:
        return self._mode

    def _publish(self, fn: Callable, msg) -> bool:
        """Publish ``msg``; False (counted) if it was refused or failed."""
        try:
            fn(msg)
        except (ValueError, WireError) as exc:
            self._counters[f"{msg.kind.value}.not_published"] += 1
            log.debug("not published: %s", exc)
        except Exception:
            self._counters[f"{msg.kind.value}.publish_errors"] += 1
            log.exception("publishing %s failed", msg.kind.value)
        else:
            return True
        return False


def _sym(P: np.ndarray) -> np.ndarray:
    P = np.asarray(P, dtype=float)
    return 0.5 * (P + P.T)
