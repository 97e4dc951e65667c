"""An encoder/decoder of protocol v2 written from docs/protocol.md alone.

It imports nothing from dhlearn: the layouts below are transcribed by hand from the spec's
tables, COBS is a byte-at-a-time port of the reference C code the spec cites, the CRC is zlib's
CRC-32 (the spec's CRC-32/ISO-HDLC) and the MAC is the standard library's HMAC-SHA256. The vector
tests compare it byte for byte with the package, and the adversarial suite attacks every MCU
implementation with it.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
import zlib
from dataclasses import dataclass

VERSION = 2
MAX_ENCODED = 280  # spec 2.1: MAX_BODY 278 -> COBS worst case
SIG_LEN = 14

# msg types (spec section 4)
HELLO, HEARTBEAT, ENABLE, DISABLE, ESTOP, CLEAR, GET_STATE, END_SESSION = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08
SET_JOINT_TARGETS, SET_GRIPPER, SET_GOAL = 0x10, 0x11, 0x12
INFO, JOINT_STATE, ACK, NACK = 0x81, 0x82, 0x83, 0x84
SESSION_TYPES = {HEARTBEAT, ENABLE, DISABLE, CLEAR, END_SESSION, SET_JOINT_TARGETS, SET_GRIPPER, SET_GOAL}
HOST_TYPES = SESSION_TYPES | {HELLO, ESTOP, GET_STATE}

# states, NACK codes, flags (spec sections 4, 8)
DISABLED, ENABLED, FAULT, ESTOP_STATE = 0, 1, 2, 3
BAD_LENGTH, UNKNOWN_TYPE, NOT_FINITE, OUT_OF_RANGE, NOT_ENABLED, FAULT_LATCHED, ESTOPPED = 1, 2, 3, 4, 5, 6, 7
VERSION_MISMATCH, WRONG_JOINT_COUNT = 10, 11
NO_SESSION, BAD_SESSION, STALE_COUNTER, RESERVED_BITS = 13, 14, 15, 16
UNSIGNED, BAD_SIGNATURE, STALE_TIMESTAMP, SIGNATURE_UNEXPECTED, BAD_VALUE = 17, 18, 19, 20, 21
ST_SESSION, ST_MOVING, ST_SIGNING = 0x01, 0x02, 0x10
FAULT_WATCHDOG, FAULT_ESTOP, FAULT_RESTART = 0x01, 0x02, 0x04
ACK_REQUESTED = 0x01


def cobs_encode(data: bytes) -> bytes:
    """Port of the canonical C encoder (Wikipedia's COBS page), byte at a time."""
    out = bytearray([0])
    code_i, code = 0, 1
    n = len(data)
    for k, b in enumerate(data):
        if b:
            out.append(b)
            code += 1
        if not b or code == 0xFF:
            out[code_i] = code
            code = 1
            code_i = len(out)
            if not b or k != n - 1:
                out.append(0)
    if code_i < len(out):
        out[code_i] = code
    return bytes(out)


def cobs_decode(block: bytes) -> bytes | None:
    out = bytearray()
    i, n = 0, len(block)
    while i < n:
        code = block[i]
        j = i + code
        if code == 0 or j > n:
            return None
        out += block[i + 1 : j]
        i = j
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def crc(b: bytes) -> bytes:
    return struct.pack("<I", zlib.crc32(b) & 0xFFFFFFFF)


def body(msg_type: int, seq: int, payload: bytes, *, version: int = VERSION, key: bytes | None = None,
         timestamp: int = 0, length: int | None = None) -> bytes:
    """header | payload | [timestamp u48 | HMAC-SHA256(key, ...)[:8]] | crc32. ``length``
    overrides the header's length field (malformed frames)."""
    head = struct.pack("<BBHB", version, msg_type, seq & 0xFFFF, len(payload) if length is None else length) + payload
    if key is not None:
        head += timestamp.to_bytes(6, "little")
        head += hmac.new(key, head, hashlib.sha256).digest()[:8]
    return head + crc(head)


def wire(b: bytes) -> bytes:
    return cobs_encode(b) + b"\x00"


def frame(msg_type: int, seq: int, payload: bytes = b"", **kw) -> bytes:  # type: ignore[no-untyped-def]
    return wire(body(msg_type, seq, payload, **kw))


# ----------------------------------------------------------------------------- payloads (spec section 4)


def p_hello(limits_hash: int, n_joints: int) -> bytes:
    return struct.pack("<IB", limits_hash, n_joints)


def p_session(session_id: int, counter: int) -> bytes:
    return struct.pack("<II", session_id, counter)


def p_targets(session_id: int, counter: int, q, flags: int = 0) -> bytes:  # type: ignore[no-untyped-def]
    return p_session(session_id, counter) + struct.pack(f"<BB{len(q)}f", flags, len(q), *q)


def p_gripper(session_id: int, counter: int, opening: float, flags: int = 0) -> bytes:
    return p_session(session_id, counter) + struct.pack("<Bf", flags, opening)


def p_goal(session_id: int, counter: int, x: float, y: float, z: float) -> bytes:
    return p_session(session_id, counter) + struct.pack("<3f", x, y, z)


@dataclass
class Reply:
    version: int
    msg_type: int
    seq: int
    payload: bytes
    fields: dict


def parse_reply(b: bytes) -> Reply | None:
    """A CRC-good unsigned MCU frame body -> its fields (INFO, JOINT_STATE, ACK, NACK)."""
    if len(b) < 9 or zlib.crc32(b[:-4]) & 0xFFFFFFFF != struct.unpack("<I", b[-4:])[0]:
        return None
    version, t, seq, length = struct.unpack_from("<BBHB", b)
    if len(b) != 9 + length:
        return None
    p = b[5 : 5 + length]
    f: dict = {}
    if t == INFO and length == 24:
        keys = ("protocol_version", "fw_major", "fw_minor", "fw_patch", "n_joints", "hello_ok", "max_frame",
                "limits_hash", "servo_rate_hz", "state_rate_hz", "watchdog_ms", "flags", "implementation", "session_id")
        f = dict(zip(keys, struct.unpack("<BBBBBBHIHHHBBI", p)))
    elif t == JOINT_STATE and length >= 24:
        keys = ("t_us", "last_target_counter", "last_rx_seq", "faults", "rx_dropped", "state", "status", "n",
                "reserved", "reserved2", "gripper")
        f = dict(zip(keys, struct.unpack_from("<IIHHHBBBBHf", p)))
        n = f["n"]
        if length == 24 + 8 * n:
            vals = struct.unpack_from(f"<{2 * n}f", p, 24)
            f["positions"], f["velocities"] = list(vals[:n]), list(vals[n:])
    elif t == ACK and length == 8:
        f = dict(zip(("seq", "msg_type", "state", "counter"), struct.unpack("<HBBI", p)))
    elif t == NACK and length == 6:
        f = dict(zip(("seq", "msg_type", "code", "detail", "reserved"), struct.unpack("<HBBBB", p)))
    return Reply(version, t, seq, p, f)


class Stream:
    """Splits received bytes into frames (at 0x00) and parses them."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[Reply]:
        self.buf += data
        out = []
        while True:
            z = self.buf.find(0)
            if z < 0:
                break
            block = bytes(self.buf[:z])
            del self.buf[: z + 1]
            if block:
                b = cobs_decode(block)
                r = parse_reply(b) if b is not None else None
                if r is not None:
                    out.append(r)
        return out


def p_info(f: dict) -> bytes:
    return struct.pack("<BBBBBBHIHHHBBI", f["protocol_version"], f["fw_major"], f["fw_minor"], f["fw_patch"],
                       f["n_joints"], f["hello_ok"], f["max_frame"], f["limits_hash"], f["servo_rate_hz"],
                       f["state_rate_hz"], f["watchdog_ms"], f["flags"], f.get("implementation", 0), f["session_id"])


def p_joint_state(f: dict) -> bytes:
    n = len(f["positions"])
    return struct.pack("<IIHHHBBBBHf", f["t_us"], f["last_target_counter"], f["last_rx_seq"], f["faults"],
                       f["rx_dropped"], f["state"], f["status"], n, 0, 0, f["gripper"]) + struct.pack(
        f"<{2 * n}f", *f["positions"], *f["velocities"])


def p_ack(f: dict) -> bytes:
    return struct.pack("<HBBI", f["seq"], f["msg_type"], f["state"], f["counter"])


def p_nack(f: dict) -> bytes:
    return struct.pack("<HBBBB", f["seq"], f["msg_type"], f["code"], f["detail"], 0)


def payload_from_fields(msg_type: int, f: dict) -> bytes:
    """The payload of any message from its named fields (as in tests/vectors/protocol_v2.json)."""
    if msg_type == HELLO:
        return p_hello(f["limits_hash"], f["n_joints"])
    if msg_type == SET_JOINT_TARGETS:
        return p_targets(f["session_id"], f["counter"], f["positions"], f["flags"])
    if msg_type == SET_GRIPPER:
        return p_gripper(f["session_id"], f["counter"], f["opening"])
    if msg_type == SET_GOAL:
        return p_goal(f["session_id"], f["counter"], f["x"], f["y"], f["z"])
    if msg_type in SESSION_TYPES:
        return p_session(f["session_id"], f["counter"])
    if msg_type in (ESTOP, GET_STATE):
        return b""
    return {INFO: p_info, JOINT_STATE: p_joint_state, ACK: p_ack, NACK: p_nack}[msg_type](f)
