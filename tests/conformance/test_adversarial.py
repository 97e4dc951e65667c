"""Protocol v2 against an adversary, on every MCU implementation (docs/protocol.md section 10).

Written from the spec alone: frames come from :mod:`spec_codec`, never from ``dhlearn.protocol``.
Only the replay test runs dhlearn itself (``dhlearn mcu``, as the legitimate host whose bytes a
proxy pty records). Each test starts its own MCU through the ``mcu`` / ``mcu_impl`` fixtures
(tests/conformance/conftest.py). Budget: about 25 s per implementation.
"""

from __future__ import annotations

import json
import math
import os
import select
import struct
import subprocess
import sys
import threading
import time
import tty

import pytest

import spec_codec as spec
from harness import ROOT, SpecHost, nack_code, open_link, paper6r_limits

LOWER, UPPER, VMAX = paper6r_limits()
HOME = [0.0, -0.5, -0.3, 0.0, -0.9, 0.0]  # configs/robots/paper6r.yaml
F32 = 1e-6  # rad: float32 on the wire
SETTLE = 0.4  # s: longer than any reply path
SCHED_SLACK = 0.1  # s: how late a loaded host may hear of the trip (100 Hz stream + scheduling)
VECTORS = json.loads((ROOT / "tests" / "vectors" / "protocol_v2.json").read_text())


def _host(impl, key: bytes | None = None) -> SpecHost:  # type: ignore[no-untyped-def]
    return SpecHost(impl.connect(), key)


def _same_q(a, b, tol: float = F32) -> bool:  # type: ignore[no-untyped-def]
    return max(abs(x - y) for x, y in zip(a, b)) <= tol


