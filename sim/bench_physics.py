"""Physics speed benchmark: ``python -m sim.bench_physics [--steps N] [--json FILE]``.

For 1, 3 and 8 vehicles it measures physics steps per second and the real-time factor
(simulated seconds per wall second) of:

* ``physics, airborne``: MuJoCo only, every vehicle hovering on open-loop hover thrust
  (no contacts), the case of a flying swarm;
* ``physics, on ground``: MuJoCo only, every vehicle resting on its four feet (4 contacts
  each): the case before take-off and after landing;
* ``+ controller``: airborne, plus each vehicle's cascaded controller at 250 Hz (what an
  autopilot adds without MAVLink);
* ``full SITL``: airborne in HOLD, each vehicle with its PX4-like autopilot: controller,
  socket polling and all default telemetry streams over UDP loopback.

The physics timestep is the world default (2 ms, 500 Hz).  Figures are computed from the
process's CPU time (reproducible on a shared machine) and, for comparison, from wall time;
each is the best of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import json
import math
import socket
import sys
import time
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import common as mavlink

from sim.autopilot import AutopilotConfig, FlightMode, Px4LikeAutopilot
from sim.control import CascadedController
from sim.world import World
from sim.vehicles import grid_poses

__all__ = ["BenchResult", "bench", "register", "main"]

_HOVER_HEIGHT_M = 2.0


@dataclass(frozen=True)
class BenchResult:
    """One case.  ``cpu_s`` is this process's CPU time (``time.process_time``): on a shared
    machine it excludes the time other processes held the core, so it is the figure that
    reproduces; ``wall_s`` is what a run took on the clock at the time."""

    n_vehicles: int
    case: str
    steps: int
    wall_s: float
    cpu_s: float

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.cpu_s

    @property
    def realtime_factor(self) -> float:
        return self.steps * 0.002 / self.cpu_s

    @property
    def realtime_factor_wall(self) -> float:
        return self.steps * 0.002 / self.wall_s


class _Timer:
    def __enter__(self):
        self.wall0, self.cpu0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.wall0
        self.cpu = time.process_time() - self.cpu0


def _airborne_world(n: int) -> World:
    poses = grid_poses(n)
    poses[:, 2] += _HOVER_HEIGHT_M
    world = World.build(n, poses)
    hover = world.config.airframe.hover_thrust_per_motor_n
    world.data.act[:] = hover
    for i in range(n):
        world.set_motor_thrusts_n(i, [hover] * 4)
    return world


def _time_physics(world: World, steps: int) -> tuple[float, float]:
    with _Timer() as t:
        for _ in range(steps):
            world.step()
    return t.wall, t.cpu


def _time_with_controller(world: World, steps: int) -> tuple[float, float]:
    ctrls = [CascadedController(world.config.airframe) for _ in range(world.n_vehicles)]
    targets = [world.position_enu_m(i) for i in range(world.n_vehicles)]
    with _Timer() as t:
        for k in range(steps):
            if k % 2 == 0:                                   # 250 Hz on a 500 Hz world
                for i, c in enumerate(ctrls):
                    out = c.update_position(world.state(i), targets[i], 0.004)
                    world.set_motor_thrusts_n(i, out.motor_thrusts_n)
            world.step()
    return t.wall, t.cpu


def _time_full_sitl(n: int, steps: int) -> tuple[float, float]:
    """Autopilots flown to a hover through MAVLink, then timed while holding."""
    world = World.build(n, grid_poses(n))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # the "onboard computer"
    sink.bind(("127.0.0.1", 0))
    sink.setblocking(False)
    port = sink.getsockname()[1]
    aps = [Px4LikeAutopilot(world, i, AutopilotConfig(instance=i, bind_port=0, remote_port=port))
           for i in range(n)]
    try:
        for ap in aps:
            ap.start()
        codec = mavlink.MAVLink(None, srcSystem=255, srcComponent=191)
        for ap in aps:
            for cmd, p1, p7 in ((mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0),
                                (mavlink.MAV_CMD_NAV_TAKEOFF, 0.0, math.nan)):
                msg = codec.command_long_encode(ap.system_id, 1, cmd, 0, p1, 0, 0, 0, 0, 0, p7)
                sink.sendto(msg.pack(codec), ("127.0.0.1", ap.local_port))
        deadline = 15.0
        while world.time_s < deadline and not all(
                ap.mode == FlightMode.HOLD and ap.armed for ap in aps):
            for ap in aps:
                ap.step(world.time_s)
            world.step()
            _drain(sink)
        with _Timer() as timer:
            for k in range(steps):
                t = world.time_s
                for ap in aps:
                    ap.step(t)
                world.step()
                if k % 50 == 0:
                    _drain(sink)
        return timer.wall, timer.cpu
    finally:
        for ap in aps:
            ap.close()
        sink.close()


def _drain(sock: socket.socket) -> None:
    while True:
        try:
            sock.recv(65535)
        except BlockingIOError:
            return


def bench(counts=(1, 3, 8), steps: int = 2000, repeat: int = 3) -> list[BenchResult]:
    """Run every case for every vehicle count; each figure is the best of ``repeat`` runs
    (the build machine is shared: the best run is the least disturbed one)."""
    def best(fn) -> tuple[float, float]:
        runs = [fn() for _ in range(repeat)]
        return min(r[0] for r in runs), min(r[1] for r in runs)

    def physics(make) -> tuple[float, float]:
        world = make()
        _time_physics(world, 100)                             # warm-up
        return _time_physics(world, steps)

    results = []
    for n in counts:
        results.append(BenchResult(n, "physics, airborne", steps, *best(lambda: physics(lambda: _airborne_world(n)))))
        results.append(BenchResult(n, "physics, on ground", steps,
                                   *best(lambda: physics(lambda: World.build(n, grid_poses(n))))))
        results.append(BenchResult(n, "+ controller (250 Hz)", steps,
                                   *best(lambda: _time_with_controller(_airborne_world(n), steps))))
        results.append(BenchResult(n, "full SITL (MAVLink)", steps, *best(lambda: _time_full_sitl(n, steps))))
    return results


def _format(results: list[BenchResult]) -> str:
    lines = [f"{'vehicles':>8}  {'case':<24} {'steps/s (cpu)':>14} {'x real time (cpu)':>18} "
             f"{'x real time (wall)':>19}"]
    for r in results:
        lines.append(f"{r.n_vehicles:>8}  {r.case:<24} {r.steps_per_s:>14.0f} {r.realtime_factor:>18.1f} "
                     f"{r.realtime_factor_wall:>19.1f}")
    return "\n".join(lines)


def _run(args) -> int:
    if args.steps < 10:
        raise ValueError("--steps must be >= 10")
    counts = tuple(int(c) for c in args.vehicles.split(","))
    if not counts or min(counts) < 1:
        raise ValueError("--vehicles: comma-separated positive counts, e.g. 1,3,8")
    if args.repeat < 1:
        raise ValueError("--repeat must be >= 1")
    results = bench(counts, args.steps, args.repeat)
    print(f"MuJoCo physics at 500 Hz (2 ms steps), {args.steps} steps per case, best of {args.repeat}")
    print(_format(results))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump([asdict(r) | {"steps_per_s": r.steps_per_s, "realtime_factor": r.realtime_factor,
                                    "realtime_factor_wall": r.realtime_factor_wall}
                       for r in results], fh, indent=2)
    return 0


def register(subparsers) -> None:
    """Add ``bench-physics`` to a ``cg-sim`` subparser set."""
    p = subparsers.add_parser("bench-physics", help="physics speed benchmark (1, 3, 8 vehicles)")
    _add_args(p)
    p.set_defaults(func=_run)


def _add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--steps", type=int, default=2000, help="physics steps per case (default 2000)")
    p.add_argument("--vehicles", default="1,3,8", help="vehicle counts (default 1,3,8)")
    p.add_argument("--repeat", type=int, default=3, help="runs per case, the best is reported (default 3)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim.bench_physics", description=__doc__.split("\n\n")[0])
    _add_args(parser)
    args = parser.parse_args(argv)
    try:
        return _run(args)
    except ValueError as exc:
        print(f"bench_physics: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
