"""`cg-planner`: the planner's command line (bench; run and status once the daemon lands)."""

from __future__ import annotations

import sys

from flight.cli import dispatch
from planner.threads import limit_native_threads

_SUBCOMMANDS = ("planner.bench", "planner.daemon_cli")


def main(argv: list[str] | None = None) -> int:
    limit_native_threads()
    return dispatch("cg-planner",
                    "Constructability-Gramian planner for range-only swarm localization.",
                    _SUBCOMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
