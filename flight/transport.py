"""Byte transports behind pymavlink-style connection strings.

Accepted strings (pymavlink/MAVProxy syntax):

- ``udpin:HOST:PORT`` (alias ``udp:``): bind and listen; replies go to the last sender
  whose datagram the link accepted as the vehicle's (:meth:`Transport.accept_peer`).
  This is how an offboard computer meets PX4 SITL (``udpin:127.0.0.1:14540``).
  Port 0 binds an ephemeral port (tests); :attr:`Transport.local_address` tells which.
- ``udpout:HOST:PORT``: send to HOST:PORT from an ephemeral port, receive replies there.
- ``tcp:HOST:PORT``: TCP client (e.g. ArduPilot SITL on 5760).
- ``serial:DEVICE[:BAUD]``, or a bare ``/dev/...`` / ``COMn`` path with optional ``,BAUD``
  (POSIX only, through termios; default 57600 baud).

:func:`parse_connection_string` validates without I/O and raises ``ValueError`` with a clear
message; :func:`open_transport` does the I/O.
"""

from __future__ import annotations

import os
import select
import socket
import threading
from dataclasses import dataclass

__all__ = ["Endpoint", "Transport", "parse_connection_string", "open_transport"]

_SCHEMES = ("udpin", "udp", "udpout", "tcp", "serial")
_BAUDS = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 921600, 1000000,
          1500000, 2000000, 3000000)


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string.

    Attributes
    ----------
    kind : str
        ``"udpin"``, ``"udpout"``, ``"tcp"`` or ``"serial"``.
    host : str
        Host or address (network kinds); the device path for ``"serial"``.
    port : int
        UDP/TCP port; the baud rate for ``"serial"``.
    text : str
        The original string.
    """

    kind: str
    host: str
    port: int
    text: str


def _parse_port(text: str, value: str, allow_zero: bool) -> int:
    try:
        port = int(value)
    except ValueError:
        raise ValueError(f"connection string {text!r}: port {value!r} is not a number") from None
    low = 0 if allow_zero else 1
    if not low <= port <= 65535:
        raise ValueError(f"connection string {text!r}: port {port} outside {low}..65535")
    return port


def _parse_baud(text: str, value: str) -> int:
    try:
        baud = int(value)
    except ValueError:
        raise ValueError(f"connection string {text!r}: baud {value!r} is not a number") from None
    if baud not in _BAUDS:
        raise ValueError(f"connection string {text!r}: unsupported baud {baud}; "
                         f"use one of {', '.join(map(str, _BAUDS))}")
    return baud


def parse_connection_string(text: str) -> Endpoint:
    """Validate a connection string (no I/O).

    Raises
    ------
    ValueError
        Unknown scheme, missing host or port, port out of range, bad baud rate.
    """
    if not isinstance(text, str) or not text.strip():
        raise ValueError("connection string is empty")
    s = text.strip()
    if s.startswith("/dev/") or s.upper().startswith("COM"):
        device, _, baud = s.partition(",")
        return Endpoint("serial", device, _parse_baud(text, baud) if baud else 57600, text)
    scheme, sep, rest = s.partition(":")
    if not sep or scheme.lower() not in _SCHEMES:
        raise ValueError(f"connection string {text!r}: expected one of "
                         "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                         "serial:DEVICE[:BAUD] or a /dev/... path")
    scheme = scheme.lower()
    if scheme == "serial":
        device, baud = rest, ""
        head, colon, tail = rest.rpartition(":")
        if colon and tail.isdigit():
            device, baud = head, tail
        if not device:
            raise ValueError(f"connection string {text!r}: missing serial device")
        return Endpoint("serial", device, _parse_baud(text, baud) if baud else 57600, text)
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise ValueError(f"connection string {text!r}: expected {scheme}:HOST:PORT")
    kind = "udpin" if scheme == "udp" else scheme
    return Endpoint(kind, host, _parse_port(text, port, allow_zero=(kind == "udpin")), text)


class Transport:
    """A bidirectional byte pipe; :meth:`recv` waits at most ``timeout_s``.

    Sends are serialized by a lock so several threads may share one transport.
    """

    local_address: tuple[str, int] | None = None
    #: True if every recv() returns one whole datagram (UDP): a MAVLink frame never spans
    #: two, so the receiver drops a partial frame left at the end of one.
    datagram: bool = False

    def accept_peer(self) -> None:
        """Reply to the sender of the datagram just received (``udpin`` only; else no-op).

        The link calls it once that datagram carried a packet of the vehicle's system (and a
        valid signature when signing is on), so a stranger's datagram cannot redirect our
        heartbeats, commands and setpoints.
        """

    def __init__(self) -> None:
        self._send_lock = threading.Lock()
        self.bytes_dropped_no_peer = 0

    def send(self, data: bytes) -> None:
        with self._send_lock:
            self._send(data)

    def _send(self, data: bytes) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def recv(self, timeout_s: float) -> bytes:  # pragma: no cover - abstract
        raise NotImplementedError

    def close(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError


class _UdpTransport(Transport):
    datagram = True

    def __init__(self, ep: Endpoint) -> None:
        super().__init__()
        try:
            infos = socket.getaddrinfo(ep.host, ep.port, type=socket.SOCK_DGRAM)
        except socket.gaierror as exc:
            raise ValueError(f"connection string {ep.text!r}: cannot resolve "
                             f"{ep.host!r}: {exc}") from None
        family, _, _, _, addr = infos[0]
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        self._peer = None
        self._last_sender = None
        self._listen = ep.kind == "udpin"
        try:
            if self._listen:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._sock.bind(addr)
            else:
                self._sock.bind(("0.0.0.0", 0) if family == socket.AF_INET else ("::", 0))
                self._peer = addr
        except OSError as exc:
            self._sock.close()
            raise OSError(f"{ep.text}: cannot bind: {exc.strerror or exc}") from None
        self.local_address = self._sock.getsockname()[:2]

    def _send(self, data: bytes) -> None:
        if self._peer is None:
            self.bytes_dropped_no_peer += len(data)
            return
        try:
            self._sock.sendto(data, self._peer)
        except OSError:
            # e.g. ECONNREFUSED from a previous ICMP: the link's liveness shows it.
            pass

    def recv(self, timeout_s: float) -> bytes:
        ready, _, _ = select.select([self._sock], [], [], timeout_s)
        if not ready:
            return b""
        try:
            data, addr = self._sock.recvfrom(65535)
        except OSError:
            return b""
        if self._listen:
            self._last_sender = addr
        return data

    def accept_peer(self) -> None:
        if self._listen and self._last_sender is not None:
            self._peer = self._last_sender

    def close(self) -> None:
        self._sock.close()


class _TcpTransport(Transport):
    def __init__(self, ep: Endpoint, connect_timeout_s: float = 3.0) -> None:
        super().__init__()
        try:
            self._sock = socket.create_connection((ep.host, ep.port), timeout=connect_timeout_s)
        except OSError as exc:
            raise OSError(f"{ep.text}: cannot connect: {exc.strerror or exc}") from None
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock.settimeout(None)
        self.local_address = self._sock.getsockname()[:2]

    def _send(self, data: bytes) -> None:
        try:
            self._sock.sendall(data)
        except OSError:
            pass

    def recv(self, timeout_s: float) -> bytes:
        ready, _, _ = select.select([self._sock], [], [], timeout_s)
        if not ready:
            return b""
        try:
            return self._sock.recv(65535)
        except OSError:
            return b""

    def close(self) -> None:
        self._sock.close()


class _SerialTransport(Transport):
    def __init__(self, ep: Endpoint) -> None:
        super().__init__()
        try:
            import termios
            import tty
        except ImportError:
            raise OSError(f"{ep.text}: serial links need a POSIX system (termios)") from None
        try:
            self._fd = os.open(ep.host, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise OSError(f"{ep.text}: cannot open {ep.host}: {exc.strerror or exc}") from None
        try:
            tty.setraw(self._fd)
            attrs = termios.tcgetattr(self._fd)
            speed = getattr(termios, f"B{ep.port}")
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(self._fd, termios.TCSANOW, attrs)
        except (termios.error, AttributeError) as exc:
            os.close(self._fd)
            raise OSError(f"{ep.text}: cannot configure {ep.host}: {exc}") from None

    def _send(self, data: bytes) -> None:
        try:
            os.write(self._fd, data)
        except OSError:
            pass

    def recv(self, timeout_s: float) -> bytes:
        ready, _, _ = select.select([self._fd], [], [], timeout_s)
        if not ready:
            return b""
        try:
            return os.read(self._fd, 4096)
        except OSError:
            return b""

    def close(self) -> None:
        os.close(self._fd)


def open_transport(endpoint: Endpoint | str) -> Transport:
    """Open the transport for an endpoint (does I/O: binds, connects or opens a device).

    Raises
    ------
    ValueError
        Malformed string or unresolvable host.
    OSError
        The socket or device cannot be opened (message names the connection string).
    """
    ep = parse_connection_string(endpoint) if isinstance(endpoint, str) else endpoint
    if ep.kind in ("udpin", "udpout"):
        return _UdpTransport(ep)
    if ep.kind == "tcp":
        return _TcpTransport(ep)
    return _SerialTransport(ep)
