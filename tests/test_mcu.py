"""The simulated microcontroller and the host client (docs/protocol.md).

Firmware tests drive the pure state machine with a manual clock (exact); client tests run the
real McuClient against it in-process through a pyserial-like shim; the end-to-end tests start
``dhlearn mcu-sim`` as a separate process and talk to it over a real pty and over TCP.

Budget: about 15 s (three simulator processes, the rest is in-process).
"""

from __future__ import annotations

import dataclasses
import math
import random
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import dhlearn.actuator
import dhlearn.mcu.firmware as firmware_mod
from dhlearn.config import load_robot_config
from dhlearn.mcu.firmware import Firmware, FirmwareSettings
from dhlearn.protocol.client import (
    LimitsMismatchError,
    McuClient,
    McuNackError,
    McuTimeoutError,
    NotHandshakenError,
    ProtocolVersionError,
)
from dhlearn.protocol._generated import TEST_WATCHDOG_PERIODS
from dhlearn.protocol.framing import FrameDecoder, encode_frame
from dhlearn.protocol.messages import (
    ACK_REQUESTED,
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
    MsgType,
    Nack,
    SetGripper,
    SetJointTargets,
    StatusFlags,
    decode_message,
    encode_message,
)

CFG = load_robot_config("paper6r")
LOWER = np.asarray(CFG.lower)
UPPER = np.asarray(CFG.upper)
VMAX = np.asarray(CFG.velocity)
HOME = np.asarray(CFG.home)
SERVO_DT = 1e-3  # the default 1 kHz servo tick
WATCHDOG = 5 * CFG.control.dt  # default: 5 control periods = 0.25 s
EXACT = 1e-12  # rad: firmware vs closed-form tracking (same float64 arithmetic, different order)
F32 = 1e-6  # rad: values that went through float32 on the wire
SIM_START_TIMEOUT = 30.0  # s: a cold Python start on a shared machine


def _other_limits_config():
    j = CFG.joints
    return dataclasses.replace(CFG, joints=(dataclasses.replace(j[0], upper=j[0].upper - 0.1),) + j[1:])


class Host:
    """Drives a Firmware frame by frame with a manual clock and decodes what it sends back.

    ``send(msg)`` sends a message instance; ``send(Cls, **fields)`` builds a session command
    with this host's session id and its next counter (and ``flags=0`` where the type has flags)."""

    def __init__(self, fw: Firmware, t: float = 0.0) -> None:
        self.fw, self.t, self.seq = fw, t, 0
        self.session, self.counter = 0, 0
        self.dec = FrameDecoder()

    def make(self, cls, **kw):  # type: ignore[no-untyped-def]
        names = {f.name for f in dataclasses.fields(cls)}
        if cls.SESSION:
            self.counter += 1
            kw = {"session_id": self.session, "counter": self.counter, **kw}
        if "flags" in names:
            kw.setdefault("flags", 0)
        return cls(**kw)

    def send(self, msg, at: float | None = None, **kw):  # type: ignore[no-untyped-def]
        if isinstance(msg, type):
            msg = self.make(msg, **kw)
        if at is not None:
            self.t = at
        out = self.fw.step(encode_message(msg, self.seq), self.t)
        self.seq = (self.seq + 1) & 0xFFFF
        replies = [decode_message(f) for f in self.dec.feed(out)]
        for r in replies:
            if isinstance(r, Info) and r.hello_ok:
                self.session, self.counter = r.session_id, 0
        return replies

    def hello(self, at: float | None = None) -> Info:
        (info,) = self.send(Hello(limits_hash=CFG.limits_hash(), n_joints=CFG.n_joints), at)
        assert isinstance(info, Info) and info.hello_ok == 1 and info.session_id != 0
        return info

    def wait_until(self, t: float):  # type: ignore[no-untyped-def]
        self.t = t
        return [decode_message(f) for f in self.dec.feed(self.fw.step(b"", t))]

    def enable(self, at: float = 0.0) -> None:
        self.hello(at)
        (ack,) = self.send(Enable)
        assert isinstance(ack, Ack) and ack.state == McuState.ENABLED


def quiet_fw(**kw) -> Firmware:  # type: ignore[no-untyped-def]
    """Firmware without the periodic state stream (replies only), booted at t = 0."""
    return Firmware(CFG, FirmwareSettings(state_rate_hz=0, **kw), now=0.0)


def expected_q(q0: np.ndarray, target: np.ndarray, t_cmd: float, t: float) -> np.ndarray:
    """Closed form of velocity-limited tracking between servo ticks (the firmware applies a target
    from the tick after it arrives)."""
    moving = (math.floor(t / SERVO_DT + 1e-9) - math.floor(t_cmd / SERVO_DT + 1e-9)) * SERVO_DT
    return q0 + np.clip(target - q0, -VMAX * moving, VMAX * moving)


def one(replies, cls):  # type: ignore[no-untyped-def]
    got = [r for r in replies if isinstance(r, cls)]
    assert len(got) == 1, replies
    return got[0]


# ----------------------------------------------------------------------------- firmware


def test_firmware_uses_the_shared_actuator_model():
    assert firmware_mod.track_targets is dhlearn.actuator.track_targets
    assert firmware_mod.clamp_targets is dhlearn.actuator.clamp_targets


