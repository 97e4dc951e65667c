"""Every message type at its edges (issue 16): payload sizes at and one byte past every layout
(docs/protocol.md section 4, transcribed by hand below and in tests/conformance/spec_codec.py),
every reserved bit and field set one at a time (NACK RESERVED_BITS with its offset), every enum
one past its last value (BAD_VALUE), joint counts at 1, MAX_JOINTS and one past, and pack/unpack
compared byte for byte with the spec's encoder, for every type, with Hypothesis over the fields.

These are the tests scripts/mutation.sh runs against dhlearn/protocol/messages.py and the
generated layouts it re-exports (dhlearn/protocol/_generated.py).
"""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conformance import spec_codec as spec  # tests/ is on sys.path
from dhlearn.protocol import _generated as g
from dhlearn.protocol.framing import Frame, FrameDecoder, decode_body
from dhlearn.protocol.messages import (
    MAX_JOINTS,
    ErrorCode,
    FaultFlags,
    Implementation,
    McuState,
    MessageError,
    StatusFlags,
    decode_message,
    encode_message,
)
from dhlearn.protocol.signing import Signer

KEY = bytes(range(0x20, 0x40))  # the spec's published test key

# spec section 4: msg_type -> (class name, fixed payload bytes, bytes per joint)
LAYOUT = {
    0x01: ("Hello", 5, 0), 0x02: ("Heartbeat", 8, 0), 0x03: ("Enable", 8, 0), 0x04: ("Disable", 8, 0),
    0x05: ("Estop", 0, 0), 0x06: ("Clear", 8, 0), 0x07: ("GetState", 0, 0), 0x08: ("EndSession", 8, 0),
    0x10: ("SetJointTargets", 10, 4), 0x11: ("SetGripper", 13, 0), 0x12: ("SetGoal", 20, 0),
    0x81: ("Info", 24, 0), 0x82: ("JointState", 24, 8), 0x83: ("Ack", 8, 0), 0x84: ("Nack", 6, 0),
}
SPEC_MAX_JOINTS = 28  # spec 4: joint arrays are at most 28 long (a JOINT_STATE of 28 fits MAX_PAYLOAD)
SESSION_TYPES = {0x02, 0x03, 0x04, 0x06, 0x08, 0x10, 0x11, 0x12}


def test_every_type_has_the_documented_layout():
    assert MAX_JOINTS == SPEC_MAX_JOINTS
    assert set(g.MESSAGE_CLASSES) == set(LAYOUT)
    for t, (name, fixed, per) in LAYOUT.items():
        cls = g.MESSAGE_CLASSES[t]
        assert (cls.__name__, int(cls.TYPE), cls.FIXED_LEN, cls.PER_JOINT, cls.SESSION) == (name, t, fixed, per,
                                                                                          t in SESSION_TYPES)
    assert g.HOST_TO_MCU == {t for t in LAYOUT if t < 0x80} and g.MCU_TO_HOST == {t for t in LAYOUT if t >= 0x80}
    assert g.SESSION_TYPES == SESSION_TYPES


# ----------------------------------------------------------------------------- example messages, from the spec


def _sample_fields(t: int, n: int = 6) -> dict:
    """Named fields of one message of type t, every field distinct and non-zero where allowed."""
    q = [0.5 * (i + 1) for i in range(n)]
    if t == 0x01:
        return dict(limits_hash=0x138ED6CB, n_joints=6)
    if t == 0x10:
        return dict(session_id=0x5EC01D01, counter=0x01020304, flags=1, positions=q)
    if t == 0x11:
        return dict(session_id=0x5EC01D01, counter=9, opening=0.015625)
    if t == 0x12:
        return dict(session_id=0x5EC01D01, counter=9, x=0.25, y=-0.125, z=0.5)
    if t in SESSION_TYPES:
        return dict(session_id=0xFEDCBA98, counter=0x7FFFFFFF)
    if t in (0x05, 0x07):
        return {}
    if t == 0x81:
        return dict(protocol_version=2, fw_major=1, fw_minor=2, fw_patch=3, n_joints=6, hello_ok=1, max_frame=281,
                    limits_hash=0xDEADBEEF, servo_rate_hz=1000, state_rate_hz=100, watchdog_ms=250, flags=3,
                    implementation=3, session_id=0xA1B2C3D4)
    if t == 0x82:
        return dict(t_us=0xC0FFEE11, last_target_counter=77, last_rx_seq=0xBEEF, faults=3, rx_dropped=0x1234, state=3,
                    status=0x3F, gripper=0.03125, positions=q, velocities=[-v for v in q])
    if t == 0x83:
        return dict(seq=0xABCD, msg_type=0x10, state=1, counter=0x11223344)
    return dict(seq=0xABCD, msg_type=0x10, code=4, detail=5)


