"""The host client at its edges (issue 16), in process and fast: no pty, no subprocess.

Two stand-ins for the serial port:

- :class:`SimPort` carries the simulated firmware (``Firmware.step``) on a manual clock: what
  the client writes is stepped through it at once and its answer is what the client reads;
- :class:`ScriptPort` answers with bytes a test builds with the spec's own encoder
  (tests/conformance/spec_codec.py), so every guard of the client is reachable by a frame of its
  own: foreign versions, NACKs, wrong INFOs, sequence gaps at 1, 0x7FFF, 0x8000, corrupted bytes.

The bytes the client sends are decoded with the spec's decoder and compared field by field.
These are the tests scripts/mutation.sh runs against dhlearn/protocol/client.py.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
import tty
from types import SimpleNamespace

import numpy as np
import pytest

from conformance import spec_codec as spec  # tests/ is on sys.path
from dhlearn.config import load_robot_config
from dhlearn.mcu.firmware import Firmware, FirmwareSettings
from dhlearn.protocol.client import (
    ClientStats,
    HandshakeError,
    LimitsMismatchError,
    McuClient,
    McuLinkError,
    McuNackError,
    McuTimeoutError,
    NotHandshakenError,
    ProtocolVersionError,
)
from dhlearn.protocol.framing import FrameDecoder
from dhlearn.protocol.messages import ErrorCode, Nack

CFG = load_robot_config("paper6r")
HASH = CFG.limits_hash()
KEY = bytes(range(0x20, 0x40))
SHORT = 0.05  # s: a timeout for answers that come at once (the ports below answer inside write)


class Clock:
    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


class ScriptPort:
    """A pyserial-like port with no fd: ``rx`` is what the client will read; ``on_write(data)``
    may append to it. Records every frame the client wrote (decoded)."""

    def __init__(self, on_write=None) -> None:  # type: ignore[no-untyped-def]
        self.rx = bytearray()
        self.tx = bytearray()
        self.on_write = on_write
        self.frames: list = []
        self._dec = FrameDecoder()
        self.closed = False
        self.flushed = 0

    def write(self, data: bytes) -> int:
        self.writes = getattr(self, "writes", 0) + 1
        self.tx += data
        self.frames += self._dec.feed(data)
        if self.on_write is not None:
            self.on_write(self, bytes(data))
        return len(data)

    def read(self, n: int) -> bytes:
        out = bytes(self.rx[:n])
        del self.rx[:n]
        return out

    def flush(self) -> None:
        self.flushed += 1

    def close(self) -> None:
        self.closed = True

    def reset_input_buffer(self) -> None:
        self.rx.clear()


class SimPort(ScriptPort):
    """The simulated firmware behind a port: each write is one ``step`` at the clock's time."""

    def __init__(self, fw: Firmware, clock: Clock) -> None:
        super().__init__(on_write=lambda port, data: port.rx.extend(fw.step(data, clock())))
        self.fw = fw


def sim(**kw):  # type: ignore[no-untyped-def]
    clock = Clock()
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0, watchdog_periods=1000), now=0.0, **kw)
    port = SimPort(fw, clock)
    return McuClient("sim", timeout=SHORT, serial_port=port), port, fw


def reply(msg_type: int, seq: int, payload: bytes, **kw) -> bytes:  # type: ignore[no-untyped-def]
    return spec.frame(msg_type, seq, payload, **kw)


def info_fields(**kw) -> dict:  # type: ignore[no-untyped-def]
    f = dict(protocol_version=2, fw_major=0, fw_minor=3, fw_patch=0, n_joints=6, hello_ok=1, max_frame=281,
             limits_hash=HASH, servo_rate_hz=1000, state_rate_hz=100, watchdog_ms=250, flags=0, implementation=1,
             session_id=0x5EC01D01)
    f.update(kw)
    return f


def js_fields(**kw) -> dict:  # type: ignore[no-untyped-def]
    f = dict(t_us=1, last_target_counter=0, last_rx_seq=0, faults=0, rx_dropped=0, state=1, status=1, gripper=0.0,
             positions=[0.0] * 6, velocities=[0.0] * 6)
    f.update(kw)
    return f


def answer_hello(**kw):  # type: ignore[no-untyped-def]
    """on_write: answer every HELLO with an INFO of these fields (echoing nothing else)."""
    def on_write(port, data):  # type: ignore[no-untyped-def]
        for f in FrameDecoder().feed(data):
            if f.msg_type == spec.HELLO:
                port.rx += reply(spec.INFO, 0, spec.p_info(info_fields(**kw)))
    return on_write


def script_client(on_write=None, **kw):  # type: ignore[no-untyped-def]
    port = ScriptPort(on_write)
    return McuClient("script", timeout=SHORT, serial_port=port, **kw), port


def sent(port: ScriptPort):  # type: ignore[no-untyped-def]
    """The last frame the client wrote: (msg_type, seq, payload)."""
    f = port.frames[-1]
    return f.msg_type, f.seq, f.payload


# ----------------------------------------------------------------------------- construction and closing


@pytest.mark.parametrize("timeout", [0.0, -1.0, math.nan, math.inf, -math.inf])
def test_timeout_must_be_finite_and_positive(timeout):
    with pytest.raises(ValueError) as e:
        McuClient("x", timeout=timeout, serial_port=ScriptPort())
    assert str(e.value) == f"timeout must be a finite number of seconds > 0, got {timeout!r}"


def test_smallest_positive_timeout_is_accepted_and_is_the_default_wait():
    c, port = script_client()
    c2 = McuClient("x", timeout=5e-324, serial_port=ScriptPort())
    assert c2.timeout == 5e-324
    with pytest.raises(McuTimeoutError) as e:
        c2.get_state()
    assert "within 0.000 s" in str(e.value) and c2.stats.timeouts == 1


def test_construction_writes_one_delimiter_and_starts_clean():
    c, port = script_client()
    assert bytes(port.tx) == b"\x00"
    s = c.stats
    assert s == ClientStats(bytes_tx=1) and s.as_dict()["bytes_tx"] == 1
    assert c.is_open and c.n_joints is None and c.session_id == 0 and not c.signing
    assert c.latest_state is None and math.isnan(c.latest_state_time) and c.info is None and c.config is None
    assert c.port_url == "script" and c.timeout == SHORT and c.disable_on_close


def test_a_port_that_cannot_be_opened_is_a_link_error():
    with pytest.raises(McuLinkError) as e:
        McuClient("/nonexistent/tty-for-a-test", timeout=0.1)
    assert str(e.value).startswith("cannot open '/nonexistent/tty-for-a-test': ")


def test_pyserial_url_without_an_fd_is_polled():
    c = McuClient("loop://", timeout=SHORT)
    try:
        assert c._fd is None
        with pytest.raises(McuTimeoutError):
            c.read_state(timeout=0.01)
    finally:
        c.close()
    assert not c.is_open


