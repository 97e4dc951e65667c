"""The microcontroller firmware as a pure state machine: ``step(bytes_in, now) -> bytes_out``.

No I/O and no clock: the caller passes the received bytes and the time (and, once, a source of
random bytes for session ids), and writes what comes back. That makes the firmware exact to
test and to fuzz; :mod:`dhlearn.mcu.transport` puts it on a pty or a TCP port. It is the
executable specification of the C firmware: the behaviour is docs/protocol.md, version 2:

- boots DISABLED, holding position, no session;
- HELLO ends any session (arm held, DISABLED) and, if the limits hash and joint count match,
  opens a new one with a random session id (never 0, never the previous id);
- every state-changing command carries ``session_id`` and a ``counter`` above the last one
  accepted in the session: NO_SESSION / BAD_SESSION / STALE_COUNTER otherwise, so no recorded
  frame of any earlier session, nor a repeat within one, is ever applied;
- a frame whose type byte is ESTOP and whose CRC is good stops the arm, whatever its version,
  length, session or signature; ESTOP and watchdog faults latch until CLEAR;
- the session watchdog: no feed (HELLO, HEARTBEAT, ENABLE, DISABLE, CLEAR, accepted targets or
  gripper) for ``watchdog_periods`` control periods -> if ENABLED hold, FAULT, flag WATCHDOG;
  the session ends in every state;
- with a key, every frame but ESTOP must be signed (HMAC-SHA256, increasing timestamp);
- ENABLED: joints track the last accepted target with :func:`dhlearn.actuator.track_targets`
  (the reach env's model), ticked at ``servo_rate_hz``; the gripper likewise at its speed;
- targets are checked before anything moves: reserved bits, wrong count, NaN/inf, or beyond the
  limits by more than ``range_tolerance`` -> NACK and the previous target stays; otherwise
  clamped into the limits with :func:`dhlearn.actuator.clamp_targets`;
- a JOINT_STATE stream at ``state_rate_hz``, and one JOINT_STATE in reply to every accepted
  SET_JOINT_TARGETS and GET_STATE.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields
from typing import Callable

import numpy as np

from dhlearn.actuator import clamp_targets, track_targets
from dhlearn.config import RobotConfig
from dhlearn.protocol._generated import (
    DEFAULT_SERVO_RATE_HZ,
    DEFAULT_STATE_RATE_HZ,
    GRIPPER_TOLERANCE_M,
    RANGE_TOLERANCE_RAD,
    WATCHDOG_PERIODS,
    InfoFlags,
)
from dhlearn.protocol.framing import MAX_FRAME, PROTOCOL_VERSION, Frame, FrameDecoder
from dhlearn.protocol.messages import (
    ACK_REQUESTED,
    MAX_JOINTS,
    MESSAGE_CLASSES,
    Ack,
    Clear,
    Disable,
    Enable,
    EndSession,
    ErrorCode,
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
from dhlearn.protocol.signing import Signer

__all__ = ["FIRMWARE_VERSION", "FirmwareSettings", "FirmwareCounters", "Firmware"]

FIRMWARE_VERSION = (0, 2, 0)
_AT_TARGET = 1e-9  # rad (or m): closer than this counts as arrived (MOVING flag)
_ESTOP = int(MsgType.ESTOP)


@dataclass(frozen=True)
class FirmwareSettings:
    """Tunables of the firmware (reported in INFO where the host needs them). The defaults are
    the schema's (dhlearn/protocol/schema.yaml, ``firmware:``), shared with the C firmware."""

    servo_rate_hz: int = DEFAULT_SERVO_RATE_HZ  # joint servo tick
    state_rate_hz: int = DEFAULT_STATE_RATE_HZ  # periodic JOINT_STATE; 0 = off
    watchdog_periods: int = WATCHDOG_PERIODS  # of the config's control period (control.dt)
    range_tolerance: float = RANGE_TOLERANCE_RAD  # rad: targets up to this far outside the limits are clamped
    gripper_tolerance: float = GRIPPER_TOLERANCE_M  # m: same for the gripper opening

    def __post_init__(self) -> None:
        if not 1 <= self.servo_rate_hz <= 65535:
            raise ValueError(f"servo_rate_hz must be 1..65535, got {self.servo_rate_hz}")
        if not 0 <= self.state_rate_hz <= 65535:
            raise ValueError(f"state_rate_hz must be 0..65535, got {self.state_rate_hz}")
        if not 1 <= self.watchdog_periods <= 1000:
            raise ValueError(f"watchdog_periods must be 1..1000, got {self.watchdog_periods}")
        if not (self.range_tolerance >= 0 and self.gripper_tolerance >= 0):
            raise ValueError("tolerances must be >= 0")