def _msg(t: int, f: dict):
    cls = g.MESSAGE_CLASSES[t]
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in f.items()}
    if t == 0x81:
        kw["implementation"] = Implementation(kw["implementation"])
    if t == 0x82:
        kw.update(faults=FaultFlags(kw["faults"]), state=McuState(kw["state"]), status=StatusFlags(kw["status"]))
    if t == 0x83:
        kw["state"] = McuState(kw["state"])
    return cls(**kw)


@pytest.mark.parametrize("t", sorted(LAYOUT), ids=lambda t: LAYOUT[t][0])
def test_pack_is_the_spec_payload_and_unpack_gives_every_field_back(t):
    f = _sample_fields(t)
    payload = spec.payload_from_fields(t, f)
    msg = _msg(t, f)
    assert msg.pack() == payload
    back = g.MESSAGE_CLASSES[t].unpack(payload)
    assert back == msg
    for k, v in f.items():
        got = getattr(back, k)
        assert (list(got) if isinstance(got, tuple) else got) == v, k


@pytest.mark.parametrize("t", sorted(LAYOUT), ids=lambda t: LAYOUT[t][0])
def test_encode_and_decode_message_are_the_spec_frame(t):
    f = _sample_fields(t)
    payload = spec.payload_from_fields(t, f)
    msg = _msg(t, f)
    assert encode_message(msg, 0x1234) == spec.frame(t, 0x1234, payload)
    signed = encode_message(msg, 0x1234, signer=Signer(KEY), timestamp=0x123456789A)
    assert signed == spec.frame(t, 0x1234, payload, key=KEY, timestamp=0x123456789A)
    for wire in (encode_message(msg, 0x1234), signed):
        (frame,) = FrameDecoder().feed(wire)
        assert decode_message(frame) == msg


# ----------------------------------------------------------------------------- sizes


@pytest.mark.parametrize("t", sorted(LAYOUT), ids=lambda t: LAYOUT[t][0])
def test_payload_one_byte_short_or_long_is_bad_length(t):
    name, fixed, per = LAYOUT[t]
    payload = spec.payload_from_fields(t, _sample_fields(t))
    cls = g.MESSAGE_CLASSES[t]
    for bad in ([payload[:-1]] if payload else []) + [payload + b"\x00"]:
        with pytest.raises(MessageError) as e:
            cls.unpack(bad)
        assert e.value.code == ErrorCode.BAD_LENGTH and e.value.detail == 0
        if per:
            n = bad[9] if t == 0x10 else bad[16]
            assert str(e.value) == f"{name} payload is {len(bad)} bytes, expected {fixed + per * n} for n = {n}"
        else:
            assert str(e.value) == f"{name} payload is {len(bad)} bytes, expected {fixed}"


@pytest.mark.parametrize("t", [0x10, 0x82], ids=["SetJointTargets", "JointState"])
def test_joint_array_payloads_shorter_than_the_fixed_part(t):
    name, fixed, _ = LAYOUT[t]
    cls = g.MESSAGE_CLASSES[t]
    for k in (0, fixed - 1):
        with pytest.raises(MessageError) as e:
            cls.unpack(bytes(k))
        assert e.value.code == ErrorCode.BAD_LENGTH
        assert str(e.value) == f"{name} payload is {k} bytes, expected >= {fixed}"
    # exactly the fixed part with n = 0: a layout that fits (0 joints), refused by pack only
    assert cls.unpack(bytes(fixed)).positions == ()


