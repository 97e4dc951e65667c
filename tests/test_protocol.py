"""The wire protocol: CRC, COBS, frames, messages (docs/protocol.md). Pure bytes; no I/O.

Budget: about 5 s (hypothesis with modest example counts)."""

from __future__ import annotations

import math
import random
import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dhlearn.protocol import cobs
from dhlearn.protocol.crc import CRC32_CHECK, crc32, crc32_reference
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
    MAX_JOINTS,
    Ack,
    Clear,
    Disable,
    Enable,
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
    assert (f.version, f.msg_type, f.seq, f.payload) == (1, msg_type, seq, payload)
    assert dec.stats.corrupted == 0


def test_max_frame_is_the_worst_case():
    # a full payload whose body has no zero at all: COBS adds its most, the frame is MAX_FRAME
    payload = b"\xaa" * MAX_PAYLOAD
    for seq in range(0x0101, 0x2000):
        body = encode_body(0x10, seq, payload)
        if 0 not in body:
            break
    else:  # pragma: no cover
        pytest.fail("no zero-free body found")
    wire = encode_frame(0x10, seq, payload)
    assert len(body) == MAX_BODY == 264
    assert len(wire) == MAX_FRAME == 267 and len(wire) - 1 == MAX_ENCODED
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
    with pytest.raises(FrameError) as e:
        decode_body(body[:4] + b"\x09" + body[5:])  # length byte says 9, there are 3
    assert e.value.kind == "length"
    bad = bytearray(body)
    bad[6] ^= 0x01
    with pytest.raises(FrameError) as e:
        decode_body(bytes(bad))
    assert e.value.kind == "crc"
    with pytest.raises(ValueError):
        encode_body(0x02, 0, b"x" * (MAX_PAYLOAD + 1))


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
        wire = encode_message(SetJointTargets(q), i)
        assert dec.feed(_corrupt(rng, wire) + b"\x00") == []
    assert dec.stats.frames_ok == 0
    assert dec.stats.corrupted >= n  # each corrupted frame counted (a split one may count twice)
    # and after all that, a good frame still comes through
    assert len(dec.feed(encode_message(Heartbeat(), 1))) == 1


def test_garbage_between_frames_costs_nothing_when_delimited():
    rng = random.Random(7)
    dec = FrameDecoder()
    wires = [encode_message(SetJointTargets((0.1 * i,) * 6), i) for i in range(200)]
    stream = bytearray()
    for w in wires:
        stream += bytes(rng.randrange(1, 256) for _ in range(rng.randrange(0, 40))) + b"\x00" + w
    frames = []
    for k in range(0, len(stream), 37):  # arbitrary chunking
        frames += dec.feed(stream[k : k + 37])
    assert [f.seq for f in frames] == list(range(200))


# ----------------------------------------------------------------------------- messages