def test_port_errors_on_fileno_reset_flush_and_close_are_tolerated():
    class Awkward(ScriptPort):
        def fileno(self):  # type: ignore[no-untyped-def]
            raise OSError("no fd")

        def reset_input_buffer(self):  # type: ignore[no-untyped-def]
            raise OSError("cannot reset")

        def flush(self):  # type: ignore[no-untyped-def]
            raise OSError("cannot flush")

        def close(self):  # type: ignore[no-untyped-def]
            raise OSError("cannot close")

    port = Awkward(answer_hello())
    c = McuClient("awk", timeout=SHORT, serial_port=port)
    assert c._fd is None
    c.handshake(CFG)
    c.close()  # END_SESSION written; flush and close failed quietly
    assert port.frames[-1].msg_type == spec.END_SESSION and not c.is_open


def test_close_ends_the_session_once_and_then_the_client_refuses_io():
    c, port = script_client(answer_hello(session_id=0xA5A5A5A5))
    c.handshake(CFG)
    c.close()
    t, _, p = sent(port)
    assert t == spec.END_SESSION and p == spec.p_session(0xA5A5A5A5, 1)
    assert port.closed and port.flushed == 1 and c.session_id == 0 and not c.is_open
    n = len(port.frames)
    c.close()
    assert len(port.frames) == n
    for call in (lambda: c._write(b"\x00"), c.poll):
        with pytest.raises(McuLinkError) as e:
            call()
        assert str(e.value) == "client is closed"


def test_close_without_a_session_or_with_disable_on_close_off_sends_nothing():
    c, port = script_client()
    c.close()
    assert port.frames == [] and port.flushed == 0 and port.closed
    port2 = ScriptPort(answer_hello())
    c2 = McuClient("x", timeout=SHORT, serial_port=port2, disable_on_close=False)
    c2.handshake(CFG)
    with c2:
        pass
    assert [f.msg_type for f in port2.frames] == [spec.HELLO] and port2.closed


def test_close_after_a_failing_write_still_closes():
    class Broken(ScriptPort):
        fail = False

        def write(self, data):  # type: ignore[no-untyped-def]
            if self.fail:
                raise OSError("unplugged")
            return super().write(data)

    port = Broken(answer_hello())
    c = McuClient("b", timeout=SHORT, serial_port=port)
    c.handshake(CFG)
    port.fail = True
    with pytest.raises(McuLinkError) as e:
        c.heartbeat()
    assert str(e.value) == "write to 'b' failed: unplugged"
    c.close()
    assert port.closed and not c.is_open


# ----------------------------------------------------------------------------- handshake: every check


def test_handshake_opens_a_session_and_the_commands_carry_it():
    c, port, fw = sim()
    info = c.handshake(CFG)
    assert info.hello_ok == 1 and info.session_id == fw._session != 0
    t, seq, p = sent(port)
    assert (t, seq, p) == (spec.HELLO, 0, spec.p_hello(HASH, 6))
    assert c.session_id == info.session_id and c.n_joints == 6 and c.info == info and c.config is CFG
    sid = info.session_id
    ack = c.enable()
    assert sent(port) == (spec.ENABLE, 1, spec.p_session(sid, 1)) and int(ack.state) == 1 and ack.counter == 1
    c.heartbeat()
    assert sent(port) == (spec.HEARTBEAT, 2, spec.p_session(sid, 2))
    assert c.set_joint_targets(CFG.home) == 3
    assert sent(port)[2] == spec.p_targets(sid, 3, list(np.float32(CFG.home)), 0)
    c.set_gripper(0.01)
    assert sent(port)[:2] == (spec.SET_GRIPPER, 4)
    assert sent(port)[2] == spec.p_gripper(sid, 4, 0.01)
    c.disable()
    assert sent(port) == (spec.DISABLE, 5, spec.p_session(sid, 5))
    c.clear()
    assert sent(port) == (spec.CLEAR, 6, spec.p_session(sid, 6))
    c.estop()
    assert sent(port) == (spec.ESTOP, 7, b"")
    ack = c.end_session()
    assert sent(port) == (spec.END_SESSION, 8, spec.p_session(sid, 7))
    assert ack.counter == 7 and c.session_id == 0 and fw._session == 0
    assert c.stats.frames_tx == 9 and c.stats.nacks == 0


@pytest.mark.parametrize("field, value, error, text", [
    ("protocol_version", 3, ProtocolVersionError, "MCU reports protocol version 3, this host speaks 2"),
    ("protocol_version", 1, ProtocolVersionError, "MCU reports protocol version 1, this host speaks 2"),
    ("n_joints", 5, LimitsMismatchError, "MCU has 5 joints, config 'paper6r' ("),
    ("n_joints", 7, LimitsMismatchError, "MCU has 7 joints, config 'paper6r' ("),
    ("limits_hash", HASH ^ 1, LimitsMismatchError, f"MCU limits hash 0x{HASH ^ 1:08x} != 0x{HASH:08x} of config 'paper6r'"),
    ("hello_ok", 0, HandshakeError, "MCU refused the HELLO (hello_ok = 0, no session)"),
    ("session_id", 0, HandshakeError, "MCU refused the HELLO (hello_ok = 0, no session)"),
])
def test_each_handshake_check_refuses_on_its_own(field, value, error, text):
    c, port = script_client(answer_hello(**{field: value}))
    with pytest.raises(error) as e:
        c.handshake(CFG)
    assert type(e.value) is error and str(e.value).startswith(text)
    assert c.info is None and c.config is None and c.n_joints is None
    # the INFO named a session (hello_ok 1) in most cases: the client must not use it
    assert c.session_id == 0
    for call in (c.enable, c.disable, c.heartbeat, c.clear, c.end_session, lambda: c.set_joint_targets(CFG.home),
                 lambda: c.set_gripper(0.0), lambda: c.set_goal([0.1, 0.0, 0.3])):
        with pytest.raises(NotHandshakenError, match="call handshake"):
            call()
    assert [f.msg_type for f in port.frames] == [spec.HELLO]


def test_a_failed_handshake_forgets_the_previous_one():
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    port.on_write = answer_hello(limits_hash=HASH ^ 0x80000000)
    with pytest.raises(LimitsMismatchError):
        c.handshake(CFG)
    assert c.n_joints is None and c.info is None
    with pytest.raises(NotHandshakenError) as e:
        c.enable()
    assert str(e.value) == "call handshake(config) first: no motion before a checked handshake"


def test_handshake_accepts_any_config_like_object_and_masks_the_hash():
    class Meta:
        n_joints = 6

        def limits_hash(self):  # type: ignore[no-untyped-def]
            return HASH - (1 << 32)  # a negative Python int for the same u32

    c, port = script_client(answer_hello(limits_hash=HASH))
    with pytest.raises(LimitsMismatchError) as e:
        c.handshake(Meta())  # the host's own value is compared unmasked
    assert "of config '?' (?)" in str(e.value)
    assert sent(port)[2] == spec.p_hello(HASH, 6)  # but sent as its u32