def test_boots_disabled_and_refuses_motion():
    fw = quiet_fw()
    h = Host(fw)
    assert fw.state == McuState.DISABLED and fw.faults == FaultFlags.NONE
    nack = one(h.send(SetJointTargets, positions=tuple(HOME + 0.1), at=0.01), Nack)
    assert nack.code == ErrorCode.NO_SESSION  # no HELLO yet: nothing is even looked at
    h.wait_until(2.0)
    assert np.array_equal(fw.q, HOME)
    assert one(h.send(Enable), Nack).code == ErrorCode.NO_SESSION
    h.hello()
    nack = one(h.send(SetJointTargets, positions=tuple(HOME + 0.1)), Nack)
    assert nack.code == ErrorCode.NOT_ENABLED


def test_enable_needs_a_matching_hello():
    fw = quiet_fw()
    h = Host(fw)
    info = one(h.send(Hello(limits_hash=_other_limits_config().limits_hash(), n_joints=6)), Info)
    assert info.hello_ok == 0 and info.limits_hash == CFG.limits_hash() and info.session_id == 0
    assert one(h.send(Enable), Nack).code == ErrorCode.NO_SESSION
    assert one(h.send(Hello(limits_hash=CFG.limits_hash(), n_joints=5)), Info).hello_ok == 0  # joint count differs
    assert one(h.send(Enable), Nack).code == ErrorCode.NO_SESSION
    assert one(h.send(Hello(limits_hash=CFG.limits_hash(), n_joints=6)), Info).hello_ok == 1
    assert one(h.send(Enable), Ack).state == McuState.ENABLED
    # a later mismatching HELLO ends the session and takes the arm away from this host
    one(h.send(Hello(limits_hash=0, n_joints=6)), Info)
    assert fw.state == McuState.DISABLED and not fw.session_open
    assert one(h.send(Enable), Nack).code == ErrorCode.NO_SESSION


def test_tracks_targets_like_the_env():
    fw = quiet_fw()
    h = Host(fw)
    h.enable(at=0.0)
    target = np.array([1.0, -1.5, 0.5, -2.0, 1.5, 2.5])
    state = one(h.send(SetJointTargets, positions=tuple(target), at=0.0), JointState)  # the reply
    assert state.last_target_counter == h.counter
    # the env steps the same model at the control period; the firmware ticks at 1 kHz
    q_env = HOME.copy()
    for k in range(1, 21):
        q_env, _ = dhlearn.actuator.track_targets(q_env, target, VMAX, CFG.control.dt)
        h.send(Heartbeat, at=k * CFG.control.dt)
        np.testing.assert_allclose(fw.q, q_env, rtol=0, atol=EXACT)
    np.testing.assert_allclose(fw.q, expected_q(HOME, target, 0.0, 1.0), rtol=0, atol=EXACT)
    assert fw.state == McuState.ENABLED


def test_reports_velocity_and_moving():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    target = HOME + np.array([1.0, -1.0, 0.5, 0.5, -0.5, 1.0])
    h.send(SetJointTargets, positions=tuple(target), at=0.0105)
    st = one(h.send(GetState(), at=0.1005), JointState)
    np.testing.assert_allclose(st.qd, VMAX * np.sign(target - HOME), rtol=F32)
    assert st.status & StatusFlags.MOVING
    np.testing.assert_allclose(st.q, expected_q(HOME, target, 0.0105, 0.1005), atol=F32)
    h.send(Heartbeat, at=0.2)
    h.send(Heartbeat, at=0.4)
    h.send(Heartbeat, at=0.6)
    st = one(h.send(GetState(), at=0.8), JointState)
    assert not st.status & StatusFlags.MOVING
    np.testing.assert_allclose(st.q, target, atol=F32)
    assert st.velocities == (0.0,) * 6


def test_clamps_small_overshoot_into_the_limits():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    tol = fw.settings.range_tolerance
    target = UPPER + 0.5 * tol
    target[1] = LOWER[1] - 0.5 * tol
    st = one(h.send(SetJointTargets, positions=tuple(target)), JointState)
    assert st.status & StatusFlags.TARGET_CLAMPED
    expect = np.clip(target.astype(np.float32).astype(np.float64), LOWER, UPPER)
    assert np.array_equal(fw.target, expect)
    for k in range(1, 40):
        h.send(Heartbeat, at=0.1 * k)
    assert np.array_equal(fw.q, expect)
    assert np.all(fw.q <= UPPER) and np.all(fw.q >= LOWER)


BAD_TARGETS = [
    (2, math.nan, ErrorCode.NOT_FINITE),
    (0, math.inf, ErrorCode.NOT_FINITE),
    (5, -math.inf, ErrorCode.NOT_FINITE),
    (3, float(UPPER[3]) + 0.05, ErrorCode.OUT_OF_RANGE),
    (1, float(LOWER[1]) - 0.05, ErrorCode.OUT_OF_RANGE),
    (4, 1e30, ErrorCode.OUT_OF_RANGE),
]


@pytest.mark.parametrize("index, value, code", BAD_TARGETS)
def test_bad_targets_are_refused_and_never_move(index, value, code):
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    good = HOME + 0.05
    h.send(SetJointTargets, positions=tuple(good), at=0.0)
    h.send(Heartbeat, at=0.1)
    bad = good.copy()
    bad[index] = value
    nack = one(h.send(SetJointTargets, positions=tuple(bad), at=0.2), Nack)
    assert (nack.code, nack.detail, nack.seq) == (code, index, h.seq - 1)
    assert fw.counters.targets_applied == 1
    assert np.array_equal(fw.target, good.astype(np.float32).astype(np.float64))
    # bad commands do not feed the watchdog: it trips 0.25 s after the last good one (t = 0.1)
    for k in range(1, 30):
        h.send(SetJointTargets, positions=tuple(bad), at=0.2 + 0.01 * k)
    assert fw.state == McuState.FAULT and fw.faults & FaultFlags.WATCHDOG
    np.testing.assert_allclose(fw.q, good, atol=F32)  # reached the good target, no further