@dataclass
class FirmwareCounters:
    rx_frames: int = 0  # CRC-good frames
    rx_rejected: int = 0  # answered with NACK
    rx_seq_gaps: int = 0  # host seq jumps (frames lost on the way in)
    tx_frames: int = 0
    targets_applied: int = 0  # accepted SET_JOINT_TARGETS
    gripper_applied: int = 0
    watchdog_trips: int = 0  # session watchdog while ENABLED (FAULT)
    estops: int = 0
    sessions_opened: int = 0
    sessions_ended: int = 0  # by HELLO, END_SESSION, watchdog or link loss
    applied: int = 0  # every command that changed state or fed the watchdog (for the fuzz)

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class Firmware:
    """The simulated MCU. Time ``now`` is in seconds on any monotonic clock.

    Args:
        config: the robot; limits, velocities, joint count, gripper and control period.
        settings: rates, watchdog and tolerances.
        now: boot time (s).
        q0: (n,) initial joint positions (rad); default ``config.home``.
        key: the shared signing key (bytes); None: signing off (signed frames are refused).
        entropy: ``entropy(k) -> k random bytes`` for session ids (default ``os.urandom``; a C
            firmware uses a hardware RNG or a flash boot counter with a timer, see the spec).
    """

    def __init__(
        self, config: RobotConfig, settings: FirmwareSettings | None = None, *, now: float = 0.0,
        q0: "np.ndarray | None" = None, key: bytes | None = None,
        entropy: Callable[[int], bytes] = os.urandom,
    ) -> None:
        if config.n_joints > MAX_JOINTS:
            raise ValueError(f"{config.n_joints} joints do not fit a frame (max {MAX_JOINTS})")
        self.config = config
        self.settings = settings or FirmwareSettings()
        self.limits_hash = config.limits_hash()
        self.n = config.n_joints
        self.lower = np.asarray(config.lower, dtype=np.float64)
        self.upper = np.asarray(config.upper, dtype=np.float64)
        self.v_max = np.asarray(config.velocity, dtype=np.float64)
        tol = self.settings.range_tolerance
        self._lo_tol = [lo - tol for lo in config.lower]
        self._hi_tol = [hi + tol for hi in config.upper]
        self.grip_max = float(config.gripper.max_opening)
        self.grip_speed = np.asarray([config.gripper.speed], dtype=np.float64)
        self.watchdog_timeout = self.settings.watchdog_periods * config.control.dt  # s
        wd_ms = round(self.watchdog_timeout * 1000)
        if not 1 <= wd_ms <= 65535:
            raise ValueError(f"watchdog of {self.watchdog_timeout * 1000:g} ms does not fit INFO.watchdog_ms (1..65535 ms)")
        self._watchdog_ms = wd_ms
        self._servo_dt = 1.0 / self.settings.servo_rate_hz
        self._signer = Signer(key) if key is not None else None
        self._entropy = entropy
        q = np.asarray(config.home if q0 is None else q0, dtype=np.float64).reshape(self.n).copy()
        self._q = q
        self._qd = np.zeros(self.n)
        self._target = q.copy()
        self._grip = np.zeros(1)  # boots closed
        self._grip_target = self._grip.copy()
        self._t0 = float(now)
        self._now = float(now)
        self._tick = 0
        self.state = McuState.DISABLED
        self.faults = FaultFlags.NONE
        self._clamped = False
        self._session = 0  # 0: no session open
        self._prev_session = 0
        self._counter = 0  # last counter accepted in the open session
        self._last_timestamp = -1  # newest signature timestamp accepted since boot
        self._wd_deadline = math.inf
        self._tx_seq = 0
        self._last_target_counter = 0
        self._last_rx_seq = 0xFFFF
        self._host_seq: int | None = None
        self.decoder = FrameDecoder()
        self.counters = FirmwareCounters()
        rate = self.settings.state_rate_hz
        self._state_period = 1.0 / rate if rate > 0 else math.inf
        self._next_state = self._t0 + self._state_period

    # ------------------------------------------------------------------ read-only views
    @property
    def q(self) -> np.ndarray:
        """(n,) joint positions (rad), a copy."""
        return self._q.copy()

    @property
    def qd(self) -> np.ndarray:
        """(n,) joint velocities over the last servo tick (rad/s), a copy."""
        return self._qd.copy()

    @property
    def target(self) -> np.ndarray:
        """(n,) the position target being tracked (rad), a copy."""
        return self._target.copy()

    @property
    def gripper(self) -> float:
        return float(self._grip[0])

    @property
    def gripper_target(self) -> float:
        return float(self._grip_target[0])

    @property
    def session_open(self) -> bool:
        return self._session != 0

    @property
    def signing(self) -> bool:
        return self._signer is not None

    @property
    def status(self) -> StatusFlags:
        s = StatusFlags.NONE
        if self._session:
            s |= StatusFlags.SESSION
        if float(np.max(np.abs(self._target - self._q))) > _AT_TARGET:
            s |= StatusFlags.MOVING
        if abs(self._grip_target[0] - self._grip[0]) > _AT_TARGET:
            s |= StatusFlags.GRIPPER_MOVING
        if self._clamped:
            s |= StatusFlags.TARGET_CLAMPED
        if self._signer is not None:
            s |= StatusFlags.SIGNING
        return s

    @property
    def info(self) -> Info:
        """The INFO this firmware would answer a matching HELLO with now (session_id: the open one, or 0)."""
        return self._info(hello_ok=int(self.session_open))

    def next_deadline(self) -> float:
        """The latest time (s) at which :meth:`step` must be called next, even with no input:
        the next state-stream frame or the session watchdog's deadline."""
        return min(self._next_state, self._wd_deadline)

    # ------------------------------------------------------------------ the step
    def step(self, data: bytes, now: float) -> bytes:
        """Advance the firmware to time ``now`` (s), having received ``data`` at ``now``;
        return the bytes to transmit. Never raises on any input bytes."""
        now = max(float(now), self._now)  # the clock never runs backwards
        self._now = now
        out = bytearray()
        if self._session and now >= self._wd_deadline:
            self._advance(self._wd_deadline)  # hold where the arm is at the deadline, not later
            if self.state == McuState.ENABLED:
                self._hold()
                self.state = McuState.FAULT
                self.faults |= FaultFlags.WATCHDOG
                self.counters.watchdog_trips += 1
            self._end_session()
        self._advance(now)
        if data:
            for frame in self.decoder.feed(data):
                self._handle(frame, out)
        if now >= self._next_state:
            self._send(self._joint_state(), out)
            self._next_state += self._state_period
            if self._next_state <= now:  # late by more than a period: skip, do not burst
                self._next_state = now + self._state_period
        return bytes(out)

    def link_lost(self, now: float) -> bytes:
        """The transport lost its peer (a TCP connection closed): the session ends (ENABLED ->
        hold, DISABLED). Returns what :meth:`step` would (nothing is sent for the loss)."""
        out = self.step(b"", now)
        self._end_session()
        return out

    # ------------------------------------------------------------------ physics
    def _advance(self, t: float) -> None:
        """Servo ticks up to time t: tick k happens at t0 + k / servo_rate."""
        k = math.floor((t - self._t0) * self.settings.servo_rate_hz + 1e-9)
        n = k - self._tick
        if n <= 0:
            return
        dt = self._servo_dt
        if n > 1:
            # the target is constant between frames, so n-1 ticks equal one step of (n-1) dt
            # (see dhlearn.actuator); the last tick gives the velocity reported
            self._q, _ = track_targets(self._q, self._target, self.v_max, (n - 1) * dt)
            self._grip, _ = track_targets(self._grip, self._grip_target, self.grip_speed, (n - 1) * dt)
        self._q, self._qd = track_targets(self._q, self._target, self.v_max, dt)
        self._grip, _ = track_targets(self._grip, self._grip_target, self.grip_speed, dt)
        self._tick = k

    def _hold(self) -> None:
        self._target = self._q.copy()
        self._grip_target = self._grip.copy()
        self._qd = np.zeros(self.n)

    # ------------------------------------------------------------------ sessions
    def _end_session(self) -> None:
        if self.state == McuState.ENABLED:
            self._hold()
            self.state = McuState.DISABLED
        if self._session:
            self.counters.sessions_ended += 1
        self._session = 0
        self._wd_deadline = math.inf

    def _open_session(self) -> int:
        while True:  # never 0 (no session), never the previous id
            sid = int.from_bytes(self._entropy(4), "little")
            if sid not in (0, self._prev_session):
                break
        self._session = self._prev_session = sid
        self._counter = 0
        self._last_target_counter = 0
        self.counters.sessions_opened += 1
        self._feed_watchdog()
        return sid

    def _feed_watchdog(self) -> None:
        self._wd_deadline = self._now + self.watchdog_timeout
        self.counters.applied += 1

    # ------------------------------------------------------------------ frames
    def _send(self, msg, out: bytearray) -> None:  # type: ignore[no-untyped-def]
        out += encode_message(msg, self._tx_seq)
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        self.counters.tx_frames += 1

    def _nack(self, frame: Frame, code: ErrorCode, detail: int, out: bytearray) -> None:
        self.counters.rx_rejected += 1
        self._send(Nack(seq=frame.seq, msg_type=frame.msg_type, code=int(code), detail=detail & 0xFF), out)

    def _ack(self, frame: Frame, counter: int, out: bytearray) -> None:
        self._send(Ack(seq=frame.seq, msg_type=frame.msg_type, state=self.state, counter=counter), out)

    def _info(self, hello_ok: int) -> Info:
        s = self.settings
        return Info(
            protocol_version=PROTOCOL_VERSION, fw_major=FIRMWARE_VERSION[0], fw_minor=FIRMWARE_VERSION[1],
            fw_patch=FIRMWARE_VERSION[2], n_joints=self.n, hello_ok=hello_ok, max_frame=MAX_FRAME,
            limits_hash=self.limits_hash, servo_rate_hz=s.servo_rate_hz, state_rate_hz=s.state_rate_hz,
            watchdog_ms=self._watchdog_ms, flags=int(InfoFlags.SIGNING_REQUIRED) if self._signer else 0,
            session_id=self._session if hello_ok else 0,
        )

    def _joint_state(self) -> JointState:
        return JointState(
            t_us=int((self._now - self._t0) * 1e6) & 0xFFFFFFFF,
            last_target_counter=self._last_target_counter, last_rx_seq=self._last_rx_seq,
            faults=self.faults, rx_dropped=self.decoder.stats.corrupted & 0xFFFF,
            state=self.state, status=self.status, gripper=float(self._grip[0]),
            positions=tuple(self._q.tolist()), velocities=tuple(self._qd.tolist()),
        )

    def _estop(self, frame: Frame, out: bytearray) -> None:
        self._hold()
        self.state = McuState.ESTOP
        self.faults |= FaultFlags.ESTOP
        self.counters.estops += 1
        self._ack(frame, 0, out)

    def _signature_refusal(self, frame: Frame) -> ErrorCode | None:
        if self._signer is None:
            return ErrorCode.SIGNATURE_UNEXPECTED if frame.signed else None
        if not frame.signed:
            return ErrorCode.UNSIGNED
        assert frame.mac is not None and frame.timestamp is not None
        if not self._signer.verify(frame.signed_data, frame.mac):
            return ErrorCode.BAD_SIGNATURE
        if frame.timestamp <= self._last_timestamp:
            return ErrorCode.STALE_TIMESTAMP
        self._last_timestamp = frame.timestamp
        return None

    def _handle(self, frame: Frame, out: bytearray) -> None:
        self.counters.rx_frames += 1
        if self._host_seq is not None and (frame.seq - self._host_seq) & 0xFFFF != 1:
            self.counters.rx_seq_gaps += 1
        self._host_seq = frame.seq
        self._last_rx_seq = frame.seq
        if frame.msg_type == _ESTOP:  # the e-stop rule: CRC good is all it needs
            self._estop(frame, out)
            return
        if frame.version != PROTOCOL_VERSION:
            self._nack(frame, ErrorCode.VERSION_MISMATCH, PROTOCOL_VERSION, out)
            return
        if not frame.layout_ok:
            self._nack(frame, ErrorCode.BAD_LENGTH, 0, out)
            return
        if frame.msg_type >= 0x80 or frame.msg_type not in MESSAGE_CLASSES:
            self._nack(frame, ErrorCode.UNKNOWN_TYPE, 0, out)
            return
        refusal = self._signature_refusal(frame)
        if refusal is not None:
            self._nack(frame, refusal, 0, out)
            return
        try:
            msg = decode_message(frame)
        except MessageError as e:
            self._nack(frame, ErrorCode(e.code), e.detail, out)
            return
        if msg.SESSION:
            if not self._session:
                self._nack(frame, ErrorCode.NO_SESSION, 0, out)
                return
            if msg.session_id != self._session:  # type: ignore[union-attr]
                self._nack(frame, ErrorCode.BAD_SESSION, 0, out)
                return
            if msg.counter <= self._counter:  # type: ignore[union-attr]
                self._nack(frame, ErrorCode.STALE_COUNTER, 0, out)
                return
            self._counter = msg.counter  # type: ignore[union-attr]
        if isinstance(msg, SetJointTargets):
            self._on_targets(frame, msg, out)
        elif isinstance(msg, Heartbeat):
            self._feed_watchdog()
        elif isinstance(msg, GetState):
            self._send(self._joint_state(), out)
        elif isinstance(msg, Hello):
            self._end_session()  # a new HELLO always ends the open session, arm held
            ok = msg.limits_hash == self.limits_hash and msg.n_joints == self.n
            if ok:
                self._open_session()
            self._send(self._info(int(ok)), out)
        elif isinstance(msg, Enable):
            if self.state == McuState.ESTOP:
                self._nack(frame, ErrorCode.ESTOPPED, 0, out)
            elif self.state == McuState.FAULT:
                self._nack(frame, ErrorCode.FAULT_LATCHED, 0, out)
            else:
                if self.state != McuState.ENABLED:
                    self._hold()  # start from where the arm is, never from a stale target
                    self._clamped = False
                    self.state = McuState.ENABLED
                self._feed_watchdog()
                self._ack(frame, msg.counter, out)
        elif isinstance(msg, Disable):
            if self.state == McuState.ENABLED:
                self._hold()
                self.state = McuState.DISABLED
            self._feed_watchdog()
            self._ack(frame, msg.counter, out)
        elif isinstance(msg, Clear):
            self.faults = FaultFlags.NONE
            if self.state in (McuState.FAULT, McuState.ESTOP):
                self._hold()
                self.state = McuState.DISABLED
            self._feed_watchdog()
            self._ack(frame, msg.counter, out)
        elif isinstance(msg, EndSession):
            self._end_session()
            self._ack(frame, msg.counter, out)
        elif isinstance(msg, SetGripper):
            self._on_gripper(frame, msg, out)
        else:  # pragma: no cover - every host type is handled above (ESTOP before decoding)
            self._nack(frame, ErrorCode.UNKNOWN_TYPE, 0, out)

    def _motion_refusal(self) -> ErrorCode | None:
        if self.state == McuState.ESTOP:
            return ErrorCode.ESTOPPED
        if self.state == McuState.FAULT:
            return ErrorCode.FAULT_LATCHED
        if self.state != McuState.ENABLED:
            return ErrorCode.NOT_ENABLED
        return None

    def _on_targets(self, frame: Frame, msg: SetJointTargets, out: bytearray) -> None:
        if len(msg.positions) != self.n:
            self._nack(frame, ErrorCode.WRONG_JOINT_COUNT, self.n, out)
            return
        # plain floats: six comparisons are cheaper than NumPy's call overhead
        lo, hi = self._lo_tol, self._hi_tol
        for i, v in enumerate(msg.positions):
            if not math.isfinite(v):
                self._nack(frame, ErrorCode.NOT_FINITE, i, out)
                return
            if v < lo[i] or v > hi[i]:
                self._nack(frame, ErrorCode.OUT_OF_RANGE, i, out)
                return
        refusal = self._motion_refusal()
        if refusal is not None:
            self._nack(frame, refusal, 0, out)
            return
        q_t = np.array(msg.positions, dtype=np.float64)
        clamped = clamp_targets(q_t, self.lower, self.upper)
        self._clamped = bool(np.any(clamped != q_t))
        self._target = clamped
        self._last_target_counter = msg.counter
        self.counters.targets_applied += 1
        self._feed_watchdog()
        self._send(self._joint_state(), out)
        if msg.flags & ACK_REQUESTED:
            self._ack(frame, msg.counter, out)

    def _on_gripper(self, frame: Frame, msg: SetGripper, out: bytearray) -> None:
        g = float(msg.opening)
        if not math.isfinite(g):
            self._nack(frame, ErrorCode.NOT_FINITE, 0, out)
            return
        tol = self.settings.gripper_tolerance
        if g < -tol or g > self.grip_max + tol:
            self._nack(frame, ErrorCode.OUT_OF_RANGE, 0, out)
            return
        refusal = self._motion_refusal()
        if refusal is not None:
            self._nack(frame, refusal, 0, out)
            return
        self._grip_target = np.asarray([min(max(g, 0.0), self.grip_max)])
        self.counters.gripper_applied += 1
        self._feed_watchdog()
        self._ack(frame, msg.counter, out)
