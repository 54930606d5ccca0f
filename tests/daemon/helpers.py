"""Test parts for the daemon: a perfect-tracking scripted MAVLink vehicle, a scripted
ranging radio publishing Range messages over Zenoh, a loopback Zenoh hub, swarm TOML files.

Real parts only: the vehicle is :class:`tests.flight.scripted_vehicle.ScriptedVehicle` (a
MAVLink 2 peer on UDP loopback); the radio publishes through a real PeerBus.
"""

from __future__ import annotations

import collections
import math
import socket
import threading
import time
from pathlib import Path

import numpy as np

from flight.protocol import Autopilot
from planner.peers import PeerBus, Range, zenoh_config
from tests.flight.scripted_vehicle import ScriptedVehicle

WAIT_S = 20.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Hub:
    """One loopback endpoint: the first config listens on it, the rest connect to it."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self._taken = False
        self._lock = threading.Lock()

    def config(self):
        with self._lock:
            first, self._taken = not self._taken, True
        if first:
            return zenoh_config(listen=[self.endpoint])
        return zenoh_config(listen=["tcp/127.0.0.1:0"], connect=[self.endpoint])

    def cli_args(self) -> list[str]:
        """Arguments of a `cg-planner run/status` that connects to the hub."""
        with self._lock:
            first, self._taken = not self._taken, True
        if first:
            return ["--listen", self.endpoint]
        return ["--listen", "tcp/127.0.0.1:0", "--connect", self.endpoint]


class TrackingVehicle(ScriptedVehicle):
    """A scripted PX4 vehicle that tracks every velocity setpoint perfectly.

    The true pose (world ENU position m, yaw rad counter-clockwise) is integrated at 200 Hz
    with the last commanded body twist, and the same twist is what the vehicle reports in
    ODOMETRY: the telemetry is consistent with the true trajectory the radio measures.
    """

    def __init__(self, system_id: int, pose0, twist0_flu=(0.0, 0.0, 0.0, 0.0), **kw) -> None:
        super().__init__(Autopilot.PX4, system_id=system_id, **kw)
        self._pose = np.asarray(pose0, dtype=float).copy()
        # flying at this body twist (FLU, yaw rate counter-clockwise) until commanded
        self._twist_flu = np.asarray(twist0_flu, dtype=float).copy()
        vx, vy, vz, w = self._twist_flu
        self.vel_body_frd_m_s = (float(vx), float(-vy), float(-vz))
        self.yawspeed_frd_rad_s = float(-w)
        self._plock = threading.Lock()
        self._t_last = time.time()
        self._phys = threading.Thread(target=self._physics, daemon=True)
        self._history: collections.deque = collections.deque(maxlen=4000)   # 20 s at 200 Hz

    def start(self, peer=None):
        super().start(peer)
        self._t_last = time.time()
        self._phys.start()
        return self

    def _on_message(self, m) -> None:
        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == self.system_id:
            with self._plock:
                self._advance(time.time())
                # frame 8 (BODY_NED): FRD body velocity, yaw rate clockwise
                self._twist_flu = np.array([m.vx, -m.vy, -m.vz, -m.yaw_rate], dtype=float)
                self.vel_body_frd_m_s = (float(m.vx), float(m.vy), float(m.vz))
                self.yawspeed_frd_rad_s = float(m.yaw_rate)
        super()._on_message(m)

    def _advance(self, t: float) -> None:
        dt = t - self._t_last
        if dt <= 0:
            return
        self._t_last = t
        v, w = self._twist_flu[:3], self._twist_flu[3]
        yaw = self._pose[3]
        c, s = math.cos(yaw), math.sin(yaw)
        self._pose[0] += (c * v[0] - s * v[1]) * dt
        self._pose[1] += (s * v[0] + c * v[1]) * dt
        self._pose[2] += v[2] * dt
        self._pose[3] += w * dt
        self._history.append((t, self._pose.copy()))

    def _physics(self) -> None:
        while not self._stop.is_set():
            with self._plock:
                self._advance(time.time())
            self._stop.wait(0.005)

    def pose(self) -> np.ndarray:
        with self._plock:
            self._advance(time.time())
            return self._pose.copy()

    def pose_at(self, t_s: float) -> np.ndarray:
        """The true pose at time ``t_s`` (nearest 5 ms sample of the last 20 s)."""
        with self._plock:
            self._advance(time.time())
            if not self._history or t_s >= self._history[-1][0]:
                return self._pose.copy()
            best = min(self._history, key=lambda e: abs(e[0] - t_s))
            return best[1].copy()

    def last_setpoints(self, n: int):
        with self._cond:
            return list(self.setpoints[-n:])


def leader_frame(pose_leader, pose_i) -> np.ndarray:
    """x_i = (R_1^T (p_i - p_1), psi_i - psi_1): the EKF's state of follower i."""
    d = np.asarray(pose_i[:3]) - np.asarray(pose_leader[:3])
    c, s = math.cos(pose_leader[3]), math.sin(pose_leader[3])
    rel = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
    dyaw = (pose_i[3] - pose_leader[3] + math.pi) % (2 * math.pi) - math.pi
    return np.append(rel, dyaw)