def test_wrong_joint_count_is_refused():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    nack = one(h.send(SetJointTargets, positions=(0.0,) * 5), Nack)
    assert (nack.code, nack.detail) == (ErrorCode.WRONG_JOINT_COUNT, 6)


def test_watchdog_fires_within_its_period_and_latches():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    target = HOME + np.array([2.0, -1.0, 1.0, 2.0, 1.0, 2.0])
    t1 = 0.0305
    h.send(SetJointTargets, positions=tuple(target), at=t1)
    assert fw.next_deadline() == pytest.approx(t1 + WATCHDOG)
    h.wait_until(t1 + WATCHDOG - 0.001)
    assert fw.state == McuState.ENABLED
    # one late call: the firmware stops the arm at the deadline, not at the call
    h.wait_until(t1 + WATCHDOG + 3.0)
    assert fw.state == McuState.FAULT and fw.faults == FaultFlags.WATCHDOG
    q_trip = expected_q(HOME, target, t1, t1 + WATCHDOG)
    np.testing.assert_allclose(fw.q, q_trip, rtol=0, atol=EXACT)
    assert np.array_equal(fw.target, fw.q) and np.all(fw.qd == 0)
    assert fw.counters.watchdog_trips == 1
    # the watchdog ended the session: nothing of it is accepted any more
    assert not fw.session_open
    assert one(h.send(Enable), Nack).code == ErrorCode.NO_SESSION
    assert one(h.send(Clear), Nack).code == ErrorCode.NO_SESSION
    # latched: in a new session nothing moves it, nothing but CLEAR unlatches it
    h.hello(at=10.0)
    assert one(h.send(Enable), Nack).code == ErrorCode.FAULT_LATCHED
    assert one(h.send(SetJointTargets, positions=tuple(HOME)), Nack).code == ErrorCode.FAULT_LATCHED
    h.send(Heartbeat, at=10.1)
    one(h.send(Disable), Ack)
    st = one(h.send(GetState()), JointState)
    assert st.state == McuState.FAULT and st.faults == FaultFlags.WATCHDOG
    np.testing.assert_allclose(fw.q, q_trip, rtol=0, atol=EXACT)
    assert one(h.send(Clear), Ack).state == McuState.DISABLED
    assert fw.faults == FaultFlags.NONE
    assert one(h.send(Enable), Ack).state == McuState.ENABLED
    np.testing.assert_allclose(fw.target, q_trip, rtol=0, atol=EXACT)  # no jump to the old target


def test_heartbeat_feeds_the_watchdog():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    target = HOME + 0.5
    h.send(SetJointTargets, positions=tuple(target), at=0.0)
    for k in range(1, 21):
        h.send(Heartbeat, at=k * 0.9 * WATCHDOG)
    assert fw.state == McuState.ENABLED
    np.testing.assert_allclose(fw.q, target, atol=F32)


def test_estop_latches_until_clear():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    h.send(SetJointTargets, positions=tuple(HOME + 1.0), at=0.0)
    assert one(h.send(Estop(), at=0.1005), Ack).state == McuState.ESTOP
    q_stop = fw.q
    np.testing.assert_allclose(q_stop, expected_q(HOME, HOME + 1.0, 0.0, 0.1005), rtol=0, atol=EXACT)
    assert fw.faults == FaultFlags.ESTOP and np.all(fw.qd == 0)
    assert one(h.send(SetJointTargets, positions=tuple(HOME)), Nack).code == ErrorCode.ESTOPPED
    assert one(h.send(Enable), Nack).code == ErrorCode.ESTOPPED
    assert one(h.send(SetGripper, opening=0.01), Nack).code == ErrorCode.ESTOPPED
    one(h.send(Disable), Ack)
    one(h.send(Hello(limits_hash=CFG.limits_hash(), n_joints=6)), Info)
    h.wait_until(30.0)
    assert fw.state == McuState.ESTOP and np.array_equal(fw.q, q_stop)
    assert not fw.session_open  # idle for longer than the watchdog: the session ended, the e-stop stays
    h.hello()
    assert fw.state == McuState.ESTOP
    assert one(h.send(Clear), Ack).state == McuState.DISABLED
    assert fw.faults == FaultFlags.NONE
    one(h.send(Enable), Ack)
    h.send(Heartbeat, at=30.1)
    assert np.array_equal(fw.q, q_stop)  # the pre-stop target is gone


def test_estop_wins_from_every_state():
    for setup in ("disabled", "enabled", "fault"):
        fw = quiet_fw()
        h = Host(fw)
        if setup != "disabled":
            h.enable()
        if setup == "fault":
            h.wait_until(1.0)
            assert fw.state == McuState.FAULT
        one(h.send(Estop()), Ack)
        assert fw.state == McuState.ESTOP and fw.faults & FaultFlags.ESTOP


def test_state_stream_at_a_fixed_rate():
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=100), now=5.0)
    dec = FrameDecoder()
    frames = []
    for k in range(1, 1001):  # one second, polled every millisecond
        frames += dec.feed(fw.step(b"", 5.0 + k * 1e-3))
    states = [decode_message(f) for f in frames]
    assert all(isinstance(s, JointState) for s in states)
    assert len(states) == 100
    t = np.array([s.t_us for s in states])
    assert np.all(np.abs(np.diff(t) - 10_000) <= 1)
    assert [f.seq for f in frames] == list(range(100))  # consecutive sequence numbers
    assert fw.next_deadline() == pytest.approx(5.0 + 1.01)


