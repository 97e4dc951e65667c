"""The C firmware under QEMU as one more MCU implementation for the conformance suite.

Registered with the harness as ``qemu`` (:class:`QemuImpl`): every adversarial test runs against
``dhlearn mcu-sim --firmware qemu`` (the image of ``firmware/``, built once per test session into
a temporary folder; with a key file, a build with ``make KEY=file`` for that test). It is skipped,
with the reason, only where the toolchain is absent; scripts/setup.sh installs it, so in CI it
runs. ``restart()`` boots a fresh QEMU (RAM state lost, as a power cycle).

:class:`QemuMcu` is the in-process variant (QEMU plus the relay in a thread) for tests that want
the port without a subprocess::

    with QemuMcu() as mcu:        # starts QEMU
        mcu.port                  # a pty path any client may open and close (like mcu-sim's)

QEMU is always stopped (``stop``/``close``/``__exit__``), and it dies with its parent even on
SIGKILL (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import os
import select
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import harness  # noqa: E402

from dhlearn.mcu.qemu import TEST_WATCHDOG_MAKE, QemuFirmware, build_firmware, toolchain_missing  # noqa: E402

__all__ = ["QEMU_SKIP_REASON", "QemuImpl", "QemuMcu", "firmware_elf"]

_missing = toolchain_missing()
QEMU_SKIP_REASON: str | None = (
    f"{', '.join(_missing)} not installed (bash scripts/setup.sh none installs the firmware toolchain)"
    if _missing else None
)
START_TIMEOUT = 30.0  # s: QEMU start and the first answered ping on a loaded machine
_ELF: dict[bool, Path] = {}
_BUILD_DIRS: list[tempfile.TemporaryDirectory] = []
_LOCK = threading.Lock()


def firmware_elf(test_watchdog: bool = False) -> Path:
    """The firmware image, built once per test session into a temporary folder: as shipped, or
    with ``test_watchdog`` the test build (make WATCHDOG=test: the schema's test_watchdog_periods)."""
    with _LOCK:
        if test_watchdog not in _ELF:
            d = tempfile.TemporaryDirectory(prefix="dhl_fw_")
            _BUILD_DIRS.append(d)
            _ELF[test_watchdog] = build_firmware(Path(d.name), extra=(TEST_WATCHDOG_MAKE,) if test_watchdog else ())
        return _ELF[test_watchdog]


class QemuMcu:
    """QEMU running the firmware behind a relay pty (see :class:`dhlearn.mcu.qemu.QemuFirmware`)."""

    name = "qemu"

    def __init__(self, elf: Path | None = None) -> None:
        self.elf = elf or firmware_elf()
        self._fw: QemuFirmware | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ready = threading.Event()
        self.port = ""
        self.error: BaseException | None = None

    def start(self) -> "QemuMcu":
        self._fw = QemuFirmware(self.elf, start_timeout=START_TIMEOUT)
        self._fw.start()
        self._stop.clear()
        self._ready.clear()

        def ready(path: str) -> None:
            self.port = path
            self._ready.set()

        def run() -> None:
            try:
                assert self._fw is not None
                self._fw.serve(on_ready=ready, should_stop=self._stop.is_set)
            except BaseException as e:  # reported by the next port use / close
                self.error = e
                self._ready.set()

        self._thread = threading.Thread(target=run, name="qemu-relay", daemon=True)
        self._thread.start()
        self._ready.wait(START_TIMEOUT)
        if not self.port:
            self.close()
            raise RuntimeError(f"QEMU relay did not start: {self.error}")
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        if self._fw is not None:
            self._fw.close()
            self._fw = None

    def restart(self) -> str:
        """Stop QEMU and boot a fresh one (an MCU restart); returns the new port."""
        self.close()
        self.port = ""
        self.start()
        return self.port

    @property
    def running(self) -> bool:
        return self._fw is not None and self._fw.running

    @property
    def pid(self) -> int:
        """QEMU's process id (to stop and continue it: a starved MCU)."""
        assert self._fw is not None and self._fw.proc is not None, "start() first"
        return self._fw.proc.pid

    def __enter__(self) -> "QemuMcu":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


@harness.register("qemu")
class QemuImpl(harness.McuImpl):
    """``dhlearn mcu-sim --firmware qemu --elf <image>`` as a subprocess (its relay pty is the port)."""

    transport = "pty"

    def __init__(self, tmp_path: Path, key_file: Path | None = None, watchdog_periods: int | None = None) -> None:
        super().__init__(tmp_path, key_file, watchdog_periods)
        self.proc: subprocess.Popen | None = None
        self.elf: Path | None = None

    def _image(self) -> Path:
        if QEMU_SKIP_REASON is not None:
            pytest.skip(QEMU_SKIP_REASON)
        if self.elf is None:
            test_wd = self.watchdog_periods == harness.TEST_WATCHDOG_PERIODS
            if self.watchdog_periods not in (harness.TEST_WATCHDOG_PERIODS, harness.SHIPPING_WATCHDOG_PERIODS):
                raise ValueError(f"the C firmware has {harness.SHIPPING_WATCHDOG_PERIODS} or {harness.TEST_WATCHDOG_PERIODS} "
                                 f"watchdog periods compiled in, not {self.watchdog_periods}")
            # the key is compiled in: a build of its own into this test's temporary folder
            self.elf = build_firmware(self.tmp_path / "fw_key", extra=(f"KEY={self.key_file}",)
                                      + ((TEST_WATCHDOG_MAKE,) if test_wd else ())) \
                if self.key_file is not None else firmware_elf(test_wd)
        return self.elf

    def start(self) -> str:
        # mcu-sim checks the image's watchdog (its INFO) against --watchdog-periods
        cmd = [sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet", "--firmware", "qemu", "--elf", str(self._image()),
               "--watchdog-periods", str(self.watchdog_periods)]
        env = dict(os.environ, PYTHONPATH=str(harness.ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                                     cwd=harness.ROOT)
        r, _, _ = select.select([self.proc.stdout], [], [], START_TIMEOUT)
        self.port = self.proc.stdout.readline().strip() if r else ""  # type: ignore[union-attr]
        if not self.port:
            self.stop()
            pytest.fail(f"qemu: mcu-sim --firmware qemu printed no port within {START_TIMEOUT} s")
        return self.port

    def stop(self) -> None:
        p, self.proc = self.proc, None
        if p is None:
            return
        if p.poll() is None:
            p.terminate()  # its finally stops QEMU
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()  # QEMU follows it (PR_SET_PDEATHSIG)
                p.wait(10)
        for f in (p.stdout, p.stderr):
            if f is not None:
                f.close()
