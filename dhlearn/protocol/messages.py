"""The messages: one frozen dataclass per message type, with fixed little-endian payloads.

Every class has ``TYPE`` (the frame's msg_type byte), ``pack() -> bytes`` (the payload) and
``unpack(payload) -> instance`` (raises :class:`MessageError` with code BAD_LENGTH on a wrong
size). Joint values travel as IEEE-754 float32 in SI units (rad, rad/s, m). Byte layouts are
given with :mod:`struct` codes and in docs/protocol.md.

Host -> MCU types are 0x01..0x7F, MCU -> host types are 0x80..0xFF.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass
from typing import ClassVar, Union

from dhlearn.protocol.framing import MAX_FRAME, MAX_PAYLOAD, Frame, encode_frame

__all__ = [
    "MsgType",
    "ErrorCode",
    "McuState",
    "StatusFlags",
    "FaultFlags",
    "MessageError",
    "Hello",
    "Heartbeat",
    "Enable",
    "Disable",
    "Estop",
    "Clear",
    "GetState",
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
    "MAX_JOINTS",
    "ACK_REQUESTED",
    "encode_message",
    "decode_message",
]


class MsgType(enum.IntEnum):
    HELLO = 0x01
    HEARTBEAT = 0x02
    ENABLE = 0x03
    DISABLE = 0x04
    ESTOP = 0x05
    CLEAR = 0x06
    GET_STATE = 0x07
    SET_JOINT_TARGETS = 0x10
    SET_GRIPPER = 0x11
    INFO = 0x81
    JOINT_STATE = 0x82
    ACK = 0x83
    NACK = 0x84


class ErrorCode(enum.IntEnum):
    """NACK reasons. ``detail`` in the NACK says more where noted."""

    BAD_LENGTH = 1  # payload size wrong for its type
    UNKNOWN_TYPE = 2  # msg_type not known, or not one the MCU accepts
    NOT_FINITE = 3  # NaN or infinity; detail = index of the first bad value
    OUT_OF_RANGE = 4  # beyond the limits by more than the tolerance; detail = index
    NOT_ENABLED = 5  # motion command while DISABLED
    FAULT_LATCHED = 6  # a watchdog fault is latched: send CLEAR
    ESTOPPED = 7  # the e-stop is latched: send CLEAR
    NOT_HANDSHAKEN = 8  # ENABLE before a HELLO whose limits hash matched
    LIMITS_MISMATCH = 9  # (reserved: a mismatching HELLO is answered with INFO hello_ok=0)
    VERSION_MISMATCH = 10  # frame version != MCU's; detail = the MCU's protocol version
    WRONG_JOINT_COUNT = 11  # n in SET_JOINT_TARGETS != the MCU's joint count; detail = MCU's n
    STALE_SEQ = 12  # SET_JOINT_TARGETS not newer than the last accepted one (a replay)


class McuState(enum.IntEnum):
    DISABLED = 0  # motors hold position, targets refused (boot state)
    ENABLED = 1  # joints track the last accepted target
    FAULT = 2  # watchdog tripped: holding, latched until CLEAR
    ESTOP = 3  # e-stop: holding (motor power off on hardware), latched until CLEAR


class StatusFlags(enum.IntFlag):
    NONE = 0
    HANDSHAKEN = 0x01  # a HELLO with the matching limits hash was received since boot
    MOVING = 0x02  # some joint is not at its target
    GRIPPER_MOVING = 0x04
    TARGET_CLAMPED = 0x08  # the last accepted target had values clamped into the limits


class FaultFlags(enum.IntFlag):
    NONE = 0
    WATCHDOG = 0x0001
    ESTOP = 0x0002


MAX_JOINTS = (MAX_PAYLOAD - 20) // 8  # 29: the largest JOINT_STATE that fits a frame
ACK_REQUESTED = 0x01  # flags bit of SET_JOINT_TARGETS / SET_GRIPPER


class MessageError(ValueError):
    """A frame with a valid CRC whose payload does not fit its type."""

    def __init__(self, code: ErrorCode, message: str, detail: int = 0) -> None:
        self.code = code
        self.detail = detail
        super().__init__(message)


def _check_len(cls: type, payload: bytes, expected: int) -> None:
    if len(payload) != expected:
        raise MessageError(
            ErrorCode.BAD_LENGTH, f"{cls.__name__} payload is {len(payload)} bytes, expected {expected}"
        )


class _Empty:
    """Messages without payload."""

    TYPE: ClassVar[MsgType]

    def pack(self) -> bytes:
        return b""

    @classmethod
    def unpack(cls, payload: bytes):  # type: ignore[no-untyped-def]
        _check_len(cls, payload, 0)
        return cls()


# ----------------------------------------------------------------------------- host -> MCU


@dataclass(frozen=True)
class Hello:
    """Opens a session. ``<IB``: limits_hash u32 (RobotConfig.limits_hash()), n_joints u8."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    _S: ClassVar[struct.Struct] = struct.Struct("<IB")
    limits_hash: int
    n_joints: int

    def pack(self) -> bytes:
        return self._S.pack(self.limits_hash, self.n_joints)

    @classmethod
    def unpack(cls, payload: bytes) -> "Hello":
        _check_len(cls, payload, cls._S.size)
        return cls(*cls._S.unpack(payload))


