"""The simulated firmware at its edges (issue 16), in process on a manual clock, fast.

Frames are built with the encoder written from docs/protocol.md alone
(tests/conformance/spec_codec.py) and the firmware's answers are parsed with its decoder, so a
layout the package gets wrong is not agreed with. Every limit is tried at the limit and one step
past it: the watchdog deadline (one tick before, at), the range tolerance (at lo - tol, one ulp
beyond), the gripper's, the reach bound, the settings' bounds, the state stream's schedule;
every refusal is reached by a frame of its own, and checked to move nothing.
"""

from __future__ import annotations

import math
import struct
from types import SimpleNamespace

import numpy as np
import pytest

from conformance import spec_codec as spec  # tests/ is on sys.path
from dhlearn.actuator import track_targets
from dhlearn.config import RobotConfig, load_robot_config, reach_bound
from dhlearn.mcu.firmware import FIRMWARE_VERSION, Firmware, FirmwareCounters, FirmwareSettings
from dhlearn.protocol.messages import ErrorCode as E

CFG = load_robot_config("paper6r")
HASH = CFG.limits_hash()
N = CFG.n_joints
LO = np.asarray(CFG.lower)
HI = np.asarray(CFG.upper)
VMAX = np.asarray(CFG.velocity)
HOME = np.asarray(CFG.home)
DT = CFG.control.dt  # 0.05 s
TOL = 0.01  # rad: spec's RANGE_TOLERANCE_RAD
GTOL = 0.002  # m: spec's GRIPPER_TOLERANCE_M
KEY = bytes(range(0x20, 0x40))
# spec states and flags
DISABLED, ENABLED, FAULT, ESTOP = 0, 1, 2, 3
S_SESSION, S_MOVING, S_GRIPPER, S_CLAMPED, S_SIGNING, S_GOAL = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20


class Rig:
    """One firmware, a clock, a host that speaks the spec."""

    def __init__(self, *, key: bytes | None = None, sign: bool = False, entropy=None, policy=None,  # type: ignore[no-untyped-def]
                 cfg: RobotConfig = CFG, **settings) -> None:
        kw = dict(state_rate_hz=0)
        kw.update(settings)
        extra = {} if entropy is None else {"entropy": entropy}
        self.fw = Firmware(cfg, FirmwareSettings(**kw), now=0.0, key=key, policy=policy, **extra)
        self.t = 0.0
        self.seq = 0
        self.sid = 0
        self.counter = 0
        self.stream = spec.Stream()
        self.key = key if sign else None
        self.ts = 1

    def raw(self, body_or_wire: bytes, at: float | None = None) -> list:
        if at is not None:
            self.t = at
        return self.stream.feed(self.fw.step(body_or_wire, self.t))

    def send(self, msg_type: int, payload: bytes = b"", at: float | None = None, **kw) -> list:  # type: ignore[no-untyped-def]
        if self.key is not None and "key" not in kw:
            kw = dict(kw, key=self.key, timestamp=self.ts)
            self.ts += 1
        w = spec.frame(msg_type, self.seq, payload, **kw)
        self.seq = (self.seq + 1) & 0xFFFF
        out = self.raw(w, at)
        for r in out:
            if r.msg_type == spec.INFO and r.fields["hello_ok"]:
                self.sid, self.counter = r.fields["session_id"], 0
        return out

    def cmd(self, msg_type: int, *args, at: float | None = None, counter: int | None = None, sid: int | None = None):  # type: ignore[no-untyped-def]
        """A session command with the next counter (or the given one)."""
        c = self.counter + 1 if counter is None else counter
        self.counter = max(self.counter, c)
        s = self.sid if sid is None else sid
        if msg_type == spec.SET_JOINT_TARGETS:
            p = spec.p_targets(s, c, *args)
        elif msg_type == spec.SET_GRIPPER:
            p = spec.p_gripper(s, c, *args)
        elif msg_type == spec.SET_GOAL:
            p = spec.p_goal(s, c, *args)
        else:
            p = spec.p_session(s, c)
        return self.send(msg_type, p, at)

    def hello(self, at: float | None = None, limits_hash: int = HASH, n: int = N):  # type: ignore[no-untyped-def]
        (r,) = self.send(spec.HELLO, spec.p_hello(limits_hash, n), at)
        assert r.msg_type == spec.INFO
        return r.fields

    def enable(self, at: float | None = None) -> None:
        self.hello(at)
        (a,) = self.cmd(spec.ENABLE)
        assert a.msg_type == spec.ACK and a.fields["state"] == ENABLED

    def state(self) -> dict:
        (r,) = self.send(spec.GET_STATE)
        return r.fields


def nack_of(replies) -> tuple[int, int]:  # type: ignore[no-untyped-def]
    (r,) = [r for r in replies if r.msg_type == spec.NACK]
    return r.fields["code"], r.fields["detail"]


def only(replies, t):  # type: ignore[no-untyped-def]
    got = [r for r in replies if r.msg_type == t]
    assert len(got) == 1, replies
    return got[0].fields


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def next_f32(x: float, direction: float) -> float:
    """The float32 next to x (a float32) toward direction."""
    i = struct.unpack("<i", struct.pack("<f", x))[0]
    up = direction > x
    i += 1 if (up == (x >= 0)) else -1
    if x == 0:
        i = 1 if up else -2147483647
    return struct.unpack("<f", struct.pack("<i", i))[0]


# ----------------------------------------------------------------------------- settings and construction


@pytest.mark.parametrize("kw", [dict(servo_rate_hz=1), dict(servo_rate_hz=65535), dict(state_rate_hz=0),
                                dict(state_rate_hz=65535), dict(watchdog_periods=1), dict(watchdog_periods=1000),
                                dict(range_tolerance=0.0), dict(gripper_tolerance=0.0)])
def test_settings_at_their_bounds_are_accepted(kw):
    s = FirmwareSettings(**kw)
    for k, v in kw.items():
        assert getattr(s, k) == v


