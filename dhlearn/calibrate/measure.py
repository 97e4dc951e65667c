"""Measure poses on the arm: drive it over the MCU protocol to each pose, read the joint state,
and read the tool point from the measuring instrument at that pose.

The joint angles recorded are the ones the MCU reports once the arm has settled (within ``tol``
of the target and at rest), not the commanded ones: they are what the calibration must explain.
The instrument is read at each pose while the arm holds it (``read(q_reported)``): a
:class:`~.tracker.TrackerClient` asking a real or simulated instrument over its line protocol, or
a :class:`~.device.SimulatedDevice` evaluated at the reported angles (:func:`simulated_reader`).
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from dhlearn.calibrate.io import Measurements
from dhlearn.calibrate.tracker import TrackerError

__all__ = ["measure_over_mcu", "simulated_reader", "tracker_reader", "MeasureError", "Reader", "DEFAULT_TOL",
           "DEFAULT_MAX_TIME_S"]

DEFAULT_TOL = 1e-4  # rad: arrival tolerance per joint
DEFAULT_MAX_TIME_S = 10.0  # s per pose
_REST = 1e-6  # rad/s: the arm counts as at rest below this joint speed
_PERIOD = 0.02  # s between target re-sends (keeps the MCU's watchdog fed)

# q_reported (n,) rad -> (p (3,) m, quat (4,) or None): one reading of the instrument at the pose held
Reader = Callable[[np.ndarray], "tuple[np.ndarray, np.ndarray | None]"]


class MeasureError(RuntimeError):
    """A pose could not be reached or measured; nothing is written."""


def simulated_reader(device: Any, orientation: bool = False) -> Reader:
    """A :class:`~.device.SimulatedDevice` read at the joint angles the MCU reported."""

    def read(q: np.ndarray) -> "tuple[np.ndarray, np.ndarray | None]":
        m = device.measure(np.asarray(q, dtype=np.float64)[None], orientation=orientation)
        return m.p[0], None if m.quat is None else m.quat[0]

    return read


def tracker_reader(client: Any, orientation: bool = False) -> Reader:
    """A :class:`~.tracker.TrackerClient`: the instrument measures the arm where it stands."""
    def read(q: np.ndarray) -> "tuple[np.ndarray, np.ndarray | None]":
        try:
            return client.read(orientation)
        except TrackerError as e:
            raise MeasureError(str(e)) from e

    return read


def measure_over_mcu(client: Any, config: Any, poses: np.ndarray, read: Reader, *, tol: float = DEFAULT_TOL,
                     max_time_s: float = DEFAULT_MAX_TIME_S, source: str = "<mcu>",
                     echo: Callable[[str], None] | None = None) -> Measurements:
    """Drive ``client`` (a :class:`~dhlearn.protocol.client.McuClient`) through ``poses`` (N, n)
    rad; at each, once settled, ``read`` the instrument; the MCU is disabled at the end.

    Returns :class:`Measurements` with the measured joint angles (N, n) and readings.
    Raises :class:`MeasureError` when a pose is not reached within ``max_time_s`` or not measured.
    """
    poses = np.asarray(poses, dtype=np.float64)
    client.handshake(config)
    client.enable()
    q_read = np.empty_like(poses)
    p = np.empty((len(poses), 3))
    quats: list[np.ndarray | None] = []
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
            try:
                p[k], quat = read(q_read[k])
            except MeasureError as e:
                raise MeasureError(f"pose {k + 1}: {e}") from e
            quats.append(quat)
            if echo:
                echo(f"pose {k + 1}/{len(poses)} reached and measured")
    finally:
        client.disable()
    quat_arr = None if not quats or quats[0] is None else np.stack(quats)  # type: ignore[arg-type]
    return Measurements(q=q_read, p=p, quat=quat_arr, rows=np.arange(2, len(poses) + 2), source=source)
