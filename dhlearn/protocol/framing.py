"""Frames: header + payload + CRC-32, COBS-stuffed, 0x00-terminated. Pure bytes in, bytes out.

Body (before stuffing), all little-endian::

    off  size  field
    0    1     version      protocol version of the sender (PROTOCOL_VERSION)
    1    1     msg_type     see dhlearn.protocol.messages.MsgType
    2    2     seq          u16, per-sender counter, +1 per frame sent, wraps
    4    1     length       payload length L, 0..MAX_PAYLOAD
    5    L     payload
    5+L  4     crc          CRC-32/ISO-HDLC over bytes 0 .. 4+L

On the wire: ``cobs(body) + b"\\x00"``. The layout of these five header bytes and the CRC's
place are the same in every protocol version, so a receiver can always read the sender's version.
See docs/protocol.md.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field, fields

from dhlearn.protocol import cobs
from dhlearn.protocol.crc import crc32

__all__ = [
    "PROTOCOL_VERSION",
    "HEADER_LEN",
    "CRC_LEN",
    "MAX_PAYLOAD",
    "MAX_BODY",
    "MAX_ENCODED",
    "MAX_FRAME",
    "Frame",
    "FrameError",
    "DecoderStats",
    "FrameDecoder",
    "encode_frame",
    "encode_body",
    "decode_body",
]

PROTOCOL_VERSION = 1
HEADER_LEN = 5
CRC_LEN = 4
MAX_PAYLOAD = 255
MAX_BODY = HEADER_LEN + MAX_PAYLOAD + CRC_LEN  # 264
MAX_ENCODED = cobs.max_encoded_len(MAX_BODY)  # 266: the most non-zero bytes a frame may have
MAX_FRAME = MAX_ENCODED + 1  # 267: with the 0x00 delimiter

_HEADER = struct.Struct("<BBHB")
_CRC = struct.Struct("<I")


@dataclass(frozen=True)
class Frame:
    """One received (or to-be-sent) frame: header fields and the raw payload."""

    version: int
    msg_type: int
    seq: int
    payload: bytes


class FrameError(ValueError):
    """A block between two delimiters is not a valid frame. ``kind`` is one of
    ``"cobs"``, ``"length"``, ``"crc"``."""

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind
        super().__init__(message)


def encode_body(msg_type: int, seq: int, payload: bytes, version: int = PROTOCOL_VERSION) -> bytes:
    """Header + payload + CRC (not stuffed). Raises ValueError on out-of-range fields."""
    if not 0 <= msg_type <= 0xFF or not 0 <= version <= 0xFF:
        raise ValueError(f"msg_type and version are u8, got {msg_type}, {version}")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds MAX_PAYLOAD={MAX_PAYLOAD}")
    head = _HEADER.pack(version, msg_type, seq & 0xFFFF, len(payload)) + bytes(payload)
    return head + _CRC.pack(crc32(head))


def encode_frame(msg_type: int, seq: int, payload: bytes, version: int = PROTOCOL_VERSION) -> bytes:
    """The bytes to write: ``cobs(body) + b"\\x00"``; at most MAX_FRAME bytes."""
    return cobs.encode(encode_body(msg_type, seq, payload, version)) + b"\x00"


def decode_body(body: bytes) -> Frame:
    """Check length and CRC of an unstuffed body. Raises :class:`FrameError`."""
    n = len(body)
    if n < HEADER_LEN + CRC_LEN:
        raise FrameError("length", f"body of {n} bytes is shorter than {HEADER_LEN + CRC_LEN}")
    version, msg_type, seq, length = _HEADER.unpack_from(body)
    if n != HEADER_LEN + length + CRC_LEN:
        raise FrameError("length", f"header says {length} payload bytes, body has {n - HEADER_LEN - CRC_LEN}")
    (crc,) = _CRC.unpack_from(body, n - CRC_LEN)
    if crc != crc32(memoryview(body)[: n - CRC_LEN]):
        raise FrameError("crc", "CRC mismatch")
    return Frame(version, msg_type, seq, bytes(body[HEADER_LEN : n - CRC_LEN]))


@dataclass
class DecoderStats:
    """What a :class:`FrameDecoder` has seen. ``corrupted`` = cobs + length + crc + oversize."""

    bytes_in: int = 0
    frames_ok: int = 0
    cobs_errors: int = 0
    length_errors: int = 0
    crc_errors: int = 0
    oversize: int = 0  # runs of more than MAX_ENCODED non-zero bytes, discarded to the next 0x00

    @property
    def corrupted(self) -> int:
        return self.cobs_errors + self.length_errors + self.crc_errors + self.oversize

    def as_dict(self) -> dict[str, int]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["corrupted"] = self.corrupted
        return d


@dataclass
class FrameDecoder:
    """Streaming decoder: feed any chunks of bytes, get the valid frames out, in order.

    Resynchronises on every 0x00: garbage costs at most the frame it touches. Empty blocks
    (consecutive delimiters) are ignored, so a sender may send 0x00 at any time to flush a
    receiver. Buffer use is bounded by MAX_ENCODED bytes.
    """

    stats: DecoderStats = field(default_factory=DecoderStats)
    _buf: bytearray = field(default_factory=bytearray, repr=False)
    _discarding: bool = field(default=False, repr=False)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Consume ``data``; return the frames it completed (possibly none). Never raises on
        bad input."""
        self.stats.bytes_in += len(data)
        out: list[Frame] = []
        buf = self._buf
        buf += data
        start = 0
        while True:
            z = buf.find(0, start)
            if z < 0:
                break
            if self._discarding:
                self._discarding = False  # the oversize run ends here; it was counted once
            elif z > start:
                self._block(buf[start:z], out)
            start = z + 1
        del buf[:start]
        if len(buf) > MAX_ENCODED:
            if not self._discarding:
                self.stats.oversize += 1
                self._discarding = True
            buf.clear()
        return out

    def _block(self, block: bytearray, out: list[Frame]) -> None:
        if len(block) > MAX_ENCODED:
            self.stats.oversize += 1
            return
        try:
            body = cobs.decode(block)
        except cobs.CobsError:
            self.stats.cobs_errors += 1
            return
        try:
            frame = decode_body(body)
        except FrameError as e:
            if e.kind == "crc":
                self.stats.crc_errors += 1
            else:
                self.stats.length_errors += 1
            return
        self.stats.frames_ok += 1
        out.append(frame)
