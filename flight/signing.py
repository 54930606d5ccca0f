"""MAVLink 2 message signing with a 32-byte key file, with a receive check that verifies first.

Signing is off unless a :class:`SigningConfig` with a key file is given to the link.

Why not pymavlink's own check: in pymavlink 2.4.50 ``MAVLink.check_signature`` stores the
packet's timestamp as the stream's newest *before* it compares the HMAC.  One forged packet
(any signature bytes) carrying a timestamp near 2**48 then makes every later genuine packet
of that stream look like a replay, locking the genuine sender out.  :func:`install_signing`
replaces the codec's ``check_signature`` on that one codec instance with
:func:`verify_then_advance`, which compares the HMAC (in constant time) first and only then
checks and advances the per-stream timestamp.

A stream is ``(link_id, system id, component id)``; timestamps are in units of 10 us since
2015-01-01 (MAVLink 2 signing specification).

Public API
----------
- :class:`SigningConfig` (frozen): key file, link id, which unsigned message ids to accept.
- :func:`load_key`, :func:`write_key` : the key file (32 raw bytes, or 64 hex digits).
- :func:`install_signing` -> :class:`SigningStats` : enable on a ``MAVLink`` codec.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import stat
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = [
    "KEY_LENGTH_BYTES",
    "SigningConfig",
    "SigningStats",
    "load_key",
    "write_key",
    "signing_timestamp_now",
    "install_signing",
    "verify_then_advance",
]

KEY_LENGTH_BYTES = 32
_EPOCH_2015_S = 1420070400
#: A new stream may start at most one minute (in 10 us units) behind our own timestamp.
_NEW_STREAM_WINDOW_10US = 60 * 100_000


@dataclass(frozen=True)
class SigningConfig:
    """MAVLink 2 signing settings.

    Attributes
    ----------
    key_path : pathlib.Path
        File holding the 32-byte secret key (raw, or as 64 hex digits).
    link_id : int
        Our link id (0-255) in outgoing signatures.
    accept_unsigned_msgids : tuple of int
        Message ids accepted without a valid signature (MAVLink suggests RADIO_STATUS, 109,
        from radios that cannot sign).  Empty by default: every unsigned packet is rejected.
    """

    key_path: Path
    link_id: int = 0
    accept_unsigned_msgids: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "key_path", Path(self.key_path))
        if not 0 <= int(self.link_id) <= 255:
            raise ValueError(f"link_id must be in 0..255, got {self.link_id}")
        object.__setattr__(self, "accept_unsigned_msgids",
                           tuple(int(m) for m in self.accept_unsigned_msgids))


@dataclass
class SigningStats:
    """Counters of the receive-side signature check (mutated by the receive thread only)."""

    accepted: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0
    rejected_old_new_stream: int = 0
    rejected_unsigned: int = 0
    accepted_unsigned: int = 0
    _signed_failure_pending: bool = False

    @property
    def rejected_total(self) -> int:
        """All packets the check refused."""
        return (self.rejected_bad_signature + self.rejected_replay
                + self.rejected_old_new_stream + self.rejected_unsigned)


def load_key(path: str | os.PathLike) -> bytes:
    """Read a signing key file.

    Parameters
    ----------
    path : path-like
        Either exactly 32 raw bytes, or 64 hexadecimal digits (surrounding whitespace allowed).

    Returns
    -------
    bytes
        The 32-byte key.

    Raises
    ------
    ValueError
        If the file is missing, unreadable or not a 32-byte key.
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read signing key file {p}: {exc.strerror or exc}") from None
    if len(data) == KEY_LENGTH_BYTES:
        key = data
    else:
        text = data.strip()
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            key = b""
        if len(key) != KEY_LENGTH_BYTES:
            raise ValueError(f"signing key file {p}: expected 32 raw bytes or 64 hex digits, "
                             f"got {len(data)} bytes")
    try:
        mode = p.stat().st_mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            log.warning("signing key file %s is readable by group/others (mode %o)",
                        p, mode & 0o777)
    except OSError:
        pass
    return key


