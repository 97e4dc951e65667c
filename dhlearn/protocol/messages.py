"""The messages of protocol version 2: one frozen dataclass per message type.

The classes, enums and bounds are generated from the one schema (``dhlearn/protocol/schema.yaml``)
into :mod:`dhlearn.protocol._generated` by ``python -m dhlearn.protocol.codegen``; this module
re-exports them and adds the frame-level helpers. Every class has ``TYPE`` (the msg_type byte),
``SESSION`` (carries the session prefix ``session_id, counter``), ``pack() -> bytes`` and
``unpack(payload)`` (raises :class:`MessageError` with the NACK code: BAD_LENGTH,
RESERVED_BITS, BAD_VALUE). Joint values are float32 in SI units (rad, rad/s, m).
"""

from __future__ import annotations

from typing import Union

from dhlearn.protocol._generated import (
    ACK_REQUESTED,
    HOST_TO_MCU,
    MAX_FRAME,
    MAX_JOINTS,
    MCU_TO_HOST,
    MESSAGE_CLASSES,
    SESSION_TYPES,
    Ack,
    Clear,
    Disable,
    Enable,
    EndSession,
    ErrorCode,
    Estop,
    FaultFlags,
    GetState,
    Heartbeat,
    Hello,
    Info,
    InfoFlags,
    JointState,
    McuState,
    MessageError,
    MsgType,
    Nack,
    SetGripper,
    SetJointTargets,
    StatusFlags,
    TargetFlags,
)
from dhlearn.protocol.framing import Frame, encode_frame
from dhlearn.protocol.signing import Signer

__all__ = [
    "MsgType",
    "ErrorCode",
    "McuState",
    "StatusFlags",
    "FaultFlags",
    "TargetFlags",
    "InfoFlags",
    "MessageError",
    "Hello",
    "Heartbeat",
    "Enable",
    "Disable",
    "Estop",
    "Clear",
    "GetState",
    "EndSession",
    "SetJointTargets",
    "SetGripper",
    "Info",
    "JointState",
    "Ack",
    "Nack",
    "Message",
    "MESSAGE_CLASSES",
    "HOST_TO_MCU",
    "MCU_TO_HOST",
    "SESSION_TYPES",
    "MAX_JOINTS",
    "ACK_REQUESTED",
    "encode_message",
    "decode_message",
]

Message = Union[
    Hello, Heartbeat, Enable, Disable, Estop, Clear, GetState, EndSession, SetJointTargets, SetGripper,
    Info, JointState, Ack, Nack,
]


def encode_message(msg: Message, seq: int, *, signer: Signer | None = None, timestamp: int | None = None) -> bytes:
    """The wire bytes of ``msg`` with frame sequence number ``seq`` (a full frame, delimiter
    included), signed when ``signer`` is given."""
    frame = encode_frame(int(msg.TYPE), seq, msg.pack(), signer=signer, timestamp=timestamp)
    assert len(frame) <= MAX_FRAME
    return frame


def decode_message(frame: Frame) -> Message:
    """The message in a (CRC-checked, version-checked) frame. Raises :class:`MessageError`
    (UNKNOWN_TYPE, BAD_LENGTH, RESERVED_BITS, BAD_VALUE)."""
    cls = MESSAGE_CLASSES.get(frame.msg_type)
    if cls is None:
        raise MessageError(ErrorCode.UNKNOWN_TYPE, f"unknown message type 0x{frame.msg_type:02x}")
    if not frame.layout_ok:
        raise MessageError(ErrorCode.BAD_LENGTH, f"frame size does not match its length field ({cls.__name__})")
    return cls.unpack(frame.payload)  # type: ignore[no-any-return]
