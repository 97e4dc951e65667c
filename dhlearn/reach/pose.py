"""Pose reach: the goal is a tool pose (position and orientation), as torch kernels.

A pose task (``ReachTask(pose=True)``) carries its goal as one ``(B, GOAL_DIM)`` tensor, the
position then the rotation matrix row by row, ``[p (3) m, R (9)]`` (:func:`pack_goal`), so every
kernel that takes a position goal ``(B, 3)`` takes a pose goal the same way and the state, the
hard-goal buffer and the evaluation need no second tensor.

Orientation error: the rotation vector of ``R_goal R^T`` (base frame, the convention of
:func:`dhlearn.ik.lm.solve_lm`); its norm is the geodesic angle ``theta`` (rad). Success: position
within ``SUCCESS_THRESHOLD`` (5 mm) and ``theta < ANGLE_THRESHOLD`` (2 deg); the fine figure is
1 mm and 0.5 deg (``FINE_DISTANCE``, ``FINE_ANGLE``).

Reward terms besides the position ones of :mod:`dhlearn.reach.task` (``info`` keys; <= 0):

- ``reward_angle           = -w_angle * theta`` (rad);
- ``reward_angle_precision = -w_angle_precision * log(1 + theta / angle_eps)``.

Everything here is elementwise ops and small reductions (no ``linalg``), so the observation's
orientation slices trace into the same ONNX graph as the position ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["GOAL_DIM", "ANGLE_THRESHOLD", "FINE_DISTANCE", "FINE_ANGLE", "ROT_ERROR_SCALE", "ANGLE_EPS",
           "POSE_REWARD_TERMS", "PoseRewardWeights", "pack_goal", "unpack_goal", "rotation_error",
           "geodesic_angle", "chordal_angle", "pose_reward_terms", "goal_from_xyz_rpy"]

GOAL_DIM = 12  # position (3) then the rotation matrix row-major (9)
ANGLE_THRESHOLD = math.radians(2.0)  # rad: pose success (with the 5 mm position radius)
FINE_DISTANCE = 0.001  # m: the fine figure's position radius
FINE_ANGLE = math.radians(0.5)  # rad: the fine figure's angle
ROT_ERROR_SCALE = math.radians(4.0)  # rad: rot_error_fine saturates here (twice the success angle, as error_mm's 1 cm)
ANGLE_EPS = 1e-4  # rad: smooths the log angle at zero error (as the 0.1 mm of log_distance)
POSE_REWARD_TERMS = ("reward_angle", "reward_angle_precision")
_TINY_SIN = 1e-7  # |sin theta| below which theta / sin(theta) is taken as its series 1 + theta^2 / 6


@dataclass(frozen=True)
class PoseRewardWeights:
    """Weights of the orientation reward terms (module docstring)."""

    angle: float = 1.0  # 1/rad (0.035 at 2 deg, as 10/m costs 0.05 at 5 mm)
    angle_precision: float = 0.2
    angle_eps: float = math.radians(0.1)  # rad


def pack_goal(p: Tensor, R: Tensor) -> Tensor:
    """(B, 3) m, (B, 3, 3) -> (B, GOAL_DIM) pose goal."""
    return torch.cat((p, R.reshape(R.shape[0], 9)), -1)


def unpack_goal(goal: Tensor) -> tuple[Tensor, Tensor]:
    """(B, GOAL_DIM) -> position (B, 3) m, rotation (B, 3, 3)."""
    return goal[:, :3], goal[:, 3:].reshape(goal.shape[0], 3, 3)


def _vee_cos(R_goal: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
    """Of ``M = R_goal R^T``: ``v = vee(M - M^T) / 2`` (B, 3) and ``cos theta = (tr M - 1) / 2`` (B,)."""
    M = R_goal @ R.transpose(-1, -2)
    v = 0.5 * torch.stack((M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]), -1)
    c = 0.5 * (M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2] - 1.0)
    return v, c


def rotation_error(R_goal: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
    """Rotation vector of ``R_goal R^T`` and its angle: (B, 3, 3), (B, 3, 3) -> (B, 3) rad, (B,) rad.

    ``theta = atan2(|v|, cos theta)`` is the geodesic angle, well conditioned at 0 and at pi; the
    vector is ``v theta / sin theta`` (its axis is ill conditioned within about 1e-7 rad of pi, where
    any axis is as good a direction to turn).
    """
    v, c = _vee_cos(R_goal, R)
    s = (v * v).sum(-1).sqrt()
    theta = torch.atan2(s, c)
    scale = torch.where(s > _TINY_SIN, theta / s.clamp(min=_TINY_SIN), 1.0 + theta * theta / 6.0)
    return v * scale.unsqueeze(-1), theta


def geodesic_angle(R_goal: Tensor, R: Tensor) -> Tensor:
    """The angle of ``R_goal R^T`` (rad): (B, 3, 3), (B, 3, 3) -> (B,)."""
    return rotation_error(R_goal, R)[1]


def chordal_angle(R_goal: Tensor, R: Tensor) -> Tensor:
    """``|R_goal - R|_F / sqrt 2 = 2 sin(theta / 2)`` (rad, equal to theta to 5e-5 relative below 2 deg),
    smooth everywhere with a finite gradient at 0: the training loss's angle. (B, 3, 3) x2 -> (B,)."""
    d2 = (R_goal - R).square().sum((-1, -2))
    return (0.5 * d2 + 1e-18).sqrt()


def pose_reward_terms(angle: Tensor, w: PoseRewardWeights) -> dict[str, Tensor]:
    """The orientation reward terms from the angle (B,) rad."""
    return {"reward_angle": -w.angle * angle,
            "reward_angle_precision": -w.angle_precision * torch.log1p(angle / w.angle_eps)}


def goal_from_xyz_rpy(xyz, rpy, dtype: torch.dtype = torch.float64) -> Tensor:  # type: ignore[no-untyped-def]
    """A pose goal from a position (3,) m and roll-pitch-yaw (3,) rad (URDF, ``R = Rz Ry Rx``, as
    ``dhlearn ik --rpy``) -> (1, GOAL_DIM). Raises ValueError on a wrong shape or a value not finite."""
    import numpy as np  # lazy: numpy is light, but only the env adapters call this

    from dhlearn.rotations import rpy_to_matrix  # lazy: keeps this module torch-only at import

    x = np.asarray(xyz, dtype=np.float64).reshape(-1)
    r = np.asarray(rpy, dtype=np.float64).reshape(-1)
    if x.shape != (3,) or r.shape != (3,):
        raise ValueError(f"a pose goal is xyz (3 numbers, m) and rpy (3 numbers, rad); got shapes {x.shape}, {r.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(r))):
        raise ValueError(f"pose goal must be finite, got xyz {x.tolist()}, rpy {r.tolist()}")
    R = rpy_to_matrix(r.tolist())
    return torch.as_tensor(np.concatenate((x, R.reshape(9))), dtype=dtype).reshape(1, GOAL_DIM)