def write_key(path: str | os.PathLike, key: bytes | None = None) -> bytes:
    """Write a key file (raw 32 bytes, mode 0600); a random key if ``key`` is None."""
    key = os.urandom(KEY_LENGTH_BYTES) if key is None else bytes(key)
    if len(key) != KEY_LENGTH_BYTES:
        raise ValueError(f"key must be {KEY_LENGTH_BYTES} bytes, got {len(key)}")
    fd = os.open(Path(path), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key)
    return key


def signing_timestamp_now(wall_time_s: float | None = None) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01) for a wall time (default now)."""
    t = time.time() if wall_time_s is None else wall_time_s
    return int(max(t - _EPOCH_2015_S, 0.0) * 100_000)


def _signature(key: bytes, msgbuf_without_sig: bytes) -> bytes:
    return hashlib.sha256(key + msgbuf_without_sig).digest()[:6]


def verify_then_advance(mav, stats: SigningStats, msgbuf: bytearray,
                        src_system: int, src_component: int) -> bool:
    """Check one signed packet: HMAC first, then the stream timestamp, then advance it.

    Parameters
    ----------
    mav : pymavlink MAVLink codec
        Its ``signing`` holds the key, our timestamp and the per-stream timestamps.
    stats : SigningStats
        Counters updated with the outcome.
    msgbuf : bytearray
        The whole packet including its 13-byte signature block.
    src_system, src_component : int
        Sender ids from the packet header.

    Returns
    -------
    bool
        True if the packet is genuine and fresh.  Only then are the stream timestamp and our
        own outgoing timestamp advanced.
    """
    signing = mav.signing
    expected = _signature(signing.secret_key, bytes(msgbuf[:-6]))
    if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
        stats.rejected_bad_signature += 1
        stats._signed_failure_pending = True
        log.debug("signature mismatch from %d/%d", src_system, src_component)
        return False
    link_id = msgbuf[-13]
    timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
    stream = (link_id, src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            stats.rejected_replay += 1
            stats._signed_failure_pending = True
            return False
    elif timestamp + _NEW_STREAM_WINDOW_10US < signing.timestamp:
        stats.rejected_old_new_stream += 1
        stats._signed_failure_pending = True
        return False
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    stats.accepted += 1
    return True


def install_signing(mav, key: bytes, *, link_id: int = 0,
                    accept_unsigned_msgids: tuple[int, ...] = (),
                    initial_timestamp: int | None = None,
                    sign_outgoing: bool = True) -> SigningStats:
    """Enable signing on one pymavlink ``MAVLink`` codec, with the verify-first receive check.

    Parameters
    ----------
    mav : pymavlink.dialects.v20.*.MAVLink
        The codec; only this instance is changed (its ``check_signature`` is replaced).
    key : bytes
        32-byte secret key.
    link_id : int
        Link id written into our signatures.
    accept_unsigned_msgids : tuple of int
        Message ids accepted unsigned (counted as ``accepted_unsigned``).
    initial_timestamp : int, optional
        Our starting timestamp (10 us since 2015); default: now.
    sign_outgoing : bool
        Sign what we send (default True).

    Returns
    -------
    SigningStats
        Live counters of the receive check.
    """
    if len(key) != KEY_LENGTH_BYTES:
        raise ValueError(f"key must be {KEY_LENGTH_BYTES} bytes, got {len(key)}")
    stats = SigningStats()
    allowed = frozenset(int(m) for m in accept_unsigned_msgids)
    signing = mav.signing
    signing.secret_key = bytes(key)
    signing.sign_outgoing = sign_outgoing
    signing.link_id = int(link_id)
    signing.timestamp = (signing_timestamp_now() if initial_timestamp is None
                         else int(initial_timestamp))

    def check_signature(msgbuf, src_system, src_component):
        return verify_then_advance(mav, stats, msgbuf, src_system, src_component)

    def allow_unsigned(_mav, msg_id):
        # pymavlink calls this both for unsigned packets and after a failed signature check;
        # a failed signed packet is already counted and is never let through.
        if stats._signed_failure_pending:
            stats._signed_failure_pending = False
            return False
        if msg_id in allowed:
            stats.accepted_unsigned += 1
            return True
        stats.rejected_unsigned += 1
        return False

    mav.check_signature = check_signature
    signing.allow_unsigned_callback = allow_unsigned
    return stats
