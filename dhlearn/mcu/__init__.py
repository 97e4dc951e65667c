"""The simulated microcontroller: a pure firmware state machine (:mod:`.firmware`) and the
edges that put it on a pty or a TCP port with a real clock (:mod:`.transport`). Torch-free."""

from __future__ import annotations

from dhlearn.mcu.firmware import FIRMWARE_VERSION, Firmware, FirmwareCounters, FirmwareSettings

__all__ = ["FIRMWARE_VERSION", "Firmware", "FirmwareCounters", "FirmwareSettings"]