@pytest.mark.parametrize("n", [1, 2, SPEC_MAX_JOINTS])
@pytest.mark.parametrize("t", [0x10, 0x82], ids=["SetJointTargets", "JointState"])
def test_joint_counts_at_the_bounds(t, n):
    f = _sample_fields(t, n)
    payload = spec.payload_from_fields(t, f)
    assert len(payload) == LAYOUT[t][1] + LAYOUT[t][2] * n
    msg = _msg(t, f)
    assert msg.pack() == payload
    back = g.MESSAGE_CLASSES[t].unpack(payload)
    assert back == msg and back.positions == tuple(f["positions"])
    if t == 0x82:
        assert back.velocities == tuple(f["velocities"]) and back.n_joints == n
        assert back.q.dtype.name == "float64" and back.q.tolist() == f["positions"]
        assert back.qd.dtype.name == "float64" and back.qd.tolist() == f["velocities"]
        assert len(spec.frame(t, 0, payload, key=KEY)) <= g.MAX_FRAME


@pytest.mark.parametrize("n", [0, SPEC_MAX_JOINTS + 1])
def test_joint_counts_past_the_bounds_are_refused_by_pack(n):
    q = tuple(float(i) for i in range(n))
    with pytest.raises(ValueError) as e:
        g.SetJointTargets(session_id=1, counter=1, flags=0, positions=q).pack()
    assert str(e.value) == f"SetJointTargets needs 1..28 joints, got {n}"
    with pytest.raises(ValueError) as e:
        g.JointState(t_us=0, last_target_counter=0, last_rx_seq=0, faults=FaultFlags(0), rx_dropped=0,
                     state=McuState.DISABLED, status=StatusFlags(0), gripper=0.0, positions=q, velocities=q).pack()
    assert str(e.value) == f"JointState needs 1..28 joints, got {n}"


def test_joint_state_with_velocities_of_another_length_is_refused():
    with pytest.raises(ValueError) as e:
        g.JointState(t_us=0, last_target_counter=0, last_rx_seq=0, faults=FaultFlags(0), rx_dropped=0,
                     state=McuState.DISABLED, status=StatusFlags(0), gripper=0.0, positions=(1.0, 2.0),
                     velocities=(1.0,)).pack()
    assert str(e.value) == "JointState: velocities has 1 values, positions has 2"


# ----------------------------------------------------------------------------- reserved bits, enum values

# (type, payload offset, allowed bits of that byte (None: the field must be 0), size in bytes)
RESERVED = [
    (0x10, 8, 0x01, 1, "SetJointTargets.flags"),
    (0x11, 8, None, 1, "SetGripper.flags"),
    (0x81, 18, 0x03, 1, "Info.flags"),
    (0x82, 10, 0x07, 2, "JointState.faults"),  # WATCHDOG, ESTOP, RESTART (docs/protocol.md, FaultFlags)
    (0x82, 15, 0x3F, 1, "JointState.status"),
    (0x82, 17, None, 1, "JointState.reserved"),
    (0x82, 18, None, 2, "JointState.reserved2"),
    (0x84, 5, None, 1, "Nack.reserved"),
]


@pytest.mark.parametrize("t, off, allowed, size, field", RESERVED, ids=[r[4] for r in RESERVED])
def test_each_reserved_bit_alone_is_refused_with_its_offset(t, off, allowed, size, field):
    f = _sample_fields(t)
    base = bytearray(spec.payload_from_fields(t, f))
    cls = g.MESSAGE_CLASSES[t]
    fmt = "<B" if size == 1 else "<H"
    for bit in range(8 * size):
        value = 1 << bit
        p = bytearray(base)
        struct.pack_into(fmt, p, off, value)
        if allowed is not None and value & allowed:
            cls.unpack(bytes(p))  # a defined bit: accepted
            continue
        with pytest.raises(MessageError) as e:
            cls.unpack(bytes(p))
        assert e.value.code == ErrorCode.RESERVED_BITS and e.value.detail == off, (field, bit)
        if allowed is None:
            assert str(e.value) == f"{field} (offset {off}) must be zero"
        else:
            assert str(e.value) == f"{field} (offset {off}) has reserved bits set: {value:#04x}"