def test_hello_without_a_handshake_keeps_the_session_it_opened():
    c, port = script_client(answer_hello(session_id=77))
    info = c.hello(HASH, 6)
    assert info.session_id == 77 and c.session_id == 77 and c.n_joints is None
    assert sent(port) == (spec.HELLO, 0, spec.p_hello(HASH, 6))
    c.heartbeat()  # the session's counters start at 1
    assert sent(port)[2] == spec.p_session(77, 1)
    c.heartbeat()
    c.hello(HASH, 6)  # a new HELLO: counters from 1 again
    c.heartbeat()
    assert sent(port)[2] == spec.p_session(77, 1)
    port.on_write = answer_hello(session_id=78, hello_ok=0)
    c.hello()
    assert c.session_id == 0 and sent(port)[2] == spec.p_hello(0, 0)
    port.on_write = answer_hello(session_id=0, hello_ok=1)
    c.hello()
    assert c.session_id == 0


def test_hello_answered_with_a_nack():
    def nack(code, detail):  # type: ignore[no-untyped-def]
        def on_write(port, data):  # type: ignore[no-untyped-def]
            for f in FrameDecoder().feed(data):
                if f.msg_type == spec.HELLO:
                    # a NACK of another type and one of another seq first: not the answer (BAD_LENGTH)
                    bad = int(ErrorCode.BAD_LENGTH)
                    port.rx += reply(spec.NACK, 0, struct.pack("<HBBBB", f.seq, spec.ENABLE, bad, 0, 0))
                    port.rx += reply(spec.NACK, 1, struct.pack("<HBBBB", f.seq + 1, spec.HELLO, bad, 0, 0))
                    port.rx += reply(spec.NACK, 2, struct.pack("<HBBBB", f.seq, spec.HELLO, code, detail, 0))
        return on_write

    c, port = script_client(nack(int(ErrorCode.VERSION_MISMATCH), 3))
    with pytest.raises(ProtocolVersionError) as e:
        c.hello()
    assert str(e.value) == "MCU speaks protocol version 3, this host speaks 2"
    c, port = script_client(nack(int(ErrorCode.UNSIGNED), 0))
    with pytest.raises(McuNackError) as e2:
        c.hello()
    assert e2.value.nack.code == ErrorCode.UNSIGNED and str(e2.value) == "MCU refused HELLO: UNSIGNED (detail 0)"
    assert type(e2.value) is McuNackError


def test_hello_answered_in_another_protocol_version():
    def v1(port, data):  # type: ignore[no-untyped-def]
        if any(f.msg_type == spec.HELLO for f in FrameDecoder().feed(data)):
            port.rx += reply(spec.INFO, 0, spec.p_info(info_fields(protocol_version=1)), version=1)

    c, port = script_client(v1)
    with pytest.raises(ProtocolVersionError) as e:
        c.hello()
    assert str(e.value) == "MCU speaks protocol version 1, this host speaks 2"
    assert c.stats.version_mismatch == 1 and c.stats.dropped == 1
    # the next HELLO starts without the old verdict
    port.on_write = answer_hello()
    assert c.hello().hello_ok == 1


def test_hello_with_no_answer_times_out_and_names_the_port():
    c, port = script_client()
    with pytest.raises(McuTimeoutError) as e:
        c.hello(timeout=0.02)
    assert str(e.value) == ("no INFO (answer to HELLO); is a dhlearn MCU on this port? from 'script' within 0.020 s")
    assert c.stats.timeouts == 1


# ----------------------------------------------------------------------------- the session's counter


def test_counter_runs_up_to_the_last_u32_and_then_needs_a_handshake():
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    c._counter = 0xFFFFFFFE
    c.heartbeat()
    assert sent(port)[2] == spec.p_session(0x5EC01D01, 0xFFFFFFFF)
    with pytest.raises(NotHandshakenError) as e:
        c.heartbeat()
    assert str(e.value) == "the session's counter is used up (2**32 - 1 commands): handshake again"
    c.handshake(CFG)  # a new session: counters from 1
    c.heartbeat()
    assert sent(port)[2] == spec.p_session(0x5EC01D01, 1)


def test_no_session_after_a_handshake_names_the_ended_session():
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    c.forget_session()
    assert c.session_id == 0
    for call in (c.enable, c.disable, c.clear, c.heartbeat, c.end_session, lambda: c.set_gripper(0.0),
                 lambda: c.set_goal([0.1, 0.0, 0.3]), lambda: c.set_joint_targets(CFG.home)):
        with pytest.raises(NotHandshakenError) as e:
            call()
        assert str(e.value) == "no session: call handshake(config) first (the previous session ended)"
    assert [f.msg_type for f in port.frames] == [spec.HELLO]


def test_estop_needs_no_session():
    c, port, fw = sim()
    ack = c.estop()
    assert sent(port) == (spec.ESTOP, 0, b"") and int(ack.state) == 3 and fw.state == 3


# ----------------------------------------------------------------------------- targets, goals, gripper: checked here


def test_targets_are_checked_before_anything_is_sent():
    c, port, fw = sim()
    c.handshake(CFG)
    c.enable()
    n = len(port.frames)
    q = np.asarray(CFG.home, dtype=np.float64)
    for bad, text in [(q[:5], "expected 6 joint targets, got shape (5,)"),
                      (np.append(q, 0.0), "expected 6 joint targets, got shape (7,)"),
                      (q.reshape(1, 6), "expected 6 joint targets, got shape (1, 6)")]:
        with pytest.raises(ValueError) as e:
            c.set_joint_targets(bad)
        assert str(e.value) == text
    for i in (0, 5):
        for v in (math.nan, math.inf, -math.inf):
            b = q.copy()
            b[i] = v
            with pytest.raises(ValueError, match="joint targets must be finite"):
                c.set_joint_targets(b)
    for v in (3.0000001e38, -3.0000001e38, 1e300):
        b = q.copy()
        b[3] = v
        with pytest.raises(ValueError, match="joint targets do not fit float32"):
            c.set_joint_targets(b)
    assert len(port.frames) == n
    # exactly 3.0e38 fits float32: sent (and refused by the MCU as out of range)
    b = q.copy()
    b[3] = 3.0e38
    counter = c.set_joint_targets(b)
    c.poll()
    assert len(port.frames) == n + 1 and c.nacks[-1].code == ErrorCode.OUT_OF_RANGE and c.nacks[-1].detail == 3
    with pytest.raises(McuNackError) as e:
        c.wait_state(counter)
    assert e.value.nack.code == ErrorCode.OUT_OF_RANGE
    # the counter was used (and checked by the MCU): the next frame carries the next one
    assert c.set_joint_targets(q) == counter + 1


