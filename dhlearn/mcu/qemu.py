"""The C firmware (``firmware/``) under QEMU, on a pty like ``dhlearn mcu-sim``.

QEMU's ``-serial pty`` has two habits that a client must not see (measured, QEMU 7.2):

- bytes the firmware sends before someone opens the pty are lost, and after a close and reopen
  QEMU takes 0.35-1.0 s before it passes host input again;
- a harness that crashes leaves QEMU running.

So :class:`QemuFirmware` opens QEMU's pty **once**, pings (GET_STATE) until the firmware answers,
drains what came before, and keeps it open; :meth:`QemuFirmware.serve` then relays it to a pty
of its own (raw, held open like ``mcu-sim``'s) that clients may open and close at will. QEMU is
started with ``PR_SET_PDEATHSIG`` (it dies with this process even on SIGKILL) and stopped in
``finally`` / :meth:`close` (SIGTERM, then SIGKILL).

Time on the emulated MCU is its 25 MHz free-running counter, which QEMU keeps at wall time; the
emulated CPU speed is no timing budget (see docs/firmware.md).
"""

from __future__ import annotations

import ctypes
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import threading
import time
import tty
from collections import deque
from pathlib import Path
from typing import Callable, Iterator

from dhlearn.config import load_robot_config
from dhlearn.mcu.transport import open_pty
from dhlearn.protocol import cobs
from dhlearn.protocol._generated import (
    DEFAULT_SERVO_RATE_HZ,
    DEFAULT_STATE_RATE_HZ,
    PROTOCOL_VERSION,
    TEST_WATCHDOG_PERIODS,
    WATCHDOG_PERIODS,
    Hello,
    Info,
    JointState,
    MsgType,
    Nack,
)
from dhlearn.protocol.crc import crc32

__all__ = [
    "FIRMWARE_DIR",
    "QEMU_MACHINE",
    "ELF_RELPATH",
    "TEST_WATCHDOG_MAKE",
    "FirmwareBuildError",
    "QemuError",
    "toolchain_missing",
    "build_firmware",
    "default_elf",
    "QemuFirmware",
]

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "firmware"  # the source tree of this checkout
QEMU_MACHINE = "mps2-an386"
QEMU_BINARY = "qemu-system-arm"
ELF_RELPATH = Path("mps2_an386") / "dhl_fw.elf"  # inside the build directory
TOOLS = ("make", "arm-none-eabi-gcc", QEMU_BINARY)
# the make option of a test build: the session watchdog of the schema's test_watchdog_periods
# (firmware/Makefile, generated/dhl_robot.h), for tests that are not about the watchdog
TEST_WATCHDOG_MAKE = "WATCHDOG=test"
ROBOT = "paper6r"  # the robot compiled in (firmware/generated/dhl_robot.h)
_PTY_LINE = re.compile(r"char device redirected to (/dev/pts/\d+)")
_PING_EVERY = 0.1  # s between pings while QEMU does not pass input yet
_STOP_GRACE = 3.0  # s between SIGTERM and SIGKILL
_MAX_WAIT = 0.02  # s: longest sleep of the relay loop, so a stop request is seen promptly
_BACKLOG = 2048  # bytes kept for a client that is not reading (as mcu-sim's transport)
_PR_SET_PDEATHSIG = 1


class FirmwareBuildError(RuntimeError):
    """``make -C firmware`` failed (or the toolchain is missing)."""


class QemuError(RuntimeError):
    """QEMU did not start, printed no pty, died, or the firmware never answered."""


def toolchain_missing() -> list[str]:
    """The tools this module needs that are not on PATH (empty: all there)."""
    return [t for t in TOOLS if shutil.which(t) is None]