MESSAGES = st.one_of(
    st.builds(Hello, st.integers(0, 2**32 - 1), u8),
    st.builds(Heartbeat), st.builds(Enable), st.builds(Disable), st.builds(Estop), st.builds(Clear),
    st.builds(GetState),
    st.builds(SetJointTargets, st.lists(f32, min_size=1, max_size=MAX_JOINTS).map(tuple), u8),
    st.builds(SetGripper, f32, u8),
    st.builds(Info, u8, u8, u8, u8, u8, u8, u16, st.integers(0, 2**32 - 1), u16, u16, u16, u16),
    st.integers(1, MAX_JOINTS).flatmap(
        lambda n: st.builds(
            JointState, st.integers(0, 2**32 - 1), u16, u16,
            st.sampled_from([FaultFlags.NONE, FaultFlags.WATCHDOG, FaultFlags.WATCHDOG | FaultFlags.ESTOP]),
            u16, st.sampled_from(list(McuState)),
            st.sampled_from([StatusFlags.NONE, StatusFlags.HANDSHAKEN | StatusFlags.MOVING]), f32,
            st.lists(f32, min_size=n, max_size=n).map(tuple), st.lists(f32, min_size=n, max_size=n).map(tuple),
        )
    ),
    st.builds(Ack, u16, u8, u8),
    st.builds(Nack, u16, u8, u8, u8, u8),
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
    msg = SetJointTargets((math.nan, math.inf, -math.inf, 0.0, 1.0, 2.0))
    (frame,) = FrameDecoder().feed(encode_message(msg, 3))
    got = decode_message(frame)
    assert math.isnan(got.positions[0]) and got.positions[1:3] == (math.inf, -math.inf)


def test_payload_sizes_are_the_documented_ones():
    assert len(Hello(1, 6).pack()) == 5
    assert len(SetJointTargets((0.0,) * 6).pack()) == 2 + 24
    assert len(SetGripper(0.01).pack()) == 5
    assert len(Info(1, 0, 1, 0, 6, 1, 267, 5, 1000, 100, 250).pack()) == 20
    js = JointState(0, 0, 0, FaultFlags.NONE, 0, McuState.DISABLED, StatusFlags.NONE, 0.0, (0.0,) * 6, (0.0,) * 6)
    assert len(js.pack()) == 20 + 8 * 6
    assert len(Ack(1, 2, 3).pack()) == 4 and len(Nack(1, 2, 3).pack()) == 6
    assert MAX_JOINTS == 29 and len(JointState(
        0, 0, 0, FaultFlags.NONE, 0, McuState.DISABLED, StatusFlags.NONE, 0.0, (0.0,) * 29, (0.0,) * 29
    ).pack()) <= MAX_PAYLOAD


def test_worked_examples_in_the_spec():
    # the byte-exact examples printed in docs/protocol.md, section "Worked examples"
    assert encode_message(Hello(0x138ED6CB, 6), 0).hex(" ") == "03 01 01 01 0b 05 cb d6 8e 13 06 1a 6b 23 b5 00"
    assert encode_message(SetJointTargets((0.0, -0.5, -0.3, 0.0, -0.9, 0.0)), 1).hex(" ") == (
        "04 01 10 01 02 1a 02 06 01 01 01 01 01 01 06 bf 9a 99 99 be 01 01 01 05 66 66 66 bf "
        "01 01 01 05 fc 8f 88 8d 00"
    )
    assert encode_message(Ack(1, 3, 1), 7).hex(" ") == "04 01 83 07 03 04 01 07 03 01 aa 1e 77 f8 00"
    # the same first frame built by hand from the spec's tables: header, payload, CRC, COBS
    body = struct.pack("<BBHB", 1, MsgType.HELLO, 0, 5) + struct.pack("<IB", 0x138ED6CB, 6)
    body += struct.pack("<I", zlib.crc32(body))
    assert wikipedia_cobs_encode(body) + b"\x00" == encode_message(Hello(0x138ED6CB, 6), 0)


@pytest.mark.parametrize(
    "msg_type, payload, code",
    [
        (0x7E, b"", ErrorCode.UNKNOWN_TYPE),
        (MsgType.HELLO, b"\x00" * 4, ErrorCode.BAD_LENGTH),
        (MsgType.ENABLE, b"\x00", ErrorCode.BAD_LENGTH),
        (MsgType.SET_JOINT_TARGETS, b"\x00\x06" + b"\x00" * 20, ErrorCode.BAD_LENGTH),
        (MsgType.SET_JOINT_TARGETS, b"\x00", ErrorCode.BAD_LENGTH),
        (MsgType.JOINT_STATE, b"\x00" * 19, ErrorCode.BAD_LENGTH),
    ],
)
def test_decode_message_errors(msg_type, payload, code):
    (frame,) = FrameDecoder().feed(encode_frame(int(msg_type), 0, payload))
    with pytest.raises(MessageError) as e:
        decode_message(frame)
    assert e.value.code == code


# ----------------------------------------------------------------------------- v2 schema, generated files, vectors

import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
from pathlib import Path  # noqa: E402

from conformance import spec_codec as spec  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
VECTORS = json.loads((ROOT / "tests" / "vectors" / "protocol_v2.json").read_text())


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
        "int main(void) { static uint8_t buf[DHL_MAX_PAYLOAD]; " + "\n".join(blocks) + " return 0; }\n"
    )
    c = tmp_path / "t.c"
    c.write_text(src)
    exe = tmp_path / "t"
    subprocess.run([gcc, "-std=c11", "-Wall", "-Wextra", "-Wpedantic", "-Wconversion", "-Werror",
                    "-I", str(ROOT / "firmware" / "generated"), str(c), "-o", str(exe)], check=True, timeout=60)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True, timeout=10).stdout.split("\n")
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
