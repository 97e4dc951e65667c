"""The host <-> microcontroller wire protocol, version 2 (docs/protocol.md): COBS + CRC-32
frames, sessions with counters, optional HMAC signing, fixed little-endian messages generated
from ``schema.yaml``, and the pyserial host client. Torch-free.

The client (:mod:`dhlearn.protocol.client`, needs pyserial) is not imported here, so the pure
framing and messages load with the standard library only.
"""

from __future__ import annotations

from dhlearn.protocol.crc import CRC32_CHECK, crc32
from dhlearn.protocol.framing import (
    MAX_FRAME,
    MAX_PAYLOAD,
    PROTOCOL_VERSION,
    DecoderStats,
    Frame,
    FrameDecoder,
    encode_frame,
)
from dhlearn.protocol.limits import limits_hash
from dhlearn.protocol.messages import (
    ErrorCode,
    FaultFlags,
    McuState,
    MsgType,
    StatusFlags,
    decode_message,
    encode_message,
)

__all__ = [
    "CRC32_CHECK",
    "crc32",
    "MAX_FRAME",
    "MAX_PAYLOAD",
    "PROTOCOL_VERSION",
    "DecoderStats",
    "Frame",
    "FrameDecoder",
    "encode_frame",
    "limits_hash",
    "ErrorCode",
    "FaultFlags",
    "McuState",
    "MsgType",
    "StatusFlags",
    "decode_message",
    "encode_message",
]