# (type, payload offset, the last defined value, field name, enum name)
ENUMS = [
    (0x81, 19, 3, "Info.implementation", "Implementation"),
    (0x82, 14, 3, "JointState.state", "McuState"),
    (0x83, 3, 3, "Ack.state", "McuState"),
]


@pytest.mark.parametrize("t, off, last, field, enum", ENUMS, ids=[e[3] for e in ENUMS])
def test_enum_values_up_to_the_last_are_accepted_and_one_past_is_bad_value(t, off, last, field, enum):
    base = bytearray(spec.payload_from_fields(t, _sample_fields(t)))
    cls = g.MESSAGE_CLASSES[t]
    for v in range(last + 1):
        base[off] = v
        assert int(getattr(cls.unpack(bytes(base)), field.split(".")[1])) == v
    for v in (last + 1, 0xFF):
        base[off] = v
        with pytest.raises(MessageError) as e:
            cls.unpack(bytes(base))
        assert e.value.code == ErrorCode.BAD_VALUE and e.value.detail == off
        assert str(e.value) == f"{field} (offset {off}) = {v} is not a {enum}"


def test_the_first_failing_check_of_a_joint_state_is_reported_in_payload_order():
    p = bytearray(spec.payload_from_fields(0x82, _sample_fields(0x82)))
    p[10], p[14], p[15], p[17] = 0x08, 9, 0x40, 1
    offsets = []
    for off in (10, 14, 15, 17):
        with pytest.raises(MessageError) as e:
            g.JointState.unpack(bytes(p))
        offsets.append(e.value.detail)
        p[off] = 0  # fix it: the next one is reported
    assert offsets == [10, 14, 15, 17]


# ----------------------------------------------------------------------------- Hypothesis over the fields