@pytest.mark.parametrize("kw, text", [
    (dict(servo_rate_hz=0), "servo_rate_hz must be 1..65535, got 0"),
    (dict(servo_rate_hz=65536), "servo_rate_hz must be 1..65535, got 65536"),
    (dict(state_rate_hz=-1), "state_rate_hz must be 0..65535, got -1"),
    (dict(state_rate_hz=65536), "state_rate_hz must be 0..65535, got 65536"),
    (dict(watchdog_periods=0), "watchdog_periods must be 1..1000, got 0"),
    (dict(watchdog_periods=1001), "watchdog_periods must be 1..1000, got 1001"),
    (dict(range_tolerance=-5e-324), "tolerances must be >= 0"),
    (dict(gripper_tolerance=-5e-324), "tolerances must be >= 0"),
    (dict(range_tolerance=math.nan), "tolerances must be >= 0"),
])
def test_settings_one_past_their_bounds_are_refused(kw, text):
    with pytest.raises(ValueError) as e:
        FirmwareSettings(**kw)
    assert str(e.value) == text


def test_defaults_are_the_spec_values():
    s = FirmwareSettings()
    assert (s.servo_rate_hz, s.state_rate_hz, s.watchdog_periods, s.range_tolerance, s.gripper_tolerance) == \
        (1000, 100, 5, TOL, GTOL)


def _cfg_with_rate(rate_hz: float) -> RobotConfig:
    d = CFG.to_dict()
    d["control"]["rate_hz"] = rate_hz
    return RobotConfig.from_dict(d, source="test.yaml")


@pytest.mark.parametrize("rate_hz, periods, ok", [
    (1000.0, 1, True),  # 1 ms: the smallest INFO.watchdog_ms (a config's rate is at most 1000 Hz)
    (1000.0 / 65.535, 1000, True),  # 65535 ms
    (1000.0 / 65.536, 1000, False),  # 65536 ms
])
def test_watchdog_must_fit_info_watchdog_ms(rate_hz, periods, ok):
    cfg = _cfg_with_rate(rate_hz)
    if ok:
        fw = Firmware(cfg, FirmwareSettings(watchdog_periods=periods, state_rate_hz=0))
        assert fw.info.watchdog_ms == round(periods * 1000 / rate_hz)
    else:
        with pytest.raises(ValueError, match=r"does not fit INFO\.watchdog_ms \(1\.\.65535 ms\)"):
            Firmware(cfg, FirmwareSettings(watchdog_periods=periods, state_rate_hz=0))


def test_more_joints_than_a_frame_holds_is_refused():
    with pytest.raises(ValueError) as e:
        Firmware(SimpleNamespace(n_joints=29))  # type: ignore[arg-type]
    assert str(e.value) == "29 joints do not fit a frame (max 28)"


def test_boot_state_and_info():
    r = Rig(key=KEY, policy=lambda q, qt, g: qt, servo_rate_hz=500, state_rate_hz=50)
    fw = r.fw
    assert fw.state == DISABLED and fw.faults == 0 and not fw.session_open and fw.signing and not fw.goal_mode
    assert np.array_equal(fw.q, HOME) and np.array_equal(fw.target, HOME) and np.array_equal(fw.qd, np.zeros(N))
    assert fw.gripper == 0.0 and fw.gripper_target == 0.0
    assert int(fw.status) == S_SIGNING
    i = fw.info
    want = dict(protocol_version=2, fw_major=FIRMWARE_VERSION[0], fw_minor=FIRMWARE_VERSION[1],
                fw_patch=FIRMWARE_VERSION[2], n_joints=N, hello_ok=0, max_frame=281, limits_hash=HASH,
                servo_rate_hz=500, state_rate_hz=50, watchdog_ms=250, flags=0x03, implementation=1, session_id=0)
    assert {k: int(getattr(i, k)) for k in want} == want
    assert Rig().fw.info.flags == 0
    assert fw.counters == FirmwareCounters()
    # q0 is copied, not aliased
    q0 = HOME + 0.1
    fw2 = Firmware(CFG, FirmwareSettings(state_rate_hz=0), q0=q0)
    q0[0] = 9.0
    assert fw2.q[0] == HOME[0] + 0.1


# ----------------------------------------------------------------------------- HELLO and sessions


def test_hello_opens_a_session_only_when_hash_and_joint_count_match():
    r = Rig()
    for h, n in [(HASH ^ 1, N), (HASH, N - 1), (HASH, N + 1)]:
        f = r.hello(limits_hash=h, n=n)
        assert f["hello_ok"] == 0 and f["session_id"] == 0 and not r.fw.session_open
    f = r.hello()
    assert f["hello_ok"] == 1 and f["session_id"] == r.fw._session != 0 and r.fw.session_open
    assert r.fw.counters.sessions_opened == 1 and r.fw.info.session_id == f["session_id"]
    # a refused HELLO ends the open session too
    r.enable()
    r.hello(limits_hash=HASH ^ 1)
    assert not r.fw.session_open and r.fw.state == DISABLED and r.fw.counters.sessions_ended == 2


def test_session_ids_skip_zero_and_the_previous_id():
    ids = iter([0, 7, 7, 0, 7, 9])
    r = Rig(entropy=lambda k: next(ids).to_bytes(k, "little"))
    assert r.hello()["session_id"] == 7
    assert r.hello()["session_id"] == 9  # 7 again and 0 are skipped


def test_session_commands_need_the_open_session_and_a_rising_counter():
    r = Rig()
    assert nack_of(r.cmd(spec.HEARTBEAT, sid=1)) == (E.NO_SESSION, 0)
    r.hello()
    assert nack_of(r.cmd(spec.ENABLE, sid=r.sid ^ 1)) == (E.BAD_SESSION, 0)
    assert only(r.cmd(spec.ENABLE, counter=5), spec.ACK)["counter"] == 5
    assert nack_of(r.cmd(spec.DISABLE, counter=5)) == (E.STALE_COUNTER, 0)
    assert nack_of(r.cmd(spec.DISABLE, counter=4)) == (E.STALE_COUNTER, 0)
    assert only(r.cmd(spec.DISABLE, counter=6), spec.ACK)["counter"] == 6
    assert r.fw.counters.rx_rejected == 4
    # the counter restarts with the session
    r.hello()
    assert only(r.cmd(spec.ENABLE, counter=1), spec.ACK)["counter"] == 1