def _v1_frame(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """A protocol v1 frame (v1 header and CRC layout are v2's; version byte 1)."""
    return spec.frame(msg_type, seq, payload, version=1)


# ----------------------------------------------------------------------------- versions, e-stop


def test_v1_host_gets_version_mismatch_and_never_motion(mcu):
    h = _host(mcu)
    q0 = h.state()["positions"]
    # v1 HELLO (the worked example of the v1 spec), ENABLE, CLEAR and a target, as a v1 host sends them
    hello_v1 = next(v for v in VECTORS["raw_frames"] if v["name"] == "hello_v1")
    for seq, data in enumerate([bytes.fromhex(hello_v1["wire_hex"]), _v1_frame(spec.ENABLE, 1), _v1_frame(spec.CLEAR, 2),
                                _v1_frame(spec.SET_JOINT_TARGETS, 3, bytes([0, 6]) + struct.pack("<6f", *UPPER))]):
        r = h.answer(data, seq)
        assert nack_code(r) == spec.VERSION_MISMATCH and r.fields["detail"] == 2, r  # type: ignore[union-attr]
        assert r.version == 2  # type: ignore[union-attr]
        assert len(r.payload) == 6  # type: ignore[union-attr]  # v1's NACK layout: a v1 host reads it
    time.sleep(0.1)
    st = h.state()
    assert st["state"] == spec.DISABLED and not st["status"] & spec.ST_SESSION and _same_q(st["positions"], q0)


def test_foreign_estop_stops_an_enabled_arm(mcu):
    """ESTOP in another version, with a payload byte, a wrong length field, or 6 bytes in all
    (the raw e-stop vectors), each to an arm moving in a valid session."""
    h = _host(mcu)
    with h.keepalive():  # not a watchdog test: a loaded host's pauses must not end the session
        vecs = [v for v in VECTORS["raw_frames"] if v["expect"] == "estop"]
        assert len(vecs) >= 4
        for vec in vecs:
            h.hello()
            assert h.command(spec.CLEAR).msg_type == spec.ACK  # type: ignore[union-attr]
            h.enable()
            # each joint toward its farther limit, at least half its range away (>= 0.5 s of
            # motion; a fixed offset from home would leave later vectors a shorter move from
            # where the previous e-stop left the arm, done before a late e-stop arrives)
            q_now = h.state()["positions"]
            target = [lo + 0.05 if q - lo > hi - q else hi - 0.05 for q, lo, hi in zip(q_now, LOWER, UPPER)]
            assert min(abs(t - q) / v for t, q, v in zip(target, q_now, VMAX)) > 0.5
            assert h.targets(target).msg_type == spec.JOINT_STATE  # type: ignore[union-attr]
            time.sleep(0.05)
            h.write(bytes.fromhex(vec["wire_hex"]))
            r = h.wait(lambda r: r.msg_type == spec.ACK and r.fields["msg_type"] == spec.ESTOP)
            assert r is not None and r.fields["state"] == spec.ESTOP_STATE, vec["name"]
            q_stop = h.state()["positions"]
            time.sleep(0.1)
            st = h.state()
            assert st["state"] == spec.ESTOP_STATE and st["faults"] & spec.FAULT_ESTOP, vec["name"]
            assert _same_q(st["positions"], q_stop), vec["name"]
            assert not _same_q(q_stop, target, 0.01), vec["name"]  # stopped short of the target


def test_estop_needs_no_session_and_latches(mcu):
    h = _host(mcu)
    with h.keepalive():  # not a watchdog test: a loaded host's pauses must not end the session
        r = h.answer(h.frame(spec.ESTOP), 0)
        assert r is not None and r.msg_type == spec.ACK and r.fields["state"] == spec.ESTOP_STATE
        h.hello()  # a new session does not unlatch it
        assert h.state()["state"] == spec.ESTOP_STATE
        assert nack_code(h.command(spec.ENABLE)) == spec.ESTOPPED
        assert h.command(spec.CLEAR).fields["state"] == spec.DISABLED  # type: ignore[union-attr]
        h.enable()


def test_bad_crc_is_dropped_silently(mcu):
    h = _host(mcu)
    bad = next(v for v in VECTORS["raw_frames"] if v["name"] == "bad_crc")
    h.replies.clear()
    h.write(bytes.fromhex(bad["wire_hex"]))
    time.sleep(0.2)
    h.pump(0.05)
    assert not [r for r in h.replies if r.msg_type in (spec.INFO, spec.ACK, spec.NACK)]
    st = h.state()
    assert st["rx_dropped"] >= 1 and not st["status"] & spec.ST_SESSION


# ----------------------------------------------------------------------------- sessions


def test_no_session_no_motion(mcu):
    h = _host(mcu)
    with h.keepalive():  # not a watchdog test: a loaded host's pauses must not end the session
        assert nack_code(h.command(spec.ENABLE)) == spec.NO_SESSION
        assert nack_code(h.targets(HOME)) == spec.NO_SESSION
        info = h.hello(limits_hash=0x12345678)  # wrong limits: no session
        assert info["hello_ok"] == 0 and info["session_id"] == 0
        assert nack_code(h.command(spec.ENABLE)) == spec.NO_SESSION
        info = h.hello()
        assert info["hello_ok"] == 1 and info["session_id"] != 0 and info["protocol_version"] == 2
        real = h.session
        for guess in (0, 1, real ^ 1, real + 1, 0xFFFFFFFF):
            assert nack_code(h.command_as(guess, spec.ENABLE)) == spec.BAD_SESSION
        h.enable()


def test_counter_must_increase(mcu):
    h = _host(mcu)
    h.hello()
    h.enable()
    st = h.targets([q + 0.1 for q in HOME])
    assert st.msg_type == spec.JOINT_STATE  # type: ignore[union-attr]
    frame = h.sent[-1]
    for _ in range(2):  # the same bytes again, and again: stale
        r = h.answer(frame, struct.unpack_from("<H", spec.cobs_decode(frame[:-1]), 2)[0])
        assert nack_code(r) == spec.STALE_COUNTER
    c = h.counter
    for stale in (c, c - 1, 1):
        h.counter = stale - 1
        assert nack_code(h.targets(HOME)) == spec.STALE_COUNTER
    h.counter = c + 1000  # a jump ahead is fine
    assert h.targets(HOME).msg_type == spec.JOINT_STATE  # type: ignore[union-attr]


def test_new_hello_ends_the_session_and_disables(mcu):
    h = _host(mcu)
    with h.keepalive():  # not a watchdog test: a loaded host's pauses must not end the session
        h.hello()
        h.enable()
        old = h.session
        assert h.targets([q + 0.3 for q in HOME]).msg_type == spec.JOINT_STATE  # type: ignore[union-attr]
        info = h.hello()
        assert info["session_id"] not in (0, old)
        st = h.state()
        assert st["state"] == spec.DISABLED and st["status"] & spec.ST_SESSION
        q = st["positions"]
        time.sleep(0.1)
        assert _same_q(h.state()["positions"], q)  # held where it was
        assert nack_code(h.command_as(old, spec.ENABLE)) == spec.BAD_SESSION


def test_watchdog_ends_the_session_within_its_period(mcu_shipping):
    """On the shipping watchdog (every other test runs on the test build's)."""
    mcu = mcu_shipping
    h = _host(mcu)
    info = h.hello()
    assert info["watchdog_ms"] == round(mcu.watchdog_s * 1e3) == 250  # docs/protocol.md: paper6r's 5 periods of 50 ms
    h.enable()
    r = h.targets([q + 1.0 for q in HOME])
    t_cmd = r.fields["t_us"]  # type: ignore[union-attr]
    fault = h.wait(lambda r: r.msg_type == spec.JOINT_STATE and r.fields["state"] == spec.FAULT, 2.0)
    assert fault is not None, "the watchdog did not trip"
    dt = (fault.fields["t_us"] - t_cmd) * 1e-6
    assert dt >= mcu.watchdog_s - mcu.servo_period_s, dt  # never early
    assert dt <= mcu.watchdog_s + SCHED_SLACK, dt  # first streamed FAULT state; the loop may run late
    # where it holds tells when it tripped, however late we hear of it: the joints (still moving
    # at v_max toward a target 1 rad away) stopped after watchdog_s +- one servo period
    q_cmd = r.fields["positions"]  # type: ignore[union-attr]
    for i, (q0, q1, v) in enumerate(zip(q_cmd, fault.fields["positions"], VMAX)):
        moved = abs(q1 - q0)
        assert v * (mcu.watchdog_s - mcu.servo_period_s) - F32 <= moved <= v * (mcu.watchdog_s + mcu.servo_period_s) + F32, (i, moved)
    assert fault.fields["faults"] & spec.FAULT_WATCHDOG and not fault.fields["status"] & spec.ST_SESSION
    assert nack_code(h.command(spec.ENABLE)) == spec.NO_SESSION  # enabling again needs a new HELLO
    h.hello()
    assert nack_code(h.command(spec.ENABLE)) == spec.FAULT_LATCHED


def test_reserved_bits_are_refused(mcu):
    h = _host(mcu)
    with h.keepalive():  # not a watchdog test: a loaded host's pauses must not end the session
        h.hello()
        h.enable()
        q0 = h.state()["positions"]
        for flags in (0x02, 0x40, 0x80):
            assert nack_code(h.targets([q + 0.2 for q in HOME], flags=flags)) == spec.RESERVED_BITS
        assert nack_code(h.command(spec.SET_GRIPPER, struct.pack("<Bf", 0x01, 0.02))) == spec.RESERVED_BITS
        time.sleep(0.1)
        assert _same_q(h.state()["positions"], q0)


def test_bad_targets_in_a_valid_session_move_nothing(mcu):
    h = _host(mcu)
    with h.keepalive():  # not a watchdog test: a loaded host's pauses must not end the session
        h.hello()
        h.enable()
        q0 = h.state()["positions"]
        for q_bad, code in [([math.nan] + HOME[1:], spec.NOT_FINITE), ([1e30] + HOME[1:], spec.OUT_OF_RANGE),
                            (HOME[:5] + [UPPER[5] + 0.02], spec.OUT_OF_RANGE), (HOME[:5], spec.WRONG_JOINT_COUNT)]:
            assert nack_code(h.targets(q_bad)) == code, q_bad
        time.sleep(0.1)
        assert _same_q(h.state()["positions"], q0)


def test_second_host_cannot_take_over(mcu):
    """The v1 takeover: a second host reads JOINT_STATE and drives the arm. TCP: refused while a
    session is open. pty: the second host lacks the session id; its HELLO stops the arm."""
    a = _host(mcu)
    a.hello()
    a.enable()
    target = [q + 0.2 for q in HOME]
    assert a.targets(target).msg_type == spec.JOINT_STATE  # type: ignore[union-attr]
    if mcu.transport == "tcp":
        b_link = open_link(mcu.port)
        try:
            with pytest.raises(EOFError):
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline:
                    b_link.write(spec.frame(spec.HELLO, 0, spec.p_hello(0, 6)))
                    b_link.read(0.1)
        finally:
            b_link.close()
        a.targets(target)
        assert a.state()["state"] == spec.ENABLED  # A keeps the arm
        assert a.command(spec.END_SESSION).msg_type == spec.ACK  # type: ignore[union-attr]
        a.link.close()
        c = SpecHost(open_link(mcu.port))  # with no session open the next host gets in
        assert c.hello()["hello_ok"] == 1
        c.link.close()
        return
    b = SpecHost(open_link(mcu.port))  # pty: a second process on the same link
    try:
        st = b.state()
        assert st["state"] == spec.ENABLED
        for guess in (0, 1, st["last_target_counter"], 0xFFFFFFFF):
            a.write(a.frame(spec.HEARTBEAT, a.tag()))  # A keeps its session fed meanwhile
            b.session, b.counter = guess, st["last_target_counter"]
            assert nack_code(b.targets(UPPER)) in (spec.BAD_SESSION, spec.NO_SESSION)
            assert nack_code(b.command(spec.CLEAR)) in (spec.BAD_SESSION, spec.NO_SESSION)
        info = b.hello()  # noticed: A's session ends, the arm stops
        assert info["session_id"] != a.session
        assert b.state()["state"] == spec.DISABLED
    finally:
        b.link.close()


def test_garbage_never_crashes_and_the_link_recovers(mcu):
    h = _host(mcu)
    with h.keepalive():  # not a watchdog test: a loaded host's pauses must not end the session
        import random

        rng = random.Random(3)
        h.write(bytes(rng.randrange(1, 256) for _ in range(3000)))  # oversize run, no delimiter
        h.write(b"\x00" + bytes(rng.randrange(256) for _ in range(5000)) + b"\x00")
        time.sleep(0.1)
        assert h.hello()["hello_ok"] == 1
        h.enable()


# ----------------------------------------------------------------------------- replay of a real session


class RecordingProxy:
    """A pty the real ``dhlearn mcu`` opens; bytes go both ways to the MCU link, host -> MCU bytes
    are recorded in order."""

    def __init__(self, link) -> None:  # type: ignore[no-untyped-def]
        self.link = link
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.recorded = bytearray()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        fds = [self.master, self.link.fileno()]
        while not self._stop.is_set():
            r, _, _ = select.select(fds, [], [], 0.02)
            if self.master in r:
                try:
                    data = os.read(self.master, 65536)
                except (BlockingIOError, OSError):
                    data = b""
                if data:
                    self.recorded += data
                    self.link.write(data)
            if self.link.fileno() in r:
                try:
                    data = self.link.read(0)
                except EOFError:
                    return
                if data:
                    try:
                        os.write(self.master, data)
                    except OSError:
                        pass

    def close(self) -> None:
        self._stop.set()
        self._t.join(5)
        os.close(self.master)
        os.close(self.slave)
        self.link.close()


def _dhlearn(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "dhlearn.cli", *args], capture_output=True, text=True, timeout=60,
                          env=env, cwd=ROOT)


