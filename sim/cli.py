"""`cg-sim`: simulated swarms (kinematic Monte Carlo experiments, MuJoCo SITL runs)."""

from __future__ import annotations

import sys

from flight.cli import dispatch
from planner.threads import limit_native_threads

_SUBCOMMANDS = ("sim.experiment", "sim.vehicles", "sim.runner", "sim.bench_physics",
               "sim.soak")


def main(argv: list[str] | None = None) -> int:
    limit_native_threads()
    return dispatch("cg-sim",
                    "Simulated swarms: kinematic Monte Carlo experiments and MuJoCo SITL runs.",
                    _SUBCOMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