def test_end_session_holds_and_disables():
    r = Rig()
    r.enable()
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME + 0.2), at=0.0)
    a = only(r.cmd(spec.END_SESSION, at=0.01), spec.ACK)
    assert a["state"] == DISABLED and not r.fw.session_open
    assert np.array_equal(r.fw.target, r.fw.q) and np.all(r.fw.qd == 0)
    assert nack_of(r.cmd(spec.HEARTBEAT)) == (E.NO_SESSION, 0)
    assert r.fw.next_deadline() == math.inf


def test_link_lost_ends_the_session_and_answers_what_step_would():
    r = Rig(state_rate_hz=100)
    r.enable()
    out = r.fw.link_lost(0.01)
    assert not r.fw.session_open and r.fw.state == DISABLED
    assert len(spec.Stream().feed(out)) == 1  # the state frame due at 10 ms


# ----------------------------------------------------------------------------- the watchdog


def test_watchdog_trips_at_its_deadline_not_a_tick_before():
    r = Rig()
    r.enable(at=0.0)
    wd = 5 * DT
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME + 1.0), at=0.0)
    r.raw(b"", math.nextafter(wd, 0.0))
    assert r.fw.state == ENABLED and r.fw.session_open
    r.raw(b"", 10.0)  # long after: the arm held where it was at the deadline
    assert r.fw.state == FAULT and r.fw.faults == 0x01 and not r.fw.session_open
    expect, _ = track_targets(HOME, HOME + 1.0, VMAX, math.floor(wd * 1000 + 1e-9) / 1000)
    assert np.allclose(r.fw.q, expect, atol=1e-12) and np.array_equal(r.fw.target, r.fw.q)
    assert r.fw.counters.watchdog_trips == 1 and r.fw.counters.sessions_ended == 1
    st = Rig.state(r)
    assert st["state"] == FAULT and st["faults"] == 0x01 and st["status"] & S_SESSION == 0
    assert nack_of(r.cmd(spec.ENABLE, sid=1)) == (E.NO_SESSION, 0)


def test_watchdog_at_exactly_its_deadline():
    r = Rig()
    r.enable(at=1.0)
    r.raw(b"", 1.0 + 5 * DT)
    assert r.fw.state == FAULT


def test_watchdog_while_disabled_ends_the_session_without_a_fault():
    r = Rig()
    r.hello(at=0.0)
    r.raw(b"", 5 * DT)
    assert r.fw.state == DISABLED and r.fw.faults == 0 and not r.fw.session_open
    assert r.fw.counters.watchdog_trips == 0 and r.fw.counters.sessions_ended == 1


@pytest.mark.parametrize("feed", [spec.HEARTBEAT, spec.DISABLE, spec.CLEAR, spec.ENABLE])
def test_each_feeding_command_moves_the_deadline(feed):
    r = Rig()
    r.enable(at=0.0)
    r.cmd(feed, at=0.2)
    assert r.fw.next_deadline() == pytest.approx(0.2 + 5 * DT)
    r.raw(b"", 0.2 + 5 * DT - 1e-6)
    assert r.fw.session_open


def test_targets_and_gripper_feed_the_watchdog_get_state_does_not():
    r = Rig()
    r.enable(at=0.0)
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME), at=0.1)
    assert r.fw.next_deadline() == pytest.approx(0.1 + 5 * DT)
    r.cmd(spec.SET_GRIPPER, 0.01, at=0.2)
    assert r.fw.next_deadline() == pytest.approx(0.2 + 5 * DT)
    r.send(spec.GET_STATE, at=0.3)
    assert r.fw.next_deadline() == pytest.approx(0.2 + 5 * DT)


def test_the_clock_never_runs_backwards():
    r = Rig()
    r.enable(at=1.0)
    r.raw(b"", 0.0)  # earlier than the last step: taken as 1.0
    assert r.fw._now == 1.0 and r.fw.session_open


# ----------------------------------------------------------------------------- the state stream


def test_state_stream_schedule_and_skip_when_late():
    r = Rig(state_rate_hz=100)  # boots at 0: first frame due at 10 ms
    assert r.fw.next_deadline() == pytest.approx(0.01)
    assert r.raw(b"", math.nextafter(0.01, 0.0)) == []
    (f,) = r.raw(b"", 0.01)
    assert f.msg_type == spec.JOINT_STATE and f.fields["t_us"] == 10000
    assert r.fw.next_deadline() == pytest.approx(0.02)
    (f,) = r.raw(b"", 0.055)  # late by more than a period: one frame, then 10 ms from now
    assert r.fw.next_deadline() == pytest.approx(0.065)
    (f,) = r.raw(b"", 0.065)
    assert r.raw(b"", 0.07) == []


def test_no_stream_at_rate_zero():
    r = Rig(state_rate_hz=0)
    assert r.raw(b"", 100.0) == [] and r.fw.next_deadline() == math.inf


def test_joint_state_fields():
    r = Rig(cfg=CFG)
    r.fw.step(b"\x05ab\x00" * 3, 0.0)  # three corrupted blocks
    st = r.state()
    assert st["rx_dropped"] == 3 and st["last_rx_seq"] == 0 and st["n"] == N
    assert st["positions"] == [f32(x) for x in HOME] and st["velocities"] == [0.0] * N
    r.raw(b"", 4294.967296 + 0.000005)
    assert r.state()["t_us"] == 5  # wraps at 2**32 us
    r.fw.decoder.stats.cobs_errors = 0x10003
    assert r.state()["rx_dropped"] == 3  # u16


