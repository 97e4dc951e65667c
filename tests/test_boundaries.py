"""Boundaries: every limit, size and error tried at the edge and one step past it.

Principles (issue 16):
- a limit is tried exactly at the limit and one representable step past it, on both sides;
- an error is a one-line message that names the problem: the message is checked, not only
  the exception type;
- byte-exact vectors written from the spec (Wikipedia's COBS examples, the CRC catalogue),
  never computed by the code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dhlearn.actuator import clamp_targets, track_targets
from dhlearn.protocol import cobs
from dhlearn.protocol.crc import CRC32_CHECK, crc32, crc32_reference

# ---------------------------------------------------------------- COBS


@pytest.mark.parametrize("n", [0, 1, 253, 254, 255, 507, 508, 509, 1000])
def test_cobs_sizes_at_and_past_each_group_boundary(n):
    """Runs of 253, 254 and 255 non-zero bytes sit at and just past one full group (0xFF)."""
    data = bytes((i % 255) + 1 for i in range(n))  # no zeros: the worst case
    enc = cobs.encode(data)
    assert 0 not in enc
    assert len(enc) == cobs.max_encoded_len(n) == n + max(1, math.ceil(n / 254))
    assert cobs.decode(enc) == data
    # the same block followed by a zero: one more group, one more byte
    enc0 = cobs.encode(data + b"\x00")
    assert cobs.decode(enc0) == data + b"\x00"


@pytest.mark.parametrize(
    "data, encoded",
    [
        # Wikipedia's examples 7 and 8 written out: 254 / 255 bytes 0x01..0xFE(, 0xFF)
        (bytes(range(1, 255)), "ff" + bytes(range(1, 255)).hex()),
        (bytes(range(1, 256)), "ff" + bytes(range(1, 255)).hex() + "02ff"),
        # example 9 and 10: 0x02..0xFF 0x00, 0x03..0xFF 0x00 0x01
        (bytes(range(2, 256)) + b"\x00", "ff" + bytes(range(2, 256)).hex() + "0101"),
        (bytes(range(3, 256)) + b"\x00\x01", "fe" + bytes(range(3, 256)).hex() + "0201"),
        # 253 bytes: the largest group that is not full
        (bytes(range(1, 254)), "fe" + bytes(range(1, 254)).hex()),
    ],
)
def test_cobs_vectors_at_the_full_group(data, encoded):
    assert cobs.encode(data).hex() == encoded
    assert cobs.decode(bytes.fromhex(encoded)) == data


def test_cobs_errors_name_the_problem():
    with pytest.raises(cobs.CobsError, match=r"^empty block$"):
        cobs.decode(b"")
    with pytest.raises(cobs.CobsError, match=r"^zero byte inside a block$"):
        cobs.decode(b"\x02\x00")
    # a group one byte longer than what is left: named with its position, code and the length
    with pytest.raises(cobs.CobsError, match=r"^group at 2 \(code 3\) runs past the end \(4 bytes\)$"):
        cobs.decode(b"\x02\x11\x03\x22")
    # exactly to the end is fine
    assert cobs.decode(b"\x02\x11\x03\x22\x33") == b"\x11\x00\x22\x33"


# ---------------------------------------------------------------- CRC


@pytest.mark.parametrize(
    "data, crc",
    [
        # CRC-32/ISO-HDLC catalogue values (reveng), not computed here
        (b"", 0x00000000),
        (b"123456789", 0xCBF43926),
        (b"\x00", 0xD202EF8D),
        (b"\xff", 0xFF000000),
        (b"\x00\x00\x00\x00", 0x2144DF1C),
        (b"\xff\xff\xff\xff", 0xFFFFFFFF),
        (b"The quick brown fox jumps over the lazy dog", 0x414FA339),
    ],
)
def test_crc32_catalogue_vectors(data, crc):
    assert crc32(data) == crc
    assert crc32_reference(data) == crc
    assert crc32(memoryview(data)) == crc32(bytearray(data)) == crc


def test_crc32_check_constant():
    assert CRC32_CHECK == 0xCBF43926


def test_crc32_table_is_the_published_one():
    """The byte-wise table a firmware embeds (the published CRC-32 table, reflected poly 0xEDB88320).

    Built at import, so it is checked by calling the builder (mutation testing cannot see import time)."""
    from dhlearn.protocol.crc import _table

    t = _table()
    assert len(t) == 256
    assert t[:8] == (0x00000000, 0x77073096, 0xEE0E612C, 0x990951BA, 0x076DC419, 0x706AF48F, 0xE963A535, 0x9E6495A3)
    assert t[128] == 0xEDB88320
    assert t[254] == 0x5A05DF1B and t[255] == 0x2D02EF8D


@settings(max_examples=60, deadline=None)
@given(st.binary(min_size=1, max_size=64), st.integers(0, 63), st.integers(0, 7))
def test_crc32_detects_every_single_bit_flip(data, byte, bit):
    byte %= len(data)
    flipped = bytearray(data)
    flipped[byte] ^= 1 << bit
    assert crc32_reference(bytes(flipped)) != crc32_reference(data)
    assert crc32(bytes(flipped)) != crc32(data)


# ---------------------------------------------------------------- actuator

DT = 0.02
V_MAX = np.array([1.0, 2.0, 0.5])


@pytest.mark.parametrize("xp", ["numpy", "torch"])
def test_track_targets_at_and_one_step_past_the_velocity_limit(xp):
    """A target exactly v_max*dt away is reached in one step; one ulp further is not."""
    step = V_MAX * DT
    q = np.zeros(3)
    at = step.copy()
    past = np.nextafter(step, np.inf)
    inside = np.nextafter(step, 0)
    cast = (lambda a: torch.tensor(a, dtype=torch.float64)) if xp == "torch" else (lambda a: a)
    for target, expect in ((at, at), (past, step), (inside, inside), (-at, -at), (-past, -step)):
        q_next, qd = track_targets(cast(q), cast(target), cast(V_MAX), DT)
        q_next, qd = np.asarray(q_next), np.asarray(qd)
        np.testing.assert_array_equal(q_next, expect)
        np.testing.assert_allclose(qd, expect / DT, rtol=1e-15)
        assert np.all(np.abs(qd) <= V_MAX * (1 + 1e-15))


def test_track_targets_with_zero_dt_stays_and_reports_zero_velocity():
    q = np.array([0.1, -0.2, 0.3])
    target = q + 1.0
    q_next, qd = track_targets(q, target, V_MAX, 0.0)
    np.testing.assert_array_equal(q_next, q)
    np.testing.assert_array_equal(qd, np.zeros(3))
    assert not np.any(np.isnan(qd))  # no 0/0


def test_track_targets_sub_steps_land_where_one_step_does():
    """The property the firmware relies on: k ticks of dt/k equal one tick of dt."""
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, (50, 3))
    target = rng.uniform(-1, 1, (50, 3))
    one, _ = track_targets(q, target, V_MAX, DT)
    for k in (2, 5, 10):
        qk = q
        for _ in range(k):
            qk, _ = track_targets(qk, target, V_MAX, DT / k)
        np.testing.assert_allclose(qk, one, rtol=0, atol=1e-15)


def test_clamp_targets_at_and_one_step_past_each_limit():
    lower = np.array([-1.0, -2.0, 0.0])
    upper = np.array([1.0, 2.0, 0.5])
    for t, expect in (
        (lower, lower),
        (upper, upper),
        (np.nextafter(lower, -np.inf), lower),
        (np.nextafter(upper, np.inf), upper),
        (np.nextafter(lower, np.inf), np.nextafter(lower, np.inf)),
        (np.nextafter(upper, -np.inf), np.nextafter(upper, -np.inf)),
    ):
        np.testing.assert_array_equal(clamp_targets(t, lower, upper), expect)
        tt = torch.tensor(t)
        assert torch.equal(clamp_targets(tt, torch.tensor(lower), torch.tensor(upper)), torch.tensor(expect))
