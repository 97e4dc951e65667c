"""Optional frame signing, in the manner of MAVLink 2 (docs/protocol.md, section "Signing").

A signed body is ``header | payload | timestamp (u48 LE, 10 us units) | mac (8 bytes) | crc``
with ``mac = HMAC-SHA256(key, header | payload | timestamp)[:8]``. The MCU keeps the newest
timestamp it accepted and refuses any signed frame that is not newer; sessions and counters
refuse replays on top of that. The key is shared: a file of hex digits (``--key FILE``), never in
the repository.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from pathlib import Path

from dhlearn.protocol._generated import MAC_LEN, MAX_KEY_LEN, MIN_KEY_LEN, SIG_TIMESTAMP_LEN

__all__ = ["Signer", "KeyError_", "load_key", "TimestampClock", "TIMESTAMP_EPOCH_UNIX", "TIMESTAMP_MAX"]

TIMESTAMP_EPOCH_UNIX = 1_420_070_400  # 2015-01-01T00:00:00Z, MAVLink's signing epoch
TIMESTAMP_MAX = (1 << (8 * SIG_TIMESTAMP_LEN)) - 1


class KeyError_(ValueError):
    """A key file that cannot be used; the message names the file."""


def load_key(path: str | Path) -> bytes:
    """Read a signing key: a text file of hex digits (whitespace ignored), MIN_KEY_LEN..MAX_KEY_LEN
    bytes. Raises :class:`KeyError_` naming the file."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise KeyError_(f"{p}: cannot read the key file ({e.strerror})") from None
    try:
        text = raw.decode("ascii")
        key = bytes.fromhex("".join(text.split()))
    except (UnicodeDecodeError, ValueError):
        raise KeyError_(f"{p}: a key file holds hex digits only (e.g. `openssl rand -hex 32 > {p.name}`)") from None
    if not MIN_KEY_LEN <= len(key) <= MAX_KEY_LEN:
        raise KeyError_(f"{p}: key is {len(key)} bytes, expected {MIN_KEY_LEN}..{MAX_KEY_LEN}")
    return key


class Signer:
    """Computes and checks MACs with one key."""

    def __init__(self, key: bytes) -> None:
        if not MIN_KEY_LEN <= len(key) <= MAX_KEY_LEN:
            raise ValueError(f"key must be {MIN_KEY_LEN}..{MAX_KEY_LEN} bytes, got {len(key)}")
        self._key = bytes(key)

    def mac(self, signed_data: bytes | bytearray | memoryview) -> bytes:
        """The MAC_LEN-byte MAC of ``header | payload | timestamp``."""
        return hmac.new(self._key, signed_data, hashlib.sha256).digest()[:MAC_LEN]

    def verify(self, signed_data: bytes | bytearray | memoryview, mac: bytes) -> bool:
        return hmac.compare_digest(self.mac(signed_data), bytes(mac))


class TimestampClock:
    """The host's signing timestamps: 10 us units since 2015-01-01 UTC (wall clock, so a restarted
    host continues above its last value), strictly increasing even when the clock is not."""

    def __init__(self, clock=time.time) -> None:  # type: ignore[no-untyped-def]
        self._clock = clock
        self._last = 0

    def next(self) -> int:
        t = int((self._clock() - TIMESTAMP_EPOCH_UNIX) * 1e5)
        t = max(t, self._last + 1)
        if t > TIMESTAMP_MAX:
            raise OverflowError("signing timestamp overflow")
        self._last = t
        return t