# ----------------------------------------------------------------------------- frames the firmware refuses


def test_host_seq_gaps_are_counted_across_the_wrap():
    r = Rig()
    for s in (0xFFFE, 0xFFFF, 0, 2, 2):
        r.raw(spec.frame(spec.GET_STATE, s, b""))
    assert r.fw.counters.rx_seq_gaps == 2 and r.fw.counters.rx_frames == 5
    assert r.state()["last_rx_seq"] == 0  # the rig's own seq, 0: after 2, a gap
    assert r.fw.counters.rx_seq_gaps == 3


@pytest.mark.parametrize("wire", [
    spec.frame(spec.ESTOP, 1, b""),
    spec.frame(spec.ESTOP, 1, b"", version=1),
    spec.frame(spec.ESTOP, 1, b"\x01\x02"),  # a payload it does not have
    spec.wire(spec.body(spec.ESTOP, 1, b"", length=9)),  # a length field that does not fit
    spec.frame(spec.ESTOP, 1, b"", key=b"\x01" * 32, timestamp=1),  # signed with a wrong key
])
def test_estop_rule_any_crc_good_estop_stops_from_enabled(wire):
    r = Rig(key=KEY)
    r.fw.state = ENABLED  # as if enabled (signing makes a rig handshake longer)
    r.fw._target = HOME + 0.5
    out = r.raw(wire, 0.0)
    a = only(out, spec.ACK)
    assert a["state"] == ESTOP and a["counter"] == 0 and a["msg_type"] == spec.ESTOP
    assert r.fw.state == ESTOP and r.fw.faults == 0x02 and np.array_equal(r.fw.target, r.fw.q)
    assert r.fw.counters.estops == 1


def test_foreign_versions_bad_layouts_and_unknown_types_are_refused_in_that_order():
    r = Rig()
    assert nack_of(r.raw(spec.frame(spec.HELLO, 1, spec.p_hello(HASH, N), version=1))) == (E.VERSION_MISMATCH, 2)
    assert nack_of(r.raw(spec.frame(0x99, 1, b"", version=3))) == (E.VERSION_MISMATCH, 2)
    assert nack_of(r.raw(spec.wire(spec.body(spec.HELLO, 1, b"\x00" * 5, length=4)))) == (E.BAD_LENGTH, 0)
    for t in (0x80, 0x81, 0x84, 0xFF, 0x09, 0x7F, 0x00):
        assert nack_of(r.raw(spec.frame(t, 1, b""))) == (E.UNKNOWN_TYPE, 0), t
    assert nack_of(r.raw(spec.frame(spec.HELLO, 1, b"\x00" * 4))) == (E.BAD_LENGTH, 0)
    p = bytearray(spec.p_targets(1, 1, [0.0] * N, 0x02))
    assert nack_of(r.raw(spec.frame(spec.SET_JOINT_TARGETS, 1, bytes(p)))) == (E.RESERVED_BITS, 8)
    assert r.fw.counters.rx_rejected == 12 and not r.fw.session_open


def test_the_nack_names_the_frame_it_refuses():
    r = Rig()
    (n,) = r.raw(spec.frame(spec.HEARTBEAT, 0x1234, spec.p_session(1, 1)))
    assert n.fields == dict(seq=0x1234, msg_type=spec.HEARTBEAT, code=E.NO_SESSION, detail=0, reserved=0)


def test_signature_checks():
    r = Rig(key=KEY, sign=True)
    assert r.hello()["hello_ok"] == 1
    # unsigned, wrong key, stale (equal) timestamp: each refused; a later timestamp accepted
    assert nack_of(r.send(spec.GET_STATE, key=None)) == (E.UNSIGNED, 0)
    assert nack_of(r.send(spec.GET_STATE, key=b"\x02" * 32, timestamp=10_000)) == (E.BAD_SIGNATURE, 0)
    last = r.ts - 1
    assert nack_of(r.send(spec.GET_STATE, key=KEY, timestamp=last)) == (E.STALE_TIMESTAMP, 0)
    assert nack_of(r.send(spec.GET_STATE, key=KEY, timestamp=last - 1)) == (E.STALE_TIMESTAMP, 0)
    assert only(r.send(spec.GET_STATE, key=KEY, timestamp=last + 1), spec.JOINT_STATE)
    # a refused frame does not advance the timestamp: the bad-MAC one at 10000 left it at last + 1
    assert only(r.send(spec.GET_STATE, key=KEY, timestamp=last + 2), spec.JOINT_STATE)
    r.ts = last + 3
    st = Rig.state(r)
    assert st["status"] & S_SIGNING


def test_a_signed_frame_to_a_firmware_without_a_key_is_refused():
    r = Rig()
    assert nack_of(r.send(spec.GET_STATE, key=KEY, timestamp=1)) == (E.SIGNATURE_UNEXPECTED, 0)
    assert only(r.send(spec.GET_STATE), spec.JOINT_STATE)


# ----------------------------------------------------------------------------- ENABLE, DISABLE, CLEAR


def test_enable_from_each_state():
    r = Rig()
    r.hello()
    r.fw._q = HOME + 0.3  # the arm is somewhere: ENABLE holds it there, whatever the old target
    a = only(r.cmd(spec.ENABLE), spec.ACK)
    assert a["state"] == ENABLED and np.array_equal(r.fw.target, HOME + 0.3)
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME), at=0.0)
    r.fw._clamped = True
    only(r.cmd(spec.ENABLE), spec.ACK)  # already ENABLED: the target stays, nothing resets
    assert np.allclose(r.fw.target, HOME, atol=1e-7) and r.fw._clamped
    r.fw.state, r.fw.faults = FAULT, 0x01
    assert nack_of(r.cmd(spec.ENABLE)) == (E.FAULT_LATCHED, 0)
    r.fw.state = ESTOP
    assert nack_of(r.cmd(spec.ENABLE)) == (E.ESTOPPED, 0)


