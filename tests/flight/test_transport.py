"""Connection strings and the byte transports (loopback sockets and a pseudo-terminal)."""

from __future__ import annotations

import os
import socket

import pytest

from flight.transport import open_transport, parse_connection_string


@pytest.mark.parametrize("text,kind,host,port", [
    ("udpin:127.0.0.1:14540", "udpin", "127.0.0.1", 14540),
    ("udp:0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
    ("udpout:10.0.0.2:14555", "udpout", "10.0.0.2", 14555),
    ("tcp:localhost:5760", "tcp", "localhost", 5760),
    ("serial:/dev/ttyUSB0:921600", "serial", "/dev/ttyUSB0", 921600),
    ("serial:/dev/ttyACM0", "serial", "/dev/ttyACM0", 57600),
    ("/dev/ttyAMA0,115200", "serial", "/dev/ttyAMA0", 115200),
])
def test_valid_connection_strings(text, kind, host, port):
    ep = parse_connection_string(text)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port)


@pytest.mark.parametrize("text,match", [
    ("", "empty"),
    ("udpin:127.0.0.1", "HOST:PORT"),
    ("udpin::14540", "HOST:PORT"),
    ("udpout:host:abc", "not a number"),
    ("tcp:host:0", "outside"),
    ("udpout:host:65536", "outside"),
    ("mavlink://x", "expected one of"),
    ("/dev/ttyUSB0,12345", "unsupported baud"),
])
def test_malformed_connection_strings(text, match):
    with pytest.raises(ValueError, match=match):
        parse_connection_string(text)


def test_udpin_replies_to_the_accepted_sender_and_udpout_reaches_it():
    server = open_transport("udpin:127.0.0.1:0")
    host, port = server.local_address
    client = open_transport(f"udpout:127.0.0.1:{port}")
    stranger = open_transport(f"udpout:127.0.0.1:{port}")
    try:
        server.send(b"dropped")                 # no peer yet: counted, not sent
        assert server.bytes_dropped_no_peer == 7
        client.send(b"hello")
        assert server.recv(1.0) == b"hello"
        server.send(b"dropped")                 # received, but not accepted as the peer yet
        assert server.bytes_dropped_no_peer == 14
        server.accept_peer()                    # the link does this for the vehicle's packets
        server.send(b"world")
        assert client.recv(1.0) == b"world"
        stranger.send(b"junk")                  # a datagram the link does not accept...
        assert server.recv(1.0) == b"junk"
        server.send(b"still yours")             # ...does not redirect the replies
        assert client.recv(1.0) == b"still yours"
        assert stranger.recv(0.05) == b""
        assert server.recv(0.01) == b""        # timeout returns empty
    finally:
        server.close()
        client.close()
        stranger.close()


def test_tcp_client():
    lst = socket.socket()
    lst.bind(("127.0.0.1", 0))
    lst.listen(1)
    t = open_transport(f"tcp:127.0.0.1:{lst.getsockname()[1]}")
    conn, _ = lst.accept()
    try:
        t.send(b"abc")
        assert conn.recv(10) == b"abc"
        conn.sendall(b"xyz")
        assert t.recv(1.0) == b"xyz"
    finally:
        t.close()
        conn.close()
        lst.close()


def test_tcp_refused_is_an_os_error_naming_the_link():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(OSError, match=f"tcp:127.0.0.1:{port}"):
        open_transport(f"tcp:127.0.0.1:{port}")


def test_serial_over_a_pseudo_terminal():
    master, slave = os.openpty()
    name = os.ttyname(slave)
    t = open_transport(f"serial:{name}:115200")
    try:
        t.send(b"\xfd\x01")
        assert os.read(master, 10) == b"\xfd\x01"
        os.write(master, b"ping")
        assert t.recv(1.0) == b"ping"
    finally:
        t.close()
        os.close(master)
        os.close(slave)


def test_missing_serial_device():
    with pytest.raises(OSError, match="cannot open"):
        open_transport("serial:/dev/does-not-exist:57600")
