"""Framing at its edges (issue 16): every bound of encode_body / decode_body / FrameDecoder tried
at the bound and one step past it, bodies compared byte for byte with the encoder written from
docs/protocol.md alone (tests/conformance/spec_codec.py), and every decoder counter checked.

Fast (pure bytes): these are the tests scripts/mutation.sh runs against dhlearn/protocol/framing.py.
"""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conformance import spec_codec as spec  # tests/ is on sys.path
from dhlearn.protocol import cobs
from dhlearn.protocol.framing import (
    MAX_ENCODED,
    MAX_FRAME,
    MAX_PAYLOAD,
    DecoderStats,
    Frame,
    FrameDecoder,
    FrameError,
    decode_body,
    encode_body,
    encode_frame,
)
from dhlearn.protocol.signing import TIMESTAMP_MAX, Signer

KEY = bytes(range(0x20, 0x40))  # the spec's published test key (tests/vectors/protocol_v2.json)
ESTOP = spec.ESTOP
HELLO = spec.HELLO
# spec 2: u8 version and type, u16 seq, u8 length, u48 timestamp (10 us units)
U8_MAX, U16_MAX, U48_MAX = 0xFF, 0xFFFF, (1 << 48) - 1
MIN_BODY_SPEC = 5 + 4  # header + CRC
MIN_ESTOP_BODY_SPEC = 2 + 4  # version, type, CRC


def test_timestamp_bound_is_u48():
    assert TIMESTAMP_MAX == U48_MAX


# ----------------------------------------------------------------------------- encode_body bounds


@pytest.mark.parametrize("msg_type", [0, 1, U8_MAX])
@pytest.mark.parametrize("version", [0, 2, U8_MAX])
def test_u8_fields_at_their_bounds_encode_as_the_spec(msg_type, version):
    assert encode_body(msg_type, 7, b"\x01\x02", version) == spec.body(msg_type, 7, b"\x01\x02", version=version)


@pytest.mark.parametrize("msg_type, version", [(-1, 2), (U8_MAX + 1, 2), (1, -1), (1, U8_MAX + 1)])
def test_u8_fields_one_past_their_bounds_raise_and_name_both(msg_type, version):
    with pytest.raises(ValueError) as e:
        encode_body(msg_type, 0, b"", version)
    assert str(e.value) == f"msg_type and version are u8, got {msg_type}, {version}"


def test_payload_at_max_encodes_and_one_past_raises():
    p = bytes(range(256))[:MAX_PAYLOAD]
    assert MAX_PAYLOAD == 255
    assert encode_body(HELLO, 1, p) == spec.body(HELLO, 1, p)
    with pytest.raises(ValueError) as e:
        encode_body(HELLO, 1, p + b"\x00")
    assert str(e.value) == "payload of 256 bytes exceeds MAX_PAYLOAD=255"


@pytest.mark.parametrize("seq, wire_seq", [(0, 0), (U16_MAX, U16_MAX), (U16_MAX + 1, 0), (0x1ABCD, 0xABCD)])
def test_seq_wraps_to_u16(seq, wire_seq):
    b = encode_body(HELLO, seq, b"")
    assert b == spec.body(HELLO, wire_seq, b"")
    assert b[2:4] == wire_seq.to_bytes(2, "little")


@pytest.mark.parametrize("ts", [0, 1, U48_MAX])
def test_signed_body_at_the_timestamp_bounds_is_the_spec_body(ts):
    b = encode_body(HELLO, 3, b"\xaa\x00", signer=Signer(KEY), timestamp=ts)
    assert b == spec.body(HELLO, 3, b"\xaa\x00", key=KEY, timestamp=ts)
    f = decode_body(b)
    assert f.timestamp == ts and f.signed and f.mac == b[-12:-4]
    assert f.signed_data == b[:-12]


@pytest.mark.parametrize("ts", [None, -1, U48_MAX + 1])
def test_signed_body_without_a_u48_timestamp_raises(ts):
    with pytest.raises(ValueError) as e:
        encode_body(HELLO, 3, b"", signer=Signer(KEY), timestamp=ts)
    assert str(e.value) == f"a signed frame needs a u48 timestamp, got {ts!r}"


