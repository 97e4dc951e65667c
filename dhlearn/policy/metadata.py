"""``policy.json``: what an exported policy needs to be deployed safely (torch-free).

Written by :func:`dhlearn.policy.export.export_policy` next to ``policy.onnx``; read by
:class:`dhlearn.policy.runtime.PolicyRuntime` and :mod:`dhlearn.deploy`. The file carries
everything the host needs besides the graph: the arm it was trained for (config hash, limits
hash, joint names and limits), the control rate, and the graph's inputs and outputs, so a
deployment host needs neither torch nor the robot's YAML.

Format (``format = "dhlearn-policy"``, ``format_version = 1``): see :data:`REQUIRED` and the
exporter's docstring.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["PolicyError", "PolicyMetadata", "load_metadata", "FORMAT", "FORMAT_VERSION", "REQUIRED", "metadata_path_for"]

FORMAT = "dhlearn-policy"
FORMAT_VERSION = 1
BATCH_DIM = "batch"  # name of the graph's symbolic batch axis
# top-level keys every policy.json has
REQUIRED = ("format", "format_version", "robot", "control", "inputs", "outputs", "observation", "action", "onnx")


class PolicyError(ValueError):
    """An exported policy that cannot be used: missing or inconsistent files, bad inputs, or an
    output that must not reach a motor (NaN)."""


def metadata_path_for(onnx_path: str | Path) -> Path:
    """``policy.onnx`` -> ``policy.json`` (same folder, same stem)."""
    p = Path(onnx_path)
    return p.with_suffix(".json")


@dataclass(frozen=True)
class PolicyMetadata:
    """Parsed ``policy.json``. ``raw`` holds the whole document.

    Also usable as the ``config`` of :meth:`dhlearn.protocol.client.McuClient.handshake` (it has
    ``name``, ``source``, ``n_joints`` and ``limits_hash()``), so deployment needs no robot YAML.
    """

    raw: dict[str, Any]
    source: str

    # ---------------------------------------------------------------- robot
    @property
    def name(self) -> str:
        return str(self.raw["robot"]["name"])

    @property
    def n_joints(self) -> int:
        return int(self.raw["robot"]["n_joints"])

    @property
    def joint_names(self) -> list[str]:
        return list(self.raw["robot"]["joint_names"])

    @property
    def lower(self) -> list[float]:
        """(n,) joint lower limits (rad)."""
        return [float(v) for v in self.raw["robot"]["lower"]]

    @property
    def upper(self) -> list[float]:
        """(n,) joint upper limits (rad)."""
        return [float(v) for v in self.raw["robot"]["upper"]]

    @property
    def config_hash(self) -> str:
        return str(self.raw["robot"]["config_hash"])

    @property
    def geometry_hash(self) -> str | None:
        """SHA-256 of the DH table and tool the policy was trained on
        (:func:`dhlearn.calibrate.geometry.geometry_hash`); None for policies exported before it."""
        v = self.raw["robot"].get("geometry_hash")
        return None if v is None else str(v)

    def limits_hash(self) -> int:
        """The robot's ``limits_hash()`` at export time (uint32), checked in the MCU handshake."""
        return int(self.raw["robot"]["limits_hash"])

    @property
    def reach(self) -> float:
        """Upper bound of the tool point's distance from the base (m)."""
        return float(self.raw["robot"]["reach_m"])

    # ---------------------------------------------------------------- control
    @property
    def rate_hz(self) -> float:
        return float(self.raw["control"]["rate_hz"])

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.rate_hz

    @property
    def input_names(self) -> list[str]:
        return [i["name"] for i in self.raw["inputs"]]

    @property
    def output_names(self) -> list[str]:
        return [o["name"] for o in self.raw["outputs"]]

    @property
    def success_threshold(self) -> float:
        """The training task's success radius (m)."""
        return float(self.raw.get("task", {}).get("success_threshold_m", 0.005))


def _fail(src: str, msg: str) -> PolicyError:
    return PolicyError(f"{src}: {msg}")


def _validate(d: Any, src: str) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise _fail(src, f"expected a JSON object, got {type(d).__name__}")
    missing = [k for k in REQUIRED if k not in d]
    if missing:
        raise _fail(src, f"missing field(s) {missing}: not a dhlearn policy.json")
    if d["format"] != FORMAT:
        raise _fail(src, f"format is {d['format']!r}, expected {FORMAT!r}")
    if d["format_version"] != FORMAT_VERSION:
        raise _fail(src, f"format_version {d['format_version']!r} is not supported (this dhlearn reads {FORMAT_VERSION})")
    r = d["robot"]
    for k in ("name", "n_joints", "joint_names", "lower", "upper", "velocity", "limits_hash", "config_hash", "reach_m"):
        if k not in r:
            raise _fail(src, f"robot.{k} is missing")
    n = r["n_joints"]
    if not isinstance(n, int) or n < 1:
        raise _fail(src, f"robot.n_joints must be a positive int, got {n!r}")
    for k in ("joint_names", "lower", "upper", "velocity"):
        if not isinstance(r[k], list) or len(r[k]) != n:
            raise _fail(src, f"robot.{k} must be a list of {n} entries")
    for lo, hi in zip(r["lower"], r["upper"]):
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise _fail(src, f"robot limits must be finite with lower < upper, got {lo}, {hi}")
    if not isinstance(r["limits_hash"], int) or not 0 <= r["limits_hash"] <= 0xFFFFFFFF:
        raise _fail(src, f"robot.limits_hash must be a uint32, got {r['limits_hash']!r}")
    rate = d["control"].get("rate_hz")
    if not isinstance(rate, (int, float)) or not (math.isfinite(rate) and rate > 0):
        raise _fail(src, f"control.rate_hz must be > 0, got {rate!r}")
    for key in ("inputs", "outputs"):
        if not isinstance(d[key], list) or not all(isinstance(e, dict) and "name" in e and "shape" in e for e in d[key]):
            raise _fail(src, f"{key} must be a list of {{name, shape, ...}}")
    return d


def load_metadata(path: str | Path) -> PolicyMetadata:
    """Read and validate a ``policy.json`` (or the one next to a ``policy.onnx``).

    Raises :class:`PolicyError` naming the file and the problem.
    """
    p = Path(path)
    if p.suffix == ".onnx":
        p = metadata_path_for(p)
    src = str(p)
    try:
        text = p.read_text()
    except OSError as e:
        raise _fail(src, f"cannot read the policy metadata ({e.strerror}); export writes it next to policy.onnx") from e
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise _fail(src, f"not valid JSON: {e}") from e
    return PolicyMetadata(_validate(d, src), src)
