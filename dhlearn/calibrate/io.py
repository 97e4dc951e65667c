"""Measurement and pose CSV files.

Measurements (one row per measured pose, a header line first)::

    q1,q2,...,qn,x,y,z[,qx,qy,qz,qw]

``q1..qn``: joint angles (rad) as read from the MCU; ``x, y, z``: the tool point (m) measured by
the external device in its own frame (or the base frame with ``--frame base``); ``qx..qw``: the
tool's orientation as a unit quaternion, for devices that measure it (all four or none).
Pose files (``dhlearn calibrate plan``) hold ``q1..qn`` only. Lines starting with ``#`` are
comments. Every error is one line naming the file, the row (the file's line number, the header
is row 1) and the column: :class:`MeasurementError`.

NumPy only (no torch): reading a file is cheap and is done before anything heavy starts.
"""

from __future__ import annotations

import csv
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["MeasurementError", "Measurements", "read_measurements", "read_poses", "write_measurements",
           "write_poses", "joint_columns", "POINT_COLUMNS", "QUAT_COLUMNS", "LIMIT_TOL", "QUAT_NORM_TOL"]

POINT_COLUMNS = ("x", "y", "z")
QUAT_COLUMNS = ("qx", "qy", "qz", "qw")
LIMIT_TOL = 1e-6  # rad: a joint reading this far outside its limits is still accepted (encoder rounding)
QUAT_NORM_TOL = 1e-3  # |1 - |quaternion|| above this is not a rotation


class MeasurementError(ValueError):
    """A measurement or pose file that cannot be used. One line: ``file: row R, column C (name): why``."""


def joint_columns(n: int) -> tuple[str, ...]:
    """``("q1", ..., "qn")``."""
    return tuple(f"q{i + 1}" for i in range(n))


@dataclass(frozen=True)
class Measurements:
    """Parsed measurements.

    Attributes:
        q: (N, n) joint angles (rad).
        p: (N, 3) measured tool points (m), device frame (or base frame); None in a pose file.
        quat: (N, 4) measured tool orientations ``(qx, qy, qz, qw)``, or None.
        rows: (N,) the file line number of each pose (for messages and the report).
        source: the file name.
    """

    q: np.ndarray
    p: np.ndarray | None
    quat: np.ndarray | None
    rows: np.ndarray
    source: str

    @property
    def n_poses(self) -> int:
        return int(self.q.shape[0])

    def subset(self, index: np.ndarray) -> "Measurements":
        """The poses at ``index`` (an index array or boolean mask)."""
        pick = lambda a: None if a is None else a[index]  # noqa: E731
        return Measurements(self.q[index], pick(self.p), pick(self.quat), self.rows[index], self.source)


def _fail(src: str, row: int, col: int | None, name: str | None, msg: str) -> MeasurementError:
    where = f"row {row}" if col is None else f"row {row}, column {col} ({name})"
    return MeasurementError(f"{src}: {where}: {msg}")


