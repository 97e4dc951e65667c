"""The microcontroller firmware as a pure state machine: ``step(bytes_in, now) -> bytes_out``.

No I/O and no clock: the caller passes the received bytes and the time, and writes what comes
back. That makes the firmware exact to test and to fuzz; :mod:`dhlearn.mcu.transport` puts it on
a pty or a TCP port. The behaviour is the one docs/protocol.md specifies:

- boots DISABLED, holding position; ENABLE needs a HELLO whose limits hash matched;
- ENABLED: joints track the last accepted target with :func:`dhlearn.actuator.track_targets`
  (the reach env's model), ticked at ``servo_rate_hz``; the gripper likewise at its speed;
- targets are checked before anything moves: wrong count, NaN/inf, or beyond the limits by more
  than ``range_tolerance`` -> NACK and the previous target stays; otherwise clamped into the
  limits with :func:`dhlearn.actuator.clamp_targets`;
- watchdog: ENABLED and no valid command (SET_JOINT_TARGETS, SET_GRIPPER, HEARTBEAT) for
  ``watchdog_periods`` control periods -> hold position, state FAULT, flag WATCHDOG, latched
  until CLEAR;
- a SET_JOINT_TARGETS whose seq is not newer than the last accepted one since the last HELLO or
  ENABLE (mod 2**16, window 2**15) is a replay: NACK STALE_SEQ;
- ESTOP from any state: hold, state ESTOP, latched until CLEAR; CLEAR -> DISABLED;
- a JOINT_STATE stream at ``state_rate_hz``, and one JOINT_STATE in reply to every accepted
  SET_JOINT_TARGETS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from dhlearn.actuator import clamp_targets, track_targets
from dhlearn.config import RobotConfig
from dhlearn.protocol.framing import MAX_FRAME, PROTOCOL_VERSION, Frame, FrameDecoder
from dhlearn.protocol.messages import (
    ACK_REQUESTED,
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
    Nack,
    SetGripper,
    SetJointTargets,
    StatusFlags,
    decode_message,
    encode_message,
)

__all__ = ["FIRMWARE_VERSION", "FirmwareSettings", "FirmwareCounters", "Firmware"]

FIRMWARE_VERSION = (0, 1, 0)
_AT_TARGET = 1e-9  # rad (or m): closer than this counts as arrived (MOVING flag)


@dataclass(frozen=True)
class FirmwareSettings:
    """Tunables of the firmware (reported in INFO where the host needs them)."""

    servo_rate_hz: int = 1000  # joint servo tick
    state_rate_hz: int = 100  # periodic JOINT_STATE; 0 = off
    watchdog_periods: int = 5  # of the config's control period (control.dt)
    range_tolerance: float = 0.01  # rad: targets up to this far outside the limits are clamped
    gripper_tolerance: float = 0.002  # m: same for the gripper opening

    def __post_init__(self) -> None:
        if not 1 <= self.servo_rate_hz <= 65535:
            raise ValueError(f"servo_rate_hz must be 1..65535, got {self.servo_rate_hz}")
        if not 0 <= self.state_rate_hz <= 65535:
            raise ValueError(f"state_rate_hz must be 0..65535, got {self.state_rate_hz}")
        if self.watchdog_periods < 1:
            raise ValueError(f"watchdog_periods must be >= 1, got {self.watchdog_periods}")
        if not (self.range_tolerance >= 0 and self.gripper_tolerance >= 0):
            raise ValueError("tolerances must be >= 0")


@dataclass
class FirmwareCounters:
    rx_frames: int = 0  # valid frames (CRC ok)
    rx_rejected: int = 0  # answered with NACK
    rx_seq_gaps: int = 0  # host seq jumps (frames lost on the way in)
    tx_frames: int = 0
    targets_applied: int = 0  # accepted SET_JOINT_TARGETS
    gripper_applied: int = 0
    watchdog_trips: int = 0
    estops: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class Firmware:
    """The simulated MCU. Time ``now`` is in seconds on any monotonic clock.

    Args:
        config: the robot; limits, velocities, joint count, gripper and control period.
        settings: rates, watchdog and tolerances.
        now: boot time (s).
        q0: (n,) initial joint positions (rad); default ``config.home``.
    """

    def __init__(
        self, config: RobotConfig, settings: FirmwareSettings | None = None, *, now: float = 0.0,
        q0: "np.ndarray | None" = None,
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
        self._servo_dt = 1.0 / self.settings.servo_rate_hz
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
        self.handshaken = False
        self._clamped = False
        self._wd_deadline = math.inf
        self._tx_seq = 0
        self._last_target_seq = 0xFFFF
        self._target_seq_valid = False  # a target was accepted since the last ENABLE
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
    def status(self) -> StatusFlags:
        s = StatusFlags.NONE
        if self.handshaken:
            s |= StatusFlags.HANDSHAKEN
        if float(np.max(np.abs(self._target - self._q))) > _AT_TARGET:
            s |= StatusFlags.MOVING
        if abs(self._grip_target[0] - self._grip[0]) > _AT_TARGET:
            s |= StatusFlags.GRIPPER_MOVING
        if self._clamped:
            s |= StatusFlags.TARGET_CLAMPED
        return s

    @property
    def info(self) -> Info:
        return self._info(hello_ok=int(self.handshaken))

    def next_deadline(self) -> float:
        """The latest time (s) at which :meth:`step` must be called next, even with no input:
        the next state-stream frame or the watchdog deadline."""
        wd = self._wd_deadline if self.state == McuState.ENABLED else math.inf
        return min(self._next_state, wd)

    # ------------------------------------------------------------------ the step
    def step(self, data: bytes, now: float) -> bytes:
        """Advance the firmware to time ``now`` (s), having received ``data`` at ``now``;
        return the bytes to transmit. Never raises on any input bytes."""
        now = max(float(now), self._now)  # the clock never runs backwards
        self._now = now
        out = bytearray()
        if self.state == McuState.ENABLED and now >= self._wd_deadline:
            self._advance(self._wd_deadline)
            self._hold()
            self.state = McuState.FAULT
            self.faults |= FaultFlags.WATCHDOG
            self.counters.watchdog_trips += 1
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

    # ------------------------------------------------------------------ frames
    def _send(self, msg, out: bytearray) -> None:  # type: ignore[no-untyped-def]
        out += encode_message(msg, self._tx_seq)
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        self.counters.tx_frames += 1

    def _nack(self, frame: Frame, code: ErrorCode, detail: int, out: bytearray) -> None:
        self.counters.rx_rejected += 1
        self._send(Nack(frame.seq, frame.msg_type, int(code), detail & 0xFF), out)

    def _ack(self, frame: Frame, out: bytearray) -> None:
        self._send(Ack(frame.seq, frame.msg_type, int(self.state)), out)

    def _feed_watchdog(self) -> None:
        self._wd_deadline = self._now + self.watchdog_timeout

    def _info(self, hello_ok: int) -> Info:
        s = self.settings
        return Info(
            protocol_version=PROTOCOL_VERSION, fw_major=FIRMWARE_VERSION[0], fw_minor=FIRMWARE_VERSION[1],
            fw_patch=FIRMWARE_VERSION[2], n_joints=self.n, hello_ok=hello_ok, max_frame=MAX_FRAME,
            limits_hash=self.limits_hash, servo_rate_hz=s.servo_rate_hz, state_rate_hz=s.state_rate_hz,
            watchdog_ms=min(65535, round(self.watchdog_timeout * 1000)),
        )

    def _joint_state(self) -> JointState:
        return JointState(
            t_us=int((self._now - self._t0) * 1e6) & 0xFFFFFFFF,
            last_target_seq=self._last_target_seq, last_rx_seq=self._last_rx_seq,
            faults=self.faults, rx_dropped=self.decoder.stats.corrupted & 0xFFFF,
            state=self.state, status=self.status, gripper=float(self._grip[0]),
            positions=tuple(self._q.tolist()), velocities=tuple(self._qd.tolist()),
        )

    def _handle(self, frame: Frame, out: bytearray) -> None:
        self.counters.rx_frames += 1
        if self._host_seq is not None and (frame.seq - self._host_seq) & 0xFFFF != 1:
            self.counters.rx_seq_gaps += 1
        self._host_seq = frame.seq
        self._last_rx_seq = frame.seq
        if frame.version != PROTOCOL_VERSION:
            self._nack(frame, ErrorCode.VERSION_MISMATCH, PROTOCOL_VERSION, out)
            return
        if frame.msg_type >= 0x80:
            self._nack(frame, ErrorCode.UNKNOWN_TYPE, 0, out)
            return
        try:
            msg = decode_message(frame)
        except MessageError as e:
            self._nack(frame, e.code, e.detail, out)
            return
        if isinstance(msg, SetJointTargets):
            self._on_targets(frame, msg, out)
        elif isinstance(msg, Heartbeat):
            self._feed_watchdog()
        elif isinstance(msg, GetState):
            self._send(self._joint_state(), out)
        elif isinstance(msg, Hello):
            ok = msg.limits_hash == self.limits_hash and msg.n_joints == self.n
            self.handshaken = ok
            self._target_seq_valid = False  # a new host session starts here
            if not ok and self.state == McuState.ENABLED:
                self._hold()  # a host that disagrees on the limits may not drive the arm
                self.state = McuState.DISABLED
            self._send(self._info(int(ok)), out)
        elif isinstance(msg, Enable):
            if self.state == McuState.ESTOP:
                self._nack(frame, ErrorCode.ESTOPPED, 0, out)
            elif self.state == McuState.FAULT:
                self._nack(frame, ErrorCode.FAULT_LATCHED, 0, out)
            elif not self.handshaken:
                self._nack(frame, ErrorCode.NOT_HANDSHAKEN, 0, out)
            else:
                if self.state != McuState.ENABLED:
                    self._hold()  # start from where the arm is, never from a stale target
                    self._clamped = False
                    self.state = McuState.ENABLED
                self._target_seq_valid = False  # a new session may restart its seq count
                self._feed_watchdog()
                self._ack(frame, out)
        elif isinstance(msg, Disable):
            if self.state == McuState.ENABLED:
                self._hold()
                self.state = McuState.DISABLED
            self._ack(frame, out)
        elif isinstance(msg, Estop):
            self._hold()
            self.state = McuState.ESTOP
            self.faults |= FaultFlags.ESTOP
            self.counters.estops += 1
            self._ack(frame, out)
        elif isinstance(msg, Clear):
            self.faults = FaultFlags.NONE
            if self.state in (McuState.FAULT, McuState.ESTOP):
                self._hold()
                self.state = McuState.DISABLED
            self._ack(frame, out)
        elif isinstance(msg, SetGripper):
            self._on_gripper(frame, msg, out)
        else:  # pragma: no cover - every host type is handled above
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
        q_t = np.array(msg.positions, dtype=np.float64)
        refusal = self._motion_refusal()
        if refusal is not None:
            self._nack(frame, refusal, 0, out)
            return
        if self._target_seq_valid and not 0 < (frame.seq - self._last_target_seq) & 0xFFFF < 0x8000:
            # a duplicate or older target (a replay, a stale buffer): never move backwards in time
            self._nack(frame, ErrorCode.STALE_SEQ, 0, out)
            return
        clamped = clamp_targets(q_t, self.lower, self.upper)
        self._clamped = bool(np.any(clamped != q_t))
        self._target = clamped
        self._last_target_seq = frame.seq
        self._target_seq_valid = True
        self.counters.targets_applied += 1
        self._feed_watchdog()
        self._send(self._joint_state(), out)
        if msg.flags & ACK_REQUESTED:
            self._ack(frame, out)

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
        self._ack(frame, out)