def test_enable_from_disabled_clears_the_clamped_flag():
    r = Rig()
    r.hello()
    r.fw._clamped = True
    only(r.cmd(spec.ENABLE), spec.ACK)
    assert not r.fw._clamped and r.fw.state == ENABLED


@pytest.mark.parametrize("s", [FAULT, ESTOP])
def test_clear_returns_a_latched_state_to_disabled(s):
    r = Rig()
    r.hello()
    r.fw.state, r.fw.faults = s, 0x03
    r.fw._target = HOME + 0.2
    a = only(r.cmd(spec.CLEAR), spec.ACK)
    assert a["state"] == DISABLED and r.fw.faults == 0 and np.array_equal(r.fw.target, r.fw.q)


def test_clear_while_enabled_keeps_it_enabled_and_its_target():
    r = Rig()
    r.enable()
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME + 0.1))
    r.fw.faults = 0x02
    a = only(r.cmd(spec.CLEAR), spec.ACK)
    assert a["state"] == ENABLED and r.fw.faults == 0 and np.allclose(r.fw.target, HOME + 0.1, atol=1e-7)


def test_disable_holds():
    r = Rig()
    r.enable(at=0.0)
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME + 0.5), at=0.0)
    a = only(r.cmd(spec.DISABLE, at=0.1), spec.ACK)
    assert a["state"] == DISABLED and np.array_equal(r.fw.target, r.fw.q) and np.all(r.fw.qd == 0)
    q = r.fw.q
    r.raw(b"", 0.2)
    assert np.array_equal(r.fw.q, q)
    assert only(r.cmd(spec.DISABLE), spec.ACK)["state"] == DISABLED  # again: harmless


# ----------------------------------------------------------------------------- targets


def test_targets_at_the_tolerance_are_clamped_one_ulp_beyond_refused():
    for i in (0, N - 1):
        for side, bound in ((-1, LO[i] - TOL), (+1, HI[i] + TOL)):
            r = Rig()
            r.enable()
            at = f32(bound)
            # the float32 closest to the bound may lie just outside it: step inside if needed
            if (at < bound) if side < 0 else (at > bound):
                at = next_f32(at, -side * math.inf)
            q = HOME.copy()
            q[i] = at
            st = only(r.cmd(spec.SET_JOINT_TARGETS, list(q)), spec.JOINT_STATE)
            want = LO[i] if side < 0 else HI[i]
            assert r.fw.target[i] == want and st["status"] & S_CLAMPED and st["last_target_counter"] == r.counter
            beyond = next_f32(at, side * math.inf)
            q[i] = beyond
            before = r.fw.target
            assert nack_of(r.cmd(spec.SET_JOINT_TARGETS, list(q))) == (E.OUT_OF_RANGE, i)
            assert np.array_equal(r.fw.target, before)


def test_targets_within_the_limits_are_not_flagged_clamped():
    r = Rig()
    r.enable()
    q = HOME.copy()
    q[1] = f32(HI[1]) if f32(HI[1]) <= HI[1] else next_f32(f32(HI[1]), -math.inf)
    st = only(r.cmd(spec.SET_JOINT_TARGETS, list(q)), spec.JOINT_STATE)
    assert not st["status"] & S_CLAMPED


def test_zero_tolerance_refuses_anything_outside():
    r = Rig(range_tolerance=0.0)
    r.enable()
    q = HOME.copy()
    q[0] = next_f32(f32(HI[0]), math.inf) if f32(HI[0]) > HI[0] else next_f32(next_f32(f32(HI[0]), math.inf), math.inf)
    assert nack_of(r.cmd(spec.SET_JOINT_TARGETS, list(q)))[0] == E.OUT_OF_RANGE


@pytest.mark.parametrize("i", [0, 3, N - 1])
@pytest.mark.parametrize("v", [math.nan, math.inf, -math.inf])
def test_non_finite_targets_name_the_joint(i, v):
    r = Rig()
    r.enable()
    q = list(HOME)
    q[i] = v
    assert nack_of(r.cmd(spec.SET_JOINT_TARGETS, q)) == (E.NOT_FINITE, i)
    assert np.array_equal(r.fw.target, HOME) and r.fw.counters.targets_applied == 0


def test_the_first_bad_joint_is_named():
    r = Rig()
    r.enable()
    q = list(HOME)
    q[2], q[4] = 99.0, math.nan
    assert nack_of(r.cmd(spec.SET_JOINT_TARGETS, q)) == (E.OUT_OF_RANGE, 2)


@pytest.mark.parametrize("n", [1, N - 1, N + 1, 28])
def test_wrong_joint_count_names_the_mcus(n):
    r = Rig()
    r.enable()
    assert nack_of(r.cmd(spec.SET_JOINT_TARGETS, [0.0] * n)) == (E.WRONG_JOINT_COUNT, N)


@pytest.mark.parametrize("s, code", [(DISABLED, E.NOT_ENABLED), (FAULT, E.FAULT_LATCHED), (ESTOP, E.ESTOPPED)])
def test_motion_is_refused_unless_enabled(s, code):
    r = Rig(policy=lambda q, qt, g: qt)
    r.hello()
    r.fw.state = s
    assert nack_of(r.cmd(spec.SET_JOINT_TARGETS, list(HOME))) == (code, 0)
    assert nack_of(r.cmd(spec.SET_GRIPPER, 0.01)) == (code, 0)
    assert nack_of(r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3)) == (code, 0)
    assert np.array_equal(r.fw.target, HOME) and r.fw.gripper_target == 0.0 and not r.fw.goal_mode


def test_accepted_target_is_answered_with_a_state_and_on_request_an_ack():
    r = Rig()
    r.enable()
    out = r.cmd(spec.SET_JOINT_TARGETS, list(HOME + 0.1), 0)
    assert [x.msg_type for x in out] == [spec.JOINT_STATE]
    out = r.cmd(spec.SET_JOINT_TARGETS, list(HOME + 0.2), 1)
    assert [x.msg_type for x in out] == [spec.JOINT_STATE, spec.ACK]
    assert out[1].fields["counter"] == r.counter and out[0].fields["last_target_counter"] == r.counter
    assert r.fw.counters.targets_applied == 2


