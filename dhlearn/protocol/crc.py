"""CRC-32 of a frame: CRC-32/ISO-HDLC, the CRC of zlib, Ethernet and PNG.

Parameters (the Rocksoft model): width 32, poly 0x04C11DB7, init 0xFFFFFFFF, refin true,
refout true, xorout 0xFFFFFFFF; check value ``crc32(b"123456789") == 0xCBF43926``.

Why 32 bits and not CRC-16: a 16-bit check passes about 1 random corruption in 65,536, i.e. a
few of every 100,000 corrupted frames; 32 bits make that about 1 in 4e9. On an ARM Cortex-M the
hardware CRC unit computes the same polynomial (set it to reflect input and output, and xor
the result with 0xFFFFFFFF, or use the table below).
"""

from __future__ import annotations

import zlib

__all__ = ["crc32", "crc32_reference", "CRC32_CHECK"]

CRC32_CHECK = 0xCBF43926  # crc32(b"123456789")

_POLY_REFLECTED = 0xEDB88320


def _table() -> tuple[int, ...]:
    out = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ _POLY_REFLECTED if c & 1 else c >> 1
        out.append(c)
    return tuple(out)


_TABLE = _table()


def crc32(data: bytes | bytearray | memoryview) -> int:
    """CRC-32/ISO-HDLC of ``data`` as an unsigned 32-bit int (zlib's C implementation)."""
    return zlib.crc32(data) & 0xFFFFFFFF


def crc32_reference(data: bytes | bytearray | memoryview) -> int:
    """The same CRC, byte-wise table-driven, as a firmware would write it (slow; for tests)."""
    c = 0xFFFFFFFF
    for b in bytes(data):
        c = _TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF
