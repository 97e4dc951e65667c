"""The wire protocol: CRC, COBS, frames, messages (docs/protocol.md). Pure bytes; no I/O.

Budget: about 5 s (hypothesis with modest example counts)."""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import random
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dhlearn.protocol import cobs
from dhlearn.protocol.crc import CRC32_CHECK, crc32, crc32_reference
from dhlearn.protocol.signing import Signer
from dhlearn.protocol.framing import (
    MAX_BODY,
    MAX_ENCODED,
    MAX_FRAME,
    MAX_PAYLOAD,
    FrameDecoder,
    FrameError,
    decode_body,
    encode_body,
    encode_frame,
)
from dhlearn.protocol.messages import (
    ACK_REQUESTED,
    MAX_JOINTS,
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
    JointState,
    McuState,
    MessageError,
    MsgType,
    Nack,
    SetGripper,
    SetJointTargets,
    StatusFlags,
    decode_message,
    encode_message,
)

from conformance import spec_codec as spec  # noqa: E402  (tests/ is on sys.path)

ROOT = Path(__file__).resolve().parent.parent
VECTORS = json.loads((ROOT / "tests" / "vectors" / "protocol_v2.json").read_text())
KEY = bytes(range(1, 33))  # a test key
EXAMPLES = 150  # hypothesis examples per property: enough to hit the edges, keeps the file fast

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
u16 = st.integers(0, 0xFFFF)
u8 = st.integers(0, 0xFF)


def wikipedia_cobs_encode(data: bytes) -> bytes:
    """A byte-at-a-time port of the C encoder on Wikipedia's COBS page: an independent reference."""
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
    else:  # a full block ended the data: the C code writes the final code outside the length
        pass
    return bytes(out)


# ----------------------------------------------------------------------------- CRC


def test_crc32_check_value():
    assert crc32(b"123456789") == CRC32_CHECK == 0xCBF43926
    assert crc32_reference(b"123456789") == CRC32_CHECK


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.binary(max_size=300))
def test_crc32_matches_table_reference(data):
    assert crc32(data) == crc32_reference(data) == zlib.crc32(data)


# ----------------------------------------------------------------------------- COBS


@pytest.mark.parametrize(
    "data, encoded",
    [  # the examples on Wikipedia's COBS page
        (b"\x00", "01 01"),
        (b"\x00\x00", "01 01 01"),
        (b"\x00\x11\x00", "01 02 11 01"),
        (b"\x11\x22\x00\x33", "03 11 22 02 33"),
        (b"\x11\x22\x33\x44", "05 11 22 33 44"),
        (b"\x11\x00\x00\x00", "02 11 01 01 01"),
    ],
)
def test_cobs_known_vectors(data, encoded):
    assert cobs.encode(data).hex(" ") == encoded
    assert cobs.decode(bytes.fromhex(encoded)) == data


def test_cobs_long_run_vectors():
    run254 = bytes(range(1, 255))  # 254 non-zero bytes
    assert cobs.encode(run254) == b"\xff" + run254
    assert cobs.encode(b"\x00" + run254) == b"\x01\xff" + run254
    assert cobs.encode(run254 + b"\xff") == b"\xff" + run254 + b"\x02\xff"
    assert cobs.encode(run254 + b"\x00") == b"\xff" + run254 + b"\x01\x01"
    # a non-canonical trailing empty group after a full block decodes the same
    assert cobs.decode(b"\xff" + run254 + b"\x01") == run254


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.binary(max_size=1200))
def test_cobs_round_trip_and_bounds(data):
    enc = cobs.encode(data)
    assert 0 not in enc
    assert len(enc) <= cobs.max_encoded_len(len(data))
    assert enc == wikipedia_cobs_encode(data)
    assert cobs.decode(enc) == data


@pytest.mark.parametrize("n", [1, 253, 254, 255, 508, 509, MAX_BODY])
def test_cobs_worst_case_stuffing(n):
    data = bytes((i % 255) + 1 for i in range(n))  # no zeros: the most overhead
    enc = cobs.encode(data)
    assert len(enc) == cobs.max_encoded_len(n) == n + math.ceil(n / 254)
    assert cobs.decode(enc) == data


@pytest.mark.parametrize("block", [b"", b"\x05\x01\x02", b"\x03\x01\x00", b"\xff\x01"])
def test_cobs_rejects_bad_blocks(block):
    with pytest.raises(cobs.CobsError):
        cobs.decode(block)


# ----------------------------------------------------------------------------- frames


@settings(max_examples=EXAMPLES, deadline=None)
@given(u8, u16, st.binary(max_size=MAX_PAYLOAD), st.data())
def test_frame_round_trip_any_chunking(msg_type, seq, payload, data):
    wire = encode_frame(msg_type, seq, payload)
    assert len(wire) <= MAX_FRAME and wire[-1] == 0 and 0 not in wire[:-1]
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=6)))
    dec = FrameDecoder()
    frames = []
    prev = 0
    for c in cuts + [len(wire)]:
        frames += dec.feed(wire[prev:c])
        prev = c
    assert len(frames) == 1
    f = frames[0]
    assert (f.version, f.msg_type, f.seq, f.payload, f.layout_ok, f.signed) == (2, msg_type, seq, payload, True, False)
    assert dec.stats.corrupted == 0


@settings(max_examples=EXAMPLES, deadline=None)
@given(u8, u16, st.binary(max_size=MAX_PAYLOAD), st.integers(0, 2**48 - 1))
def test_signed_frame_round_trip_and_mac(msg_type, seq, payload, ts):
    signer = Signer(KEY)
    wire = encode_frame(msg_type, seq, payload, signer=signer, timestamp=ts)
    assert len(wire) <= MAX_FRAME
    (f,) = FrameDecoder().feed(wire)
    assert (f.msg_type, f.seq, f.payload, f.timestamp, f.signed) == (msg_type, seq, payload, ts, True)
    assert signer.verify(f.signed_data, f.mac)
    assert not Signer(bytes(32)).verify(f.signed_data, f.mac)  # another key
    mac = hmac.new(KEY, f.signed_data, hashlib.sha256).digest()[:8]  # the spec's MAC, written out
    assert f.mac == mac


def test_max_frame_is_the_worst_case():
    # a full signed payload whose body has no zero at all: COBS adds its most, the frame is MAX_FRAME
    payload = b"\xaa" * MAX_PAYLOAD
    signer = Signer(KEY)
    for seq in range(0x0101, 0x4000):
        body = encode_body(0x10, seq, payload, signer=signer, timestamp=0xAAAAAAAAAAAA)
        if 0 not in body:
            break
    else:  # pragma: no cover
        pytest.fail("no zero-free body found")
    wire = encode_frame(0x10, seq, payload, signer=signer, timestamp=0xAAAAAAAAAAAA)
    assert len(body) == MAX_BODY == 278
    assert len(wire) == MAX_FRAME == 281 and len(wire) - 1 == MAX_ENCODED
    assert len(encode_body(0x10, 1, payload)) == MAX_BODY - 14  # unsigned
    dec = FrameDecoder()
    assert [f.payload for f in dec.feed(wire)] == [payload]


def test_oversize_run_is_discarded_and_decoder_resyncs():
    good = encode_frame(0x02, 5, b"")
    dec = FrameDecoder()
    assert dec.feed(b"\x07" * (MAX_ENCODED + 1)) == []  # no delimiter in sight: dropped, bounded
    assert dec.stats.oversize == 1
    assert len(dec._buf) <= MAX_ENCODED
    assert dec.feed(b"\x07" * 5000) == []  # still the same oversize run: counted once
    assert dec.stats.oversize == 1
    frames = dec.feed(b"\x00" + good)  # the run ends at the next 0x00; the next frame is fine
    assert [f.seq for f in frames] == [5]
    assert dec.feed(b"\x09" * (MAX_ENCODED + 1) + b"\x00" + good)[0].seq == 5
    assert dec.stats.oversize == 2