def test_exchange_returns_the_echo_and_wait_ack_waits_for_the_ack():
    c, port, fw = sim()
    c.handshake(CFG)
    c.enable()
    q = np.asarray(CFG.home) + 0.01
    st = c.exchange(q)
    assert st.last_target_counter == c._counter and np.allclose(fw.target, q)
    counter = c.set_joint_targets(q - 0.02, wait_ack=True)
    assert sent(port)[2][8] == 1  # flags: ACK_REQUESTED
    assert c.wait_state(counter).last_target_counter == counter
    assert c.set_joint_targets(q) and sent(port)[2][8] == 0
    with pytest.raises(McuTimeoutError):
        c.wait_state(12345, timeout=0.01)  # a counter nobody sent


def test_wait_ack_raises_on_nack():
    c, port, fw = sim()
    c.handshake(CFG)  # not enabled: targets are refused NOT_ENABLED
    with pytest.raises(McuNackError) as e:
        c.set_joint_targets(CFG.home, wait_ack=True)
    assert e.value.nack.code == ErrorCode.NOT_ENABLED
    assert str(e.value) == "MCU refused SET_JOINT_TARGETS: NOT_ENABLED (detail 0)"


def test_target_and_echo_books_are_bounded():
    c, port, fw = sim()
    c.handshake(CFG)
    c.enable()
    q = np.asarray(CFG.home)
    counters = [c.set_joint_targets(q) for _ in range(70)]
    assert len(c._target_seqs) == 64 and list(c._target_seqs) == counters[-64:]
    c.poll()
    assert len(c._first_echo) <= 64
    assert c.wait_state(counters[-1]).last_target_counter == counters[-1]
    # the oldest echoes were dropped (nobody waited for them), the newest kept
    assert counters[0] not in c._first_echo


def test_first_echo_book_keeps_the_newest_64():
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    for k in range(1, 70):
        c._target_seqs[k] = k
    port.rx += b"".join(reply(spec.JOINT_STATE, k, spec.p_joint_state(js_fields(last_target_counter=k)))
                        for k in range(1, 70))
    c.poll()
    assert len(c._first_echo) == 64 and sorted(c._first_echo) == list(range(6, 70))
    # a second echo of the same counter does not replace the first (the MCU's reply)
    port.rx += reply(spec.JOINT_STATE, 70, spec.p_joint_state(js_fields(last_target_counter=69, t_us=999)))
    c.poll()
    assert c._first_echo[69].t_us == 1 and c.latest_state.t_us == 999


@pytest.mark.parametrize("goal", [[0.1, 0.0], [0.1, 0.0, 0.3, 0.0], [math.nan, 0.0, 0.3], [0.1, math.inf, 0.3],
                                  [0.1, 0.0, -math.inf]])
def test_goal_must_be_three_finite_numbers(goal):
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    with pytest.raises(ValueError) as e:
        c.set_goal(goal)
    assert str(e.value) == f"the goal must be 3 finite numbers (x y z, m), got {goal!r}"
    assert [f.msg_type for f in port.frames] == [spec.HELLO]


def test_goal_is_sent_as_the_spec_layout():
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    with pytest.raises(McuTimeoutError) as e:
        c.set_goal(np.array([[0.25], [-0.125], [0.5]]), timeout=0.01)
    assert sent(port) == (spec.SET_GOAL, 1, spec.p_goal(0x5EC01D01, 1, 0.25, -0.125, 0.5))
    assert str(e.value) == "no ACK of SETGOAL (seq 1) from 'script' within 0.010 s"


@pytest.mark.parametrize("opening", [math.nan, math.inf, -math.inf])
def test_gripper_opening_must_be_finite(opening):
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    with pytest.raises(ValueError) as e:
        c.set_gripper(opening)
    assert str(e.value) == f"gripper opening must be finite, got {opening!r}"
    assert len(port.frames) == 1


def test_gripper_needs_a_handshake():
    c, port = script_client()
    with pytest.raises(NotHandshakenError):
        c.set_gripper(0.0)
    with pytest.raises(NotHandshakenError):
        c.set_goal([0.1, 0.0, 0.3])
    assert port.frames == []


# ----------------------------------------------------------------------------- replies and states


def test_replies_are_matched_by_seq_and_a_nack_raises_with_the_command_name():
    def on_write(port, data):  # type: ignore[no-untyped-def]
        for f in FrameDecoder().feed(data):
            if f.msg_type == spec.HELLO:
                port.rx += reply(spec.INFO, 0, spec.p_info(info_fields()))
            elif f.msg_type == spec.ENABLE:
                # an ACK of another seq, then the NACK of this one
                port.rx += reply(spec.ACK, 1, struct.pack("<HBBI", f.seq + 7, f.msg_type, 1, 0))
                port.rx += reply(spec.NACK, 2, struct.pack("<HBBBB", f.seq, f.msg_type, int(ErrorCode.FAULT_LATCHED), 0, 0))

    c, port = script_client(on_write)
    c.handshake(CFG)
    with pytest.raises(McuNackError) as e:
        c.enable()
    assert e.value.nack == Nack(seq=1, msg_type=spec.ENABLE, code=int(ErrorCode.FAULT_LATCHED), detail=0)
    assert "ENABLE" in str(e.value) and c.stats.nacks == 1 and list(c.nacks) == [e.value.nack]
    assert len(c._replies) == 0 and c.stats.stale_replies == 1  # the ACK of a frame never sent: dropped


@pytest.mark.parametrize("code, lost", [(ErrorCode.NO_SESSION, True), (ErrorCode.BAD_SESSION, True),
                                        (ErrorCode.STALE_COUNTER, False), (ErrorCode.NOT_ENABLED, False)])
def test_nacks_that_say_the_session_is_gone_forget_it(code, lost):
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    hb = c.heartbeat()
    port.rx += reply(spec.NACK, 5, struct.pack("<HBBBB", hb, spec.HEARTBEAT, int(code), 0, 0))
    assert c.poll() == 1
    assert (c.session_id == 0) == lost and c.stats.nacks == 1


def test_read_state_returns_each_state_once_and_get_state_asks_for_a_new_one():
    c, port, fw = sim()
    with pytest.raises(McuTimeoutError) as e:
        c.read_state(timeout=0.01)
    assert str(e.value) == "no JOINT_STATE from 'sim' within 0.010 s"
    st = c.get_state()
    assert sent(port) == (spec.GET_STATE, 0, b"") and st.state == 0 and c.latest_state == st
    assert c.stats.states == 1 and c.latest_state_time > 0
    with pytest.raises(McuTimeoutError):
        c.read_state(timeout=0.01)  # already returned
    port.rx += port.fw.step(spec.frame(spec.GET_STATE, 50, b""), 0.0)
    assert c.read_state().t_us == st.t_us
    # get_state skips a state already waiting: it returns the answer to its own GET_STATE
    port.rx += reply(spec.JOINT_STATE, 1, spec.p_joint_state(js_fields(t_us=424242)))
    assert c.get_state().t_us != 424242


