"""The limits hash: what host, simulator and firmware must agree on before anything moves.

``limits_hash`` = the first 4 bytes, read as a little-endian u32, of SHA-256 over the
little-endian float64 sequence ``n, lower_1, upper_1, velocity_1, ..., lower_n, upper_n,
velocity_n`` (rad, rad, rad/s; ``n`` as a float64). The one implementation on the host side:
:meth:`dhlearn.config.RobotConfig.limits_hash` must give the same value (tested), the C header
``firmware/generated/dhl_robot.h`` carries the value computed here, and deploy recomputes it from
a policy's recorded limits instead of trusting the recorded hash.
"""

from __future__ import annotations

import hashlib
import struct
from typing import Sequence

__all__ = ["limits_hash"]


def limits_hash(lower: Sequence[float], upper: Sequence[float], velocity: Sequence[float]) -> int:
    """(n,), (n,), (n,) rad, rad, rad/s -> u32. Raises ValueError on different lengths."""
    n = len(lower)
    if len(upper) != n or len(velocity) != n or n == 0:
        raise ValueError(f"limits_hash needs n >= 1 lower, upper and velocity values, got {len(lower)}, {len(upper)}, {len(velocity)}")
    values = [float(n)]
    for lo, hi, v in zip(lower, upper, velocity):
        values += [float(lo), float(hi), float(v)]
    digest = hashlib.sha256(struct.pack(f"<{len(values)}d", *values)).digest()
    return int.from_bytes(digest[:4], "little")