def test_unsigned_body_ignores_a_timestamp():
    assert encode_body(HELLO, 3, b"x", timestamp=5) == spec.body(HELLO, 3, b"x")


def test_largest_frame_is_max_frame_bytes():
    # a payload of 255 non-zero bytes, signed: the longest body; COBS adds ceil(278/254) = 2 bytes
    p = b"\x01" * MAX_PAYLOAD
    w = encode_frame(HELLO, 0xFFFF, p, signer=Signer(KEY), timestamp=U48_MAX)
    b = spec.body(HELLO, 0xFFFF, p, key=KEY, timestamp=U48_MAX)
    assert w == spec.wire(b)
    assert w[-1] == 0 and 0 not in w[:-1]
    assert len(b) == 278 and len(w) <= MAX_FRAME == 281 and MAX_ENCODED == 280


@settings(max_examples=60, deadline=None)
@given(msg_type=st.integers(0, U8_MAX), seq=st.integers(0, 1 << 20), payload=st.binary(max_size=MAX_PAYLOAD),
       version=st.integers(0, U8_MAX), signed=st.booleans(), ts=st.integers(0, U48_MAX))
def test_encode_is_the_spec_encoder_and_decodes_back(msg_type, seq, payload, version, signed, ts):
    kw = dict(signer=Signer(KEY), timestamp=ts) if signed else {}
    b = encode_body(msg_type, seq, payload, version, **kw)
    assert b == spec.body(msg_type, seq, payload, version=version, **(dict(key=KEY, timestamp=ts) if signed else {}))
    assert encode_frame(msg_type, seq, payload, version, **kw) == spec.wire(b)
    f = decode_body(b)
    assert (f.version, f.msg_type, f.seq) == (version, msg_type, seq & U16_MAX)
    if signed and version != 2:
        # a signature on a foreign version does not fit v2's layout: CRC good, layout not
        assert not f.layout_ok and f.payload == b""
    else:
        assert f.layout_ok and f.payload == payload and f.signed == signed
        assert f.timestamp == (ts if signed else None)


# ----------------------------------------------------------------------------- decode_body: size, CRC, layout


def _with_crc(head: bytes) -> bytes:
    return head + spec.crc(head)


@pytest.mark.parametrize("n", range(0, MIN_ESTOP_BODY_SPEC))
def test_body_shorter_than_an_estop_is_a_length_error_even_with_a_good_crc(n):
    b = _with_crc(bytes([2, ESTOP])[: max(n - 4, 0)])[:n]
    with pytest.raises(FrameError) as e:
        decode_body(b)
    assert e.value.kind == "length"
    assert str(e.value) == f"body of {n} bytes is shorter than 6"


@pytest.mark.parametrize("n", range(MIN_ESTOP_BODY_SPEC, MIN_BODY_SPEC))
def test_short_crc_good_estop_is_honoured_without_layout(n):
    b = _with_crc(bytes([7, ESTOP, 1, 2, 3])[: n - 4])
    f = decode_body(b)
    assert f == Frame(7, ESTOP, 0, b"", layout_ok=False)
    assert not f.signed


@pytest.mark.parametrize("n", range(MIN_ESTOP_BODY_SPEC, MIN_BODY_SPEC))
def test_short_crc_good_non_estop_is_a_length_error(n):
    b = _with_crc(bytes([2, HELLO, 1, 2, 3])[: n - 4])
    with pytest.raises(FrameError) as e:
        decode_body(b)
    assert e.value.kind == "length" and str(e.value) == f"body of {n} bytes is shorter than 9"


