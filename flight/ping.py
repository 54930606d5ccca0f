"""``cg-flight ping CONNECTION``: is a vehicle there, what is it, and does it answer commands?

Waits for the vehicle's heartbeat, prints its identity (system/component id, PX4 or
ArduPilot), mode, armed and landed state, then sends one harmless command
(SET_MESSAGE_INTERVAL of HEARTBEAT to 1 Hz, unless ``--no-command``) and reports the ACK
and its round trip.

Exit status: 0 the vehicle answered; 1 no heartbeat or the command was refused or never
acknowledged (one clear line on stderr); 2 bad input (malformed connection string, bad key).
"""

from __future__ import annotations

import json
import sys

from flight.cli import positive_float
from flight.link import CommandError, FlightError, LinkConfig, VehicleLink
from flight.protocol import mavlink2
from flight.signing import SigningConfig

__all__ = ["register", "run"]


def register(sub) -> None:
    """Add the ``ping`` subcommand to a ``cg-flight`` subparsers object."""
    p = sub.add_parser("ping", help="check that a vehicle answers (heartbeat and a command)",
                       description=__doc__.split("\n\n")[1])
    p.add_argument("connection", metavar="CONNECTION",
                   help="udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or serial:DEV[:BAUD]")
    p.add_argument("--sysid", type=int, default=1, help="vehicle system id (default 1)")
    p.add_argument("--timeout", type=positive_float, default=5.0,
                   help="seconds to wait for the heartbeat (default 5)")
    p.add_argument("--ack-timeout", type=positive_float, default=1.0,
                   help="seconds to wait for each COMMAND_ACK (default 1)")
    p.add_argument("--retries", type=int, default=2, help="command resends (default 2)")
    p.add_argument("--key", default=None, help="MAVLink 2 signing key file (default: unsigned)")
    p.add_argument("--no-command", action="store_true", help="only wait for the heartbeat")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def run(args, out=None) -> int:
    """Entry point of ``cg-flight ping`` (returns the exit status)."""
    out = sys.stdout if out is None else out
    if not 1 <= args.sysid <= 255:
        raise ValueError(f"--sysid must be in 1..255, got {args.sysid}")
    if args.retries < 0:
        raise ValueError(f"--retries must be >= 0, got {args.retries}")
    cfg = LinkConfig(connection=args.connection, target_system=args.sysid,
                     ack_timeout_s=args.ack_timeout, command_retries=args.retries,
                     signing=None if args.key is None else SigningConfig(args.key))
    link = VehicleLink(cfg)
    try:
        link.connect()
    except OSError as exc:
        print(f"cg-flight ping: error: {exc}", file=sys.stderr)
        return 1
    try:
        info = link.wait_heartbeat(args.timeout)
        snap = link.telemetry()
        result = {
            "system_id": info.system_id, "component_id": info.component_id,
            "autopilot": info.autopilot.value, "mode": snap.mode.value,
            "armed": snap.armed.value,
            "landed_state": None if snap.landed_state.value is None
            else snap.landed_state.value.name,
        }
        if not args.no_command:
            ack = link.request_telemetry(((mavlink2.MAVLINK_MSG_ID_HEARTBEAT, 1.0),))[0]
            result["command"] = {"name": ack.name, "status": ack.status.name,
                                 "attempts": ack.attempts,
                                 "round_trip_ms": round(ack.elapsed_s * 1e3, 2)}
            if not ack.ok:
                raise CommandError(ack)
    except FlightError as exc:
        print(f"cg-flight ping: error: {exc}", file=sys.stderr)
        return 1
    finally:
        link.close()
    if args.json:
        out.write(json.dumps(result, indent=2) + "\n")
    else:
        line = (f"vehicle {result['system_id']}/{result['component_id']} "
                f"({result['autopilot']}): mode {result['mode']}, "
                f"{'armed' if result['armed'] else 'disarmed'}, "
                f"landed state {result['landed_state']}")
        if "command" in result:
            c = result["command"]
            line += (f"; command {c['status']} in {c['round_trip_ms']} ms "
                     f"({c['attempts']} attempt(s))")
        out.write(line + "\n")
    return 0
