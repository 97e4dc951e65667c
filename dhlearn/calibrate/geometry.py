"""The geometry hash: which DH table and tool a model (or a policy trained on it) assumes.

Torch-free (deploy imports it). Limits are not part of it (the MCU handshake's limits hash
covers them): a calibrated arm keeps its limits and changes only its geometry.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

__all__ = ["geometry_hash", "geometry_of"]


def geometry_of(config: Any) -> dict[str, Any]:
    """The geometric part of a :class:`~dhlearn.config.RobotConfig`: convention, each joint's
    ``alpha, a, d, theta_offset`` (rad, m) and the tool's ``xyz`` (m) and ``rpy`` (rad)."""
    conv = getattr(config.convention, "value", config.convention)
    return {
        "convention": str(conv),
        "dh": [[float(j.alpha), float(j.a), float(j.d), float(j.theta_offset)] for j in config.joints],
        "tool": {"xyz": [float(v) for v in config.tool.xyz], "rpy": [float(v) for v in config.tool.rpy]},
    }


def geometry_hash(config: Any) -> str:
    """SHA-256 (hex) of :func:`geometry_of`'s canonical JSON (floats as ``repr``: exact)."""
    blob = json.dumps(geometry_of(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()