def test_tracking_matches_the_actuator_model_tick_by_tick():
    r = Rig()
    r.enable(at=0.0)
    target = HOME + np.array([0.3, -0.2, 0.2, 0.3, 0.3, -0.3])
    r.cmd(spec.SET_JOINT_TARGETS, list(target), at=0.0)
    tgt = np.array([f32(x) for x in target])
    for t, ticks in [(0.0005, 0), (0.001, 1), (0.0379, 37), (0.1, 100)]:
        r.raw(b"", t)
        expect, _ = track_targets(HOME, tgt, VMAX, ticks * 0.001)
        assert np.allclose(r.fw.q, expect, atol=1e-12), t
        assert r.state()["status"] & S_MOVING or ticks == 0
    r.cmd(spec.HEARTBEAT, at=0.2)
    r.raw(b"", 0.25)  # 0.3 rad at 1.5 rad/s: arrived at 0.2 s
    assert np.allclose(r.fw.q, tgt, atol=1e-12) and not r.state()["status"] & S_MOVING


def test_moving_flag_threshold():
    r = Rig()
    r.enable()
    r.fw._q = np.zeros(N)
    r.fw._target = np.full(N, 1e-9)
    assert not r.fw.status & S_MOVING
    r.fw._target[3] = -2e-9
    assert r.fw.status & S_MOVING
    r.fw._grip, r.fw._grip_target = np.zeros(1), np.full(1, 1e-9)
    assert not r.fw.status & S_GRIPPER
    r.fw._grip_target = np.full(1, -2e-9)
    assert r.fw.status & S_GRIPPER
    assert r.fw.status & S_SESSION and not r.fw.status & S_GOAL


def test_velocity_reported_is_that_of_the_last_tick():
    r = Rig()
    r.enable(at=0.0)
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME + 1.0), at=0.0)
    r.raw(b"", 0.01)
    assert np.allclose(r.fw.qd, VMAX)  # every joint at its velocity limit
    r.raw(b"", 5.0)
    r.cmd(spec.HEARTBEAT, at=5.0)  # (the watchdog: fed late, but it has not been polled since)


# ----------------------------------------------------------------------------- gripper


def test_gripper_tolerances_at_and_one_step_past():
    gmax = CFG.gripper.max_opening
    for v, ok, target in [(0.0, True, 0.0), (gmax, True, gmax), (-GTOL, True, 0.0), (gmax + GTOL, True, gmax),
                          (-0.0021, False, None), (gmax + 0.0021, False, None), (0.04, True, 0.04)]:
        r = Rig()
        r.enable()
        out = r.cmd(spec.SET_GRIPPER, v)
        vf = f32(v)
        inside = -GTOL <= vf <= gmax + GTOL
        if ok and inside:
            a = only(out, spec.ACK)
            assert a["counter"] == r.counter and r.fw.gripper_target == pytest.approx(min(max(vf, 0.0), gmax))
            assert r.fw.counters.gripper_applied == 1
        else:
            assert nack_of(out) == (E.OUT_OF_RANGE, 0), v
            assert r.fw.gripper_target == 0.0


def test_gripper_exact_float_tolerance_edges():
    """Tolerances in float64 against the float32 opening: the float32 nearest to -tol inside
    the bound is accepted, the next one out refused."""
    r = Rig()
    r.enable()
    edge = f32(-GTOL)
    if edge < -GTOL:
        edge = next_f32(edge, math.inf)
    assert only(r.cmd(spec.SET_GRIPPER, edge), spec.ACK)
    assert r.fw.gripper_target == 0.0
    assert nack_of(r.cmd(spec.SET_GRIPPER, next_f32(edge, -math.inf))) == (E.OUT_OF_RANGE, 0)


@pytest.mark.parametrize("v", [math.nan, math.inf, -math.inf])
def test_gripper_not_finite(v):
    r = Rig()
    r.enable()
    assert nack_of(r.cmd(spec.SET_GRIPPER, v)) == (E.NOT_FINITE, 0)


def test_gripper_moves_at_its_speed():
    r = Rig(watchdog_periods=1000)
    r.enable(at=0.0)
    r.cmd(spec.SET_GRIPPER, 0.05, at=0.0)
    r.raw(b"", 0.1)
    assert r.fw.gripper == pytest.approx(0.01) and r.fw.status & S_GRIPPER  # 0.1 m/s
    r.raw(b"", 0.6)
    assert r.fw.gripper == f32(0.05) and not r.fw.status & S_GRIPPER


# ----------------------------------------------------------------------------- goals-only mode


def _policy(step=0.01):  # type: ignore[no-untyped-def]
    calls = []

    def p(q, qt, g):  # type: ignore[no-untyped-def]
        calls.append((q.copy(), qt.copy(), g.copy()))
        return qt + step

    return p, calls


def test_goal_at_the_reach_bound_accepted_one_float32_beyond_refused():
    reach = reach_bound(CFG)
    z = f32(reach)
    if z > reach:
        z = next_f32(z, -math.inf)
    p, calls = _policy()
    r = Rig(policy=p)
    r.enable()
    assert only(r.cmd(spec.SET_GOAL, 0.0, 0.0, z), spec.ACK)["counter"] == r.counter
    assert r.fw.goal_mode and r.fw.counters.goals_applied == 1
    r2 = Rig(policy=p)
    r2.enable()
    assert nack_of(r2.cmd(spec.SET_GOAL, 0.0, 0.0, next_f32(z, math.inf))) == (E.OUT_OF_RANGE, 0)
    assert not r2.fw.goal_mode
    # straight down and sideways too
    for g in [(0.0, 0.0, -next_f32(z, math.inf)), (next_f32(z, math.inf), 0.0, 0.0), (0.0, -next_f32(z, math.inf), 0.0)]:
        assert nack_of(r2.cmd(spec.SET_GOAL, *g)) == (E.OUT_OF_RANGE, 0)