# ----------------------------------------------------------------------------- what comes in: counted


@pytest.mark.parametrize("first, second, gaps, lost, ooo", [
    (10, 11, 0, 0, 0), (10, 12, 1, 1, 0), (0xFFFF, 0, 0, 0, 0), (0xFFFF, 1, 1, 1, 0),
    (0, 0x7FFF, 1, 0x7FFE, 0), (0, 0x8000, 1, 0x7FFF, 0), (0, 0x8001, 0, 0, 1), (10, 10, 0, 0, 1), (10, 9, 0, 0, 1),
])
def test_sequence_gaps_at_their_bounds(first, second, gaps, lost, ooo):
    c, port = script_client()
    for seq in (first, second):
        port.rx += reply(spec.JOINT_STATE, seq, spec.p_joint_state(js_fields()))
    assert c.poll() == 2
    s = c.stats
    assert (s.seq_gaps, s.frames_lost, s.out_of_order, s.frames_rx, s.states) == (gaps, lost, ooo, 2, 2)


def test_every_kind_of_unusable_input_is_counted_and_dropped():
    c, port = script_client()
    good = reply(spec.JOINT_STATE, 0, spec.p_joint_state(js_fields()))
    body = bytearray(spec.body(spec.JOINT_STATE, 0, spec.p_joint_state(js_fields())))
    body[-1] ^= 0x01
    port.rx += (spec.wire(bytes(body))  # CRC error
                + b"\x05ab\x00"  # COBS error
                + spec.wire(spec.body(spec.HELLO, 1, b"")[:5])  # too short
                + b"\x01" * 300 + b"\x00"  # oversize
                + reply(spec.INFO, 2, b"\x00", version=3)  # another version
                + reply(0x99, 3, b"")  # unknown type
                + reply(spec.JOINT_STATE, 4, b"\x00" * 5)  # bad payload
                + reply(spec.HELLO, 5, spec.p_hello(1, 6))  # a host type coming back
                + good)
    assert c.poll() == 5
    s = c.stats
    assert (s.crc_errors, s.cobs_errors, s.length_errors, s.oversize, s.corrupted) == (1, 1, 1, 1, 4)
    assert (s.version_mismatch, s.unknown_type, s.bad_payload, s.states) == (1, 2, 1, 1)
    assert s.dropped == 4 + 1 + 2 + 1
    assert s.frames_rx == 5 and s.bytes_rx > 0 and c.latest_state is not None
    snap = c.stats
    snap.states = 99
    assert c.stats.states == 1  # a copy


def test_info_outside_a_hello_is_kept_for_the_next_hello_only():
    c, port = script_client()
    port.rx += reply(spec.INFO, 0, spec.p_info(info_fields(session_id=9)))
    c.poll()
    assert len(c._infos) == 1
    port.on_write = answer_hello(session_id=10)
    assert c.hello().session_id == 10  # the stale INFO was cleared by the HELLO


# ----------------------------------------------------------------------------- the fd path (a socket pair)


class FdPort(ScriptPort):
    def __init__(self, sock: socket.socket) -> None:
        super().__init__()
        self.sock = sock

    def fileno(self) -> int:
        return self.sock.fileno()


def test_fd_path_reads_and_writes_through_the_fd():
    a, b = socket.socketpair()
    a.setblocking(False)
    try:
        port = FdPort(a)
        c = McuClient("fd", timeout=SHORT, serial_port=port)
        assert c._fd == a.fileno()
        assert b.recv(16) == b"\x00" and port.tx == b"" and getattr(port, "writes", 0) == 0  # straight to the fd
        b.sendall(reply(spec.JOINT_STATE, 0, spec.p_joint_state(js_fields(t_us=5))))
        assert c.read_state().t_us == 5
        assert c.poll(0.0) == 0
        b.sendall(reply(spec.JOINT_STATE, 1, spec.p_joint_state(js_fields(t_us=6))))
        assert c.poll(SHORT) == 1 and c.latest_state.t_us == 6
        assert c.stats.bytes_rx == 2 * len(reply(spec.JOINT_STATE, 1, spec.p_joint_state(js_fields(t_us=6))))
        b.close()
        with pytest.raises(McuLinkError) as e:
            c.poll(SHORT)
        assert str(e.value) == "'fd': the other side closed the link"
    finally:
        a.close()


def test_fd_path_hands_what_the_kernel_does_not_take_to_pyserial():
    r, w = os.pipe()
    os.set_blocking(w, False)
    try:
        port = FdPort.__new__(FdPort)
        ScriptPort.__init__(port)
        port.fileno = lambda: w  # type: ignore[method-assign]
        c = McuClient("pipe", timeout=SHORT, serial_port=port)
        big = b"\x01" * (1 << 20)  # more than a pipe holds
        c._write(big)
        assert len(port.tx) > 0 and len(port.tx) < len(big)  # the rest went to pyserial's write
        assert c.stats.bytes_tx == 1 + len(big)
        # a full pipe: the kernel takes nothing, pyserial gets it all
        c._write(b"\x02\x03")
        assert bytes(port.tx[-2:]) == b"\x02\x03"
    finally:
        os.close(r)
        os.close(w)


def test_fd_read_errors_are_link_errors():
    # a pty master whose slave side is closed: select says readable, read fails (EIO)
    master, slave = os.openpty()
    tty.setraw(slave)  # no echo of the client's first delimiter
    try:
        port = ScriptPort()
        port.fileno = lambda: master  # type: ignore[attr-defined]
        c = McuClient("pty", timeout=SHORT, serial_port=port)
        os.close(slave)
        with pytest.raises(McuLinkError) as e:
            c.poll(SHORT)
        assert str(e.value).startswith("read from 'pty' failed: ")
    finally:
        os.close(master)


def test_a_read_that_fails_in_pyserial_is_a_link_error():
    class Bad(ScriptPort):
        def read(self, n):  # type: ignore[no-untyped-def]
            raise OSError("gone")

    c = McuClient("bad", timeout=SHORT, serial_port=Bad())
    with pytest.raises(McuLinkError) as e:
        c.poll()
    assert str(e.value) == "read from 'bad' failed: gone"


def test_polling_without_an_fd_waits_a_little_for_bytes():
    calls = []

    class Late(ScriptPort):
        def read(self, n):  # type: ignore[no-untyped-def]
            calls.append(n)
            if len(calls) == 3:  # poll(1.0)'s second look, after the short sleep, finds a frame
                return reply(spec.JOINT_STATE, 0, spec.p_joint_state(js_fields()))
            return b""

    c = McuClient("late", timeout=SHORT, serial_port=Late())
    assert c.poll(0.0) == 0 and len(calls) == 1  # no wait: one look
    assert c.poll(1.0) == 1 and len(calls) == 3 and calls[-1] == 65536