def _record_cli_session(impl) -> tuple[bytes, list[float]]:  # type: ignore[no-untyped-def]
    """A legitimate session through the proxy: CLEAR, then ENABLE and targets to Q (dhlearn mcu)."""
    proxy = RecordingProxy(impl.connect())
    q = [0.3, -0.7, -0.1, 0.4, -0.6, 0.5]
    try:
        r = _dhlearn("mcu", "clear", "--port", proxy.path)
        assert r.returncode == 0, r.stderr
        r = _dhlearn("mcu", "move", *map(str, q), "--port", proxy.path)
        assert r.returncode == 0, r.stderr
    finally:
        proxy.close()
    return bytes(proxy.recorded), q


def test_replayed_session_applies_nothing(mcu):
    """Bytes of a real ``dhlearn mcu`` session (CLEAR, ENABLE, targets), recorded by a proxy pty,
    written back verbatim after an ESTOP, after a CLEAR, after a DISABLE and after an MCU restart:
    no command of it is carried out, no joint moves, nothing unlatches."""
    recorded, q_moved = _record_cli_session(mcu)
    types = {b[1] for b in (spec.cobs_decode(x) for x in recorded.split(b"\x00") if x) if b}
    assert {spec.HELLO, spec.CLEAR, spec.ENABLE, spec.SET_JOINT_TARGETS, spec.DISABLE, spec.END_SESSION} <= types
    h = _host(mcu)
    assert _same_q(h.state()["positions"], q_moved, 1e-3)  # the recorded session did move the arm
    for after in ("estop", "clear", "disable", "restart"):
        if after == "estop":
            seq = h.seq
            h.answer(h.frame(spec.ESTOP), seq)
        elif after == "clear":
            h.hello()
            h.command(spec.CLEAR)
        elif after == "disable":
            h.hello()
            h.enable()
            h.command(spec.DISABLE)
        else:
            h.link.close()
            mcu.restart()
            h = _host(mcu)
        before = h.state()
        h.replies.clear()
        h.write(recorded)  # verbatim
        time.sleep(SETTLE)
        h.pump(0.05)
        acks = [r for r in h.replies if r.msg_type == spec.ACK and r.fields["msg_type"] != spec.ESTOP]
        assert acks == [], (after, acks)  # not one replayed command was carried out
        st = h.state()
        assert _same_q(st["positions"], before["positions"]), after  # no joint moved
        assert st["state"] != spec.ENABLED and st["state"] in (before["state"], spec.DISABLED), after
        assert st["faults"] == before["faults"], after  # nothing unlatched
        if after == "estop":
            assert st["state"] == spec.ESTOP_STATE and st["faults"] & spec.FAULT_ESTOP
            h.hello()
            h.command(spec.CLEAR)