def test_gripper():
    fw = quiet_fw()
    h = Host(fw)
    assert one(h.send(Hello(limits_hash=CFG.limits_hash(), n_joints=6)), Info).hello_ok
    assert one(h.send(SetGripper, opening=0.04), Nack).code == ErrorCode.NOT_ENABLED
    one(h.send(Enable), Ack)
    one(h.send(SetGripper, opening=0.04, at=0.0), Ack)
    h.send(Heartbeat, at=0.2)
    assert fw.gripper == pytest.approx(CFG.gripper.speed * 0.2, abs=1e-12)
    h.send(Heartbeat, at=0.4)
    h.send(Heartbeat, at=0.6)
    assert fw.gripper == pytest.approx(0.04, abs=F32)
    assert (one(h.send(SetGripper, opening=math.nan), Nack).code) == ErrorCode.NOT_FINITE
    assert (one(h.send(SetGripper, opening=0.2), Nack).code) == ErrorCode.OUT_OF_RANGE
    assert (one(h.send(SetGripper, opening=-0.01), Nack).code) == ErrorCode.OUT_OF_RANGE
    assert fw.gripper_target == pytest.approx(0.04, abs=F32)


def test_version_unknown_type_and_bad_length():
    fw = quiet_fw()
    h = Host(fw)
    dec = FrameDecoder()
    for version in (1, 3, 0xFF):
        out = fw.step(encode_frame(MsgType.HELLO, 9, Hello(limits_hash=CFG.limits_hash(), n_joints=6).pack(), version=version), 0.0)
        (nack,) = [decode_message(f) for f in dec.feed(out)]
        assert (nack.code, nack.detail, nack.seq) == (ErrorCode.VERSION_MISMATCH, 2, 9)
        assert not fw.session_open
    for msg_type, payload, code in [
        (0x7E, b"", ErrorCode.UNKNOWN_TYPE),
        (MsgType.JOINT_STATE, b"", ErrorCode.UNKNOWN_TYPE),  # an MCU->host type sent to the MCU
        (MsgType.HELLO, b"\x01\x02", ErrorCode.BAD_LENGTH),
        (MsgType.SET_JOINT_TARGETS, b"\x00\x06\x00", ErrorCode.BAD_LENGTH),
        (MsgType.ENABLE, b"\x00" * 7, ErrorCode.BAD_LENGTH),
    ]:
        (nack,) = [decode_message(f) for f in dec.feed(fw.step(encode_frame(msg_type, 3, payload), 0.0))]
        assert (nack.msg_type, nack.code) == (msg_type, code)
    assert h.fw.counters.rx_rejected == 8


def test_replayed_or_older_targets_are_refused():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    first = encode_message(h.make(SetJointTargets, positions=tuple(HOME + 0.1)), 100)
    second = encode_message(h.make(SetJointTargets, positions=tuple(HOME + 0.2)), 101)
    dec = FrameDecoder()
    assert isinstance(decode_message(dec.feed(fw.step(first, 0.0))[0]), JointState)
    assert isinstance(decode_message(dec.feed(fw.step(second, 0.0))[0]), JointState)
    for replay in (first, second):
        (nack,) = [decode_message(f) for f in dec.feed(fw.step(replay, 0.0))]
        assert nack.code == ErrorCode.STALE_COUNTER
    assert np.array_equal(fw.target, (HOME + 0.2).astype(np.float32).astype(np.float64))
    # the counter is unsigned 32-bit and never wraps: a jump ahead is fine, anything below is stale
    big = SetJointTargets(session_id=h.session, counter=0xFFFF_FFF0, flags=0, positions=tuple(HOME))
    (st,) = [decode_message(f) for f in dec.feed(fw.step(encode_message(big, 5), 0.0))]
    assert isinstance(st, JointState) and st.last_target_counter == 0xFFFF_FFF0
    h.counter = 3  # a host that restarted its count inside the session is refused
    assert one(h.send(SetJointTargets, positions=tuple(HOME)), Nack).code == ErrorCode.STALE_COUNTER
    # another session's id is refused whatever its counter
    other = SetJointTargets(session_id=h.session ^ 1, counter=0xFFFF_FFFF, flags=0, positions=tuple(HOME))
    (nack,) = [decode_message(f) for f in dec.feed(fw.step(encode_message(other, 6), 0.0))]
    assert nack.code == ErrorCode.BAD_SESSION
    # a new session: its count starts at 1 again, and the old session's frames are dead
    h.hello()
    one(h.send(Enable), Ack)
    assert one(h.send(SetJointTargets, positions=tuple(HOME)), JointState).last_target_counter == 2
    for replay in (first, second):
        (nack,) = [decode_message(f) for f in dec.feed(fw.step(replay, 0.0))]
        assert nack.code == ErrorCode.BAD_SESSION
    assert fw.counters.targets_applied == 4


def test_session_ids_differ_and_are_never_zero():
    ids = set()
    for boot in range(20):
        fw = quiet_fw()
        h = Host(fw)
        for _ in range(5):
            ids.add(h.hello().session_id)
    assert len(ids) == 100 and 0 not in ids
    # even an entropy source that repeats itself never gives 0 nor the previous id twice in a row
    seq = iter([b"\0\0\0\0", b"\x01\0\0\0", b"\x01\0\0\0", b"\0\0\0\0", b"\x02\0\0\0"])
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0), now=0.0, entropy=lambda k: next(seq))
    h = Host(fw)
    assert [h.hello().session_id, h.hello().session_id] == [1, 2]