# ----------------------------------------------------------------------------- errors and timeouts, each call


def test_nack_error_carries_code_detail_and_names_them():
    e = McuNackError(Nack(seq=3, msg_type=0x10, code=int(ErrorCode.OUT_OF_RANGE), detail=2), "SET_JOINT_TARGETS")
    assert e.code is ErrorCode.OUT_OF_RANGE and e.detail == 2 and e.nack.seq == 3
    assert str(e) == "MCU refused SET_JOINT_TARGETS: OUT_OF_RANGE (detail 2)"
    u = McuNackError(Nack(seq=3, msg_type=0x10, code=200, detail=0), "ENABLE")
    assert u.code == 200 and not isinstance(u.code, ErrorCode) and str(u) == "MCU refused ENABLE: error 200 (detail 0)"


CALLS = {
    "enable": lambda c, t: c.enable(timeout=t),
    "disable": lambda c, t: c.disable(timeout=t),
    "end_session": lambda c, t: c.end_session(timeout=t),
    "estop": lambda c, t: c.estop(timeout=t),
    "clear": lambda c, t: c.clear(timeout=t),
    "set_gripper": lambda c, t: c.set_gripper(0.01, timeout=t),
    "set_goal": lambda c, t: c.set_goal([0.1, 0.0, 0.3], timeout=t),
    "targets_ack": lambda c, t: c.set_joint_targets(CFG.home, wait_ack=True, timeout=t),
    "exchange": lambda c, t: c.exchange(CFG.home, timeout=t),
    "wait_state": lambda c, t: c.wait_state(c.set_joint_targets(CFG.home), timeout=t),
    "read_state": lambda c, t: c.read_state(timeout=t),
    "get_state": lambda c, t: c.get_state(timeout=t),
    "hello": lambda c, t: c.hello(timeout=t),
    "handshake": lambda c, t: c.handshake(CFG, timeout=t),
}


@pytest.mark.parametrize("name", sorted(CALLS))
def test_every_call_waits_its_own_timeout(name):
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    port.on_write = None  # silent from now on
    c.timeout = 0.2
    with pytest.raises(McuTimeoutError) as e:
        CALLS[name](c, 0.011)
    assert "within 0.011 s" in str(e.value)
    # and without one, the client's default
    c2, port2 = script_client(answer_hello())
    c2.handshake(CFG)
    port2.on_write = None
    with pytest.raises(McuTimeoutError) as e:
        CALLS[name](c2, None)
    assert f"within {SHORT:.3f} s" in str(e.value)


def test_wait_state_raises_only_for_the_nack_of_its_own_frame():
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    counter = c.set_joint_targets(CFG.home)
    seq = c._target_seqs[counter]
    # a NACK of that seq but another type, and one of this type but another seq: neither is the answer
    port.rx += reply(spec.NACK, 0, struct.pack("<HBBBB", seq, spec.HEARTBEAT, int(ErrorCode.STALE_COUNTER), 0, 0))
    port.rx += reply(spec.NACK, 1, struct.pack("<HBBBB", seq + 1, spec.SET_JOINT_TARGETS, 4, 0, 0))
    with pytest.raises(McuTimeoutError):
        c.wait_state(counter, timeout=0.01)
    assert len(c._replies) == 0 and c.stats.stale_replies == 2  # neither names a frame this client sent
    port.rx += reply(spec.NACK, 2, struct.pack("<HBBBB", seq, spec.SET_JOINT_TARGETS, 4, 1, 0))
    with pytest.raises(McuNackError) as e:
        c.wait_state(counter, timeout=0.01)
    assert str(e.value) == "MCU refused SET_JOINT_TARGETS: OUT_OF_RANGE (detail 1)"
    assert len(c._replies) == 0


def test_a_state_returned_by_wait_state_is_not_returned_again_by_read_state():
    c, port, fw = sim()
    c.handshake(CFG)
    c.enable()
    st = c.exchange(CFG.home)
    assert c.latest_state == st
    with pytest.raises(McuTimeoutError):
        c.read_state(timeout=0.01)


def test_the_nack_of_hello_is_taken_from_the_replies():
    def on_write(port, data):  # type: ignore[no-untyped-def]
        for f in FrameDecoder().feed(data):
            if f.msg_type == spec.HELLO:
                port.rx += reply(spec.NACK, 0, struct.pack("<HBBBB", f.seq, spec.HELLO, int(ErrorCode.UNSIGNED), 0, 0))

    c, port = script_client(on_write)
    with pytest.raises(McuNackError):
        c.hello()
    assert len(c._replies) == 0 and len(c.nacks) == 1


def test_targets_are_read_as_float64_whatever_they_are_given_as():
    c, port, fw = sim()
    c.handshake(CFG)
    c.enable()
    text = [str(v) for v in CFG.home]
    c.set_joint_targets(text)  # numbers as text (a CSV row): converted, not refused
    assert sent(port)[2] == spec.p_targets(c.session_id, c._counter, list(CFG.home), 0)
    from decimal import Decimal

    c.set_joint_targets([Decimal(str(v)) for v in CFG.home])
    assert sent(port)[2] == spec.p_targets(c.session_id, c._counter, list(CFG.home), 0)


def test_limits_mismatch_names_the_config_and_its_source():
    c, port = script_client(answer_hello(limits_hash=HASH ^ 2))
    with pytest.raises(LimitsMismatchError) as e:
        c.handshake(CFG)
    assert str(e.value) == (f"MCU limits hash 0x{HASH ^ 2:08x} != 0x{HASH:08x} of config 'paper6r' ({CFG.source}): "
                            "the firmware was built for other joint limits or velocities")
    c, port = script_client(answer_hello(n_joints=5))
    with pytest.raises(LimitsMismatchError) as e:
        c.handshake(CFG)
    assert str(e.value) == f"MCU has 5 joints, config 'paper6r' ({CFG.source}) has 6"


def test_session_commands_before_any_handshake_name_the_missing_handshake():
    c, port = script_client()
    for call in (c.heartbeat, c.disable, c.clear, c.end_session):
        with pytest.raises(NotHandshakenError) as e:
            call()
        assert str(e.value) == "call handshake(config) first: no motion before a checked handshake"
    assert port.frames == []