@pytest.mark.parametrize("i", [0, 1, 2])
def test_goal_not_finite_names_the_axis(i):
    r = Rig(policy=_policy()[0])
    r.enable()
    g = [0.1, 0.0, 0.3]
    g[i] = math.nan
    assert nack_of(r.cmd(spec.SET_GOAL, *g)) == (E.NOT_FINITE, i)


def test_goal_without_a_policy_is_no_policy():
    r = Rig()
    r.enable()
    assert nack_of(r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3)) == (E.NO_POLICY, 0)


def test_goal_mode_steps_the_policy_every_control_period_on_the_tick_grid():
    p, calls = _policy(0.001)
    r = Rig(policy=p)
    r.enable(at=0.0)
    r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3, at=0.0)
    assert len(calls) == 1  # the first step at once, from the position held (q_target = q)
    q0, qt0, g0 = calls[0]
    assert np.array_equal(q0, HOME) and np.array_equal(qt0, HOME) and np.allclose(g0, [f32(0.1), 0.0, f32(0.3)])
    assert np.allclose(r.fw.target, HOME + 0.001) and r.fw.status & S_GOAL
    r.raw(b"", DT - 0.001)
    assert len(calls) == 1
    r.cmd(spec.HEARTBEAT, at=DT)
    assert len(calls) == 2 and r.fw.counters.policy_steps == 2
    r.cmd(spec.HEARTBEAT, at=3 * DT)
    assert len(calls) == 4
    # a second goal while in the mode: no extra step, the goal changes
    r.cmd(spec.SET_GOAL, 0.2, 0.0, 0.3, at=3 * DT)
    assert len(calls) == 4 and r.fw.counters.goals_applied == 2
    r.cmd(spec.HEARTBEAT, at=4 * DT)
    assert np.allclose(calls[-1][2], [f32(0.2), 0.0, f32(0.3)])


def test_policy_output_is_clamped_into_the_limits():
    r = Rig(policy=lambda q, qt, g: qt + 100.0)
    r.enable()
    r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3)
    assert np.array_equal(r.fw.target, HI)


@pytest.mark.parametrize("bad", [lambda q, qt, g: qt * math.nan, lambda q, qt, g: qt[:-1],
                                 lambda q, qt, g: 1 / 0, lambda q, qt, g: np.append(qt, 0.0)])
def test_a_bad_policy_output_holds_and_leaves_the_mode(bad):
    r = Rig(policy=bad)
    r.enable()
    only(r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3), spec.ACK)
    assert not r.fw.goal_mode and np.array_equal(r.fw.target, r.fw.q)
    assert r.fw.counters.policy_refused == 1 and r.fw.counters.policy_steps == 1


def test_targets_or_any_hold_end_goals_only_mode():
    for end in ("targets", "disable", "estop"):
        r = Rig(policy=_policy()[0])
        r.enable()
        r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3)
        assert r.fw.goal_mode
        if end == "targets":
            r.cmd(spec.SET_JOINT_TARGETS, list(HOME))
        elif end == "disable":
            r.cmd(spec.DISABLE)
        else:
            r.send(spec.ESTOP)
        assert not r.fw.goal_mode, end


def test_goal_mode_clears_the_clamped_flag_and_velocity():
    r = Rig(policy=_policy()[0])
    r.enable(at=0.0)
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME + 5.0), at=0.0)  # clamped into the limits (within tol? no)
    r.fw._clamped = True
    r.raw(b"", 0.01)
    r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3, at=0.01)
    assert not r.fw._clamped


# ----------------------------------------------------------------------------- counters


def test_counters_as_dict_has_every_field():
    c = FirmwareCounters(rx_frames=3)
    d = c.as_dict()
    assert d["rx_frames"] == 3 and set(d) == {f for f in FirmwareCounters.__dataclass_fields__}


def test_get_state_answers_at_any_time_without_a_session():
    r = Rig()
    st = r.state()
    assert st["state"] == DISABLED and st["status"] == 0 and r.fw.counters.tx_frames == 1


def test_a_batch_shaped_float32_policy_output_is_flattened_into_a_float64_target():
    # the exported ONNX step answers (1, n) float32: taken as (n,), stored as float64
    r = Rig(policy=lambda q, qt, g: (qt + 0.01).astype(np.float32).reshape(1, -1))
    r.enable()
    only(r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3), spec.ACK)
    assert r.fw.goal_mode and r.fw.target.dtype == np.float64 and r.fw.target.shape == (N,)
    assert np.allclose(r.fw.target, HOME + 0.01, atol=1e-6) and r.fw.counters.policy_refused == 0


def test_an_estop_adds_to_a_latched_watchdog_fault_and_each_is_counted():
    r = Rig()
    r.enable(at=0.0)
    r.raw(b"", 1.0)  # the watchdog trips
    assert r.fw.faults == 0x01
    r.send(spec.ESTOP)
    assert r.fw.faults == 0x03 and r.fw.state == ESTOP
    r.send(spec.ESTOP)
    assert r.fw.counters.estops == 2 and r.fw.faults == 0x03


def _cfg_with_gripper(max_opening: float) -> RobotConfig:
    d = CFG.to_dict()
    d["gripper"]["max_opening"] = max_opening
    return RobotConfig.from_dict(d, source="test.yaml")


def test_gripper_bounds_are_inclusive_with_zero_tolerance():
    r = Rig(cfg=_cfg_with_gripper(0.0625), gripper_tolerance=0.0)  # 0.0625 is exact in float32
    r.enable()
    for v in (0.0, 0.0625):
        only(r.cmd(spec.SET_GRIPPER, v), spec.ACK)
        assert r.fw.gripper_target == v
    assert r.fw.counters.gripper_applied == 2
    for v in (next_f32(0.0, -math.inf), next_f32(0.0625, math.inf)):
        assert nack_of(r.cmd(spec.SET_GRIPPER, v)) == (E.OUT_OF_RANGE, 0)