def test_decode_body_errors():
    body = encode_body(0x02, 1, b"abc")
    assert decode_body(body).payload == b"abc"
    with pytest.raises(FrameError) as e:
        decode_body(body[:5])
    assert e.value.kind == "length"
    # the CRC covers the whole body and is checked first: a length byte changed in transit is a CRC error
    with pytest.raises(FrameError) as e:
        decode_body(body[:4] + b"\x09" + body[5:])
    assert e.value.kind == "crc"
    bad = bytearray(body)
    bad[6] ^= 0x01
    with pytest.raises(FrameError) as e:
        decode_body(bytes(bad))
    assert e.value.kind == "crc"
    # a CRC-good body whose length field does not fit: passed on, marked, for the e-stop rule
    odd = spec.body(0x02, 1, b"abc", length=9)
    f = decode_body(odd)
    assert (f.msg_type, f.layout_ok) == (0x02, False)
    with pytest.raises(MessageError) as me:
        decode_message(f)
    assert me.value.code == ErrorCode.BAD_LENGTH
    with pytest.raises(FrameError) as e:  # 6..8 bytes with a good CRC: only an ESTOP is honoured
        decode_body(spec.crc(b"\x02\x02") and b"\x02\x02" + spec.crc(b"\x02\x02"))
    assert e.value.kind == "length"
    with pytest.raises(ValueError):
        encode_body(0x02, 0, b"x" * (MAX_PAYLOAD + 1))


@pytest.mark.parametrize("vec", [v for v in VECTORS["raw_frames"] if v["expect"] == "estop"], ids=lambda v: v["name"])
def test_estop_rule_any_version_or_length(vec):
    (f,) = FrameDecoder().feed(bytes.fromhex(vec["wire_hex"]))
    assert f.msg_type == MsgType.ESTOP


@settings(max_examples=EXAMPLES, deadline=None)
@given(st.binary(max_size=3000))
def test_random_bytes_never_crash_the_decoder(data):
    dec = FrameDecoder()
    dec.feed(data)
    dec.feed(b"\x00")
    assert dec.stats.frames_ok == 0  # 32-bit CRC: a random block passes with p ~ 2**-32
    assert len(dec._buf) <= MAX_ENCODED


def _corrupt(rng: random.Random, wire: bytes) -> bytes:
    """A damaged copy of a frame's stuffed bytes (delimiter removed), always != the original."""
    enc = bytearray(wire[:-1])
    while True:
        out = bytearray(enc)
        kind = rng.randrange(6)
        if kind == 0:  # 1..4 bit flips
            for _ in range(rng.randint(1, 4)):
                i = rng.randrange(len(out))
                out[i] ^= 1 << rng.randrange(8)
        elif kind == 1:  # a byte replaced (possibly by 0x00: splits the frame)
            out[rng.randrange(len(out))] = rng.randrange(256)
        elif kind == 2:  # insertion
            out.insert(rng.randrange(len(out) + 1), rng.randrange(256))
        elif kind == 3:  # deletion
            del out[rng.randrange(len(out))]
        elif kind == 4:  # truncation
            out = out[: rng.randrange(len(out))]
        else:  # a burst of random bytes over a run
            i = rng.randrange(len(out))
            for k in range(i, min(len(out), i + rng.randint(2, 12))):
                out[k] = rng.randrange(256)
        if bytes(enc) not in bytes(out).split(b"\x00"):  # a 0x00 inserted at an end is not damage
            return bytes(out)


def test_corrupted_frames_are_never_accepted():
    rng = random.Random(1234)
    dec = FrameDecoder()
    n = 3000
    for i in range(n):
        q = tuple(rng.uniform(-3, 3) for _ in range(6))
        wire = encode_message(SetJointTargets(session_id=7, counter=i + 1, flags=0, positions=q), i)
        assert dec.feed(_corrupt(rng, wire) + b"\x00") == []
    assert dec.stats.frames_ok == 0
    assert dec.stats.corrupted >= n  # each corrupted frame counted (a split one may count twice)
    # and after all that, a good frame still comes through
    assert len(dec.feed(encode_message(Heartbeat(session_id=7, counter=9), 1))) == 1


def test_garbage_between_frames_costs_nothing_when_delimited():
    rng = random.Random(7)
    dec = FrameDecoder()
    wires = [encode_message(SetJointTargets(session_id=3, counter=i + 1, flags=0, positions=(0.1 * i,) * 6), i)
             for i in range(200)]
    stream = bytearray()
    for w in wires:
        stream += bytes(rng.randrange(1, 256) for _ in range(rng.randrange(0, 40))) + b"\x00" + w
    frames = []
    for k in range(0, len(stream), 37):  # arbitrary chunking
        frames += dec.feed(stream[k : k + 37])
    assert [f.seq for f in frames] == list(range(200))


# ----------------------------------------------------------------------------- messages

u32 = st.integers(0, 2**32 - 1)
SESSION_MSGS = [Heartbeat, Enable, Disable, Clear, EndSession]
MESSAGES = st.one_of(
    st.builds(Hello, limits_hash=u32, n_joints=u8),
    *[st.builds(c, session_id=u32, counter=u32) for c in SESSION_MSGS],
    st.builds(Estop), st.builds(GetState),
    st.builds(SetJointTargets, session_id=u32, counter=u32, flags=st.sampled_from([0, ACK_REQUESTED]),
              positions=st.lists(f32, min_size=1, max_size=MAX_JOINTS).map(tuple)),
    st.builds(SetGripper, session_id=u32, counter=u32, opening=f32),
    st.builds(Info, protocol_version=u8, fw_major=u8, fw_minor=u8, fw_patch=u8, n_joints=u8, hello_ok=u8,
              max_frame=u16, limits_hash=u32, servo_rate_hz=u16, state_rate_hz=u16, watchdog_ms=u16,
              flags=st.sampled_from([0, 1]), session_id=u32),
    st.integers(1, MAX_JOINTS).flatmap(
        lambda n: st.builds(
            JointState, t_us=u32, last_target_counter=u32, last_rx_seq=u16,
            faults=st.sampled_from([FaultFlags.NONE, FaultFlags.WATCHDOG, FaultFlags.WATCHDOG | FaultFlags.ESTOP]),
            rx_dropped=u16, state=st.sampled_from(list(McuState)),
            status=st.sampled_from([StatusFlags.NONE, StatusFlags.SESSION | StatusFlags.MOVING | StatusFlags.SIGNING]),
            gripper=f32, positions=st.lists(f32, min_size=n, max_size=n).map(tuple),
            velocities=st.lists(f32, min_size=n, max_size=n).map(tuple),
        )
    ),
    st.builds(Ack, seq=u16, msg_type=u8, state=st.sampled_from(list(McuState)), counter=u32),
    st.builds(Nack, seq=u16, msg_type=u8, code=u8, detail=u8),
)


@settings(max_examples=3 * EXAMPLES, deadline=None)
@given(MESSAGES, u16)
def test_message_round_trip(msg, seq):
    wire = encode_message(msg, seq)
    assert len(wire) <= MAX_FRAME
    (frame,) = FrameDecoder().feed(wire)
    assert frame.seq == seq and frame.msg_type == int(msg.TYPE)
    assert decode_message(frame) == msg


def test_nan_and_inf_travel_so_the_mcu_can_refuse_them():
    msg = SetJointTargets(session_id=1, counter=1, flags=0, positions=(math.nan, math.inf, -math.inf, 0.0, 1.0, 2.0))
    (frame,) = FrameDecoder().feed(encode_message(msg, 3))
    got = decode_message(frame)
    assert math.isnan(got.positions[0]) and got.positions[1:3] == (math.inf, -math.inf)


def test_payload_sizes_are_the_documented_ones():
    assert len(Hello(limits_hash=1, n_joints=6).pack()) == 5
    assert all(len(c(session_id=1, counter=2).pack()) == 8 for c in SESSION_MSGS)
    assert len(Estop().pack()) == len(GetState().pack()) == 0
    assert len(SetJointTargets(session_id=1, counter=2, flags=0, positions=(0.0,) * 6).pack()) == 10 + 24
    assert len(SetGripper(session_id=1, counter=2, opening=0.01).pack()) == 13
    assert len(Info(protocol_version=2, fw_major=0, fw_minor=2, fw_patch=0, n_joints=6, hello_ok=1, max_frame=281,
                    limits_hash=5, servo_rate_hz=1000, state_rate_hz=100, watchdog_ms=250, flags=0,
                    session_id=9).pack()) == 24

    def js(n: int) -> JointState:
        return JointState(t_us=0, last_target_counter=0, last_rx_seq=0, faults=FaultFlags.NONE, rx_dropped=0,
                          state=McuState.DISABLED, status=StatusFlags.NONE, gripper=0.0, positions=(0.0,) * n,
                          velocities=(0.0,) * n)

    assert len(js(6).pack()) == 24 + 8 * 6
    assert len(Ack(seq=1, msg_type=2, state=McuState.ENABLED, counter=3).pack()) == 8
    assert len(Nack(seq=1, msg_type=2, code=3, detail=0).pack()) == 6
    assert MAX_JOINTS == 28 and len(js(28).pack()) <= MAX_PAYLOAD < len(js(28).pack()) + 8
    with pytest.raises(ValueError):
        js(29).pack()


@pytest.mark.parametrize(
    "msg_type, payload, code",
    [
        (0x7E, b"", ErrorCode.UNKNOWN_TYPE),
        (MsgType.HELLO, b"\x00" * 4, ErrorCode.BAD_LENGTH),
        (MsgType.ENABLE, b"\x00", ErrorCode.BAD_LENGTH),
        (MsgType.ENABLE, b"", ErrorCode.BAD_LENGTH),  # a v1-style ENABLE carries no session
        (MsgType.SET_JOINT_TARGETS, b"\x00" * 8 + b"\x00\x06" + b"\x00" * 20, ErrorCode.BAD_LENGTH),
        (MsgType.SET_JOINT_TARGETS, b"\x00", ErrorCode.BAD_LENGTH),
        (MsgType.SET_JOINT_TARGETS, b"\x00" * 8 + b"\x02\x01" + b"\x00" * 4, ErrorCode.RESERVED_BITS),
        (MsgType.SET_GRIPPER, b"\x00" * 8 + b"\x01" + b"\x00" * 4, ErrorCode.RESERVED_BITS),
        (MsgType.JOINT_STATE, b"\x00" * 23, ErrorCode.BAD_LENGTH),
        (MsgType.JOINT_STATE, b"\x00" * 14 + b"\x07" + b"\x00" * 9, ErrorCode.BAD_VALUE),  # state 7
        (MsgType.NACK, b"\x00" * 5 + b"\x01", ErrorCode.RESERVED_BITS),
    ],
)
def test_decode_message_errors(msg_type, payload, code):
    (frame,) = FrameDecoder().feed(encode_frame(int(msg_type), 0, payload))
    with pytest.raises(MessageError) as e:
        decode_message(frame)
    assert e.value.code == code


# ----------------------------------------------------------------------------- v2 schema, generated files, vectors



def test_generated_files_are_fresh():
    from dhlearn.protocol.codegen import stale_files

    assert stale_files() == [], "run: python -m dhlearn.protocol.codegen"


def test_codegen_check_names_a_stale_file(tmp_path):
    # a copy of the tree's generated inputs with one table edited: --check must name it
    from dhlearn.protocol import codegen

    (tmp_path / "docs").mkdir()
    doc = (ROOT / codegen.OUT_DOC).read_text().replace("| `MAX_FRAME` | 281 |", "| `MAX_FRAME` | 267 |")
    (tmp_path / codegen.OUT_DOC).write_text(doc)
    assert codegen.OUT_DOC in codegen.stale_files(tmp_path)


@pytest.mark.parametrize("vec", VECTORS["frames"], ids=lambda v: v["name"])
def test_vectors_match_an_encoder_written_from_the_spec(vec):
    key = bytes.fromhex(VECTORS["test_key_hex"]) if vec["signed"] else None
    payload = spec.payload_from_fields(vec["msg_type"], vec["fields"])
    body = spec.body(vec["msg_type"], vec["seq"], payload, key=key, timestamp=vec.get("timestamp", 0))
    assert body.hex() == vec["body_hex"]
    assert spec.wire(body).hex() == vec["wire_hex"]
    assert wikipedia_cobs_encode(body) == cobs.encode(body) == bytes.fromhex(vec["wire_hex"])[:-1]


@pytest.mark.parametrize("vec", VECTORS["frames"], ids=lambda v: v["name"])
def test_vectors_decode_with_the_generated_classes(vec):
    from dhlearn.protocol import _generated as g

    b = bytes.fromhex(vec["body_hex"])
    n_sig = g.SIG_LEN if vec["signed"] else 0
    payload = b[g.HEADER_LEN : len(b) - g.CRC_LEN - n_sig]
    msg = g.MESSAGE_CLASSES[vec["msg_type"]].unpack(payload)
    for k, v in vec["fields"].items():
        got = getattr(msg, k)
        assert (list(got) if isinstance(got, tuple) else got) == v, k
    assert msg.pack() == payload


def test_vector_constants_are_the_documented_bounds():
    c = VECTORS["constants"]
    assert c["MAX_BODY"] == c["HEADER_LEN"] + c["MAX_PAYLOAD"] + c["SIG_LEN"] + c["CRC_LEN"] == 278
    assert c["MAX_ENCODED"] == c["MAX_BODY"] + math.ceil(c["MAX_BODY"] / 254) == spec.MAX_ENCODED
    assert c["MAX_FRAME"] == c["MAX_ENCODED"] + 1
    assert c["MAX_JOINTS"] == (c["MAX_PAYLOAD"] - 24) // 8 == 28
    biggest = next(v for v in VECTORS["frames"] if v["name"] == "joint_state_max")
    assert len(bytes.fromhex(biggest["wire_hex"])) <= c["MAX_FRAME"]


def test_limits_hash_is_computed_one_way_on_every_side():
    from dhlearn.config import load_robot_config
    from dhlearn.protocol.limits import limits_hash

    cfg = load_robot_config("paper6r")
    h = limits_hash(cfg.lower, cfg.upper, cfg.velocity)
    assert h == cfg.limits_hash() == 0x138ED6CB
    header = (ROOT / "firmware" / "generated" / "dhl_robot.h").read_text()
    assert f"#define DHL_ROBOT_LIMITS_HASH {h:#010x}u" in header
    # the spec's definition, written out: SHA-256 over n, then (lower, upper, velocity) per joint
    import hashlib

    vals = [6.0] + [x for j in cfg.joints for x in (j.lower, j.upper, j.velocity)]
    assert int.from_bytes(hashlib.sha256(struct.pack("<19d", *vals)).digest()[:4], "little") == h


def _c_fill(vec: dict) -> str:
    """C statements filling a dhl_<msg>_t named m from a vector's fields."""
    lines = []
    for k, v in vec["fields"].items():
        if isinstance(v, list):
            lines.append(f"m.n = {len(v)};")
            lines += [f"m.{k}[{i}] = {float(x)!r}f;" for i, x in enumerate(v)]
        elif isinstance(v, float):
            lines.append(f"m.{k} = {v!r}f;")
        else:
            lines.append(f"m.{k} = {v}u;")
    return " ".join(lines)


def test_c_header_packs_and_unpacks_the_vectors(tmp_path):
    """Compile (C11, -Wall -Wextra -Wconversion -Werror) a program that packs every vector's fields
    with firmware/generated/dhl_protocol.h and unpacks them again; its bytes must be the vectors'."""
    gcc = shutil.which("gcc") or shutil.which("cc")
    assert gcc, "a C compiler is needed to check the generated header (apt-get install gcc)"
    from dhlearn.protocol import _generated as g

    blocks = []
    for vec in VECTORS["frames"]:
        low = vec["msg_name"].lower()
        blocks.append(
            "{ dhl_%s_t m; memset(&m, 0, sizeof m); %s size_t n = dhl_%s_pack(&m, buf); dump(\"%s\", buf, n);"
            " dhl_%s_t r; uint8_t d; uint8_t e = dhl_%s_unpack(&r, buf, n, &d); if (e) return 10 + e; }"
            % (low, _c_fill(vec), low, vec["name"], low, low))
    src = (
        '#include <stdio.h>\n#include "dhl_protocol.h"\n#include "dhl_robot.h"\n'
        "static void dump(const char *name, const uint8_t *b, size_t n) { printf(\"%s \", name);"
        " for (size_t i = 0; i < n; i++) printf(\"%02x\", b[i]); printf(\"\\n\"); }\n"
        "int main(void) { static uint8_t buf[DHL_MAX_PAYLOAD]; " + "\n".join(blocks) +
        ' for (unsigned t = 0; t < 256; t++) printf("class %u %d %d\\n", t, dhl_is_host_type((uint8_t)t),'
        " dhl_is_session_type((uint8_t)t)); return 0; }\n"
    )
    c = tmp_path / "t.c"
    c.write_text(src)
    exe = tmp_path / "t"
    subprocess.run([gcc, "-std=c11", "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", "-Werror",
                    "-I", str(ROOT / "firmware" / "generated"), str(c), "-o", str(exe)], check=True, timeout=60)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True, timeout=10).stdout.split("\n")
    classes = {int(w[1]): (int(w[2]), int(w[3])) for w in (line.split() for line in out) if w and w[0] == "class"}
    assert classes == {t: (int(t in spec.HOST_TYPES), int(t in spec.SESSION_TYPES)) for t in range(256)}
    out = [line for line in out if not line.startswith("class ")]
    got = dict(line.split(" ") if " " in line else (line, "") for line in out if line)
    for vec in VECTORS["frames"]:
        b = bytes.fromhex(vec["body_hex"])
        n_sig = g.SIG_LEN if vec["signed"] else 0
        assert got[vec["name"]] == b[g.HEADER_LEN : len(b) - g.CRC_LEN - n_sig].hex(), vec["name"]


