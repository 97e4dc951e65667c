"""Host client for the MCU link, over pyserial: a device path (``/dev/ttyACM0``), a pty path
(``/dev/pts/7``) or any pyserial URL (``socket://127.0.0.1:5760``).

Typical use::

    cfg = load_robot_config("paper6r")
    with McuClient("/dev/ttyACM0", timeout=0.5) as mcu:   # key=load_key(path) to sign
        mcu.handshake(cfg)          # opens a session; raises HandshakeError before anything can move
        mcu.enable()
        state = mcu.exchange(q)     # send targets, wait for the state that echoes them
        ...
    # leaving the block sends END_SESSION (the MCU holds and disables the arm)

Every state-changing command carries the session id of the last successful handshake and a
counter that the client increments (protocol v2, docs/protocol.md section 5).

The client is synchronous and single-threaded: every call reads what has arrived, so there is
no background thread to race with. It counts what went wrong on the way in (``stats``).
Torch-free (NumPy and pyserial only).
"""

from __future__ import annotations

import math
import os
import select
import time
from collections import deque
from dataclasses import dataclass, fields
from typing import Callable, Sequence, TypeVar

import numpy as np

from dhlearn.protocol.framing import PROTOCOL_VERSION, Frame, FrameDecoder
from dhlearn.protocol.messages import (
    ACK_REQUESTED,
    Ack,
    Clear,
    Disable,
    Enable,
    EndSession,
    ErrorCode,
    Estop,
    GetState,
    Heartbeat,
    Hello,
    Info,
    JointState,
    Message,
    MessageError,
    Nack,
    SetGoal,
    SetGripper,
    SetJointTargets,
    decode_message,
    encode_message,
)
from dhlearn.protocol.signing import Signer, TimestampClock

__all__ = [
    "McuClient",
    "ClientStats",
    "McuError",
    "McuLinkError",
    "McuTimeoutError",
    "McuNackError",
    "HandshakeError",
    "ProtocolVersionError",
    "LimitsMismatchError",
    "NotHandshakenError",
]

T = TypeVar("T")


class McuError(RuntimeError):
    """Base class of the client's errors."""


class McuLinkError(McuError):
    """The port could not be opened, or failed (device unplugged, simulator gone)."""


class McuTimeoutError(McuError, TimeoutError):
    """No (matching) answer within the timeout."""


class McuNackError(McuError):
    """The MCU refused a command. ``code`` is an :class:`ErrorCode` (or int if unknown)."""

    def __init__(self, nack: Nack, what: str) -> None:
        self.nack = nack
        try:
            self.code: ErrorCode | int = ErrorCode(nack.code)
        except ValueError:
            self.code = nack.code
        self.detail = nack.detail
        name = self.code.name if isinstance(self.code, ErrorCode) else f"error {self.code}"
        super().__init__(f"MCU refused {what}: {name} (detail {nack.detail})")


class HandshakeError(McuError):
    """The MCU is not the one this config describes; nothing was enabled."""


class ProtocolVersionError(HandshakeError):
    pass


class LimitsMismatchError(HandshakeError):
    pass


class NotHandshakenError(McuError):
    """A session command before a successful :meth:`McuClient.handshake` (or after the session
    ended: watchdog, another host's HELLO, END_SESSION)."""


_SESSION_LOST = (ErrorCode.NO_SESSION, ErrorCode.BAD_SESSION)
_UNANSWERED_KEPT = 1024  # frames awaiting an answer that are remembered (a 100 Hz loop: 10 s)