def test_session_ends_on_hello_end_session_and_watchdog_and_link_loss():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    one(h.send(EndSession), Ack)
    assert fw.state == McuState.DISABLED and not fw.session_open
    assert one(h.send(Enable), Nack).code == ErrorCode.NO_SESSION
    h.enable(at=1.0)
    fw.link_lost(1.01)  # the TCP connection closed
    assert fw.state == McuState.DISABLED and not fw.session_open and fw.faults == FaultFlags.NONE
    # while DISABLED the watchdog ends an idle session too (no fault: nothing was moving)
    h.hello(at=2.0)
    h.wait_until(2.0 + WATCHDOG + 0.01)
    assert not fw.session_open and fw.faults == FaultFlags.NONE and fw.state == McuState.DISABLED
    assert fw.counters.sessions_opened == 3 and fw.counters.sessions_ended == 3


def test_reserved_bits_and_fields_are_refused():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    for flags in (0x02, 0x80, 0xFF):
        nack = one(h.send(SetJointTargets, positions=tuple(HOME + 0.1), flags=flags), Nack)
        assert (nack.code, nack.detail) == (ErrorCode.RESERVED_BITS, 8)
    payload = bytearray(h.make(SetGripper, opening=0.01).pack())
    payload[8] = 1  # SET_GRIPPER.flags is reserved
    (nack,) = [decode_message(f) for f in h.dec.feed(fw.step(encode_frame(MsgType.SET_GRIPPER, 50, bytes(payload)), 0.0))]
    assert (nack.code, nack.detail) == (ErrorCode.RESERVED_BITS, 8)
    assert fw.counters.targets_applied == 0 and fw.counters.gripper_applied == 0


def test_ack_on_request():
    fw = quiet_fw()
    h = Host(fw)
    h.enable()
    replies = h.send(SetJointTargets, positions=tuple(HOME), flags=ACK_REQUESTED)
    assert [type(r) for r in replies] == [JointState, Ack]


def _enabled_holding_fw() -> tuple[Firmware, Host, np.ndarray]:
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0, watchdog_periods=1000), now=0.0)
    h = Host(fw)
    h.enable()
    target = HOME + 0.3
    h.send(SetJointTargets, positions=tuple(target))
    return fw, h, fw.target


@settings(max_examples=100, deadline=None)
@given(st.lists(st.binary(max_size=400), max_size=8))
def test_random_bytes_never_crash_and_never_move_the_target(chunks):
    fw, h, target = _enabled_holding_fw()
    frames_before = fw.counters.rx_frames
    for k, c in enumerate(chunks):
        fw.step(c, 0.01 * (k + 1))
    fw.step(b"\x00", 1.0)
    assert fw.counters.rx_frames == frames_before
    assert np.array_equal(fw.target, target) and fw.state == McuState.ENABLED


def _corrupt(rng: random.Random, wire: bytes) -> bytes:
    enc = bytearray(wire[:-1])
    while True:
        out = bytearray(enc)
        kind = rng.randrange(4)
        if kind == 0:
            for _ in range(rng.randint(1, 3)):
                out[rng.randrange(len(out))] ^= 1 << rng.randrange(8)
        elif kind == 1:
            out[rng.randrange(len(out))] = rng.randrange(256)
        elif kind == 2:
            del out[rng.randrange(len(out))]
        else:
            out.insert(rng.randrange(len(out) + 1), rng.randrange(256))
        if bytes(enc) not in bytes(out).split(b"\x00"):  # a 0x00 inserted at an end is not damage
            return bytes(out)


def test_corrupted_frames_are_never_applied():
    fw, h, target = _enabled_holding_fw()
    rng = random.Random(99)
    applied = 0
    dangerous = [Clear, Enable, Disable, EndSession]
    for i in range(1500):
        q = tuple(rng.uniform(lo, hi) for lo, hi in zip(CFG.lower, CFG.upper))
        if i % 2:
            msg = h.make(SetJointTargets, positions=q)
        elif i % 10 == 0:
            msg = Hello(limits_hash=CFG.limits_hash(), n_joints=6)
        else:
            msg = h.make(dangerous[i % len(dangerous)])
        before = (fw.target, fw.state, fw.counters.rx_frames, fw.session_open, fw.counters.applied)
        fw.step(_corrupt(rng, encode_message(msg, h.seq)) + b"\x00", h.t)
        after = (fw.target, fw.state, fw.counters.rx_frames, fw.session_open, fw.counters.applied)
        if not (np.array_equal(before[0], after[0]) and before[1:] == after[1:]):
            applied += 1
        if i % 100 == 0:  # a valid frame now and then: the link still works after garbage
            st = one(h.send(SetJointTargets, positions=q), JointState)
            assert st.last_target_counter == h.counter
            target = fw.target
    assert applied == 0
    assert fw.decoder.stats.corrupted >= 1500


# ----------------------------------------------------------------------------- client (in-process)


class FirmwareSerial:
    """A pyserial-like port wired to a Firmware on the real clock (no fd: the client polls)."""

    def __init__(self, fw: Firmware, mangle=None) -> None:  # type: ignore[no-untyped-def]
        self.fw, self.rx, self.mangle = fw, bytearray(), mangle
        self.t0 = time.monotonic()

    def _out(self, data: bytes) -> None:
        if self.mangle is not None:
            data = self.mangle(data)
        self.rx += data

    def write(self, data: bytes) -> int:
        self._out(self.fw.step(bytes(data), time.monotonic() - self.t0))
        return len(data)

    def read(self, n: int) -> bytes:
        self._out(self.fw.step(b"", time.monotonic() - self.t0))
        out = bytes(self.rx[:n])
        del self.rx[:n]
        return out

    def reset_input_buffer(self) -> None:
        self.rx.clear()

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass


def test_handshake_mismatch_refuses_before_anything_moves():
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=50), now=0.0)
    with McuClient("sim://", serial_port=FirmwareSerial(fw), timeout=0.5) as c:
        with pytest.raises(LimitsMismatchError, match="limits hash"):
            c.handshake(_other_limits_config())
        with pytest.raises(NotHandshakenError):
            c.enable()
        with pytest.raises(NotHandshakenError):
            c.set_joint_targets(HOME)
        with pytest.raises(NotHandshakenError):
            c.set_gripper(0.01)
        sent = c.stats.frames_tx
        assert fw.state == McuState.DISABLED and not fw.session_open
        # and the MCU refuses on its own account: an ENABLE sent anyway (any session id) is NACKed
        with pytest.raises(McuNackError) as e:
            c._command(Enable(session_id=1, counter=1), 0.5)
        assert e.value.code == ErrorCode.NO_SESSION
        assert c.stats.frames_tx == sent + 1
        assert fw.counters.targets_applied == 0 and np.array_equal(fw.q, HOME)
        five = dataclasses.replace(CFG, joints=CFG.joints[:5], home=CFG.home[:5])
        with pytest.raises(LimitsMismatchError, match="joints"):
            c.handshake(five)
        # the right config passes
        info = c.handshake(CFG)
        assert info.limits_hash == CFG.limits_hash() and c.n_joints == 6


class ForeignMcu(FirmwareSerial):
    """Answers every frame with a NACK VERSION_MISMATCH in protocol version 3."""

    def write(self, data: bytes) -> int:
        for f in FrameDecoder().feed(bytes(data)):
            self.rx += encode_frame(MsgType.NACK, 0, Nack(seq=f.seq, msg_type=f.msg_type, code=ErrorCode.VERSION_MISMATCH,
                                                          detail=3).pack(), version=3)
        return len(data)


def test_protocol_version_mismatch_refuses():
    with McuClient("sim://", serial_port=ForeignMcu(quiet_fw()), timeout=0.3) as c:
        with pytest.raises(ProtocolVersionError, match="version 3"):
            c.handshake(CFG)
        with pytest.raises(NotHandshakenError):
            c.enable()
        assert c.stats.version_mismatch >= 1


def test_client_refuses_bad_targets_locally():
    fw = quiet_fw()
    with McuClient("sim://", serial_port=FirmwareSerial(fw)) as c:
        c.handshake(CFG)
        c.enable()
        sent = c.stats.frames_tx
        for bad in ([math.nan] + [0.0] * 5, [0.0] * 5 + [math.inf], [0.0] * 5, [[0.0] * 6], [1e39] + [0.0] * 5):
            with pytest.raises(ValueError):
                c.set_joint_targets(bad)
        with pytest.raises(ValueError):
            c.set_gripper(math.nan)
        assert c.stats.frames_tx == sent
        # out of range is the MCU's call: it NACKs, the client raises, nothing moved
        with pytest.raises(McuNackError) as e:
            c.exchange(UPPER + 1.0)
        assert e.value.code == ErrorCode.OUT_OF_RANGE and e.value.detail == 0
        assert np.array_equal(fw.target, fw.q)
        st = c.exchange(HOME + 0.01)
        np.testing.assert_allclose(st.q, HOME, atol=0.01)
        assert c.set_joint_targets(HOME, wait_ack=True) == fw._counter
    assert fw.state == McuState.DISABLED and not fw.session_open  # leaving the block ended the session


def test_client_counts_corruption_and_sequence_gaps():
    fw = Firmware(CFG, FirmwareSettings(state_rate_hz=0), now=0.0)
    rng = random.Random(5)
    counts = {"corrupted": 0, "dropped": 0}

    def mangle(data: bytes) -> bytes:
        if not data:  # the client's empty polls must not consume the generator: the mangling then
            return data  # depends on the MCU's frames alone, not on how often a loaded host polled
        out = bytearray()
        for frame in data.split(b"\x00")[:-1]:
            r = rng.random()
            if r < 0.1:  # a flipped bit
                frame = bytearray(frame)
                frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
                out += bytes(frame) + b"\x00"
                counts["corrupted"] += 1
            elif r < 0.2:  # lost
                counts["dropped"] += 1
            else:
                out += frame + b"\x00"
        if rng.random() < 0.2:
            out = bytes(rng.randrange(1, 256) for _ in range(rng.randrange(1, 30))) + b"\x00" + out
        return bytes(out)

    with McuClient("sim://", serial_port=FirmwareSerial(fw), timeout=0.2) as c:
        c.handshake(CFG)
        c.enable()
        c._ser.mangle = mangle
        ok = 0
        for k in range(300):
            try:
                c.exchange(HOME + 0.001 * (k % 10), timeout=0.02)
                ok += 1
            except McuTimeoutError:
                pass
            c.heartbeat()
        s = c.stats
    assert ok > 200
    assert s.corrupted >= counts["corrupted"] > 0  # plus the injected garbage blocks
    # every frame corrupted or dropped shows as lost in the sequence (the last ones may not yet)
    assert counts["corrupted"] + counts["dropped"] - 3 <= s.frames_lost <= counts["corrupted"] + counts["dropped"]
    assert s.seq_gaps > 0 and s.timeouts == 300 - ok


