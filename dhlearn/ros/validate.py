"""Checks of what arrives from ROS, before anything can reach the microcontroller. Pure
Python + NumPy (no ROS, no torch), so they are tested without either.

Every check raises :class:`RejectedMessage` with a reason a user can act on; the bridge logs
it, publishes it on ``~rejected`` and forwards nothing. A message is accepted or rejected whole:
one bad point rejects the trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from dhlearn.actuator import clamp_targets
from dhlearn.config import RobotConfig, reach_bound
from dhlearn.protocol._generated import RANGE_TOLERANCE_RAD
from dhlearn.rotations import quaternion_to_matrix  # re-exported: the ROS goal checks use it

__all__ = [
    "RejectedMessage",
    "TrajectoryPoint",
    "CartesianGoal",
    "check_joint_trajectory",
    "check_joint_target",
    "LIMIT_MARGIN_RAD",
    "check_point_goal",
    "check_pose_goal",
    "reach_bound",
    "quaternion_to_matrix",
    "QUATERNION_NORM_TOL",
    "MAX_TRAJECTORY_POINTS",
]

QUATERNION_NORM_TOL = 1e-3  # |q| may differ from 1 by this much (float32 publishers); renormalised
MAX_TRAJECTORY_POINTS = 10_000  # more is a runaway publisher, not a trajectory
MAX_TIME_FROM_START = 3600.0  # s
# the MCU's own rule (docs/protocol.md 6.3): a target up to this far past a limit is clamped into
# it, further is refused; the bridge applies the same rule so it never turns an absurd target
# into a full-range move
LIMIT_MARGIN_RAD = RANGE_TOLERANCE_RAD


class RejectedMessage(ValueError):
    """A ROS message that must not reach the microcontroller; ``str(e)`` is the reason."""


@dataclass(frozen=True)
class TrajectoryPoint:
    """One checked joint target: ``q`` (n,) rad in the config's joint order, inside the limits;
    ``time_from_start`` (s); ``clamped`` whether some value was moved into the limits."""

    time_from_start: float
    q: np.ndarray
    clamped: bool


@dataclass(frozen=True)
class CartesianGoal:
    """A checked tool goal in the base frame: ``position`` (3,) m; ``rotation`` (3, 3) or None
    (position-only goal)."""

    position: np.ndarray
    rotation: np.ndarray | None = None


def check_joint_trajectory(
    config: RobotConfig, joint_names: Sequence[str], points: Sequence[tuple[Sequence[float], float]],
) -> list[TrajectoryPoint]:
    """Check a JointTrajectory and return its points in the config's joint order, clamped as the
    MCU clamps: values within :data:`LIMIT_MARGIN_RAD` past a limit are clipped to it, anything
    further rejects the whole trajectory.

    Args:
        joint_names: the message's ``joint_names``: each config joint exactly once, any order.
        points: ``(positions, time_from_start_s)`` per point; positions follow ``joint_names``.
    Returns:
        the points, ``q`` (n,) reordered to ``config.joint_names`` and clipped into
        ``[lower, upper]`` with :func:`dhlearn.actuator.clamp_targets`.
    Raises:
        RejectedMessage: wrong/duplicate/missing names, wrong count, no points, NaN/inf,
            a value beyond a limit by more than the margin, negative or decreasing times.
    """
    want = list(config.joint_names)
    names = [str(x) for x in joint_names]
    if len(names) != len(want):
        raise RejectedMessage(f"joint_names has {len(names)} names {names}, the robot has {len(want)}: {want}")
    if len(set(names)) != len(names):
        raise RejectedMessage(f"joint_names has duplicates: {names}")
    unknown = sorted(set(names) - set(want))
    if unknown:
        raise RejectedMessage(f"unknown joint names {unknown}; the robot's joints are {want}")
    if not points:
        raise RejectedMessage("trajectory has no points")
    if len(points) > MAX_TRAJECTORY_POINTS:
        raise RejectedMessage(f"trajectory has {len(points)} points (at most {MAX_TRAJECTORY_POINTS})")
    order = [names.index(w) for w in want]  # message index of each config joint
    out: list[TrajectoryPoint] = []
    t_prev = -math.inf
    for k, (positions, t) in enumerate(points):
        try:
            p = np.asarray(list(positions), dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise RejectedMessage(f"point {k}: positions are not numbers ({e})") from None
        if p.shape != (len(want),):
            raise RejectedMessage(f"point {k}: {p.size} positions for {len(want)} joints")
        if not np.all(np.isfinite(p)):
            bad = [names[i] for i in np.flatnonzero(~np.isfinite(p))]
            raise RejectedMessage(f"point {k}: non-finite position for joint(s) {bad}")
        t = float(t)
        if not math.isfinite(t) or t < 0 or t > MAX_TIME_FROM_START:
            raise RejectedMessage(f"point {k}: time_from_start {t} s is not in [0, {MAX_TIME_FROM_START}]")
        if t < t_prev:
            raise RejectedMessage(f"point {k}: time_from_start {t} s is before the previous point's {t_prev} s")
        t_prev = t
        q = p[order]
        qc = check_joint_target(config, q, f"point {k}: ")
        out.append(TrajectoryPoint(t, qc, bool(np.any(qc != q))))
    return out


def check_joint_target(config: RobotConfig, q: np.ndarray, where: str = "") -> np.ndarray:
    """(n,) rad in the config's order -> clamped (n,), as the MCU does it; a value beyond a limit by
    more than :data:`LIMIT_MARGIN_RAD` raises :class:`RejectedMessage` naming the joint."""
    lo = np.asarray(config.lower, dtype=np.float64)
    hi = np.asarray(config.upper, dtype=np.float64)
    bad = np.flatnonzero((q < lo - LIMIT_MARGIN_RAD) | (q > hi + LIMIT_MARGIN_RAD))
    if bad.size:
        i = int(bad[0])
        raise RejectedMessage(
            f"{where}joint {config.joint_names[i]} target {float(q[i]):.6g} rad is beyond its limits "
            f"[{lo[i]:.4f}, {hi[i]:.4f}] rad by more than the MCU's margin ({LIMIT_MARGIN_RAD} rad)")
    return clamp_targets(q, lo, hi)


def _position(config: RobotConfig, xyz: Sequence[float]) -> np.ndarray:
    p = np.asarray(list(xyz), dtype=np.float64)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise RejectedMessage(f"goal position must be 3 finite numbers, got {list(xyz)}")
    r, bound = float(np.linalg.norm(p)), reach_bound(config)
    if r > bound:
        raise RejectedMessage(
            f"goal {p.round(4).tolist()} m is {r:.3f} m from the base, outside the workspace (reach <= {bound:.3f} m)"
        )
    return p


def check_point_goal(config: RobotConfig, xyz: Sequence[float]) -> CartesianGoal:
    """A position goal (m, base frame): finite and within :func:`reach_bound`."""
    return CartesianGoal(_position(config, xyz))


def check_pose_goal(config: RobotConfig, xyz: Sequence[float], quat_xyzw: Sequence[float]) -> CartesianGoal:
    """A pose goal: position as :func:`check_point_goal`, orientation a unit quaternion
    ``(x, y, z, w)`` within :data:`QUATERNION_NORM_TOL` of norm 1 (renormalised)."""
    p = _position(config, xyz)
    qv = np.asarray(list(quat_xyzw), dtype=np.float64)
    if qv.shape != (4,) or not np.all(np.isfinite(qv)):
        raise RejectedMessage(f"goal orientation must be 4 finite numbers (x, y, z, w), got {list(quat_xyzw)}")
    norm = float(np.linalg.norm(qv))
    if abs(norm - 1.0) > QUATERNION_NORM_TOL:
        raise RejectedMessage(f"goal orientation quaternion has norm {norm:.6f}, not 1 (an all-zero quaternion is not a rotation)")
    return CartesianGoal(p, quaternion_to_matrix(qv / norm))
