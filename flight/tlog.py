""".tlog recording and reading.

A .tlog is a plain concatenation of records, each an 8-byte big-endian count of
microseconds since the Unix epoch followed by one raw MAVLink packet (v1 or v2, signature
block included).  pymavlink (``mavutil.mavlink_connection("x.tlog")``), MAVProxy, MAVExplorer
and QGroundControl read this format.  Following pymavlink, the two low bits of the
timestamp carry a link number; we always write link 0.

Public API
----------
- :class:`TlogWriter` : ``open()`` / ``write(packet)`` / ``close()``, or a context manager;
  thread-safe (the link's receive, heartbeat and streamer threads share one writer).
- :func:`read_tlog` : iterate :class:`TlogRecord` (time, raw packet, decoded message); a
  corrupted file raises :class:`TlogError` (a ``ValueError``) naming the byte offset.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

log = logging.getLogger(__name__)

__all__ = ["TlogError", "TlogRecord", "TlogWriter", "read_tlog", "packet_length"]

_STAMP = struct.Struct(">Q")
#: Timestamps outside [2000-01-01, 2100-01-01) are taken as corruption, not as data.
_MIN_PLAUSIBLE_US = 946_684_800 * 1_000_000
_MAX_PLAUSIBLE_US = 4_102_444_800 * 1_000_000


class TlogError(ValueError):
    """A .tlog that cannot be read (truncated, not a .tlog, corrupted packet)."""


@dataclass(frozen=True)
class TlogRecord:
    """One .tlog record.

    Attributes
    ----------
    time_s : float
        Record time, seconds since the Unix epoch (wall clock of the recorder).
    raw : bytes
        The packet as on the wire.
    msg : pymavlink MAVLink_message
        The decoded message (``MAVLink_unknown`` for ids outside the dialect).
    offset : int
        Byte offset of the record in the file.
    """

    time_s: float
    raw: bytes
    msg: object
    offset: int


def packet_length(header: bytes) -> int | None:
    """Total length of the MAVLink packet starting with ``header`` (needs >= 3 bytes).

    Returns None if the first byte is not a MAVLink v1 (0xFE) or v2 (0xFD) marker.
    """
    if len(header) < 3:
        raise ValueError("need at least 3 header bytes")
    marker, payload_len = header[0], header[1]
    if marker == 0xFE:
        return 6 + payload_len + 2
    if marker == 0xFD:
        signed = bool(header[2] & mavlink2.MAVLINK_IFLAG_SIGNED)
        return 10 + payload_len + 2 + (13 if signed else 0)
    return None


class TlogWriter:
    """Append MAVLink packets with timestamps to a .tlog file.

    Parameters
    ----------
    path : path-like
        Output file; created (or truncated, unless ``append``) by :meth:`open`.
    append : bool
        Append to an existing file instead of truncating it.
    wall_clock : callable, optional
        Returns seconds since the Unix epoch; default :func:`time.time`.  (A .tlog is wall
        time by definition; the link's injectable monotonic clock is not used here.)
    """

    def __init__(self, path: str | os.PathLike, *, append: bool = False,
                 wall_clock=time.time) -> None:
        self.path = Path(path)
        self._append = append
        self._wall_clock = wall_clock
        self._file = None
        self._lock = threading.Lock()
        self.records_written = 0

    def open(self) -> "TlogWriter":
        """Open the file for writing; returns self."""
        with self._lock:
            if self._file is None:
                try:
                    self._file = open(self.path, "ab" if self._append else "wb")
                except OSError as exc:
                    raise ValueError(f"cannot open tlog {self.path} for writing: "
                                     f"{exc.strerror or exc}") from None
        return self

    def write(self, packet: bytes, time_s: float | None = None) -> None:
        """Write one record (no-op after :meth:`close`).

        Parameters
        ----------
        packet : bytes
            A whole raw MAVLink packet.
        time_s : float, optional
            Seconds since the Unix epoch; default now.
        """
        with self._lock:
            if self._file is None:
                return
            # stamped under the lock: the send and receive threads both write, and a stamp
            # taken before waiting for the lock put records 0.15 ms out of order under load
            t = self._wall_clock() if time_s is None else time_s
            usec = int(t * 1e6) & ~3
            self._file.write(_STAMP.pack(usec) + bytes(packet))
            self._file.flush()
            self.records_written += 1

    def close(self) -> None:
        """Flush and close; idempotent."""
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None

    def __enter__(self) -> "TlogWriter":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()


def _decode(codec, raw: bytes, offset: int):
    try:
        return codec.decode(bytearray(raw))
    except mavlink2.MAVError as exc:
        raise TlogError(f"corrupted packet in tlog at byte {offset}: {exc}") from None
    except Exception as exc:  # pymavlink raises assorted errors on malformed payloads
        raise TlogError(f"corrupted packet in tlog at byte {offset}: {exc}") from None


def iter_tlog_bytes(data: bytes, *, start_offset: int = 0, partial_ok: bool = False):
    """Parse records from ``data``; yields :class:`TlogRecord`.

    With ``partial_ok`` an incomplete last record is left unread (for following a growing
    file): iteration stops and the generator's return value is the number of bytes consumed.
    Without it, an incomplete record is an error.
    """
    codec = mavlink2.MAVLink(None)
    pos = 0
    n = len(data)
    while pos < n:
        offset = start_offset + pos
        if n - pos < 8 + 3:
            if partial_ok:
                return pos
            raise TlogError(f"truncated tlog record at byte {offset} ({n - pos} bytes left)")
        (usec,) = _STAMP.unpack_from(data, pos)
        if not _MIN_PLAUSIBLE_US <= usec < _MAX_PLAUSIBLE_US:
            raise TlogError(f"not a tlog, or corrupted: implausible timestamp {usec} us "
                            f"at byte {offset}")
        length = packet_length(data[pos + 8:pos + 11])
        if length is None:
            raise TlogError(f"corrupted tlog: no MAVLink marker at byte {offset + 8} "
                            f"(found 0x{data[pos + 8]:02x})")
        end = pos + 8 + length
        if end > n:
            if partial_ok:
                return pos
            raise TlogError(f"truncated tlog: packet at byte {offset + 8} needs {length} "
                            f"bytes, {n - pos - 8} left")
        raw = bytes(data[pos + 8:end])
        msg = _decode(codec, raw, offset + 8)
        yield TlogRecord(time_s=usec * 1e-6, raw=raw, msg=msg, offset=offset)
        pos = end
    return pos


def read_tlog(path: str | os.PathLike) -> Iterator[TlogRecord]:
    """Iterate the records of a .tlog file.

    Raises
    ------
    TlogError
        The file cannot be read, is empty of MAVLink, or is corrupted (the message names the
        byte offset).  Nothing is silently skipped.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise TlogError(f"cannot read tlog {p}: {exc.strerror or exc}") from None
    yield from iter_tlog_bytes(data)
