"""Measure poses on the arm: drive it over the MCU protocol to each pose, read the joint state,
and read the tool point from the measuring device (here :class:`~.device.SimulatedDevice`).

The joint angles recorded are the ones the MCU reports once the arm has settled (within ``tol``
of the target and at rest), not the commanded ones: they are what the calibration must explain.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from dhlearn.calibrate.io import Measurements

__all__ = ["measure_over_mcu", "MeasureError", "DEFAULT_TOL", "DEFAULT_MAX_TIME_S"]

DEFAULT_TOL = 1e-4  # rad: arrival tolerance per joint
DEFAULT_MAX_TIME_S = 10.0  # s per pose
_REST = 1e-6  # rad/s: the arm counts as at rest below this joint speed
_PERIOD = 0.02  # s between target re-sends (keeps the MCU's watchdog fed)


class MeasureError(RuntimeError):
    """A pose could not be reached; nothing is written."""


def measure_over_mcu(client: Any, config: Any, poses: np.ndarray, device: Any, *, tol: float = DEFAULT_TOL,
                     max_time_s: float = DEFAULT_MAX_TIME_S, orientation: bool = False,
                     echo: Callable[[str], None] | None = None) -> Measurements:
    """Drive ``client`` (a handshaken-or-not :class:`~dhlearn.protocol.client.McuClient`) through
    ``poses`` (N, n) rad and measure each with ``device``; the MCU is disabled at the end.

    Returns :class:`Measurements` with the measured joint angles (N, n) and device readings.
    Raises :class:`MeasureError` when a pose is not reached within ``max_time_s``.
    """
    poses = np.asarray(poses, dtype=np.float64)
    client.handshake(config)
    client.enable()
    q_read = np.empty_like(poses)
    try:
        for k, q in enumerate(poses):
            goal = np.clip(q, config.lower, config.upper)
            end = time.monotonic() + max_time_s
            while True:
                st = client.exchange(q)
                if float(np.max(np.abs(st.q - goal))) <= tol and float(np.max(np.abs(st.qd))) <= _REST:
                    break
                if time.monotonic() > end:
                    raise MeasureError(f"pose {k + 1}: not reached within {max_time_s} s "
                                       f"(max joint error {float(np.max(np.abs(st.q - goal))):.3g} rad)")
                time.sleep(_PERIOD)
            q_read[k] = st.q
            if echo:
                echo(f"pose {k + 1}/{len(poses)} reached")
    finally:
        client.disable()
    m = device.measure(q_read, orientation=orientation, source="<mcu>")
    return m
