"""The C firmware under QEMU as one more MCU implementation for the conformance suite.

The suite's fixture (parametrized over implementations: sim-pty, sim-tcp, ...) can add::

    from conformance.impl_qemu import QEMU_SKIP_REASON, QemuMcu

    with QemuMcu() as mcu:        # builds firmware/ into a temp dir once per session, starts QEMU
        mcu.port                  # a pty path any client may open and close (like mcu-sim's)
        mcu.restart()             # a fresh MCU (new boot): for the replay-after-restart tests
        mcu.name                  # "qemu"

``QEMU_SKIP_REASON`` is None when the toolchain is there (scripts/setup.sh installs it: in CI it
must run), else the reason to skip with. QEMU is always stopped (``close``/``__exit__``, and it
dies with this process even on SIGKILL: PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import tempfile
import threading
from pathlib import Path

from dhlearn.mcu.qemu import QemuFirmware, build_firmware, toolchain_missing

__all__ = ["QEMU_SKIP_REASON", "QemuMcu", "firmware_elf"]

_missing = toolchain_missing()
QEMU_SKIP_REASON: str | None = (
    f"{', '.join(_missing)} not installed (bash scripts/setup.sh none installs the firmware toolchain)"
    if _missing else None
)
START_TIMEOUT = 30.0  # s: QEMU start and the first answered ping on a loaded machine
_ELF: Path | None = None
_BUILD_DIR: tempfile.TemporaryDirectory | None = None
_LOCK = threading.Lock()


def firmware_elf() -> Path:
    """The firmware image, built once per test session into a temporary folder."""
    global _ELF, _BUILD_DIR
    with _LOCK:
        if _ELF is None:
            _BUILD_DIR = tempfile.TemporaryDirectory(prefix="dhl_fw_")
            _ELF = build_firmware(Path(_BUILD_DIR.name))
        return _ELF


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

    def __enter__(self) -> "QemuMcu":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