def test_worked_example_in_the_v2_spec():
    doc = (ROOT / "docs" / "protocol.md").read_text()
    b = spec.body(spec.HELLO, 0, spec.p_hello(0x138ED6CB, 6))
    assert f"body   02 01 00 00 05 | cb d6 8e 13 06 | {b[-4:].hex(' ')}" in doc
    assert f"wire   {spec.wire(b).hex(' ')}" in doc


@pytest.mark.parametrize("vec", VECTORS["frames"], ids=lambda v: v["name"])
def test_vectors_decode_with_the_package_framing(vec):
    (f,) = FrameDecoder().feed(bytes.fromhex(vec["wire_hex"]))
    assert (f.version, f.msg_type, f.seq, f.signed) == (2, vec["msg_type"], vec["seq"], vec["signed"])
    if vec["signed"]:
        assert f.timestamp == vec["timestamp"] and f.mac.hex() == vec["mac_hex"]
        assert Signer(bytes.fromhex(VECTORS["test_key_hex"])).verify(f.signed_data, f.mac)
    msg = decode_message(f)
    assert encode_message(msg, vec["seq"], **({"signer": Signer(bytes.fromhex(VECTORS["test_key_hex"])),
                                               "timestamp": vec["timestamp"]} if vec["signed"] else {})).hex() == vec["wire_hex"]


def test_key_files_are_checked_and_errors_name_the_file(tmp_path):
    from dhlearn.protocol.signing import KeyError_, TimestampClock, load_key

    good = tmp_path / "k"
    good.write_text(" ".join(bytes(range(32)).hex()[i : i + 8] for i in range(0, 64, 8)) + "\n")
    assert load_key(good) == bytes(range(32))
    for name, content, why in [("short", "abcd", "2 bytes"), ("text", "not a key", "hex digits only"),
                               ("long", "00" * 65, "65 bytes")]:
        p = tmp_path / name
        p.write_text(content)
        with pytest.raises(KeyError_) as e:
            load_key(p)
        assert str(p) in str(e.value) and why in str(e.value)
    with pytest.raises(KeyError_, match="cannot read"):
        load_key(tmp_path / "missing")
    clock = TimestampClock(clock=lambda: 1_700_000_000.0)  # a clock that stands still
    ts = [clock.next() for _ in range(5)]
    assert ts == sorted(set(ts)) and ts[0] == (1_700_000_000 - 1_420_070_400) * 100_000


def test_c_headers_compile_for_the_cortex_m4(tmp_path):
    """The firmware's target (QEMU mps2-an386, Cortex-M4F): C11, hard float, no double promotion."""
    gcc = shutil.which("arm-none-eabi-gcc")
    if gcc is None:
        pytest.skip("arm-none-eabi-gcc not installed (Debian package gcc-arm-none-eabi, which the firmware build needs)")
    src = tmp_path / "m4.c"
    src.write_text(
        '#include "dhl_protocol.h"\n#include "dhl_robot.h"\nuint8_t buf[DHL_MAX_PAYLOAD];\n'
        "int f(void) { dhl_joint_state_t s; uint8_t d; memset(&s, 0, sizeof s); s.n = DHL_ROBOT_N_JOINTS;\n"
        "  for (unsigned i = 0; i < DHL_ROBOT_N_JOINTS; i++) s.positions[i] = DHL_ROBOT_HOME[i];\n"
        "  size_t n = dhl_joint_state_pack(&s, buf);\n"
        "  return (int)dhl_joint_state_unpack(&s, buf, n, &d) + dhl_is_session_type(buf[0]); }\n")
    subprocess.run([gcc, "-std=c11", "-mcpu=cortex-m4", "-mthumb", "-mfloat-abi=hard", "-mfpu=fpv4-sp-d16", "-Wall",
                    "-Wextra", "-Wpedantic", "-Wconversion", "-Wdouble-promotion", "-Werror", "-O2", "-c",
                    "-I", str(ROOT / "firmware" / "generated"), str(src), "-o", str(tmp_path / "m4.o")],
                   check=True, timeout=60)