u32 = st.integers(0, 0xFFFFFFFF)
u16 = st.integers(0, 0xFFFF)
u8 = st.integers(0, 0xFF)
f32 = st.floats(width=32, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(sid=u32, counter=u32, flags=st.sampled_from([0, 1]), q=st.lists(f32, min_size=1, max_size=SPEC_MAX_JOINTS),
       seq=u16)
def test_set_joint_targets_round_trip_through_the_spec(sid, counter, flags, q, seq):
    payload = spec.p_targets(sid, counter, q, flags)
    msg = g.SetJointTargets.unpack(payload)
    assert (msg.session_id, msg.counter, msg.flags, list(msg.positions)) == (sid, counter, flags, q)
    assert msg.pack() == payload and encode_message(msg, seq) == spec.frame(0x10, seq, payload)


@settings(max_examples=40, deadline=None)
@given(fields=st.fixed_dictionaries(dict(
    t_us=u32, last_target_counter=u32, last_rx_seq=u16, faults=st.integers(0, 7), rx_dropped=u16,
    state=st.integers(0, 3), status=st.integers(0, 0x3F), gripper=f32)), n=st.integers(1, SPEC_MAX_JOINTS),
    data=st.data())
def test_joint_state_round_trips_through_the_spec(fields, n, data):
    f = dict(fields, positions=data.draw(st.lists(f32, min_size=n, max_size=n)),
             velocities=data.draw(st.lists(f32, min_size=n, max_size=n)))
    payload = spec.p_joint_state(f)
    msg = g.JointState.unpack(payload)
    for k, v in f.items():
        got = getattr(msg, k)
        assert (list(got) if isinstance(got, tuple) else got) == v, k
    assert msg.pack() == payload


@settings(max_examples=40, deadline=None)
@given(v=st.lists(u8, min_size=6, max_size=6), mf=u16, h=u32, rates=st.lists(u16, min_size=3, max_size=3),
       flags=st.integers(0, 3), impl=st.integers(0, 3), sid=u32)
def test_info_round_trips_through_the_spec(v, mf, h, rates, flags, impl, sid):
    f = dict(protocol_version=v[0], fw_major=v[1], fw_minor=v[2], fw_patch=v[3], n_joints=v[4], hello_ok=v[5],
             max_frame=mf, limits_hash=h, servo_rate_hz=rates[0], state_rate_hz=rates[1], watchdog_ms=rates[2],
             flags=flags, implementation=impl, session_id=sid)
    payload = spec.p_info(f)
    msg = g.Info.unpack(payload)
    assert {k: int(getattr(msg, k)) for k in f} == f and msg.pack() == payload
    assert msg.fw_version == f"{v[1]}.{v[2]}.{v[3]}"


@settings(max_examples=30, deadline=None)
@given(sid=u32, counter=u32, opening=f32, xyz=st.lists(f32, min_size=3, max_size=3), h=u32, n=u8,
       seq=u16, t=u8, state=st.integers(0, 3), code=u8, detail=u8)
def test_small_messages_round_trip_through_the_spec(sid, counter, opening, xyz, h, n, seq, t, state, code, detail):
    cases = [
        (g.Hello, spec.p_hello(h, n), dict(limits_hash=h, n_joints=n)),
        (g.SetGripper, spec.p_gripper(sid, counter, opening), dict(session_id=sid, counter=counter, opening=opening)),
        (g.SetGoal, spec.p_goal(sid, counter, *xyz), dict(session_id=sid, counter=counter, x=xyz[0], y=xyz[1], z=xyz[2])),
        (g.Ack, struct.pack("<HBBI", seq, t, state, counter), dict(seq=seq, msg_type=t, state=state, counter=counter)),
        (g.Nack, struct.pack("<HBBBB", seq, t, code, detail, 0), dict(seq=seq, msg_type=t, code=code, detail=detail)),
    ] + [(g.MESSAGE_CLASSES[k], spec.p_session(sid, counter), dict(session_id=sid, counter=counter))
         for k in (0x02, 0x03, 0x04, 0x06, 0x08)]
    for cls, payload, f in cases:
        msg = cls.unpack(payload)
        assert {k: getattr(msg, k) for k in f} == f, cls.__name__
        assert msg.pack() == payload, cls.__name__


def test_nack_names_its_code():
    assert g.Nack(seq=0, msg_type=1, code=4, detail=0).error == "OUT_OF_RANGE"
    assert g.Nack(seq=0, msg_type=1, code=200, detail=0).error == "error 200"


# ----------------------------------------------------------------------------- decode_message's own checks


@pytest.mark.parametrize("t", [0x00, 0x09, 0x13, 0x80, 0x85, 0xFF])
def test_unknown_types_are_unknown_type_and_named_in_hex(t):
    with pytest.raises(MessageError) as e:
        decode_message(Frame(2, t, 0, b""))
    assert e.value.code == ErrorCode.UNKNOWN_TYPE and str(e.value) == f"unknown message type 0x{t:02x}"


@pytest.mark.parametrize("t", sorted(LAYOUT), ids=lambda t: LAYOUT[t][0])
def test_a_frame_whose_size_does_not_fit_its_length_field_is_bad_length(t):
    # CRC good, length field one off: decode_body gives layout_ok False; decode_message refuses it
    payload = spec.payload_from_fields(t, _sample_fields(t))
    f = decode_body(spec.body(t, 1, payload, length=len(payload) + 1))
    assert not f.layout_ok
    with pytest.raises(MessageError) as e:
        decode_message(f)
    assert e.value.code == ErrorCode.BAD_LENGTH
    assert str(e.value) == f"frame size does not match its length field ({LAYOUT[t][0]})"
    # layout_ok decides, not the payload: the same payload in a layout_ok frame decodes
    assert decode_message(Frame(2, t, 1, payload)) == g.MESSAGE_CLASSES[t].unpack(payload)
