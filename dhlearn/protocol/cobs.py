"""Consistent Overhead Byte Stuffing (Cheshire & Baker, 1999): removes every 0x00 from a
block so that 0x00 can delimit frames.

The encoded block is a sequence of groups ``code, data[code - 1]``: each group stands for its
``code - 1`` data bytes followed by an implicit 0x00, except that a group with ``code == 0xFF``
has no implicit zero (254 data bytes), and the implicit zero after the last group is dropped.
Worst case (no zeros at all) adds one code byte per started run of 254 bytes:
``max_encoded_len(n) = n + max(1, ceil(n / 254))``. The encoding here is the canonical one
(Wikipedia's examples): 254 non-zero bytes encode as ``FF d1 .. d254``, with no trailing group.
"""

from __future__ import annotations

__all__ = ["encode", "decode", "CobsError", "max_encoded_len"]


class CobsError(ValueError):
    """An encoded block is not valid COBS (a zero byte, or a group running past the end)."""


def max_encoded_len(n: int) -> int:
    """Largest COBS encoding of ``n`` data bytes (without the 0x00 delimiter)."""
    return n + max(1, -(-n // 254))


def encode(data: bytes | bytearray) -> bytes:
    """COBS-encode ``data``; the result has no 0x00 byte (append one as the delimiter)."""
    data = bytes(data)
    pieces = data.split(b"\x00")  # the runs between zeros; each zero is implicit
    if len(data) < 254:  # every frame but the largest: no run can fill a group
        return b"".join([_CODE[len(p) + 1] + p for p in pieces])
    parts: list[bytes] = []
    last = len(pieces) - 1
    for k, piece in enumerate(pieces):
        while len(piece) >= 254:  # full groups: code 0xFF, 254 bytes, no implicit zero
            parts.append(b"\xff")
            parts.append(piece[:254])
            piece = piece[254:]
            if not piece and k == last:
                return b"".join(parts)  # ends on a full group: nothing left to say
        parts.append(_CODE[len(piece) + 1])
        parts.append(piece)
    return b"".join(parts)


_CODE = tuple(bytes([c]) for c in range(256))


def decode(block: bytes | bytearray) -> bytes:
    """Decode one COBS block (without its delimiter). Raises :class:`CobsError`."""
    block = bytes(block)
    n = len(block)
    if n == 0:
        raise CobsError("empty block")
    if 0 in block:
        raise CobsError("zero byte inside a block")
    parts: list[bytes] = []
    i = 0
    while i < n:
        code = block[i]
        j = i + code
        if j > n:
            raise CobsError(f"group at {i} (code {code}) runs past the end ({n} bytes)")
        parts.append(block[i + 1 : j])
        i = j
        if code != 0xFF and i < n:
            parts.append(b"\x00")
    return b"".join(parts)
