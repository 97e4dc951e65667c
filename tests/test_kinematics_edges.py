"""Edges of the kinematics kernels that the main tests do not reach.

Principles, each applied to every kernel of dhlearn.kinematics:
- the documented shape ``(..., k)`` holds for a batch of several dimensions, not only (N, k):
  a kernel applied to a (4, 5) batch equals the same kernel applied element by element;
- dtype and device follow the input (float16 / float64; the "meta" device stands in for an
  accelerator, so a tensor made on the default device is caught without one);
- every special branch (gimbal lock, tiny angles, near pi) is checked against an independent
  reference (matrix_exp of the skew matrix, the rotation rebuilt from the result).
"""

from __future__ import annotations

import math

import pytest
import torch

from dhlearn.kinematics.rotations import (
    make_pose,
    matrix_to_rpy,
    pose_error,
    rotation_angle,
    rotation_log,
    rpy_to_matrix,
)

F64 = torch.float64
# float64 round trip through trig functions of O(1) angles
EXACT_TOL = 1e-12
# the log map near 0 and pi in float64 (the main test's tolerance)
LOG_TOL = 1e-7
BATCH = (4, 5)


def skew(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w.unbind(-1)
    return torch.stack(
        (torch.stack((z, -zz, y), -1), torch.stack((zz, z, -x), -1), torch.stack((-y, x, z), -1)), -2
    )


def exp_so3(w: torch.Tensor) -> torch.Tensor:
    """Independent reference: the matrix exponential of the skew matrix."""
    return torch.linalg.matrix_exp(skew(w))


def axis_angles(angles: torch.Tensor, seed: int) -> torch.Tensor:
    """Axis-angle vectors with the given angles (..., ) and random unit axes: (..., 3)."""
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(angles.shape + (3,), generator=g, dtype=F64)
    return axis / axis.norm(dim=-1, keepdim=True) * angles.unsqueeze(-1)


def mixed_rotations(seed: int = 0) -> torch.Tensor:
    """A (4, 5) batch of rotations mixing every branch: tiny, generic, near pi. -> (4, 5, 3)."""
    angles = torch.tensor(
        [
            [0.0, 1e-9, 3e-8, 0.3, 1.0],
            [2.0, 2.9, 3.0, math.pi - 1e-3, math.pi - 1e-6],
            [0.5, math.pi - 0.05, 1e-5, 2.5, 0.01],
            [math.pi - 0.1, 3.1, 0.2, 1.5, 2.2],
        ],
        dtype=F64,
    )
    return axis_angles(angles, seed)


def test_rotation_log_of_a_several_dimensional_batch_equals_elementwise():
    w = mixed_rotations()
    R = exp_so3(w)
    out = rotation_log(R)
    assert out.shape == BATCH + (3,)
    flat = torch.stack([rotation_log(r) for r in R.reshape(-1, 3, 3)]).reshape(BATCH + (3,))
    assert torch.allclose(out, flat, rtol=0, atol=EXACT_TOL)
    assert torch.allclose(out, w, rtol=0, atol=LOG_TOL)


def test_rotation_angle_of_a_several_dimensional_batch():
    w = mixed_rotations(1)
    ang = rotation_angle(exp_so3(w))
    assert ang.shape == BATCH
    assert torch.allclose(ang, w.norm(dim=-1), rtol=0, atol=1e-9)


def test_rotation_log_of_tiny_rotations_is_the_rotation_vector():
    """Below the small-angle switch the log map is the series 1 + theta^2/6, not twice it."""
    for angle in (1e-12, 1e-9, 5e-8, 2e-7):
        w = axis_angles(torch.full((3,), angle, dtype=F64), seed=3)
        got = rotation_log(exp_so3(w))
        # relative to the angle: the skew part carries ~1e-16 absolute rounding
        assert torch.allclose(got, w, rtol=0, atol=angle * 1e-6 + 1e-15), angle


def test_rotation_log_near_pi_picks_the_sign_of_the_skew_part():
    """Near pi the axis comes from the symmetric part; its sign from the (small) skew part."""
    angles = torch.tensor([math.pi - 0.2, math.pi - 0.05, math.pi - 1e-3, math.pi - 1e-6], dtype=F64)
    for seed in range(6):
        w = axis_angles(angles, seed)
        assert torch.allclose(rotation_log(exp_so3(w)), w, rtol=0, atol=LOG_TOL), seed
        assert torch.allclose(rotation_log(exp_so3(-w)), -w, rtol=0, atol=LOG_TOL), seed


def test_rotation_log_exactly_at_pi_is_a_valid_log():
    """At exactly pi both +a*pi and -a*pi are logs; whichever is returned must rebuild R."""
    for axis in ([1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.6, 0.8, 0.0], [0.0, -0.6, 0.8]):
        a = torch.tensor(axis, dtype=F64)
        R = 2 * torch.outer(a, a) - torch.eye(3, dtype=F64)  # rotation by pi about a, exactly symmetric
        w = rotation_log(R)
        assert abs(w.norm().item() - math.pi) < 1e-12
        assert torch.allclose(exp_so3(w), R, rtol=0, atol=1e-12)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_matrix_to_rpy_in_gimbal_lock_rebuilds_the_rotation(pitch):
    """At pitch = +-pi/2 roll and yaw mix; the angles returned must give back the same matrix."""
    rolls = torch.tensor([0.0, 0.3, -1.2, 2.5, 3.0], dtype=F64)
    yaws = torch.tensor([0.0, -0.7, 1.9, -2.8, 0.4], dtype=F64)
    rpy = torch.stack((rolls, torch.full_like(rolls, pitch), yaws), -1)
    R = rpy_to_matrix(rpy)
    back = matrix_to_rpy(R)
    assert torch.all(back[:, 0] == 0), "locked: roll is set to 0"
    assert torch.allclose(back[:, 1], torch.full_like(rolls, pitch), atol=1e-7)
    assert torch.allclose(rpy_to_matrix(back), R, rtol=0, atol=1e-7)


def test_matrix_to_rpy_of_a_several_dimensional_batch_round_trips():
    g = torch.Generator().manual_seed(2)
    rpy = (torch.rand(BATCH + (3,), generator=g, dtype=F64) - 0.5) * torch.tensor([6.2, 3.1, 6.2], dtype=F64)
    rpy[0, 0, 1] = math.pi / 2  # one in gimbal lock among them
    R = rpy_to_matrix(rpy)
    back = matrix_to_rpy(R)
    assert back.shape == BATCH + (3,)
    assert torch.allclose(rpy_to_matrix(back), R, rtol=0, atol=1e-7)
    assert torch.allclose(back[1:], rpy[1:], rtol=0, atol=EXACT_TOL)


def test_make_pose_of_a_several_dimensional_batch():
    g = torch.Generator().manual_seed(4)
    xyz = torch.randn(BATCH + (3,), generator=g, dtype=F64)
    rpy = torch.randn(BATCH + (3,), generator=g, dtype=F64)
    T = make_pose(xyz, rpy)
    assert T.shape == BATCH + (4, 4)
    assert torch.equal(T[..., :3, 3], xyz)
    assert torch.equal(T[..., :3, :3], rpy_to_matrix(rpy))
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64).expand(BATCH + (4,))
    assert torch.equal(T[..., 3, :], bottom)