def test_a_signing_client_signs_every_frame_and_the_firmware_accepts_them():
    clock = Clock()
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0, watchdog_periods=1000), key=KEY)
    port = SimPort(fw, clock)
    c = McuClient("signed", timeout=SHORT, serial_port=port, key=KEY)
    assert c.signing
    c.handshake(CFG)
    c.enable()
    st = c.exchange(np.asarray(CFG.home) + 0.01)
    assert st.last_target_counter == c._counter and fw.counters.rx_rejected == 0
    c.estop()
    assert fw.state == 3
    ts = []
    for f in port.frames:
        assert f.signed and f.seq == len(ts)
        assert spec.body(f.msg_type, f.seq, f.payload, key=KEY, timestamp=f.timestamp)[:-4] == \
            f.signed_data + f.mac  # the MAC is HMAC-SHA256(key, header | payload | timestamp)[:8]
        ts.append(f.timestamp)
    assert ts == sorted(set(ts)) and len(ts) == 4
    # an unsigned client is refused by that firmware
    c2 = McuClient("unsigned", timeout=SHORT, serial_port=SimPort(fw, clock))
    with pytest.raises(McuNackError) as e:
        c2.hello(HASH, 6)
    assert e.value.code == ErrorCode.UNSIGNED and not c2.signing


