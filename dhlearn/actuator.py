"""The joint actuator model, shared by the reach env and the simulated microcontroller.

Each joint tracks its position target at its velocity limit: per control period ``dt`` a joint
moves ``clip(q_target - q, -v_max dt, v_max dt)``. Because the step is a clipped move toward a
fixed target, k sub-steps of ``dt / k`` land exactly where one step of ``dt`` does; so the
firmware may tick faster than the host's control rate and still agree with the env.

Works unchanged on NumPy arrays and torch tensors (both have ``.clip`` with array bounds).
"""

from __future__ import annotations

from typing import TypeVar

__all__ = ["track_targets", "clamp_targets"]

A = TypeVar("A")


def track_targets(q: A, q_target: A, v_max: A, dt: float) -> tuple[A, A]:
    """Advance joints toward their targets at bounded speed.

    Args:
        q: (..., n) joint positions (rad).
        q_target: (..., n) joint position targets (rad), already inside the limits.
        v_max: (n,) velocity limits (rad/s), > 0.
        dt: time step (s), >= 0.

    Returns:
        ``(q_next, qd)``: (..., n) new positions (rad) and the mean velocity over the step
        (rad/s; zero when ``dt == 0``).
    """
    step = v_max * dt
    delta = (q_target - q).clip(-step, step)  # type: ignore[operator, union-attr]
    q_next = q + delta  # type: ignore[operator]
    qd = delta / dt if dt > 0 else delta * 0.0  # type: ignore[operator]
    return q_next, qd


def clamp_targets(q_target: A, lower: A, upper: A) -> A:
    """Clip joint targets into ``[lower, upper]``: (..., n) -> (..., n)."""
    return q_target.clip(lower, upper)  # type: ignore[union-attr]
