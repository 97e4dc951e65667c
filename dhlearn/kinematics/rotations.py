"""Rotation helpers: roll-pitch-yaw, the SO(3) log map, and pose errors. Batched, pure."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["rpy_to_matrix", "matrix_to_rpy", "rotation_log", "rotation_angle", "pose_error", "make_pose"]


def rpy_to_matrix(rpy: Tensor) -> Tensor:
    """URDF roll-pitch-yaw to rotation: ``R = Rz(yaw) Ry(pitch) Rx(roll)``.

    Args:
        rpy: (..., 3) angles (rad).
    Returns:
        (..., 3, 3) rotation matrix.
    """
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    rows = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    return torch.stack([torch.stack(row, -1) for row in rows], -2)


def matrix_to_rpy(R: Tensor) -> Tensor:
    """Rotation to URDF roll-pitch-yaw (inverse of :func:`rpy_to_matrix`).

    Args:
        R: (..., 3, 3) rotation matrix.
    Returns:
        (..., 3) ``(roll, pitch, yaw)`` in rad, pitch in [-pi/2, pi/2]. At pitch = +-pi/2
        (gimbal lock) roll is set to 0 and the whole rotation about z goes into yaw.
    """
    sp = (-R[..., 2, 0]).clamp(-1.0, 1.0)
    cp = torch.hypot(R[..., 0, 0], R[..., 1, 0])
    pitch = torch.atan2(sp, cp)
    locked = cp < 1e-9
    roll = torch.where(locked, torch.zeros_like(sp), torch.atan2(R[..., 2, 1], R[..., 2, 2]))
    yaw_free = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    # gimbal lock: R = Rz(yaw) Ry(+-pi/2); read yaw from the second column
    yaw_locked = torch.atan2(-R[..., 0, 1], R[..., 1, 1])
    yaw = torch.where(locked, yaw_locked, yaw_free)
    return torch.stack((roll, pitch, yaw), -1)


def rotation_angle(R: Tensor) -> Tensor:
    """Angle (rad, in [0, pi]) of a rotation: (..., 3, 3) -> (...,). Accurate near 0 and pi."""
    v = torch.stack((R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return torch.atan2(0.5 * torch.linalg.vector_norm(v, dim=-1), 0.5 * (tr - 1.0))


def rotation_log(R: Tensor) -> Tensor:
    """SO(3) log map: rotation (..., 3, 3) -> axis-angle vector (..., 3) (rad), ``|w| <= pi``.

    Uses ``w = theta / (2 sin theta) vee(R - R^T)`` away from pi and the symmetric part of R
    near pi, where the skew part vanishes.
    """
    v = 0.5 * torch.stack((R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    c = 0.5 * (tr - 1.0)
    s = torch.linalg.vector_norm(v, dim=-1)
    theta = torch.atan2(s, c)
    small = s < 1e-7
    scale = torch.where(small, 1.0 + theta * theta / 6.0, theta / torch.where(small, torch.ones_like(s), s))
    w = v * scale.unsqueeze(-1)
    # near pi: (R + R^T)/2 - c I = (1 - c) a a^T; take the column with the largest diagonal
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    B = 0.5 * (R + R.transpose(-1, -2)) - c[..., None, None] * eye
    diag = torch.diagonal(B, dim1=-2, dim2=-1)
    k = diag.argmax(-1, keepdim=True)
    col = torch.gather(B, -1, k.unsqueeze(-2).expand(B.shape[:-1] + (1,))).squeeze(-1)
    axis = col / torch.linalg.vector_norm(col, dim=-1, keepdim=True).clamp_min(1e-300)
    sign = torch.where((axis * v).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(R.dtype)
    w_pi = axis * sign * theta.unsqueeze(-1)
    near_pi = (c < -0.99).unsqueeze(-1)
    return torch.where(near_pi, w_pi, w)


def pose_error(T: Tensor, T_goal: Tensor) -> tuple[Tensor, Tensor]:
    """Error that takes ``T`` to ``T_goal``, both expressed in the base frame.

    Args:
        T, T_goal: (..., 4, 4) poses.
    Returns:
        ``(dp, dw)``: (..., 3) position error ``p_goal - p`` (m) and (..., 3) rotation error
        ``log(R_goal R^T)`` (rad), so that ``[dp; dw] = J dq`` to first order.
    """
    dp = T_goal[..., :3, 3] - T[..., :3, 3]
    dw = rotation_log(T_goal[..., :3, :3] @ T[..., :3, :3].transpose(-1, -2))
    return dp, dw


def make_pose(xyz: Tensor, rpy: Tensor) -> Tensor:
    """(..., 3) position (m) and (..., 3) roll-pitch-yaw (rad) -> (..., 4, 4) pose."""
    R = rpy_to_matrix(rpy)
    top = torch.cat((R, xyz.unsqueeze(-1)), -1)
    bottom = torch.zeros(top.shape[:-2] + (1, 4), dtype=top.dtype, device=top.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat((top, bottom), -2)