@dataclass
class ClientStats:
    """Counters of the host side of the link.

    ``corrupted`` frames failed COBS, length or CRC checks (or were oversize);
    ``dropped`` = corrupted + frames with a valid CRC that were still unusable (other protocol
    version, unknown type, bad payload); ``frames_lost`` is the sum of the MCU's sequence gaps
    (``seq_gaps`` events), which includes frames lost in the OS or on the wire.
    """

    bytes_tx: int = 0
    bytes_rx: int = 0
    frames_tx: int = 0
    frames_rx: int = 0  # valid frames
    crc_errors: int = 0
    cobs_errors: int = 0
    length_errors: int = 0
    oversize: int = 0
    corrupted: int = 0
    version_mismatch: int = 0
    unknown_type: int = 0
    bad_payload: int = 0
    dropped: int = 0
    seq_gaps: int = 0
    frames_lost: int = 0
    out_of_order: int = 0  # seq went backwards (duplicate or reordered frame)
    nacks: int = 0
    # ACK/NACK naming no frame this client sent and has not had answered (seq and type): the
    # answer to an earlier client's frame on the same port (e.g. its closing END_SESSION, whose
    # ACK comes back after it closed); dropped, never taken as the answer to this client's frame
    stale_replies: int = 0
    timeouts: int = 0
    states: int = 0  # JOINT_STATE frames received

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class McuClient:
    """One host-side session with one MCU.

    Args:
        port_url: device path, pty path or pyserial URL (``socket://host:port``, ...).
        timeout: default seconds to wait for an answer (every call takes its own ``timeout``
            too).
        baudrate: for a real UART; ignored by USB CDC, ptys and sockets. 500 Hz of 6-joint
            states needs about 400 kbit/s of payload, so use >= 1 Mbaud on a UART.
        disable_on_close: on :meth:`close`, end the session (END_SESSION: the MCU holds and
            disables the arm, and the next host may connect at once).
        serial_port: an already open pyserial-like object to use instead of opening
            ``port_url`` (tests).
        key: the shared signing key (``dhlearn.protocol.signing.load_key``); every frame is
            then signed. None: unsigned (an MCU with a key refuses everything but ESTOP).
    """

    def __init__(
        self, port_url: str, *, timeout: float = 0.5, baudrate: int = 1_000_000,
        disable_on_close: bool = True, serial_port: object | None = None, key: bytes | None = None,
    ) -> None:
        if not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"timeout must be a finite number of seconds > 0, got {timeout!r}")
        self.port_url = port_url
        self.timeout = float(timeout)
        self.disable_on_close = disable_on_close
        self._signer = Signer(key) if key is not None else None
        self._clock = TimestampClock()
        if serial_port is None:
            import serial  # pyserial; imported here so the pure protocol needs none

            try:
                serial_port = serial.serial_for_url(port_url, baudrate=baudrate, timeout=0, write_timeout=max(timeout, 1.0))
            except (serial.SerialException, OSError, ValueError) as e:
                raise McuLinkError(f"cannot open {port_url!r}: {e}") from e
        self._ser = serial_port
        try:
            self._fd: int | None = self._ser.fileno()  # type: ignore[attr-defined]
        except Exception:  # some URL handlers (loop://, rfc2217://) have no fd: poll instead
            self._fd = None
        try:
            self._ser.reset_input_buffer()  # type: ignore[attr-defined]
        except Exception:
            pass
        self._decoder = FrameDecoder()
        self._stats = ClientStats()
        self._tx_seq = 0
        self._rx_seq: int | None = None
        self._foreign_version: int | None = None
        self._replies: deque[Ack | Nack] = deque(maxlen=256)
        # seq -> msg_type of the frames sent and not answered yet: an ACK/NACK is this client's
        # only if it names one of them (each host starts at seq 0, so a previous client's late
        # ACK names seqs this client uses too: its END_SESSION at seq 2 was taken as the ACK of
        # this client's ENABLE at seq 2, before the MCU had even read it)
        self._unanswered: dict[int, int] = {}
        self._infos: deque[Info] = deque(maxlen=8)
        self._latest_state: JointState | None = None
        self._latest_state_time = math.nan
        self._state_count = 0
        self._state_returned = 0
        self.nacks: deque[Nack] = deque(maxlen=100)  # every NACK received, newest last
        self.info: Info | None = None
        self.config = None  # the RobotConfig of the last successful handshake
        self._n: int | None = None
        self._session = 0  # the session id of the last handshake (0: none)
        self._counter = 0  # the last session counter sent
        self._target_seqs: dict[int, int] = {}  # counter -> frame seq of recent targets
        # counter -> the first JOINT_STATE echoing it: the MCU's reply on accepting the target
        # (a later stream frame echoes it too, with a later t_us)
        self._first_echo: dict[int, JointState] = {}
        self._closed = False
        # a lone delimiter ends whatever partial frame the MCU may have buffered
        self._write(b"\x00")

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "McuClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """End the session (END_SESSION, if one is open and ``disable_on_close``), close the port."""
        if self._closed:
            return
        try:
            if self.disable_on_close and self._session:
                self._send(EndSession(**self._tag()))
                self._session = 0
                try:
                    self._ser.flush()  # type: ignore[attr-defined]
                except Exception:
                    pass
        except McuError:
            pass
        finally:
            self._closed = True
            try:
                self._ser.close()  # type: ignore[attr-defined]
            except Exception:
                pass

    @property
    def is_open(self) -> bool:
        return not self._closed

    @property
    def n_joints(self) -> int | None:
        """Joint count agreed in the handshake (None before)."""
        return self._n

    @property
    def session_id(self) -> int:
        """The open session's id as this client believes it (0: none). A NACK NO_SESSION or
        BAD_SESSION (the watchdog, or another host's HELLO ended it) sets it to 0."""
        return self._session

    @property
    def signing(self) -> bool:
        return self._signer is not None

    def forget_session(self) -> None:
        """Drop the session (e.g. a JOINT_STATE showed none open); a new handshake opens one."""
        self._session = 0

    def _tag(self) -> dict[str, int]:
        """session_id and the next counter for a session command."""
        if not self._session:
            raise NotHandshakenError("no session: call handshake(config) first (the previous session ended)"
                                     if self._n is not None else "call handshake(config) first: no motion before a checked handshake")
        if self._counter >= 0xFFFFFFFF:  # spec 5.2: the counter never wraps; a new HELLO is needed
            raise NotHandshakenError("the session's counter is used up (2**32 - 1 commands): handshake again")
        self._counter += 1
        return {"session_id": self._session, "counter": self._counter}

    @property
    def stats(self) -> ClientStats:
        """A snapshot of the counters (a copy)."""
        d = self._decoder.stats
        s = self._stats
        s.crc_errors, s.cobs_errors, s.length_errors, s.oversize = d.crc_errors, d.cobs_errors, d.length_errors, d.oversize
        s.corrupted = d.corrupted
        s.dropped = d.corrupted + s.version_mismatch + s.unknown_type + s.bad_payload
        return ClientStats(**s.as_dict())

    @property
    def latest_state(self) -> JointState | None:
        """The newest JOINT_STATE received so far (None before the first)."""
        return self._latest_state

    @property
    def latest_state_time(self) -> float:
        """``time.monotonic()`` when :attr:`latest_state` was received (NaN before)."""
        return self._latest_state_time

    # ------------------------------------------------------------------ session
    def hello(self, limits_hash: int = 0, n_joints: int = 0, timeout: float | None = None) -> Info:
        """Send HELLO and return the MCU's INFO, without judging it (see :meth:`handshake`).
        HELLO ends whatever session the MCU had open (the arm stops). Raises
        :class:`ProtocolVersionError` if the MCU speaks another protocol version."""
        self._foreign_version = None
        self._infos.clear()
        self._session, self._counter = 0, 0  # HELLO ends any session
        seq = self._send(Hello(limits_hash=limits_hash & 0xFFFFFFFF, n_joints=n_joints))

        def got() -> Info | None:
            for r in self._replies:
                if isinstance(r, Nack) and r.seq == seq and r.msg_type == int(Hello.TYPE):
                    self._replies.remove(r)
                    if r.code == ErrorCode.VERSION_MISMATCH:
                        raise ProtocolVersionError(f"MCU speaks protocol version {r.detail}, this host speaks {PROTOCOL_VERSION}")
                    raise McuNackError(r, "HELLO")  # e.g. UNSIGNED: the MCU requires a signing key
            if self._foreign_version is not None:
                raise ProtocolVersionError(
                    f"MCU speaks protocol version {self._foreign_version}, this host speaks {PROTOCOL_VERSION}"
                )
            return self._infos.popleft() if self._infos else None

        info = self._wait(got, timeout, "INFO (answer to HELLO); is a dhlearn MCU on this port?")
        if info.hello_ok and info.session_id:
            self._session = info.session_id  # ended by close() (END_SESSION); motion needs handshake()
        return info

    def handshake(self, config, timeout: float | None = None) -> Info:  # type: ignore[no-untyped-def]
        """Check that the MCU runs this protocol version and the same robot limits.

        Args:
            config: what this host will command: a :class:`dhlearn.config.RobotConfig`, or any
                object with ``limits_hash() -> int`` and ``n_joints`` (e.g. a policy's metadata).

        Returns the MCU's :class:`Info`. Raises :class:`ProtocolVersionError`,
        :class:`LimitsMismatchError` (joint count or ``limits_hash()`` differ) or
        :class:`McuTimeoutError`; after a failure every motion command raises
        :class:`NotHandshakenError`, and the MCU itself refuses ENABLE.
        """
        self.info, self.config, self._n = None, None, None
        want_hash = int(config.limits_hash())
        info = self.hello(want_hash, config.n_joints, timeout)
        try:
            self._check_info(info, config, want_hash)
        except HandshakeError:
            # hello() adopted whatever session the INFO named: a session this host refuses to
            # use is forgotten, so that no command (not even DISABLE or HEARTBEAT) goes out in it
            self._session, self._counter = 0, 0
            raise
        self.info, self.config, self._n = info, config, config.n_joints
        self._session, self._counter = info.session_id, 0
        self._target_seqs.clear()  # counters restart in the new session
        self._first_echo.clear()
        return info

    @staticmethod
    def _check_info(info: Info, config, want_hash: int) -> None:  # type: ignore[no-untyped-def]
        what = f"config {getattr(config, 'name', '?')!r} ({getattr(config, 'source', '?')})"
        if info.protocol_version != PROTOCOL_VERSION:
            raise ProtocolVersionError(
                f"MCU reports protocol version {info.protocol_version}, this host speaks {PROTOCOL_VERSION}"
            )
        if info.n_joints != config.n_joints:
            raise LimitsMismatchError(
                f"MCU has {info.n_joints} joints, {what} has {config.n_joints}"
            )
        if info.limits_hash != want_hash:
            raise LimitsMismatchError(
                f"MCU limits hash 0x{info.limits_hash:08x} != 0x{want_hash:08x} of {what}: "
                "the firmware was built for other joint limits or velocities"
            )
        if not info.hello_ok or not info.session_id:
            raise HandshakeError("MCU refused the HELLO (hello_ok = 0, no session)")

    def _require_handshake(self) -> int:
        if self._n is None:
            # an explicit raise, not _tag(): a session opened by a bare hello() is no handshake
            raise NotHandshakenError("call handshake(config) first: no motion before a checked handshake")
        if not self._session:
            self._tag()  # raises NotHandshakenError with the reason
        return self._n

    # ------------------------------------------------------------------ commands
    def enable(self, timeout: float | None = None) -> Ack:
        """ENABLE (the MCU starts holding its current position as the target)."""
        self._require_handshake()
        return self._command(Enable(**self._tag()), timeout)

    def disable(self, timeout: float | None = None) -> Ack:
        return self._command(Disable(**self._tag()), timeout)

    def end_session(self, timeout: float | None = None) -> Ack:
        """END_SESSION: the MCU holds and disables the arm; the next host may HELLO."""
        ack = self._command(EndSession(**self._tag()), timeout)
        self._session = 0
        return ack

    def estop(self, timeout: float | None = None) -> Ack:
        """Latching emergency stop; allowed at any time, even before a handshake."""
        return self._command(Estop(), timeout)

    def clear(self, timeout: float | None = None) -> Ack:
        """Clear latched faults (watchdog, e-stop); the MCU goes to DISABLED. Needs a session
        (after a watchdog fault: a new handshake)."""
        return self._command(Clear(**self._tag()), timeout)

    def heartbeat(self) -> int:
        """Feed the MCU's session watchdog without a new target; returns the frame's seq."""
        return self._send(Heartbeat(**self._tag()))

    def set_gripper(self, opening: float, timeout: float | None = None) -> Ack:
        """Gripper opening target (m, 0 .. config.gripper.max_opening); waits for the ACK."""
        self._require_handshake()
        g = float(opening)
        if not math.isfinite(g):
            raise ValueError(f"gripper opening must be finite, got {opening!r}")
        return self._command(SetGripper(**self._tag(), opening=g), timeout)

    def set_goal(self, goal: Sequence[float] | np.ndarray, timeout: float | None = None) -> Ack:
        """SET_GOAL: goals-only mode, the MCU's own policy drives the tool point to ``goal``
        (3,) m (docs/protocol.md 6.5); waits for the ACK. The watchdog still needs
        :meth:`heartbeat` every few control periods."""
        self._require_handshake()
        g = [float(v) for v in np.asarray(goal, dtype=np.float64).reshape(-1)]
        if len(g) != 3 or not all(math.isfinite(v) for v in g):
            raise ValueError(f"the goal must be 3 finite numbers (x y z, m), got {goal!r}")
        return self._command(SetGoal(**self._tag(), x=g[0], y=g[1], z=g[2]), timeout)

    def set_joint_targets(self, q: Sequence[float] | np.ndarray, *, wait_ack: bool = False,
                          timeout: float | None = None) -> int:
        """Send all joint position targets in one frame; returns its session counter (what
        the MCU echoes in JOINT_STATE ``last_target_counter``).

        Args:
            q: (n,) targets (rad), sent as float32. Non-finite values or a wrong length raise
                ``ValueError`` here, before anything is sent.
            wait_ack: request an ACK and wait for it (raises :class:`McuNackError` on NACK).
                Without it the call does not block; a NACK is recorded in :attr:`nacks`, and the
                JOINT_STATE that answers an accepted target echoes the counter (see :meth:`exchange`).
        """
        n = self._require_handshake()
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (n,):
            raise ValueError(f"expected {n} joint targets, got shape {arr.shape}")
        values = arr.tolist()
        for v in values:  # plain floats: cheaper than NumPy reductions for a handful of joints
            if not math.isfinite(v):
                raise ValueError(f"joint targets must be finite, got {values}")
            if abs(v) > 3.0e38:
                raise ValueError(f"joint targets do not fit float32: {values}")
        tag = self._tag()
        msg = SetJointTargets(**tag, flags=ACK_REQUESTED if wait_ack else 0, positions=tuple(values))
        seq = self._send(msg)
        counter = tag["counter"]
        self._target_seqs[counter] = seq
        if len(self._target_seqs) > 64:
            del self._target_seqs[next(iter(self._target_seqs))]
        if wait_ack:
            self._wait_reply(seq, "SET_JOINT_TARGETS", timeout, int(SetJointTargets.TYPE))
        return counter

    def exchange(self, q: Sequence[float] | np.ndarray, timeout: float | None = None) -> JointState:
        """Send targets and return the first JOINT_STATE that echoes them (the MCU's reply).
        Raises :class:`McuNackError` if the MCU refused them."""
        counter = self.set_joint_targets(q)
        return self.wait_state(counter, timeout)

    def wait_state(self, counter: int, timeout: float | None = None) -> JointState:
        """Wait for a JOINT_STATE with ``last_target_counter == counter`` (what
        :meth:`set_joint_targets` returned); a NACK of that frame raises :class:`McuNackError`."""
        seq = self._target_seqs.get(counter)

        def got() -> JointState | None:
            for r in self._replies:
                if isinstance(r, Nack) and r.seq == seq and r.msg_type == int(SetJointTargets.TYPE):
                    self._replies.remove(r)
                    raise McuNackError(r, "SET_JOINT_TARGETS")
            st = self._first_echo.pop(counter, None)
            if st is not None:
                self._state_returned = self._state_count
                return st
            return None

        return self._wait(got, timeout, f"JOINT_STATE echoing target counter {counter}")

    def read_state(self, timeout: float | None = None) -> JointState:
        """The newest JOINT_STATE not returned before: what has arrived is read first, and if
        nothing new is there, wait for the next one (stream or reply)."""
        def got() -> JointState | None:
            if self._state_count > self._state_returned:
                self._state_returned = self._state_count
                return self._latest_state
            return None

        return self._wait(got, timeout, "JOINT_STATE")

    def get_state(self, timeout: float | None = None) -> JointState:
        """Ask for a JOINT_STATE now (GET_STATE; does not feed the watchdog) and return it."""
        self.poll()
        self._state_returned = self._state_count
        self._send(GetState())
        return self.read_state(timeout)

    def poll(self, timeout: float = 0.0) -> int:
        """Read and handle whatever has arrived; if nothing has, wait up to ``timeout`` s for
        bytes. Returns the number of frames handled (updates :attr:`latest_state`, :attr:`nacks`)."""
        return self._pump(timeout)

    # ------------------------------------------------------------------ internals
    def _write(self, data: bytes) -> None:
        if self._closed:
            raise McuLinkError("client is closed")
        try:
            if self._fd is not None:
                # straight to the fd (pyserial opens it non-blocking): saves pyserial's per-call
                # select; whatever the kernel does not take now goes through pyserial's write
                try:
                    n = os.write(self._fd, data)
                except BlockingIOError:
                    n = 0
                if n < len(data):
                    self._ser.write(data[n:])  # type: ignore[attr-defined]
            else:
                self._ser.write(data)  # type: ignore[attr-defined]
        except McuError:
            raise
        except Exception as e:
            raise McuLinkError(f"write to {self.port_url!r} failed: {e}") from e
        self._stats.bytes_tx += len(data)

    def _send(self, msg: Message) -> int:
        seq = self._tx_seq
        if self._signer is not None:
            self._write(encode_message(msg, seq, signer=self._signer, timestamp=self._clock.next()))
        else:
            self._write(encode_message(msg, seq))
        self._tx_seq = (seq + 1) & 0xFFFF
        self._stats.frames_tx += 1
        self._unanswered.pop(seq, None)  # after a wrap: the new frame replaces the old one's entry
        self._unanswered[seq] = int(type(msg).TYPE)
        if len(self._unanswered) > _UNANSWERED_KEPT:  # frames that get no ACK (targets, GET_STATE)
            del self._unanswered[next(iter(self._unanswered))]
        return seq

    def _command(self, msg: Message, timeout: float | None) -> Ack:
        seq = self._send(msg)
        return self._wait_reply(seq, type(msg).__name__.upper(), timeout, int(type(msg).TYPE))

    def _wait_reply(self, seq: int, what: str, timeout: float | None, msg_type: int) -> Ack:
        def got() -> Ack | None:
            for r in self._replies:
                if r.seq == seq and r.msg_type == msg_type:
                    self._replies.remove(r)
                    if isinstance(r, Nack):
                        raise McuNackError(r, what)
                    return r
            return None

        return self._wait(got, timeout, f"ACK of {what} (seq {seq})")

    def _wait(self, got: Callable[[], T | None], timeout: float | None, what: str) -> T:
        timeout = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + timeout
        self._pump(0.0)
        while True:
            r = got()
            if r is not None:
                return r
            left = deadline - time.monotonic()
            if left <= 0:
                self._stats.timeouts += 1
                raise McuTimeoutError(f"no {what} from {self.port_url!r} within {timeout:.3f} s")
            self._pump(left)

    def _read_available(self) -> bytes:
        try:
            return bytes(self._ser.read(65536))  # type: ignore[attr-defined]  # timeout=0: what is there
        except Exception as e:
            raise McuLinkError(f"read from {self.port_url!r} failed: {e}") from e

    def _read_fd(self, wait: float) -> bytes:
        assert self._fd is not None
        r, _, _ = select.select([self._fd], [], [], wait)
        if not r:
            return b""
        try:
            data = os.read(self._fd, 65536)
        except BlockingIOError:
            return b""
        except OSError as e:  # EIO: the pty's other side is gone
            raise McuLinkError(f"read from {self.port_url!r} failed: {e}") from e
        if not data:
            raise McuLinkError(f"{self.port_url!r}: the other side closed the link")
        return data

    def _pump(self, wait: float) -> int:
        """Handle what has arrived; if nothing has, wait up to ``wait`` s for bytes."""
        if self._closed:
            raise McuLinkError("client is closed")
        if self._fd is not None:
            data = self._read_fd(max(wait, 0.0))
        else:
            data = self._read_available()
            if not data and wait > 0:
                time.sleep(min(wait, 0.0005))
                data = self._read_available()
        if not data:
            return 0
        self._stats.bytes_rx += len(data)
        frames = self._decoder.feed(data)
        now = time.monotonic()
        for f in frames:
            self._dispatch(f, now)
        return len(frames)

    def _dispatch(self, frame: Frame, now: float) -> None:
        s = self._stats
        s.frames_rx += 1
        if self._rx_seq is not None:
            gap = (frame.seq - self._rx_seq - 1) & 0xFFFF
            if 0 < gap < 0x8000:
                s.seq_gaps += 1
                s.frames_lost += gap
            elif gap >= 0x8000:
                s.out_of_order += 1
        self._rx_seq = frame.seq
        if frame.version != PROTOCOL_VERSION:
            s.version_mismatch += 1
            self._foreign_version = frame.version
            return
        try:
            msg = decode_message(frame)
        except MessageError as e:
            if e.code == ErrorCode.UNKNOWN_TYPE:
                s.unknown_type += 1
            else:
                s.bad_payload += 1
            return
        if isinstance(msg, JointState):
            s.states += 1
            self._latest_state = msg
            self._latest_state_time = now
            self._state_count += 1
            c = msg.last_target_counter
            if c in self._target_seqs and c not in self._first_echo:
                if len(self._first_echo) >= 64:  # echoes nobody waited for: keep the newest
                    del self._first_echo[next(iter(self._first_echo))]
                self._first_echo[c] = msg
        elif isinstance(msg, (Ack, Nack)):
            if self._unanswered.get(msg.seq) != msg.msg_type:
                s.stale_replies += 1  # not an answer to any frame of ours (see _unanswered)
                return
            del self._unanswered[msg.seq]
            if isinstance(msg, Nack):
                s.nacks += 1
                self.nacks.append(msg)
                if msg.code in _SESSION_LOST:
                    self.forget_session()  # the MCU has no session of ours: stop sending in it
            self._replies.append(msg)
        elif isinstance(msg, Info):
            self._infos.append(msg)
        else:  # a host->MCU type coming back (echo on a misconfigured tty?)
            s.unknown_type += 1
