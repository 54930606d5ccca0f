"""`cg-flight`: command-line entry point, and the small dispatcher all three CLIs share.

Each subcommand lives in its own module, which exposes ``register(subparsers)`` and sets
``func`` on its parser; a CLI only lists its modules, so adding a command never touches
another command's code.  ``cg-planner`` and ``cg-sim`` (edges that may import flight/)
reuse :func:`dispatch`.
"""

from __future__ import annotations

import argparse
import importlib
import math
import sys
from collections.abc import Callable, Sequence

_SUBCOMMANDS = ("flight.inspect", "flight.ping")


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return value


def int_at_least(minimum: int) -> Callable[[str], int]:
    """argparse type factory: an integer >= ``minimum``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}")
        return value
    parse.__name__ = f"int_at_least_{minimum}"
    return parse


def dispatch(prog: str, description: str, modules: Sequence[str],
             argv: list[str] | None = None) -> int:
    """Build the parser from ``modules``' ``register`` functions and run the command.

    Bad input at the boundary (``ValueError``) becomes one clear line on stderr and exit
    status 2, never a traceback.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", required=True)
    for module_name in modules:
        importlib.import_module(module_name).register(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2


def main(argv: list[str] | None = None) -> int:
    return dispatch("cg-flight", "MAVLink flight-stack tools (setpoint inspection, vehicle ping).",
                    _SUBCOMMANDS, argv)


if __name__ == "__main__":
    sys.exit(main())