class ScriptedRadio:
    """Publishes Range messages for every ordered pair within ``d_up_m`` at ``rate_hz``,
    computed from the vehicles' true poses, with Gaussian noise of variance ``var_m2``;
    ``measurers``: only pairs measured by these vehicles (a two-way ranging radio gives
    the pair's distance to its initiator only, sim.radio_model), default all."""

    def __init__(self, bus: PeerBus, vehicles: dict[int, TrackingVehicle], *, rate_hz=20.0,
                 var_m2=0.015, d_up_m=7.0, seed=0, measurers=None) -> None:
        self.bus, self.vehicles = bus, vehicles
        self.measurers = None if measurers is None else set(measurers)
        self.period = 1.0 / rate_hz
        self.var, self.d_up = var_m2, d_up_m
        self.rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.published = 0

    def start(self) -> "ScriptedRadio":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            t = time.time()
            poses = {i: v.pose() for i, v in self.vehicles.items()}
            for i in poses:
                for j in poses:
                    if i == j or (self.measurers is not None and i not in self.measurers):
                        continue
                    d = float(np.linalg.norm(poses[i][:3] - poses[j][:3]))
                    if d > self.d_up:
                        continue
                    z = max(0.0, d + self.rng.normal(0.0, math.sqrt(self.var)))
                    self.bus.publish_range(Range(i, j, t, z, self.var))
                    self.published += 1
            self._stop.wait(max(0.0, self.period - (time.time() - t)))


FAST_TOML = """
[swarm]
vehicle_ids = {ids}
leader_id = 1

[planner]
n_steps = 12
horizon_s = {horizon}
replan_period_s = {replan}
max_solve_s = {max_solve}
solve_deadline_s = {deadline}

[safety]
plan_max_age_s = {plan_age}
neighbour_plan_max_age_s = 4.0
brake_s = {brake}
hold_s = {hold}
after_hold = "{after_hold}"

[daemon]
status_period_s = 0.25
{vehicles}
"""


def write_config(path: Path, x0: dict[int, tuple], ids=(1, 2, 3), *, horizon=8.0, replan=1.5,
                 max_solve=2.0, deadline=3.0, plan_age=5.0, brake=0.5, hold=0.5,
                 after_hold="stop_stream", extra: str = "") -> Path:
    veh = "".join(f"\n[vehicles.{i}]\nx0 = {list(map(float, x))}\n" for i, x in x0.items())
    path.write_text(FAST_TOML.format(ids=list(ids), horizon=horizon, replan=replan,
                                     max_solve=max_solve, deadline=deadline, plan_age=plan_age,
                                     brake=brake, hold=hold, after_hold=after_hold,
                                     vehicles=veh) + extra)
    return path