def test_pose_error_is_goal_minus_pose_in_the_base_frame():
    """dp = p_goal - p; dw = log(R_goal R^T): applying exp(dw) to R gives R_goal."""
    g = torch.Generator().manual_seed(5)
    xyz = torch.randn(BATCH + (3,), generator=g, dtype=F64)
    rpy = torch.randn(BATCH + (3,), generator=g, dtype=F64)
    xyz_goal = torch.randn(BATCH + (3,), generator=g, dtype=F64)
    w = axis_angles(torch.rand(BATCH, generator=g, dtype=F64) * 2.5, seed=6)
    T = make_pose(xyz, rpy)
    T_goal = T.clone()
    T_goal[..., :3, 3] = xyz_goal
    T_goal[..., :3, :3] = exp_so3(w) @ T[..., :3, :3]
    dp, dw = pose_error(T, T_goal)
    assert dp.shape == dw.shape == BATCH + (3,)
    assert torch.allclose(dp, xyz_goal - xyz, rtol=0, atol=EXACT_TOL)
    assert torch.allclose(dw, w, rtol=0, atol=LOG_TOL)
    zero_p, zero_w = pose_error(T, T)
    assert torch.all(zero_p == 0) and torch.allclose(zero_w, torch.zeros_like(zero_w), atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_rotation_kernels_keep_the_input_dtype(dtype):
    rpy = torch.tensor([[0.1, 0.2, 3.1], [0.3, -1.0, 0.5]], dtype=dtype)
    R = rpy_to_matrix(rpy)
    assert R.dtype == dtype
    assert rotation_log(R).dtype == dtype
    assert matrix_to_rpy(R).dtype == dtype
    assert rotation_angle(R).dtype == dtype
    T = make_pose(torch.zeros(2, 3, dtype=dtype), rpy)
    assert T.dtype == dtype
    assert pose_error(T, T)[1].dtype == dtype


def test_rotation_kernels_keep_the_input_device():
    """The meta device stands in for an accelerator: a tensor made on the default device would
    meet a meta tensor and raise."""
    R = torch.eye(3, device="meta").expand(2, 3, 3)
    assert rotation_log(R).device.type == "meta"
    assert matrix_to_rpy(R).device.type == "meta"
    assert rotation_angle(R).device.type == "meta"
    z = torch.zeros(2, 3, device="meta")
    T = make_pose(z, z)
    assert T.device.type == "meta"
    assert pose_error(T, T)[1].device.type == "meta"