def build_firmware(build_dir: Path | None = None, *, extra: tuple[str, ...] = (), timeout: float = 300.0) -> Path:
    """``make -C firmware O=build_dir`` (default ``firmware/build``) with ``extra`` make
    arguments (e.g. ``("KEY=file",)``); returns the mps2-an386 ELF's path."""
    if not (FIRMWARE_DIR / "Makefile").is_file():
        raise FirmwareBuildError(f"no firmware sources at {FIRMWARE_DIR} (an installed package has none): run from a "
                                 f"checkout, or build there and pass --elf")
    missing = toolchain_missing()
    if missing:
        raise FirmwareBuildError(f"cannot build the firmware: {', '.join(missing)} not found "
                                 f"(bash scripts/setup.sh none installs the toolchain)")
    out = Path(build_dir) if build_dir is not None else FIRMWARE_DIR / "build"
    cmd = ["make", "-s", "-C", str(FIRMWARE_DIR), f"O={out.resolve()}", *extra, "all"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        tail = (r.stdout + r.stderr).strip().splitlines()[-15:]
        raise FirmwareBuildError("make -C firmware failed:\n" + "\n".join(tail))
    return out.resolve() / ELF_RELPATH


def default_elf() -> Path:
    return FIRMWARE_DIR / "build" / ELF_RELPATH


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except Exception:  # not Linux: close() and the finally blocks still stop QEMU
        pass


class QemuFirmware:
    """QEMU ``-M mps2-an386`` running ``elf``, its UART on a pty held open here.

    Use as a context manager (QEMU is stopped on exit, whatever happened)::

        with QemuFirmware(elf) as q:
            q.serve(on_ready=print, should_stop=lambda: False)

    Args:
        elf: the firmware image (:func:`build_firmware`).
        start_timeout: seconds for QEMU to print its pty and the firmware to answer a ping.
        extra_args: more QEMU arguments (e.g. ``("-gdb", "tcp::3333", "-S")`` to debug; then
            the ping waits for the debugger's ``continue``).
        machine: the QEMU board: ``mps2-an386`` (default) or ``netduinoplus2`` for the STM32F4
            image (``firmware/build/stm32f4/dhl_fw.elf``; QEMU has no watchdog model there).
    """

    def __init__(self, elf: Path | str, *, start_timeout: float = 20.0, extra_args: tuple[str, ...] = (),
                 machine: str = QEMU_MACHINE) -> None:
        self.elf = Path(elf)
        self.machine = machine
        self.start_timeout = float(start_timeout)
        self.extra_args = tuple(extra_args)
        self.proc: subprocess.Popen[bytes] | None = None
        self.qemu_pty: str | None = None
        self.fd: int | None = None
        self.log: deque[str] = deque(maxlen=50)  # QEMU's own output, for error messages
        self.ping_s = float("nan")  # time from QEMU start to the first answered ping

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> "QemuFirmware":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        if not self.elf.is_file():
            raise QemuError(f"no firmware image at {self.elf} (build it: make -C firmware)")
        if shutil.which(QEMU_BINARY) is None:
            raise QemuError(f"{QEMU_BINARY} not found (bash scripts/setup.sh none installs it)")
        cmd = [QEMU_BINARY, "-M", self.machine, "-display", "none", "-monitor", "none", "-serial", "pty",
               "-kernel", str(self.elf), *self.extra_args]
        t0 = time.monotonic()
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     preexec_fn=_die_with_parent)
        try:
            self.qemu_pty = self._read_pty_line(t0 + self.start_timeout)
            threading.Thread(target=self._drain_log, daemon=True).start()
            fd = os.open(self.qemu_pty, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            tty.setraw(fd)
            self.fd = fd
            self._ping(t0 + self.start_timeout)
            self.ping_s = time.monotonic() - t0
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop QEMU (SIGTERM, then SIGKILL) and close the pty. Safe to call twice."""
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:
                pass
            self.fd = None
        p = self.proc
        if p is not None and p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=_STOP_GRACE)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if p is not None and p.stdout is not None:
            try:
                p.stdout.close()
            except OSError:
                pass

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    # ------------------------------------------------------------------ start-up steps
    def _read_pty_line(self, deadline: float) -> str:
        assert self.proc is not None and self.proc.stdout is not None
        out = self.proc.stdout
        buf = b""
        while time.monotonic() < deadline:
            r, _, _ = select.select([out], [], [], 0.1)
            if r:
                chunk = os.read(out.fileno(), 4096)
                if not chunk:
                    break  # QEMU exited
                buf += chunk
                m = _PTY_LINE.search(buf.decode(errors="replace"))
                if m:
                    self.log.extend(buf.decode(errors="replace").splitlines())
                    return m.group(1)
            elif self.proc.poll() is not None:
                break
        text = buf.decode(errors="replace").strip()
        raise QemuError(f"QEMU printed no pty within {self.start_timeout:g} s"
                        + (f" (exit {self.proc.poll()})" if self.proc.poll() is not None else "")
                        + (f": {text}" if text else ""))

    def _drain_log(self) -> None:
        p = self.proc
        if p is None or p.stdout is None:
            return
        try:
            for line in iter(p.stdout.readline, b""):
                self.log.append(line.decode(errors="replace").rstrip())
        except (OSError, ValueError):
            pass

    def _ping(self, deadline: float) -> None:
        """GET_STATE until a JOINT_STATE echoes the ping's seq (or a NACK names it); then drop
        whatever else arrived, so that the first client sees only fresh frames. Built on the
        generated schema layer (GET_STATE needs no session)."""
        assert self.fd is not None
        seq = 0x4000  # far from a host's usual start, and harmless: GET_STATE changes nothing
        while time.monotonic() < deadline:
            if not self.running:
                raise QemuError(f"QEMU exited ({self.proc.poll() if self.proc else '?'}): " + " | ".join(self.log))
            seq = (seq + 1) & 0xFFFF
            self._send(MsgType.GET_STATE, seq)
            for body in self._bodies(time.monotonic() + _PING_EVERY):
                payload = body[5:-4]
                try:
                    answered = ((body[1] == MsgType.JOINT_STATE and JointState.unpack(payload).last_rx_seq == seq)
                                or (body[1] == MsgType.NACK and Nack.unpack(payload).seq == seq))
                except Exception:  # another layout (another version): not our answer
                    continue
                if answered:
                    self._drain()
                    return
        raise QemuError(f"the firmware in QEMU did not answer within {self.start_timeout:g} s")

    def _drain(self, span: float = 0.03) -> None:
        """Discard what arrives within ``span`` s (the state stream never pauses, so bounded)."""
        assert self.fd is not None
        end = time.monotonic() + span
        while (left := end - time.monotonic()) > 0:
            if select.select([self.fd], [], [], left)[0]:
                self._read()

    def read_info(self, timeout: float = 5.0) -> Info | None:
        """The image's INFO (its watchdog_ms, rates, limits hash), asked with a HELLO that opens no
        session (limits hash 0). Before :meth:`serve` only; None where the image has a key (it
        answers an unsigned HELLO with NACK UNSIGNED)."""
        assert self.fd is not None
        seq = 0x4100
        self._send(MsgType.HELLO, seq, Hello(limits_hash=0, n_joints=0).pack())
        for b in self._bodies(time.monotonic() + timeout):
            try:
                if b[1] == MsgType.INFO:
                    info = Info.unpack(b[5:-4])
                elif b[1] == MsgType.NACK and Nack.unpack(b[5:-4]).seq == seq:
                    info = None
                else:
                    continue
            except Exception:  # another layout (another version): not our answer
                continue
            self._drain()
            return info
        raise QemuError(f"the firmware in QEMU did not answer a HELLO within {timeout:g} s")

    def _send(self, msg_type: int, seq: int, payload: bytes = b"") -> None:
        """One unsigned frame of the current version (the start-up probes need no session)."""
        body = bytes([PROTOCOL_VERSION, msg_type, seq & 0xFF, seq >> 8, len(payload)]) + payload
        self._write_all(b"\x00" + cobs.encode(body + crc32(body).to_bytes(4, "little")) + b"\x00")

    def _bodies(self, until: float) -> Iterator[bytes]:
        """The frame bodies (header, payload, CRC) that arrive intact before ``until`` (monotonic s);
        blocks that do not decode or fail their CRC are skipped."""
        assert self.fd is not None
        buf = bytearray()
        while (left := until - time.monotonic()) > 0:
            if not select.select([self.fd], [], [], left)[0]:
                continue
            buf += self._read()
            *blocks, rest = bytes(buf).split(b"\x00")
            buf = bytearray(rest)
            for block in blocks:
                try:
                    body = cobs.decode(block)
                except cobs.CobsError:
                    continue
                if len(body) >= 9 and crc32(body[:-4]) == int.from_bytes(body[-4:], "little"):
                    yield body

    def _read(self) -> bytes:
        assert self.fd is not None
        try:
            return os.read(self.fd, 65536)
        except (BlockingIOError, InterruptedError):
            return b""

    def _write_all(self, data: bytes) -> None:
        assert self.fd is not None
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.fd, view)
                view = view[n:]
            except (BlockingIOError, InterruptedError):
                select.select([], [self.fd], [], 0.05)

    # ------------------------------------------------------------------ the relay
    def serve(self, *, on_ready: Callable[[str], None], should_stop: Callable[[], bool],
              max_backlog: int = _BACKLOG) -> dict[str, int]:
        """Relay QEMU's pty to a new pty (raw, held open) until ``should_stop()`` or QEMU exits;
        ``on_ready(path)`` gets the new pty's path. Frames a client does not read are dropped
        whole beyond ``max_backlog`` bytes (as mcu-sim does). Returns the relay's counters."""
        assert self.fd is not None, "start() first"
        master, slave, path = open_pty()
        counters = {"bytes_to_mcu": 0, "bytes_from_mcu": 0, "frames_dropped": 0}
        out = bytearray()
        partial = bytearray()
        on_ready(path)
        try:
            while not should_stop():
                if not self.running:
                    raise QemuError(f"QEMU exited ({self.proc.poll() if self.proc else '?'})")
                r, _, _ = select.select([self.fd, master], [master] if out else [], [], _MAX_WAIT)
                if master in r:
                    try:
                        data = os.read(master, 65536)
                    except (BlockingIOError, InterruptedError):
                        data = b""
                    except OSError:  # EIO cannot happen while we hold the slave; stay idle
                        data = b""
                    if data:
                        self._write_all(data)
                        counters["bytes_to_mcu"] += len(data)
                if self.fd in r:
                    data = self._read()
                    counters["bytes_from_mcu"] += len(data)
                    partial += data
                    end = partial.rfind(0) + 1  # whole frames only: a dropped one leaves no debris
                    if end:
                        if len(out) + end <= max_backlog:
                            out += partial[:end]
                        else:
                            counters["frames_dropped"] += partial.count(0, 0, end)
                        del partial[:end]
                    if len(partial) > max_backlog:  # no delimiter at all: not frames; drop
                        partial.clear()
                if out:
                    try:
                        n = os.write(master, out)
                        del out[:n]
                    except (BlockingIOError, InterruptedError):
                        pass
        finally:
            os.close(master)
            os.close(slave)
        return counters


def run_cli(args) -> int:  # type: ignore[no-untyped-def]
    """``dhlearn mcu-sim --firmware qemu``: build (unless ``--elf``; ``--watchdog-periods`` of the
    schema's test_watchdog_periods: a test build), start QEMU, check the image's watchdog (its
    INFO) against ``--watchdog-periods``, print the relay pty on line 1 of stdout, serve until
    SIGINT/SIGTERM, stop QEMU in every case."""
    compiled_in = {"rate": DEFAULT_STATE_RATE_HZ, "servo_rate": DEFAULT_SERVO_RATE_HZ, "robot": ROBOT}
    if args.tcp is not None:
        print("dhlearn mcu-sim: --firmware qemu serves a pty only (drop --tcp)", file=sys.stderr)
        return 2
    if getattr(args, "key", None) is not None:
        print("dhlearn mcu-sim: the C firmware's signing key is compiled in (make -C firmware KEY=FILE, then "
              "--elf); drop --key", file=sys.stderr)
        return 2
    for name, default in compiled_in.items():
        if getattr(args, name) != default:
            print(f"dhlearn mcu-sim: --{name.replace('_', '-')} is compiled into the firmware (firmware/generated/"
                  f"dhl_robot.h from the robot YAML); --firmware qemu cannot change it", file=sys.stderr)
            return 2
    periods = args.watchdog_periods
    if periods not in (WATCHDOG_PERIODS, TEST_WATCHDOG_PERIODS):
        print(f"dhlearn mcu-sim: --watchdog-periods is compiled into the firmware: {WATCHDOG_PERIODS} (as shipped) or "
              f"{TEST_WATCHDOG_PERIODS} (a test build, make -C firmware {TEST_WATCHDOG_MAKE}), not {periods}",
              file=sys.stderr)
        return 2
    test_build = periods == TEST_WATCHDOG_PERIODS
    want_ms = round(periods * 1000.0 / load_robot_config(ROBOT).control.rate_hz)
    try:
        elf = Path(args.elf) if args.elf else (build_firmware(FIRMWARE_DIR / "build" / "test-watchdog",
                                                              extra=(TEST_WATCHDOG_MAKE,))
                                               if test_build else build_firmware())
    except (FirmwareBuildError, subprocess.TimeoutExpired) as e:
        print(f"dhlearn mcu-sim: {e}", file=sys.stderr)
        return 1
    stop = {"flag": False}

    def _stop(signum, frame):  # type: ignore[no-untyped-def]
        stop["flag"] = True

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    qemu = QemuFirmware(elf)
    try:
        qemu.start()
        info = qemu.read_info()
        if info is not None and info.watchdog_ms != want_ms:
            print(f"dhlearn mcu-sim: {elf} has a {info.watchdog_ms} ms session watchdog, --watchdog-periods {periods} "
                  f"asks for {want_ms} ms: build it with make -C firmware "
                  f"{TEST_WATCHDOG_MAKE if test_build else 'WATCHDOG=shipping'}", file=sys.stderr)
            return 2
        if info is None and not args.quiet:
            print(f"mcu-sim: {elf} has a signing key: its watchdog was not checked (an unsigned HELLO is refused)",
                  file=sys.stderr)

        def ready(path: str) -> None:
            print(path, flush=True)
            if not args.quiet:
                wd = f"{info.watchdog_ms} ms" if info is not None else "not read"
                print(f"mcu-sim: C firmware {elf} under QEMU {QEMU_MACHINE} (its UART {qemu.qemu_pty}, answered "
                      f"after {qemu.ping_s:.2f} s; session watchdog {wd}), relayed to {path}", file=sys.stderr, flush=True)

        counters = qemu.serve(on_ready=ready, should_stop=lambda: stop["flag"])
    except (QemuError, OSError) as e:
        print(f"dhlearn mcu-sim: {e}", file=sys.stderr)
        return 1
    finally:
        qemu.close()
    if not args.quiet:
        print(f"mcu-sim: QEMU stopped; relay {counters}", file=sys.stderr)
    return 0