# ----------------------------------------------------------------------------- signing


@pytest.fixture
def key_file(tmp_path):
    key = os.urandom(32)
    p = tmp_path / "mcu.key"
    p.write_text(key.hex() + "\n")
    return p, key


def test_signing_refuses_unsigned_forged_and_replayed_frames(mcu_impl, key_file):
    path, key = key_file
    impl = mcu_impl(path)
    h = _host(impl)
    r = h.answer(h.frame(spec.HELLO, spec.p_hello(0, 6)), 0)
    # unsigned HELLO: refused (the hash is not even looked at)
    assert nack_code(r) == spec.UNSIGNED
    forged = SpecHost(h.link, key=os.urandom(32))
    assert nack_code(forged.answer(forged.frame(spec.HELLO, spec.p_hello(0, 6)), 0)) == spec.BAD_SIGNATURE
    h.key = key
    info = h.hello()
    assert info["hello_ok"] == 1 and info["flags"] & 1
    hello_bytes = h.sent[-1]
    assert nack_code(h.answer(hello_bytes, h.seq - 1)) == spec.STALE_TIMESTAMP  # a replay of a signed frame
    h.enable()
    st = h.state()
    assert st["status"] & spec.ST_SIGNING and st["state"] == spec.ENABLED
    # a frame signed over other bytes (one payload byte changed, MAC kept): refused
    frame = bytearray(spec.body(spec.ENABLE, 50, h.tag(), key=key, timestamp=SpecHost._ts + 10))
    frame[6] ^= 0x01
    frame = frame[:-4] + spec.crc(bytes(frame[:-4]))
    assert nack_code(h.answer(spec.wire(bytes(frame)), 50)) == spec.BAD_SIGNATURE
    # ESTOP needs no signature
    nokey = SpecHost(h.link)
    r = nokey.answer(nokey.frame(spec.ESTOP), 0)
    assert r is not None and r.msg_type == spec.ACK and r.fields["state"] == spec.ESTOP_STATE


def test_unkeyed_mcu_refuses_signed_frames(mcu):
    h = _host(mcu, key=os.urandom(32))
    r = h.answer(h.frame(spec.HELLO, spec.p_hello(0, 6)), 0)
    assert nack_code(r) == spec.SIGNATURE_UNEXPECTED