class FakeTime:
    """The client's clock: only sleeping advances it."""

    def __init__(self) -> None:
        self.t = 100.0

    def monotonic(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


class Counting(ScriptPort):
    """Gives a frame at the n-th read; fails the test (as a link error) after too many reads."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.reads, self.at = 0, at

    def read(self, n):  # type: ignore[no-untyped-def]
        self.reads += 1
        if self.reads > 10_000:
            raise OSError("read 10000 times: the wait never ended")
        if self.reads == self.at:
            return reply(spec.JOINT_STATE, 0, spec.p_joint_state(js_fields(t_us=77)))
        return b""


def test_a_zero_timeout_looks_once_and_gives_up(monkeypatch):
    import dhlearn.protocol.client as C

    monkeypatch.setattr(C, "time", FakeTime())
    port = Counting(at=0)
    c = McuClient("x", timeout=SHORT, serial_port=port)
    with pytest.raises(McuTimeoutError) as e:
        c.read_state(timeout=0.0)
    assert "within 0.000 s" in str(e.value) and port.reads == 1


def test_the_wait_polls_until_the_answer_comes_within_the_timeout(monkeypatch):
    import dhlearn.protocol.client as C

    clock = FakeTime()
    monkeypatch.setattr(C, "time", clock)
    port = Counting(at=5)
    c = McuClient("x", timeout=SHORT, serial_port=port)
    t0 = clock.t
    assert c.read_state(timeout=0.5).t_us == 77
    assert port.reads == 5 and clock.t - t0 == pytest.approx(2 * 0.0005)  # two short sleeps on the way
    # the same answer after the deadline is a timeout
    port2 = Counting(at=10_001)
    c2 = McuClient("y", timeout=SHORT, serial_port=port2)
    t0 = clock.t
    with pytest.raises(McuTimeoutError):
        c2.read_state(timeout=0.002)
    assert clock.t - t0 == pytest.approx(0.002, abs=0.0005 + 1e-12)


def test_poll_and_the_first_look_do_not_wait_on_a_silent_fd():
    a, b = socket.socketpair()
    try:
        c = McuClient("fd", timeout=SHORT, serial_port=FdPort(a))
        t0 = time.perf_counter()
        assert c.poll() == 0
        with pytest.raises(McuTimeoutError):
            c.read_state(timeout=0.01)
        # generous for a loaded machine; a wait of a second (a default of 1 s) would exceed it
        assert time.perf_counter() - t0 < 0.5
    finally:
        a.close()
        b.close()


def test_every_counter_counts_each_event():
    c, port = script_client()
    from dhlearn.protocol.messages import GetState

    mine = [c._send(GetState()) for _ in range(2)]  # frames of ours the two NACKs below answer
    js = lambda seq: reply(spec.JOINT_STATE, seq, spec.p_joint_state(js_fields()))  # noqa: E731
    nk = lambda seq: reply(spec.NACK, seq, struct.pack("<HBBBB", mine[seq - 15], spec.GET_STATE,  # noqa: E731
                                                       int(ErrorCode.NOT_ENABLED), 0, 0))
    port.rx += (js(0) + js(3) + js(7)  # two gaps: 2 + 3 frames lost
                + js(7) + js(7)  # two duplicates: out of order
                + reply(spec.INFO, 8, b"", version=1) + reply(spec.INFO, 9, b"", version=3)  # two foreign versions
                + reply(0x99, 10, b"") + reply(0x98, 11, b"")  # two unknown types
                + reply(spec.JOINT_STATE, 12, b"") + reply(spec.ACK, 13, b"\x00") + reply(spec.NACK, 14, b"")  # three bad
                + nk(15) + nk(16))
    assert c.poll() == 14
    s = c.stats
    assert (s.seq_gaps, s.frames_lost, s.out_of_order) == (2, 5, 2)
    assert (s.version_mismatch, s.unknown_type, s.bad_payload, s.nacks, s.states) == (2, 2, 3, 2, 5)
    assert s.dropped == 2 + 2 + 3 and len(c.nacks) == 2 and c._state_count == 5


def test_opening_a_url_passes_the_documented_defaults(monkeypatch):
    import serial

    seen = {}

    def fake(url, **kw):  # type: ignore[no-untyped-def]
        seen.update(kw, url=url)
        return ScriptPort()

    monkeypatch.setattr(serial, "serial_for_url", fake)
    c = McuClient("/dev/ttyTEST")
    assert c.timeout == 0.5 and seen == dict(url="/dev/ttyTEST", baudrate=1_000_000, timeout=0, write_timeout=1.0)
    McuClient("/dev/ttyTEST", timeout=2.5, baudrate=115200)
    assert seen == dict(url="/dev/ttyTEST", baudrate=115200, timeout=0, write_timeout=2.5)


def test_the_books_of_replies_infos_and_nacks_keep_the_newest():
    c, port = script_client()
    from dhlearn.protocol.messages import GetState

    assert [c._send(GetState()) for _ in range(430)] == list(range(430))  # the frames the answers name
    ack = lambda k: reply(spec.ACK, k & 0xFFFF, struct.pack("<HBBI", k, spec.GET_STATE, 1, k))  # noqa: E731
    port.rx += b"".join(ack(k) for k in range(300))
    c.poll()
    assert len(c._replies) == 256 and c._replies[0].seq == 300 - 256 and c._replies[-1].seq == 299
    port.rx += b"".join(reply(spec.INFO, k, spec.p_info(info_fields(session_id=k + 1))) for k in range(300, 310))
    c.poll()
    assert len(c._infos) == 8 and [i.session_id for i in c._infos] == list(range(303, 311))
    port.rx += b"".join(reply(spec.NACK, k, struct.pack("<HBBBB", k, spec.GET_STATE, 5, k & 0xFF, 0))
                        for k in range(310, 430))
    c.poll()
    assert len(c.nacks) == 100 and c.nacks[0].seq == 330 and c.nacks[-1].seq == 429 and c.stats.nacks == 120


def test_a_spurious_wakeup_reads_nothing_and_corrupts_nothing(monkeypatch):
    import dhlearn.protocol.client as C

    a, b = socket.socketpair()
    try:
        c = McuClient("fd", timeout=SHORT, serial_port=FdPort(a))
        frame = reply(spec.JOINT_STATE, 0, spec.p_joint_state(js_fields(t_us=9)))
        b.sendall(frame)

        def would_block(fd, n):  # type: ignore[no-untyped-def]
            raise BlockingIOError()

        # select says readable, the read would block (another reader, a spurious wake-up)
        monkeypatch.setattr(C, "os", SimpleNamespace(read=would_block, write=os.write))
        assert c.poll(SHORT) == 0 and c.stats.bytes_rx == 0
        monkeypatch.setattr(C, "os", os)
        assert c.poll(SHORT) == 1 and c.latest_state.t_us == 9 and c.stats.corrupted == 0
        assert c.stats.bytes_rx == len(frame)
    finally:
        a.close()
        b.close()


def test_wait_state_timeout_names_the_counter():
    c, port = script_client(answer_hello())
    c.handshake(CFG)
    counter = c.set_joint_targets(CFG.home)
    with pytest.raises(McuTimeoutError) as e:
        c.wait_state(counter, timeout=0.01)
    assert str(e.value) == f"no JOINT_STATE echoing target counter {counter} from 'script' within 0.010 s"


def test_each_timeout_is_counted():
    c, port = script_client()
    for k in range(3):
        with pytest.raises(McuTimeoutError):
            c.read_state(timeout=0.001)
    assert c.stats.timeouts == 3


# ----------------------------------------------------------------------------- which reply answers which frame
def _nack(seq: int, msg_type: int, code: int = int(ErrorCode.NOT_ENABLED), mcu_seq: int = 0) -> bytes:
    return reply(spec.NACK, mcu_seq, struct.pack("<HBBBB", seq, msg_type, code, 0, 0))


def test_a_pending_nack_of_an_earlier_targets_frame_answers_only_that_frame():
    """A NACK of targets frame 1 that nobody has waited for yet is not the answer of targets
    frame 2 (same type, other seq): not to its ACK wait, not to its JOINT_STATE wait."""
    first_seq: list[int] = []

    def on_write(port, data):  # type: ignore[no-untyped-def]
        for f in FrameDecoder().feed(data):
            if f.msg_type == spec.HELLO:
                port.rx += reply(spec.INFO, 0, spec.p_info(info_fields()))
            elif f.msg_type == spec.SET_JOINT_TARGETS:
                counter = struct.unpack_from("<II", f.payload)[1]
                if not first_seq:
                    first_seq.append(f.seq)
                    port.rx += _nack(f.seq, spec.SET_JOINT_TARGETS, mcu_seq=1)
                else:
                    port.rx += reply(spec.ACK, 2, struct.pack("<HBBI", f.seq, spec.SET_JOINT_TARGETS, 2, counter))
                    port.rx += reply(spec.JOINT_STATE, 3, spec.p_joint_state(js_fields(last_target_counter=counter)))

    c, port = script_client(on_write)
    c.handshake(CFG)
    c1 = c.set_joint_targets(CFG.home)
    c.poll()
    assert [r.seq for r in c._replies] == first_seq  # the NACK waits for its own frame's wait
    c2 = c.set_joint_targets(CFG.home, wait_ack=True)  # the ACK of frame 2, not frame 1's NACK
    assert c.wait_state(c2).last_target_counter == c2
    with pytest.raises(McuNackError) as e:
        c.wait_state(c1)
    assert e.value.nack.seq == first_seq[0] and len(c._replies) == 0


def test_a_late_nack_of_an_earlier_hello_is_not_the_answer_of_this_one():
    """The first HELLO goes unanswered (timeout); its NACK arrives while the second HELLO waits,
    just before the second one's INFO: the second hello() returns that INFO."""
    hellos: list[int] = []

    def on_write(port, data):  # type: ignore[no-untyped-def]
        for f in FrameDecoder().feed(data):
            if f.msg_type == spec.HELLO:
                hellos.append(f.seq)
                if len(hellos) == 2:
                    port.rx += _nack(hellos[0], spec.HELLO, int(ErrorCode.UNSIGNED), mcu_seq=1)
                    port.rx += reply(spec.INFO, 2, spec.p_info(info_fields(session_id=77)))

    c, port = script_client(on_write)
    with pytest.raises(McuTimeoutError):
        c.hello()
    assert c.hello().session_id == 77
    assert [r.seq for r in c._replies] == [hellos[0]]  # left for nobody: the first hello gave up


def _unanswered_targets(c, k: int) -> list[int]:  # type: ignore[no-untyped-def]
    """k targets frames that get no answer: their seqs."""
    from dhlearn.protocol.messages import GetState

    return [c._send(GetState()) for _ in range(k)]


def _is_remembered(c, port, seq: int) -> bool:  # type: ignore[no-untyped-def]
    """Whether a NACK naming ``seq`` (GET_STATE) is taken as an answer (not counted stale)."""
    before = c.stats.stale_replies
    port.rx += _nack(seq, spec.GET_STATE)
    c.poll()
    return c.stats.stale_replies == before


def test_the_newest_unanswered_frames_are_remembered_up_to_the_bound():
    from dhlearn.protocol.client import _UNANSWERED_KEPT

    c, port = script_client()
    seqs = _unanswered_targets(c, _UNANSWERED_KEPT + 5)
    assert len(c._unanswered) == _UNANSWERED_KEPT
    assert not _is_remembered(c, port, seqs[-_UNANSWERED_KEPT - 1])  # one past the bound: forgotten
    assert _is_remembered(c, port, seqs[-_UNANSWERED_KEPT])  # the oldest of the newest KEPT
    assert _is_remembered(c, port, seqs[-1])


def test_a_seq_used_again_after_the_wrap_counts_as_the_newest_frame():
    """After 65536 frames the seq wraps; a frame with a seq still remembered (its first use never
    answered) replaces that entry as the newest, so the bound forgets the older ones first. The
    client's seq counter is set to the wrapped value directly instead of sending 65536 frames."""
    from dhlearn.protocol.client import _UNANSWERED_KEPT

    c, port = script_client()
    a = _unanswered_targets(c, 3)[0]  # a, then two more
    c._tx_seq = a  # the wrap
    assert _unanswered_targets(c, 1) == [a]
    c._tx_seq = (a + 0x1000) & 0xFFFF  # far from the others, so no other seq is used again
    _unanswered_targets(c, _UNANSWERED_KEPT - 1)  # a's second use is now the oldest of the newest KEPT
    assert _is_remembered(c, port, a)
