"""Building the zenoh.Config a :class:`~planner.peers.bus.PeerBus` opens with.

Two sources:

* the embedded default (:func:`zenoh_config` with no file): peer mode, listening on
  ``tcp/127.0.0.1:0`` (loopback, a free port), multicast scouting off, optional connect
  endpoints, received messages capped at :data:`DEFAULT_MAX_MESSAGE_BYTES`;
* a user's Zenoh JSON5 file (``config_file=``), taken as written, so a swarm can point at
  routers and set TLS, user/password or access control without code changes.  Explicit
  keyword arguments (mode, listen, connect, multicast_scouting) override the file's values;
  arguments left at None do not touch it.

Every argument is validated before Zenoh sees it; errors are :class:`ConfigError`.
"""

from __future__ import annotations

import json
import re
from os import PathLike
from pathlib import Path
from typing import Iterable

import zenoh

__all__ = ["ConfigError", "DEFAULT_LISTEN", "DEFAULT_MAX_MESSAGE_BYTES", "MODES", "validate_endpoint", "zenoh_config"]

DEFAULT_LISTEN = ("tcp/127.0.0.1:0",)
# Zenoh drops (uncounted, link kept) any received message above this; ours are <= 4 KB.
# Zenoh's own default is 1 GB, which lets a hostile peer make us allocate that much.
DEFAULT_MAX_MESSAGE_BYTES = 65536
MODES = ("peer", "client", "router")
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_PORT_RE = re.compile(r"(?P<host>\[[0-9A-Fa-f:.%a-zA-Z]+\]|[A-Za-z0-9.\-_]+):(?P<port>[0-9]{1,5})")


class ConfigError(ValueError):
    """The Zenoh configuration (file, endpoint or option) is invalid."""


def validate_endpoint(endpoint: object) -> str:
    """Return ``endpoint`` if it is a well-formed Zenoh endpoint, else raise ConfigError.

    Accepted: ``<proto>/<host>:<port>[?metadata][#config]`` for tcp, udp, tls, quic, ws
    (host a name, an IPv4 address or a bracketed IPv6 address; port 0..65535), and
    ``<proto>/<address>`` for unixsock-stream, unixpipe, serial, vsock.
    """
    if not isinstance(endpoint, str) or not endpoint:
        raise ConfigError(f"endpoint must be a non-empty str, got {endpoint!r}")
    if any(c.isspace() for c in endpoint):
        raise ConfigError(f"endpoint {endpoint!r} contains whitespace")
    proto, sep, rest = endpoint.partition("/")
    if not sep or not rest:
        raise ConfigError(f"endpoint {endpoint!r} is not of the form <protocol>/<address>")
    if proto in _OTHER_PROTOCOLS:
        return endpoint
    if proto not in _IP_PROTOCOLS:
        raise ConfigError(f"endpoint {endpoint!r}: unknown protocol {proto!r}; expected one of "
                          f"{_IP_PROTOCOLS + _OTHER_PROTOCOLS}")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    m = _HOST_PORT_RE.fullmatch(address)
    if not m:
        raise ConfigError(f"endpoint {endpoint!r}: address {address!r} is not <host>:<port>")
    if int(m["port"]) > 65535:
        raise ConfigError(f"endpoint {endpoint!r}: port {m['port']} > 65535")
    return endpoint


def _endpoints(name: str, values: Iterable[str]) -> list[str]:
    if isinstance(values, (str, bytes)):
        raise ConfigError(f"{name} must be a sequence of endpoints, not a single string")
    return [validate_endpoint(v) for v in values]


def zenoh_config(*, config_file: str | PathLike[str] | None = None,
                 mode: str | None = None,
                 listen: Iterable[str] | None = None,
                 connect: Iterable[str] | None = None,
                 multicast_scouting: bool | None = None) -> zenoh.Config:
    """Build a zenoh.Config: the embedded default, or ``config_file`` plus overrides.

    Parameters
    ----------
    config_file : path of a Zenoh JSON5 config file, or None for the embedded default
    mode : "peer" (default of the embedded config), "client" or "router"
    listen : endpoints to listen on (embedded default ``tcp/127.0.0.1:0``)
    connect : endpoints to connect to (embedded default none)
    multicast_scouting : enable UDP multicast scouting (embedded default False)

    Raises
    ------
    ConfigError
        on a missing/unreadable/invalid file, unknown mode, malformed endpoint.
    """
    if mode is not None and mode not in MODES:
        raise ConfigError(f"mode must be one of {MODES}, got {mode!r}")
    if multicast_scouting is not None and not isinstance(multicast_scouting, bool):
        raise ConfigError("multicast_scouting must be a bool")
    listen_l = None if listen is None else _endpoints("listen", listen)
    connect_l = None if connect is None else _endpoints("connect", connect)

    if config_file is None:
        conf = zenoh.Config()
        mode = mode or "peer"
        listen_l = list(DEFAULT_LISTEN) if listen_l is None else listen_l
        connect_l = [] if connect_l is None else connect_l
        multicast_scouting = False if multicast_scouting is None else multicast_scouting
        conf.insert_json5("transport/link/rx/max_message_size", str(DEFAULT_MAX_MESSAGE_BYTES))
    else:
        path = Path(config_file)
        if not path.exists():
            raise ConfigError(f"Zenoh config file {str(path)!r} does not exist")
        if not path.is_file():
            raise ConfigError(f"Zenoh config file {str(path)!r} is not a regular file")
        try:
            path.open("rb").close()
        except OSError as exc:
            raise ConfigError(f"Zenoh config file {str(path)!r} is not readable: {exc}") from None
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises ZError (not a public base we can rely on)
            raise ConfigError(f"Zenoh config file {str(path)!r} is invalid: {exc}") from None

    try:
        if mode is not None:
            conf.insert_json5("mode", json.dumps(mode))
        if listen_l is not None:
            conf.insert_json5("listen/endpoints", json.dumps(listen_l))
        if connect_l is not None:
            conf.insert_json5("connect/endpoints", json.dumps(connect_l))
        if multicast_scouting is not None:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    except Exception as exc:
        raise ConfigError(f"Zenoh rejected the configuration: {exc}") from None
    return conf