@pytest.mark.parametrize("n", [MIN_ESTOP_BODY_SPEC, MIN_BODY_SPEC, 40])
def test_crc_is_checked_before_the_length(n):
    good = _with_crc(bytes([2, ESTOP, 0, 0, n - 9 if n >= 9 else 0]) + bytes(max(n - 9, 0)))[:n] if n >= 9 \
        else _with_crc(bytes([2, ESTOP]))
    assert decode_body(good).msg_type == ESTOP
    for i in range(len(good)):  # any single flipped bit anywhere: CRC error, never a frame
        bad = bytearray(good)
        bad[i] ^= 0x10
        with pytest.raises(FrameError) as e:
            decode_body(bytes(bad))
        assert e.value.kind == "crc" and str(e.value) == "CRC mismatch"


def test_minimal_body_is_an_empty_payload():
    f = decode_body(spec.body(HELLO, 0x1234, b""))
    assert f == Frame(2, HELLO, 0x1234, b"")
    assert f.layout_ok and f.timestamp is None and f.mac is None and f.signed_data == b""


@pytest.mark.parametrize("extra", [-1, 1, 13, 15])
def test_size_not_matching_the_length_field_is_not_a_layout(extra):
    payload = bytes(range(1, 21))
    b = spec.body(HELLO, 9, payload, length=len(payload) - extra)
    f = decode_body(b)
    assert f == Frame(2, HELLO, 9, b"", layout_ok=False)


def test_signature_sized_extra_is_a_signature_only_in_version_2():
    b2 = spec.body(HELLO, 9, b"\x05\x06", key=KEY, timestamp=0x0102030405)
    f = decode_body(b2)
    assert f.layout_ok and f.payload == b"\x05\x06" and f.timestamp == 0x0102030405
    assert f.mac == b2[2 + 5 + 6 : 2 + 5 + 6 + 8]
    assert f.signed_data == b2[: 5 + 2 + 6]
    assert Signer(KEY).verify(f.signed_data, f.mac)
    for v in (1, 3):
        fv = decode_body(spec.body(HELLO, 9, b"\x05\x06", version=v, key=KEY, timestamp=1))
        assert fv == Frame(v, HELLO, 9, b"", layout_ok=False)


def test_signed_body_with_the_largest_payload():
    p = bytes(range(1, 256))
    b = spec.body(HELLO, 1, p, key=KEY, timestamp=U48_MAX)
    f = decode_body(b)
    assert f.payload == p and f.timestamp == U48_MAX and len(f.mac) == 8


# ----------------------------------------------------------------------------- FrameDecoder


def test_decoder_counts_bytes_and_frames_and_ignores_empty_blocks():
    w = spec.frame(HELLO, 1, b"\x00\x01")
    d = FrameDecoder()
    data = b"\x00\x00" + w + b"\x00" + w
    out = d.feed(data)
    assert [f.seq for f in out] == [1, 1]
    assert d.stats == DecoderStats(bytes_in=len(data), frames_ok=2)
    assert d.stats.as_dict() == dict(bytes_in=len(data), frames_ok=2, cobs_errors=0, length_errors=0,
                                     crc_errors=0, oversize=0, corrupted=0)


@settings(max_examples=40, deadline=None)
@given(payloads=st.lists(st.binary(max_size=40), min_size=1, max_size=5), cuts=st.lists(st.integers(0, 400), max_size=8))
def test_decoder_gives_the_same_frames_whatever_the_chunking(payloads, cuts):
    data = b"".join(spec.frame(0x82, i, p) for i, p in enumerate(payloads))
    d = FrameDecoder()
    out = []
    last = 0
    for c in sorted(c % (len(data) + 1) for c in cuts) + [len(data)]:
        out += d.feed(data[last:c])
        last = c
    assert [(f.seq, f.payload) for f in out] == list(enumerate(payloads))
    assert d.stats.bytes_in == len(data) and d.stats.frames_ok == len(payloads) and d.stats.corrupted == 0