def test_client_times_out_on_a_silent_port():
    class Silent(FirmwareSerial):
        def write(self, data: bytes) -> int:
            return len(data)

    with McuClient("sim://", serial_port=Silent(quiet_fw()), timeout=0.1) as c:
        t = time.monotonic()
        with pytest.raises(McuTimeoutError):
            c.handshake(CFG)
        assert 0.1 <= time.monotonic() - t < 1.0


def test_protocol_and_mcu_do_not_import_torch():
    code = (
        "import sys, dhlearn.protocol.client, dhlearn.mcu.firmware, dhlearn.mcu.transport, "
        "dhlearn.commands.mcu, dhlearn.commands.mcu_sim; assert 'torch' not in sys.modules, 'torch'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# ----------------------------------------------------------------------------- end to end


def _start_sim(*args: str) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen(
        [sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    r, _, _ = select.select([p.stdout], [], [], SIM_START_TIMEOUT)
    if not r:
        p.kill()
        pytest.fail("mcu-sim printed no port")
    url = p.stdout.readline().strip()
    assert url, p.stderr.read()
    return p, url


def _stop_sim(p: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
    p.send_signal(sig)
    try:
        assert p.wait(10) == 0, p.stderr.read()
    finally:
        if p.poll() is None:
            p.kill()


@pytest.fixture(scope="module")
def pty_sim():
    p, url = _start_sim("--pty")
    assert url.startswith("/dev/")
    yield url
    _stop_sim(p)


@pytest.fixture(scope="module")
def pty_sim_test_watchdog():
    """The simulator with the schema's test watchdog, for tests that are not about the watchdog and
    leave a session idle while something else runs (a loaded host: well past 250 ms)."""
    p, url = _start_sim("--pty", "--watchdog-periods", str(TEST_WATCHDOG_PERIODS))
    assert url.startswith("/dev/")
    yield url
    _stop_sim(p)


def test_end_to_end_over_a_pty(pty_sim):
    with McuClient(pty_sim, timeout=1.0) as c:
        with pytest.raises(LimitsMismatchError):
            c.handshake(_other_limits_config())
        st = c.get_state()
        assert st.state == McuState.DISABLED and not st.status & StatusFlags.SESSION
        c.handshake(CFG)
        c.clear()
        c.enable()
        q0 = c.get_state().q
        target = np.clip(q0 + np.array([0.3, -0.2, 0.2, 0.3, 0.3, -0.3]), LOWER, UPPER)
        t_start = time.monotonic()
        while True:
            st = c.exchange(target)
            if np.max(np.abs(st.q - target)) < 1e-5:
                break
            assert time.monotonic() - t_start < 3.0, st
            time.sleep(0.005)
        # the slowest joint needs max(|dq| / v) s; the sim runs on its real clock
        assert time.monotonic() - t_start >= np.max(np.abs(target - q0) / VMAX) - 0.02
        with pytest.raises(ValueError):
            c.set_joint_targets([math.nan] * 6)
        with pytest.raises(McuNackError) as e:
            c.exchange(np.where(np.arange(6) == 2, UPPER + 0.5, target))
        assert e.value.code == ErrorCode.OUT_OF_RANGE and e.value.detail == 2
        # garbage on the line: the MCU drops it, counts it, and the next command works
        c._ser.write(bytes(range(1, 200)) + b"\x00\x07\x07\x07\x00")
        st = c.exchange(target)
        assert st.rx_dropped >= 2 and st.state == McuState.ENABLED
        np.testing.assert_allclose(st.q, target, atol=1e-5)
        # watchdog: stop commanding; within its period (+ scheduling slack) it holds and latches
        t_last = time.monotonic()
        deadline = t_last + c.info.watchdog_ms / 1000 + 0.5
        while True:
            st = c.read_state(timeout=0.5)
            if st.state == McuState.FAULT:
                break
            assert time.monotonic() < deadline, st
        assert st.faults & FaultFlags.WATCHDOG
        assert time.monotonic() - t_last >= c.info.watchdog_ms / 1000 - 0.02
        assert not st.status & StatusFlags.SESSION  # the watchdog ended the session
        with pytest.raises(McuNackError) as e:
            c.enable()
        assert e.value.code == ErrorCode.NO_SESSION and c.session_id == 0
        with pytest.raises(NotHandshakenError):
            c.clear()  # the client knows now: nothing more is sent in a dead session
        c.handshake(CFG)
        with pytest.raises(McuNackError) as e:
            c.enable()
        assert e.value.code == ErrorCode.FAULT_LATCHED
        c.clear()
        c.enable()
        c.estop()
        with pytest.raises(McuNackError) as e:
            c.enable()
        assert e.value.code == ErrorCode.ESTOPPED
        time.sleep(0.1)
        assert c.get_state().state == McuState.ESTOP
        c.clear()
        assert c.get_state().state == McuState.DISABLED
        s = c.stats
        assert s.corrupted == 0 and s.frames_lost == 0 and s.states > 0


def test_cli_against_the_pty_sim(pty_sim, capsys):
    from dhlearn.cli import main

    assert main(["mcu", "status", "--port", pty_sim]) == 0
    assert "handshake OK" in capsys.readouterr().out
    assert main(["mcu", "move", "5", "-30", "-20", "0", "45", "0", "--deg", "--port", pty_sim]) == 0
    out = capsys.readouterr().out
    assert "DISABLED" in out and "+5.00, -30.00, -20.00, +0.00, +45.00, +0.00" in out
    assert main(["mcu", "move", "0", "0", "0", "0", "9", "0", "--port", pty_sim]) == 2
    err = capsys.readouterr().err
    assert "target 4 (j5)" in err and "nothing was sent" in err
    assert main(["mcu", "estop", "--port", pty_sim]) == 0
    assert main(["mcu", "move", "0", "0", "0", "0", "0", "0", "--port", pty_sim]) == 1
    assert "ESTOPPED" in capsys.readouterr().err
    assert main(["mcu", "clear", "--port", pty_sim]) == 0
    assert main(["mcu", "gripper", "20", "--mm", "--port", pty_sim]) == 0
    assert "gripper   20.0 mm" in capsys.readouterr().out


def test_end_to_end_over_tcp():
    p, url = _start_sim("--tcp", "0", "--rate", "50")
    try:
        assert url.startswith("socket://127.0.0.1:")
        with McuClient(url, timeout=1.0) as c:
            info = c.handshake(CFG)
            assert info.state_rate_hz == 50
            c.enable()
            c.exchange(HOME + 0.01)
            counter = c.set_joint_targets(HOME + 0.02)
            st = c.wait_state(counter)
            assert st.state == McuState.ENABLED and st.last_target_counter == counter
    finally:
        _stop_sim(p, signal.SIGINT)


@pytest.mark.parametrize("argv, what", [
    (["move", "0", "0", "0", "0", "0", "0", "--tol", "-1", "--max-time", "nan"], "--tol"),
    (["move", "0", "0", "0", "0", "0", "0", "--max-time", "nan"], "--max-time"),
    (["move", "0", "0", "0", "0", "0", "0", "--rate", "-1"], "--rate"),
    (["move", "0", "0", "0", "0", "0", "0", "--rate", "0"], "--rate"),
    (["move", "0", "0", "0", "0", "0", "0", "--rate", "inf"], "--rate"),
    (["move", "nan", "0", "0", "0", "0", "0"], "target 0 (j1) is not finite"),
    (["move", "1e30", "0", "0", "0", "0", "0"], "target 0 (j1)"),
    (["move", "0", "0", "0", "0", "0"], "has 6 joints, got 5"),
    (["move", "0", "0", "0", "0", "0", "0", "--timeout", "0"], "--timeout"),
    (["enable", "--hold", "-2"], "--hold"),
    (["enable", "--hold", "nan"], "--hold"),
    (["gripper", "0.5"], "gripper opening"),
    (["gripper", "nan", "--mm"], "gripper opening"),
    (["status", "--baud", "0"], "--baud"),
])
def test_cli_checks_every_number_before_the_port_opens(argv, what, capsys):
    """Issue 11, item 5: no bad number reaches the MCU; the port is not even opened (it does not exist)."""
    from dhlearn.cli import main

    assert main(["mcu", *argv, "--port", "/nonexistent/tty"]) == 2
    err = capsys.readouterr().err
    assert what in err and "nothing was sent" in err and "cannot open" not in err


def test_cli_rate_slower_than_the_watchdog_is_refused_before_enable(pty_sim, capsys):
    from dhlearn.cli import main

    assert main(["mcu", "move", *map(str, HOME), "--rate", "2", "--port", pty_sim]) == 2
    assert "slower than the MCU's watchdog" in capsys.readouterr().err
    with McuClient(pty_sim, timeout=1.0) as c:
        assert c.get_state().state == McuState.DISABLED


def test_status_does_not_end_another_hosts_session(pty_sim_test_watchdog, capsys):
    from dhlearn.cli import main

    pty_sim = pty_sim_test_watchdog

    with McuClient(pty_sim, timeout=1.0) as c:
        c.handshake(CFG)
        c.enable()
        assert main(["mcu", "status", "--port", pty_sim]) == 0
        assert "session   open (another host)" in capsys.readouterr().out
        assert c.exchange(HOME).state == McuState.ENABLED  # still ours


def test_sim_binds_loopback_unless_given_a_key(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--tcp", "0", "--host", "0.0.0.0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a loopback address" in r.stderr and "--key" in r.stderr
    bad = tmp_path / "short.key"
    bad.write_text("abcd")
    r = subprocess.run([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--tcp", "0", "--key", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and str(bad) in r.stderr and "2 bytes" in r.stderr


def test_signed_session_end_to_end_over_tcp(tmp_path, capsys):
    """A non-loopback bind with a key: the client signs; without the key nothing but ESTOP is accepted."""
    from dhlearn.protocol.signing import load_key

    key_file = tmp_path / "mcu.key"
    key_file.write_text(bytes(range(40, 72)).hex() + "\n")
    p, url = _start_sim("--tcp", "0", "--host", "0.0.0.0", "--key", str(key_file))
    try:
        url = url.replace("0.0.0.0", "127.0.0.1")
        with McuClient(url, timeout=1.0) as c:  # no key: everything but ESTOP is refused
            with pytest.raises(McuNackError) as e:
                c.handshake(CFG)
            assert e.value.code == ErrorCode.UNSIGNED and "UNSIGNED" in str(e.value)
            assert c.estop().state == McuState.ESTOP
        from dhlearn.cli import main

        assert main(["mcu", "status", "--hello", "--port", url]) == 1  # no --key: refused, and told why
        assert "UNSIGNED" in (err := capsys.readouterr().err) and "give --key FILE" in err
        with McuClient(url, timeout=1.0, key=load_key(key_file)) as c:
            info = c.handshake(CFG)
            assert info.flags & 1
            c.clear()
            c.enable()
            st = c.exchange(HOME + 0.01)
            assert st.state == McuState.ENABLED and st.status & StatusFlags.SIGNING
    finally:
        _stop_sim(p, signal.SIGINT)