def test_goal_exactly_at_the_reach_bound_is_accepted():
    d = CFG.to_dict()
    for j in d["joints"]:
        j["a"], j["d"] = 0.0, 0.0
    d["joints"][0]["d"], d["joints"][2]["a"] = 0.25, 0.25  # reach 0.5: exact in float32 and float64
    d["tool"]["xyz"] = [0.0, 0.0, 0.0]
    cfg = RobotConfig.from_dict(d, source="test.yaml")
    assert reach_bound(cfg) == 0.5
    for g, ok in [((0.0, 0.0, 0.5), True), ((0.3, 0.4, 0.0), False), ((0.0, 0.0, next_f32(0.5, 1.0)), False)]:
        r = Rig(cfg=cfg, policy=lambda q, qt, goal: qt)
        r.enable()
        out = r.cmd(spec.SET_GOAL, *g)
        if ok:
            only(out, spec.ACK)
        else:
            # (0.3, 0.4, 0) in float32 lies a hair outside 0.5: refused like one float32 step beyond
            assert nack_of(out) == (E.OUT_OF_RANGE, 0), g


def test_each_refused_policy_output_is_counted_and_the_lower_limit_clamps():
    outs = iter([None, "nan", "low", "nan"])

    def p(q, qt, g):  # type: ignore[no-untyped-def]
        k = next(outs)
        if k == "nan":
            return qt * math.nan
        if k == "low":
            return qt - 100.0
        return qt

    r = Rig(policy=p)
    r.enable(at=0.0)
    r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3, at=0.0)  # first step: accepted (None -> qt)
    r.cmd(spec.HEARTBEAT, at=DT)  # nan: refused, mode left
    assert r.fw.counters.policy_refused == 1 and not r.fw.goal_mode
    r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3, at=DT)  # a new goal: first step "low": clamped to the lower limits
    assert np.array_equal(r.fw.target, LO)
    r.cmd(spec.HEARTBEAT, at=2 * DT)  # nan again
    assert r.fw.counters.policy_refused == 2


def test_applied_counts_every_command_that_fed_the_watchdog():
    r = Rig()
    r.enable()  # HELLO (opens the session, feeds) + ENABLE
    r.cmd(spec.HEARTBEAT)
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME))
    r.send(spec.GET_STATE)  # does not feed
    assert r.fw.counters.applied == 4


def test_goal_mode_reads_false_after_any_hold_or_new_targets():
    for end in ("targets", "disable"):
        r = Rig(policy=_policy()[0])
        r.enable()
        r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3)
        assert r.fw.goal_mode is True
        r.cmd(spec.SET_JOINT_TARGETS, list(HOME)) if end == "targets" else r.cmd(spec.DISABLE)
        assert r.fw.goal_mode is False, end


def test_a_new_session_starts_with_no_target_counter_echoed():
    r = Rig()
    r.enable()
    r.cmd(spec.SET_JOINT_TARGETS, list(HOME), counter=41)
    assert r.state()["last_target_counter"] == 41
    r.hello()
    assert r.state()["last_target_counter"] == 0


def test_limits_exact_in_float32_are_inclusive_at_zero_tolerance():
    d = CFG.to_dict()
    d["joints"][0]["lower"], d["joints"][0]["upper"] = -2.0, 2.0
    cfg = RobotConfig.from_dict(d, source="test.yaml")
    r = Rig(cfg=cfg, range_tolerance=0.0)
    r.hello(limits_hash=cfg.limits_hash())
    only(r.cmd(spec.ENABLE), spec.ACK)
    for v in (-2.0, 2.0):
        q = list(HOME)
        q[0] = v
        st = only(r.cmd(spec.SET_JOINT_TARGETS, q), spec.JOINT_STATE)
        assert r.fw.target[0] == v and not st["status"] & S_CLAMPED
    for v in (next_f32(-2.0, -math.inf), next_f32(2.0, math.inf)):
        q = list(HOME)
        q[0] = v
        assert nack_of(r.cmd(spec.SET_JOINT_TARGETS, q)) == (E.OUT_OF_RANGE, 0)


def test_each_watchdog_trip_is_counted():
    r = Rig()
    for k in range(2):
        r.enable(at=r.t)
        r.raw(b"", r.t + 1.0)
        assert r.fw.state == FAULT
        r.hello()
        only(r.cmd(spec.CLEAR), spec.ACK)
    assert r.fw.counters.watchdog_trips == 2


def test_two_servo_ticks_move_two_ticks():
    r = Rig()
    r.enable(at=0.0)
    target = HOME + 1.0
    r.cmd(spec.SET_JOINT_TARGETS, list(target), at=0.0)
    r.raw(b"", 0.002)
    expect, _ = track_targets(HOME, np.array([f32(x) for x in target]), VMAX, 0.002)
    assert np.allclose(r.fw.q, expect, atol=1e-12)


def test_state_stream_keeps_its_grid_and_skips_exactly_one_period_late():
    period = 1.0 / 64  # exact in binary
    r = Rig(state_rate_hz=64)
    (f,) = r.raw(b"", period + 0.003)  # a little late: the next one stays on the grid
    assert r.fw.next_deadline() == 2 * period
    (f,) = r.raw(b"", 3 * period)  # exactly one period late: the next is one period from now, no burst
    assert r.fw.next_deadline() == 4 * period
    assert r.raw(b"", 3 * period) == []


def test_a_non_numeric_policy_output_is_refused_not_raised():
    r = Rig(policy=lambda q, qt, g: ["x"] * N)
    r.enable()
    only(r.cmd(spec.SET_GOAL, 0.1, 0.0, 0.3), spec.ACK)  # step never raises: the output is refused, the arm held
    assert not r.fw.goal_mode and r.fw.counters.policy_refused == 1 and np.array_equal(r.fw.target, r.fw.q)
