"""A fleet of simulated vehicles (MuJoCo world + one PX4-like autopilot each), and the
``cg-sim vehicles`` subcommand that runs only them, for external MAVLink clients.

:class:`SitlFleet` is the piece a runner wires: it owns the world and the autopilots and
advances them in lockstep, one physics step at a time (:meth:`SitlFleet.step`), either as
fast as the CPU allows or paced to the wall clock (:meth:`SitlFleet.run`).

Ports: vehicle k binds ``local_port_base + k`` (PX4: 14580 + k) and sends to
``remote_port_base + k`` (PX4: 14540 + k), system id k + 1.  ``local_port_base = 0`` binds
every vehicle to a free port (tests); :attr:`SitlFleet.local_ports` tells which.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from sim.autopilot import (PX4_SITL_LOCAL_PORT_BASE, PX4_SITL_REMOTE_PORT_BASE, AutopilotConfig,
                           Px4LikeAutopilot)
from sim.world import BoxObstacle, World, WorldConfig, ground_poses

__all__ = ["FleetConfig", "SitlFleet", "grid_poses", "register"]

_log = logging.getLogger(__name__)


def grid_poses(n: int, spacing_m: float = 2.0, yaw_rad: float = 0.0) -> np.ndarray:
    """(n, 4) ground poses on a square grid, ``spacing_m`` apart, row by row from the
    origin (vehicle 0, the leader, at the origin).  With the default 2 m every vehicle of
    up to 8 is within 7 m (Du) of the leader."""
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise ValueError(f"spacing_m must be positive, got {spacing_m!r}")
    cols = math.ceil(math.sqrt(n))
    xy = [[spacing_m * (k % cols), spacing_m * (k // cols), yaw_rad] for k in range(n)]
    return ground_poses(xy)


@dataclass(frozen=True)
class FleetConfig:
    """What to simulate and where the autopilots listen."""

    n_vehicles: int = 1
    poses: tuple[tuple[float, float, float, float], ...] | None = None
    """(n, 4) x, y, z, yaw (any array-like; stored as tuples); None = :func:`grid_poses`."""
    obstacles: tuple[BoxObstacle, ...] = ()
    world: WorldConfig = field(default_factory=WorldConfig)
    local_port_base: int = PX4_SITL_LOCAL_PORT_BASE
    remote_port_base: int = PX4_SITL_REMOTE_PORT_BASE
    remote_host: str = "127.0.0.1"
    bind_host: str = "127.0.0.1"
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    """Template for every autopilot; instance and ports are filled in per vehicle."""

    def __post_init__(self) -> None:
        if self.poses is not None:
            object.__setattr__(self, "poses", tuple(tuple(float(x) for x in row)
                                                    for row in np.asarray(self.poses, dtype=float)))
        if not isinstance(self.n_vehicles, (int, np.integer)) or not 1 <= self.n_vehicles <= 64:
            raise ValueError(f"n_vehicles must be an integer in [1, 64], got {self.n_vehicles!r}")
        if not 0 <= self.local_port_base <= 65535 - self.n_vehicles:
            raise ValueError(f"local_port_base out of range: {self.local_port_base}")
        if not 1 <= self.remote_port_base <= 65535 - self.n_vehicles:
            raise ValueError(f"remote_port_base out of range: {self.remote_port_base}")

    def autopilot_config(self, k: int) -> AutopilotConfig:
        bind = 0 if self.local_port_base == 0 else self.local_port_base + k
        return replace(self.autopilot, instance=k, bind_port=bind, bind_host=self.bind_host,
                       remote_port=self.remote_port_base + k, remote_host=self.remote_host,
                       airframe=self.world.airframe)


class SitlFleet:
    """World + autopilots.  No I/O before :meth:`start`; use as a context manager."""

    def __init__(self, config: FleetConfig) -> None:
        self.config = config
        self.world: World | None = None
        self.autopilots: list[Px4LikeAutopilot] = []

    def start(self) -> SitlFleet:
        cfg = self.config
        poses = grid_poses(cfg.n_vehicles) if cfg.poses is None else np.asarray(cfg.poses, dtype=float)
        self.world = World.build(cfg.n_vehicles, poses, obstacles=cfg.obstacles, config=cfg.world)
        try:
            for k in range(cfg.n_vehicles):
                ap = Px4LikeAutopilot(self.world, k, cfg.autopilot_config(k))
                ap.start(self.world.time_s)
                self.autopilots.append(ap)
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        for ap in self.autopilots:
            ap.close()
        self.autopilots = []

    def __enter__(self) -> SitlFleet:
        if self.world is None:
            self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def time_s(self) -> float:
        return self._require_world().time_s

    @property
    def local_ports(self) -> list[int]:
        return [ap.local_port for ap in self.autopilots]

    def _require_world(self) -> World:
        if self.world is None:
            raise RuntimeError("fleet not started: call start() first")
        return self.world

    def step(self) -> None:
        """One lockstep tick: every autopilot at the current sim time, then one physics step."""
        world = self._require_world()
        t = world.time_s
        for ap in self.autopilots:
            ap.step(t)
        world.step()

    def run(self, duration_s: float | None = None, realtime: bool = True,
            should_stop: Callable[[], bool] | None = None, speed: float = 1.0,
            on_step: Callable[[float], None] | None = None) -> int:
        """Step until ``duration_s`` of simulation time has passed (None: until
        ``should_stop()`` or KeyboardInterrupt).  With ``realtime`` the simulation is paced
        to ``speed`` x the wall clock (sleeping when ahead; when the CPU cannot keep up it
        runs late rather than skipping physics).  ``on_step(sim_time_s)`` is called after
        every physics step (radio sampling, recording).  Returns the number of steps."""
        world = self._require_world()
        if duration_s is not None and not (math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"duration_s must be >= 0, got {duration_s!r}")
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be positive, got {speed!r}")
        t_end = None if duration_s is None else world.time_s + duration_s
        t0_sim, t0_wall = world.time_s, time.monotonic()
        steps = 0
        late_logged = False
        while t_end is None or world.time_s < t_end - 0.5 * world.timestep_s:
            if should_stop is not None and steps % 50 == 0 and should_stop():
                break
            self.step()
            steps += 1
            if on_step is not None:
                on_step(world.time_s)
            if realtime and steps % 5 == 0:      # pace every 10 ms of sim time
                ahead = (world.time_s - t0_sim) / speed - (time.monotonic() - t0_wall)
                if ahead > 0:
                    time.sleep(ahead)
                elif ahead < -0.5 and not late_logged:
                    _log.warning("simulation running %.2f s behind real time", -ahead)
                    late_logged = True
        return steps


# ------------------------------------------------------------------------------ CLI
def register(subparsers) -> None:
    """Add ``vehicles`` to a ``cg-sim`` subparser set."""
    p = subparsers.add_parser(
        "vehicles", help="run only the simulated vehicles (PX4-like SITL) for external MAVLink clients",
        description="Simulated quadrotors with PX4-like SITL autopilots.  Vehicle k has MAVLink "
                    "system id k+1, binds udp 127.0.0.1:(local base + k) and sends to "
                    "127.0.0.1:(remote base + k): connect MAVSDK with udp://:14540+k.")
    p.add_argument("--robots", type=int, default=1, help="number of vehicles (default 1)")
    p.add_argument("--realtime", action=argparse.BooleanOptionalAction, default=True,
                   help="pace the simulation to the wall clock (default on; --no-realtime runs "
                        "as fast as possible)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds to run (default: until Ctrl-C)")
    p.add_argument("--spacing", type=float, default=2.0, help="start grid spacing, m (default 2)")
    p.add_argument("--local-port-base", type=int, default=PX4_SITL_LOCAL_PORT_BASE,
                   help="vehicle k binds this + k (default 14580; 0 = free ports)")
    p.add_argument("--remote-port-base", type=int, default=PX4_SITL_REMOTE_PORT_BASE,
                   help="vehicle k sends to this + k (default 14540)")
    p.add_argument("--offboard-stream-s", type=float, default=1.0,
                   help="how long setpoints must have streamed before OFFBOARD is accepted "
                        "(default 1.0, PX4's ~1 s; MAVSDK's set-then-start flow needs a pause "
                        "of this length between set_velocity_body() and offboard.start())")
    p.add_argument("--log-level", default="INFO", help="logging level (default INFO)")
    p.set_defaults(func=_run_vehicles)


def _run_vehicles(args) -> int:
    if args.robots < 1:
        raise ValueError(f"--robots must be >= 1, got {args.robots}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration >= 0):
        raise ValueError(f"--duration must be >= 0, got {args.duration}")
    level = getattr(logging, str(args.log_level).upper(), None)
    if not isinstance(level, int):
        raise ValueError(f"--log-level: unknown level {args.log_level!r}")
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not (math.isfinite(args.offboard_stream_s) and args.offboard_stream_s >= 0):
        raise ValueError(f"--offboard-stream-s must be >= 0, got {args.offboard_stream_s}")
    config = FleetConfig(n_vehicles=args.robots, poses=grid_poses(args.robots, args.spacing),
                         local_port_base=args.local_port_base,
                         remote_port_base=args.remote_port_base,
                         autopilot=AutopilotConfig(offboard_stream_required_s=args.offboard_stream_s))
    with SitlFleet(config) as fleet:
        for k, port in enumerate(fleet.local_ports):
            print(f"vehicle {k}: sysid {k + 1}, udp 127.0.0.1:{port} -> "
                  f"127.0.0.1:{config.remote_port_base + k}", flush=True)
        wall0 = time.monotonic()
        try:
            steps = fleet.run(args.duration, realtime=args.realtime)
        except KeyboardInterrupt:
            steps = None
        wall = time.monotonic() - wall0
        sim_t = fleet.time_s
        print(f"simulated {sim_t:.2f} s in {wall:.2f} s wall "
              f"({sim_t / wall if wall > 0 else float('inf'):.1f}x real time)"
              + ("" if steps is None else f", {steps} steps"), flush=True)
    return 0


def _main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim.vehicles ...`` (same as ``cg-sim vehicles ...``)."""
    from flight.cli import dispatch
    return dispatch("cg-sim", "Simulated vehicles for external MAVLink clients.", ("sim.vehicles",),
                    ["vehicles", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(_main())
