"""Signing (docs/protocol.md section 9) at its edges: key lengths at 16 and 64 bytes and one
byte past each, every key-file error named, the MAC against RFC 4231's published HMAC-SHA256
vector truncated to 8 bytes, verification failing on one flipped bit anywhere, timestamps in
10 us units, strictly increasing, accepted up to the u48 maximum and refused one past it.
"""

from __future__ import annotations

import pytest

from dhlearn.protocol.signing import TIMESTAMP_EPOCH_UNIX, TIMESTAMP_MAX, KeyError_, Signer, TimestampClock, load_key

MIN_KEY, MAX_KEY, MAC_BYTES = 16, 64, 8  # docs/protocol.md section 9

# RFC 4231, test case 4: key 0x01..0x19 (25 bytes), data 0xcd x 50
RFC4231_KEY = bytes(range(1, 26))
RFC4231_DATA = b"\xcd" * 50
RFC4231_HMAC_SHA256 = bytes.fromhex("82558a389a443c0ea4cc819899f2083a85f0faa3e578f8077a2e3ff46729665b")


def test_mac_is_the_first_8_bytes_of_hmac_sha256():
    s = Signer(RFC4231_KEY)
    assert s.mac(RFC4231_DATA) == RFC4231_HMAC_SHA256[:MAC_BYTES]
    assert s.mac(bytearray(RFC4231_DATA)) == s.mac(memoryview(RFC4231_DATA)) == RFC4231_HMAC_SHA256[:8]
    assert s.verify(RFC4231_DATA, RFC4231_HMAC_SHA256[:8])


def test_verify_fails_on_any_flipped_bit_or_a_short_mac():
    s = Signer(RFC4231_KEY)
    mac = s.mac(RFC4231_DATA)
    for i in range(len(RFC4231_DATA)):
        flipped = bytearray(RFC4231_DATA)
        flipped[i] ^= 0x01
        assert not s.verify(bytes(flipped), mac)
    for i in range(MAC_BYTES):
        for bit in range(8):
            m = bytearray(mac)
            m[i] ^= 1 << bit
            assert not s.verify(RFC4231_DATA, bytes(m))
    assert not s.verify(RFC4231_DATA, mac[:7])
    assert not s.verify(RFC4231_DATA, RFC4231_HMAC_SHA256)  # the untruncated HMAC is not the MAC
    assert not Signer(bytes(range(2, 27))).verify(RFC4231_DATA, mac)  # another key


@pytest.mark.parametrize("n, ok", [(MIN_KEY - 1, False), (MIN_KEY, True), (MAX_KEY, True), (MAX_KEY + 1, False), (0, False)])
def test_key_length_at_and_one_byte_past_each_bound(tmp_path, n, ok):
    key = bytes(range(n)) if n <= 256 else b"\x00" * n
    path = tmp_path / "k.hex"
    path.write_text(key.hex() + "\n")
    if ok:
        assert Signer(key).mac(b"x") and load_key(path) == key
        return
    with pytest.raises(ValueError, match=rf"^key must be 16\.\.64 bytes, got {n}$"):
        Signer(key)
    with pytest.raises(KeyError_, match=rf"k\.hex: key is {n} bytes, expected 16\.\.64$"):
        load_key(path)


def test_key_file_errors_name_the_file(tmp_path):
    with pytest.raises(KeyError_, match=r"missing\.hex: cannot read the key file \(No such file or directory\)$"):
        load_key(tmp_path / "missing.hex")
    bad = tmp_path / "bad.hex"
    bad.write_text("zz" * 16)
    with pytest.raises(KeyError_, match=r"bad\.hex: a key file holds hex digits only \(e\.g\. `openssl rand -hex 32 > bad\.hex`\)$"):
        load_key(bad)
    bad.write_bytes(b"\xff\xfe" * 16)
    with pytest.raises(KeyError_, match=r"hex digits only"):
        load_key(bad)
    spaced = tmp_path / "spaced.hex"
    key = bytes(range(32))
    spaced.write_text(" ".join(key[i:i + 4].hex() for i in range(0, 32, 4)) + "\n\t")
    assert load_key(spaced) == key


def test_timestamps_are_10_us_units_since_2015_and_strictly_increasing():
    now = [TIMESTAMP_EPOCH_UNIX + 1.0]
    clk = TimestampClock(lambda: now[0])
    assert clk.next() == 100_000  # 1 s after the epoch
    assert clk.next() == 100_001  # the clock did not move: still newer
    now[0] -= 0.5  # the wall clock steps back
    assert clk.next() == 100_002
    now[0] = TIMESTAMP_EPOCH_UNIX + 2.5
    assert clk.next() == 250_000
    assert TIMESTAMP_EPOCH_UNIX == 1_420_070_400  # 2015-01-01T00:00:00Z


def test_timestamp_accepted_up_to_the_u48_maximum_and_refused_past_it():
    assert TIMESTAMP_MAX == 2**48 - 1
    clk = TimestampClock(lambda: float(TIMESTAMP_EPOCH_UNIX))
    clk._last = TIMESTAMP_MAX - 1  # a host near the end of the counter's range
    assert clk.next() == TIMESTAMP_MAX
    with pytest.raises(OverflowError, match="^signing timestamp overflow$"):
        clk.next()
    assert clk._last == TIMESTAMP_MAX  # nothing consumed by the refusal