def test_each_kind_of_bad_block_is_counted_in_its_own_counter():
    good = spec.body(HELLO, 1, b"abc")
    bad_crc = good[:-1] + bytes([good[-1] ^ 1])
    short = spec.body(HELLO, 1, b"")[:5]  # 5 bytes: shorter than an e-stop
    d = FrameDecoder()
    out = d.feed(b"\x05ab\x00"  # COBS: the group runs past the end
                 + spec.wire(bad_crc) + spec.wire(bad_crc)
                 + spec.wire(short) + spec.wire(short)
                 + spec.wire(good) + spec.wire(good))
    assert [f.payload for f in out] == [b"abc", b"abc"]
    s = d.stats
    assert (s.cobs_errors, s.crc_errors, s.length_errors, s.oversize, s.frames_ok) == (1, 2, 2, 0, 2)
    assert s.corrupted == 5 and s.as_dict()["corrupted"] == 5


def _block_of(n: int) -> bytes:
    """n non-zero bytes that are a COBS block (groups of 0xFF) but not a frame."""
    return bytes([0xFF] + [1] * 254) * (n // 255) + (bytes([n % 255] + [1] * (n % 255 - 1)) if n % 255 else b"")


@pytest.mark.parametrize("chunked", [False, True])
def test_block_of_max_encoded_bytes_is_decoded_and_one_more_is_oversize(chunked):
    for n, oversize in [(MAX_ENCODED, 0), (MAX_ENCODED + 1, 1)]:
        blk = _block_of(n)
        assert len(blk) == n and 0 not in blk and cobs.decode(blk) is not None
        d = FrameDecoder()
        good = spec.frame(HELLO, 5, b"ok")
        if chunked:
            out = [f for b in blk + b"\x00" + good for f in d.feed(bytes([b]))]
        else:
            out = d.feed(blk + b"\x00" + good)
        assert [f.payload for f in out] == [b"ok"], n
        assert d.stats.oversize == oversize, n
        # a block that fits is looked at: it is a CRC error, not silently skipped
        assert d.stats.crc_errors == 1 - oversize, n
        assert d.stats.corrupted == 1, n


def test_long_run_without_a_delimiter_is_counted_once_and_the_next_frame_is_kept():
    d = FrameDecoder()
    good = spec.frame(HELLO, 8, b"after")
    assert d.feed(b"\x01" * (MAX_ENCODED + 1)) == []
    assert d.stats.oversize == 1 and len(d._buf) == 0
    assert d.feed(b"\x01" * 1000) == []  # still the same run: not counted again, nothing kept
    assert d.stats.oversize == 1 and len(d._buf) == 0
    out = d.feed(b"\x01\x01\x00" + good)  # the run ends at this 0x00; what follows is a frame
    assert [f.payload for f in out] == [b"after"]
    assert d.stats.oversize == 1 and d.stats.frames_ok == 1 and d.stats.corrupted == 1
    # a second run after the first has ended is a second oversize event
    d.feed(b"\x02" * (MAX_ENCODED + 1))
    assert d.stats.oversize == 2


def test_buffer_at_max_encoded_is_kept_and_completes():
    body = spec.body(HELLO, 3, b"\x01" * 255, key=KEY, timestamp=1)  # 278 bytes
    w = spec.wire(body)
    assert len(w) - 1 <= MAX_ENCODED
    d = FrameDecoder()
    assert d.feed(w[:-1]) == []  # not terminated yet: held, not discarded
    assert len(d._buf) == len(w) - 1 and d.stats.oversize == 0
    (f,) = d.feed(b"\x00")
    assert f.payload == b"\x01" * 255 and f.signed
    pad = b"\x01" * (MAX_ENCODED - (len(w) - 1))
    d2 = FrameDecoder()
    assert d2.feed(pad + w[:-1][: MAX_ENCODED - len(pad)]) == []
    assert len(d2._buf) == MAX_ENCODED and d2.stats.oversize == 0  # exactly MAX_ENCODED: held


@pytest.mark.parametrize("data", [b"", b"\x00", b"\x00" * 3])
def test_nothing_in_nothing_out(data):
    d = FrameDecoder()
    assert d.feed(data) == [] and d.stats.corrupted == 0 and d.stats.bytes_in == len(data)
    assert d.stats.frames_ok == 0


def test_frame_error_carries_its_kind():
    e = FrameError("cobs", "msg")
    assert e.kind == "cobs" and str(e) == "msg" and isinstance(e, ValueError)
