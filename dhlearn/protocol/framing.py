"""Frames: header + payload [+ signature] + CRC-32, COBS-stuffed, 0x00-terminated. Pure bytes.

Body (before stuffing), all little-endian (docs/protocol.md, section 2)::

    off      size  field
    0        1     version      protocol version of the sender (PROTOCOL_VERSION = 2)
    1        1     msg_type     see MsgType
    2        2     seq          u16, per-sender frame counter (loss counting only)
    4        1     length       payload length L
    5        L     payload
    5+L      14    signature    only on signed frames: u48 timestamp, 8-byte MAC
    n-4      4     crc          CRC-32/ISO-HDLC over every byte before it

The 5 header bytes and the CRC's place (the last 4 bytes) are the same in every version.
Decoding checks the CRC over the whole block *before* the length field, so that a frame whose
type byte is ESTOP and whose CRC is good is honoured whatever its version or length
(:attr:`Frame.layout_ok` is False for those; the firmware stops on them and answers nothing
else to them).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field, fields

from dhlearn.protocol import cobs
from dhlearn.protocol._generated import (
    CRC_LEN,
    HEADER_LEN,
    MAC_LEN,
    MAX_BODY,
    MAX_ENCODED,
    MAX_FRAME,
    MAX_PAYLOAD,
    MIN_BODY,
    MIN_ESTOP_BODY,
    PROTOCOL_VERSION,
    SIG_LEN,
    SIG_TIMESTAMP_LEN,
    MsgType,
)
from dhlearn.protocol.crc import crc32
from dhlearn.protocol.signing import TIMESTAMP_MAX, Signer

__all__ = [
    "PROTOCOL_VERSION",
    "HEADER_LEN",
    "CRC_LEN",
    "SIG_LEN",
    "MAC_LEN",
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

_HEADER = struct.Struct("<BBHB")
_CRC = struct.Struct("<I")
_ESTOP = int(MsgType.ESTOP)


@dataclass(frozen=True)
class Frame:
    """One received (or to-be-sent) frame.

    ``layout_ok`` is False for a CRC-good block whose length field does not fit its size (only
    an ESTOP or a foreign version may look like that). ``timestamp``/``mac`` are set on signed
    frames, and ``signed_data`` is what the MAC covers (header | payload | timestamp)."""

    version: int
    msg_type: int
    seq: int
    payload: bytes
    timestamp: int | None = None
    mac: bytes | None = None
    signed_data: bytes = b""
    layout_ok: bool = True

    @property
    def signed(self) -> bool:
        return self.mac is not None


class FrameError(ValueError):
    """A block between two delimiters is not a frame. ``kind``: ``"cobs"``, ``"length"``, ``"crc"``."""

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind
        super().__init__(message)


def encode_body(msg_type: int, seq: int, payload: bytes, version: int = PROTOCOL_VERSION, *,
                signer: Signer | None = None, timestamp: int | None = None) -> bytes:
    """Header + payload [+ signature] + CRC (not stuffed). With ``signer``, ``timestamp`` (u48,
    10 us units) is required. Raises ValueError on out-of-range fields."""
    if not 0 <= msg_type <= 0xFF or not 0 <= version <= 0xFF:
        raise ValueError(f"msg_type and version are u8, got {msg_type}, {version}")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds MAX_PAYLOAD={MAX_PAYLOAD}")
    head = _HEADER.pack(version, msg_type, seq & 0xFFFF, len(payload)) + bytes(payload)
    if signer is not None:
        if timestamp is None or not 0 <= timestamp <= TIMESTAMP_MAX:
            raise ValueError(f"a signed frame needs a u48 timestamp, got {timestamp!r}")
        head += timestamp.to_bytes(SIG_TIMESTAMP_LEN, "little")
        head += signer.mac(head)
    return head + _CRC.pack(crc32(head))


def encode_frame(msg_type: int, seq: int, payload: bytes, version: int = PROTOCOL_VERSION, *,
                 signer: Signer | None = None, timestamp: int | None = None) -> bytes:
    """The bytes to write: ``cobs(body) + b"\\x00"``; at most MAX_FRAME bytes."""
    return cobs.encode(encode_body(msg_type, seq, payload, version, signer=signer, timestamp=timestamp)) + b"\x00"


def decode_body(body: bytes) -> Frame:
    """Check an unstuffed body: size, CRC over everything before the last 4 bytes, then the
    layout. Raises :class:`FrameError`. See the module docstring for the e-stop rule."""
    n = len(body)
    if n < MIN_ESTOP_BODY:
        raise FrameError("length", f"body of {n} bytes is shorter than {MIN_ESTOP_BODY}")
    (crc,) = _CRC.unpack_from(body, n - CRC_LEN)
    if crc != crc32(memoryview(body)[: n - CRC_LEN]):
        raise FrameError("crc", "CRC mismatch")
    version, msg_type = body[0], body[1]
    if n < MIN_BODY:
        if msg_type == _ESTOP:
            return Frame(version, msg_type, 0, b"", layout_ok=False)
        raise FrameError("length", f"body of {n} bytes is shorter than {MIN_BODY}")
    _, _, seq, length = _HEADER.unpack_from(body)
    extra = n - MIN_BODY - length
    if extra == 0:
        return Frame(version, msg_type, seq, bytes(body[HEADER_LEN : HEADER_LEN + length]))
    if extra == SIG_LEN and version == PROTOCOL_VERSION:
        end = HEADER_LEN + length
        ts = int.from_bytes(body[end : end + SIG_TIMESTAMP_LEN], "little")
        mac = bytes(body[end + SIG_TIMESTAMP_LEN : end + SIG_TIMESTAMP_LEN + MAC_LEN])
        return Frame(version, msg_type, seq, bytes(body[HEADER_LEN:end]), ts, mac,
                     bytes(body[: end + SIG_TIMESTAMP_LEN]))
    # CRC good but the size does not fit: an ESTOP (honoured anyway) or another version's layout
    return Frame(version, msg_type, seq, b"", layout_ok=False)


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
    """Streaming decoder: feed any chunks of bytes, get the CRC-good frames out, in order.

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