@dataclass(frozen=True)
class Heartbeat(_Empty):
    """Feeds the watchdog; no reply."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT


@dataclass(frozen=True)
class Enable(_Empty):
    TYPE: ClassVar[MsgType] = MsgType.ENABLE


@dataclass(frozen=True)
class Disable(_Empty):
    TYPE: ClassVar[MsgType] = MsgType.DISABLE


@dataclass(frozen=True)
class Estop(_Empty):
    TYPE: ClassVar[MsgType] = MsgType.ESTOP


@dataclass(frozen=True)
class Clear(_Empty):
    TYPE: ClassVar[MsgType] = MsgType.CLEAR


@dataclass(frozen=True)
class GetState(_Empty):
    """Asks for one JOINT_STATE; does not feed the watchdog."""

    TYPE: ClassVar[MsgType] = MsgType.GET_STATE


@dataclass(frozen=True)
class SetJointTargets:
    """All joint position targets in one frame. ``<BB`` flags, n, then ``<nf`` positions (rad).

    flags bit 0 (ACK_REQUESTED): also answer with ACK. Accepted targets are always answered
    with a JOINT_STATE, refused ones with a NACK."""

    TYPE: ClassVar[MsgType] = MsgType.SET_JOINT_TARGETS
    positions: tuple[float, ...]
    flags: int = 0

    def pack(self) -> bytes:
        n = len(self.positions)
        if not 1 <= n <= MAX_JOINTS:
            raise ValueError(f"SetJointTargets needs 1..{MAX_JOINTS} joints, got {n}")
        return struct.pack(f"<BB{n}f", self.flags, n, *self.positions)

    @classmethod
    def unpack(cls, payload: bytes) -> "SetJointTargets":
        if len(payload) < 2:
            raise MessageError(ErrorCode.BAD_LENGTH, f"SetJointTargets payload is {len(payload)} bytes, expected >= 2")
        flags, n = payload[0], payload[1]
        _check_len(cls, payload, 2 + 4 * n)
        return cls(struct.unpack_from(f"<{n}f", payload, 2), flags)


@dataclass(frozen=True)
class SetGripper:
    """Gripper opening target. ``<Bf``: flags (reserved, 0), opening (m, 0..max_opening).
    Always answered with ACK or NACK."""

    TYPE: ClassVar[MsgType] = MsgType.SET_GRIPPER
    _S: ClassVar[struct.Struct] = struct.Struct("<Bf")
    opening: float
    flags: int = 0

    def pack(self) -> bytes:
        return self._S.pack(self.flags, self.opening)

    @classmethod
    def unpack(cls, payload: bytes) -> "SetGripper":
        _check_len(cls, payload, cls._S.size)
        flags, opening = cls._S.unpack(payload)
        return cls(opening, flags)


# ----------------------------------------------------------------------------- MCU -> host


@dataclass(frozen=True)
class Info:
    """Answer to HELLO. ``<BBBBBBHIHHHH`` (20 bytes)."""

    TYPE: ClassVar[MsgType] = MsgType.INFO
    _S: ClassVar[struct.Struct] = struct.Struct("<BBBBBBHIHHHH")
    protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    n_joints: int
    hello_ok: int  # 1: the HELLO's limits hash and joint count match the MCU's; 0: refused
    max_frame: int  # bytes on the wire, delimiter included (MAX_FRAME)
    limits_hash: int
    servo_rate_hz: int
    state_rate_hz: int  # periodic JOINT_STATE stream; 0 = off
    watchdog_ms: int
    reserved: int = 0

    def pack(self) -> bytes:
        return self._S.pack(
            self.protocol_version, self.fw_major, self.fw_minor, self.fw_patch, self.n_joints,
            self.hello_ok, self.max_frame, self.limits_hash, self.servo_rate_hz,
            self.state_rate_hz, self.watchdog_ms, self.reserved,
        )

    @classmethod
    def unpack(cls, payload: bytes) -> "Info":
        _check_len(cls, payload, cls._S.size)
        return cls(*cls._S.unpack(payload))

    @property
    def fw_version(self) -> str:
        return f"{self.fw_major}.{self.fw_minor}.{self.fw_patch}"


@dataclass(frozen=True)
class JointState:
    """The MCU's state. ``<IHHHHBBBBf`` (20 bytes) then ``<nf`` positions (rad) and ``<nf``
    velocities (rad/s): 20 + 8 n bytes."""

    TYPE: ClassVar[MsgType] = MsgType.JOINT_STATE
    _S: ClassVar[struct.Struct] = struct.Struct("<IHHHHBBBBf")
    t_us: int  # MCU clock, microseconds since boot, wraps at 2**32
    last_target_seq: int  # seq of the last accepted SET_JOINT_TARGETS (0xFFFF: none yet)
    last_rx_seq: int  # seq of the last valid frame received from the host
    faults: FaultFlags
    rx_dropped: int  # frames the MCU discarded as corrupted (COBS/length/CRC/oversize), wraps
    state: McuState
    status: StatusFlags
    gripper: float  # m, opening
    positions: tuple[float, ...]  # rad
    velocities: tuple[float, ...]  # rad/s

    @property
    def n_joints(self) -> int:
        return len(self.positions)

    @property
    def q(self):  # type: ignore[no-untyped-def]
        """positions as a float64 NumPy array: (n,) rad."""
        import numpy as np  # lazy: the message structs themselves need no numpy

        return np.asarray(self.positions, dtype=np.float64)

    @property
    def qd(self):  # type: ignore[no-untyped-def]
        """velocities as a float64 NumPy array: (n,) rad/s."""
        import numpy as np  # lazy: the message structs themselves need no numpy

        return np.asarray(self.velocities, dtype=np.float64)

    def pack(self) -> bytes:
        n = len(self.positions)
        if len(self.velocities) != n or not 1 <= n <= MAX_JOINTS:
            raise ValueError(f"JointState needs 1..{MAX_JOINTS} positions and as many velocities")
        return self._S.pack(
            self.t_us & 0xFFFFFFFF, self.last_target_seq, self.last_rx_seq, int(self.faults),
            self.rx_dropped & 0xFFFF, int(self.state), int(self.status), n, 0, self.gripper,
        ) + struct.pack(f"<{2 * n}f", *self.positions, *self.velocities)

    @classmethod
    def unpack(cls, payload: bytes) -> "JointState":
        if len(payload) < cls._S.size:
            raise MessageError(ErrorCode.BAD_LENGTH, f"JointState payload is {len(payload)} bytes, expected >= 20")
        t_us, tseq, rseq, faults, dropped, state, status, n, _r, grip = cls._S.unpack_from(payload)
        _check_len(cls, payload, cls._S.size + 8 * n)
        try:
            st = McuState(state)
        except ValueError:
            raise MessageError(ErrorCode.BAD_LENGTH, f"JointState has unknown state {state}") from None
        vals = struct.unpack_from(f"<{2 * n}f", payload, cls._S.size)
        return cls(
            t_us, tseq, rseq, FaultFlags(faults), dropped, st, StatusFlags(status), grip,
            vals[:n], vals[n:],
        )


@dataclass(frozen=True)
class Ack:
    """``<HBB``: seq and type of the acknowledged frame, the MCU state after it."""

    TYPE: ClassVar[MsgType] = MsgType.ACK
    _S: ClassVar[struct.Struct] = struct.Struct("<HBB")
    seq: int
    msg_type: int
    state: int

    def pack(self) -> bytes:
        return self._S.pack(self.seq, self.msg_type, self.state)

    @classmethod
    def unpack(cls, payload: bytes) -> "Ack":
        _check_len(cls, payload, cls._S.size)
        return cls(*cls._S.unpack(payload))


@dataclass(frozen=True)
class Nack:
    """``<HBBBB``: seq and type of the refused frame, error code, detail, reserved (0)."""

    TYPE: ClassVar[MsgType] = MsgType.NACK
    _S: ClassVar[struct.Struct] = struct.Struct("<HBBBB")
    seq: int
    msg_type: int
    code: int
    detail: int = 0
    reserved: int = 0

    def pack(self) -> bytes:
        return self._S.pack(self.seq, self.msg_type, self.code, self.detail, self.reserved)

    @classmethod
    def unpack(cls, payload: bytes) -> "Nack":
        _check_len(cls, payload, cls._S.size)
        return cls(*cls._S.unpack(payload))

    @property
    def error(self) -> str:
        try:
            return ErrorCode(self.code).name
        except ValueError:
            return f"error {self.code}"


Message = Union[
    Hello, Heartbeat, Enable, Disable, Estop, Clear, GetState, SetJointTargets, SetGripper,
    Info, JointState, Ack, Nack,
]

MESSAGE_CLASSES: dict[int, type] = {
    int(c.TYPE): c
    for c in (Hello, Heartbeat, Enable, Disable, Estop, Clear, GetState, SetJointTargets, SetGripper,
              Info, JointState, Ack, Nack)
}
HOST_TO_MCU = frozenset(t for t in MESSAGE_CLASSES if t < 0x80)
MCU_TO_HOST = frozenset(t for t in MESSAGE_CLASSES if t >= 0x80)


def encode_message(msg: Message, seq: int) -> bytes:
    """The wire bytes of ``msg`` with sequence number ``seq`` (a full frame, delimiter included)."""
    frame = encode_frame(int(msg.TYPE), seq, msg.pack())
    assert len(frame) <= MAX_FRAME
    return frame


def decode_message(frame: Frame) -> Message:
    """The message in a (CRC-checked) frame. Raises :class:`MessageError` (UNKNOWN_TYPE,
    BAD_LENGTH). The caller checks ``frame.version`` first."""
    cls = MESSAGE_CLASSES.get(frame.msg_type)
    if cls is None:
        raise MessageError(ErrorCode.UNKNOWN_TYPE, f"unknown message type 0x{frame.msg_type:02x}")
    return cls.unpack(frame.payload)  # type: ignore[no-any-return]