def _read(path: str | Path, config: Any, with_points: bool) -> Measurements:
    src = str(path)
    n = config.n_joints
    qcols = joint_columns(n)
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise MeasurementError(f"{src}: cannot read: {e.strerror}") from e
    except UnicodeDecodeError as e:
        raise MeasurementError(f"{src}: not a text (CSV) file: {e.reason}") from e
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise MeasurementError(f"{src}: row 1: empty file (expected a header {','.join(qcols)},x,y,z)")
    head_row, head_line = lines[0]
    header = [h.strip() for h in next(csv.reader([head_line]))]
    # the joint count first: a file for another arm gets that message, not "unknown column q7"
    file_q = [h for h in header if len(h) > 1 and h[0] == "q" and h[1:].isdigit()]
    if sorted(file_q, key=lambda h: int(h[1:])) != list(qcols):
        m = max((int(h[1:]) for h in file_q), default=0)
        raise _fail(src, head_row, None, None,
                    f"header has joint columns {','.join(file_q) or 'none'}: a file for a {m}-joint arm; "
                    f"{config.name} has {n} joints ({','.join(qcols)})")
    allowed = list(qcols) + (list(POINT_COLUMNS) + list(QUAT_COLUMNS) if with_points else [])
    for k, h in enumerate(header):
        if h not in allowed:
            raise _fail(src, head_row, k + 1, h, f"unknown column (expected {','.join(allowed)})")
        if header.index(h) != k:
            raise _fail(src, head_row, k + 1, h, "duplicate column")
    if with_points:
        missing = [c for c in POINT_COLUMNS if c not in header]
        if missing:
            raise _fail(src, head_row, None, None, f"missing column(s) {','.join(missing)} (the measured tool point, m)")
        quat_present = [c for c in QUAT_COLUMNS if c in header]
        if quat_present and len(quat_present) != 4:
            raise _fail(src, head_row, None, None, f"orientation needs all of {','.join(QUAT_COLUMNS)}, got {','.join(quat_present)}")
    width = len(header)
    data = np.empty((len(lines) - 1, width), dtype=np.float64)
    for r, (row, line) in enumerate(lines[1:]):
        cells = next(csv.reader([line]))
        if len(cells) != width:
            raise _fail(src, row, None, None, f"{len(cells)} values, the header has {width} columns")
        for k, cell in enumerate(cells):
            try:
                v = float(cell)
            except ValueError:
                raise _fail(src, row, k + 1, header[k], f"not a number: {cell.strip()!r}") from None
            if not math.isfinite(v):
                raise _fail(src, row, k + 1, header[k], f"not a finite number: {cell.strip()!r}")
            data[r, k] = v
    if data.shape[0] == 0:
        raise _fail(src, head_row, None, None, "no data rows after the header")
    rows = np.array([row for row, _ in lines[1:]], dtype=np.int64)
    col = {h: k for k, h in enumerate(header)}
    q = data[:, [col[c] for c in qcols]]
    lo, hi = np.asarray(config.lower), np.asarray(config.upper)
    bad = (q < lo - LIMIT_TOL) | (q > hi + LIMIT_TOL)
    if bad.any():
        r, j = np.argwhere(bad)[0]
        raise _fail(src, int(rows[r]), col[qcols[j]] + 1, qcols[j],
                    f"{q[r, j]:.6g} rad is outside the limits [{lo[j]:.6g}, {hi[j]:.6g}] of {config.joint_names[j]}")
    p = quat = None
    if with_points:
        p = data[:, [col[c] for c in POINT_COLUMNS]]
        if "qx" in col:
            quat = data[:, [col[c] for c in QUAT_COLUMNS]]
            norm = np.linalg.norm(quat, axis=1)
            off = np.abs(norm - 1.0) > QUAT_NORM_TOL
            if off.any():
                r = int(np.argmax(off))
                raise _fail(src, int(rows[r]), col["qx"] + 1, "qx",
                            f"quaternion (qx,qy,qz,qw) has norm {norm[r]:.6g}, not 1")
            quat = quat / norm[:, None]
    return Measurements(q=q, p=p, quat=quat, rows=rows, source=src)


def read_measurements(path: str | Path, config: Any) -> Measurements:
    """Read a measurement CSV for the arm ``config`` (a :class:`~dhlearn.config.RobotConfig`).

    Raises :class:`MeasurementError` (file, row, column) on an unreadable file, a header for
    another joint count, unknown / missing / duplicate columns, a wrong number of cells, a cell
    that is not a finite number, a joint angle outside the limits, or a non-unit quaternion.
    """
    return _read(path, config, with_points=True)


def read_poses(path: str | Path, config: Any) -> Measurements:
    """Read a pose CSV (``q1..qn``, rad); same checks as :func:`read_measurements`."""
    return _read(path, config, with_points=False)


def _write_atomic(path: str | Path, header: Sequence[str], rows: np.ndarray, comment: str | None) -> None:
    """Write a CSV next to ``path`` and rename it into place: a failure leaves no partial file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "w", newline="") as f:
            if comment:
                for ln in comment.splitlines():
                    f.write(f"# {ln}\n")
            w = csv.writer(f)
            w.writerow(header)
            for r in rows:
                w.writerow([repr(float(v)) for v in r])
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_measurements(path: str | Path, q: np.ndarray, p: np.ndarray, quat: np.ndarray | None = None,
                       comment: str | None = None) -> None:
    """Write q (N, n) rad, p (N, 3) m and optionally quat (N, 4) as a measurement CSV."""
    q, p = np.asarray(q, dtype=np.float64), np.asarray(p, dtype=np.float64)
    header = list(joint_columns(q.shape[1])) + list(POINT_COLUMNS)
    cols = [q, p]
    if quat is not None:
        header += list(QUAT_COLUMNS)
        cols.append(np.asarray(quat, dtype=np.float64))
    _write_atomic(path, header, np.concatenate(cols, axis=1), comment)


def write_poses(path: str | Path, q: np.ndarray, comment: str | None = None) -> None:
    """Write q (N, n) rad as a pose CSV."""
    q = np.asarray(q, dtype=np.float64)
    _write_atomic(path, joint_columns(q.shape[1]), q, comment)
