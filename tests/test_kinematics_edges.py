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
import re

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


# ============================================================== DH kernels (dhlearn.kinematics.dh)

import dhlearn.kinematics.dh as dh  # noqa: E402
from dhlearn.convention import DHConvention  # noqa: E402
from dhlearn.kinematics.dh import (  # noqa: E402
    check_joint_shape,
    fk_and_jacobian,
    fk_chain,
    jacobian_chain,
    position_jacobian_columns,
)

CHAIN_TOL = 1e-12  # float64 chain of 7 links vs the elementary-matrix reference
JAC_TOL = 1e-9  # float64 analytic Jacobian vs autograd of the reference

# Every constant the kernel folds, and values next to them: twists 0, +-90 deg (column swaps),
# 90 deg plus 1e-13 (not folded), generic; zero and nonzero lengths; zero and nonzero offsets.
ARMS = {
    "folded": dict(alpha=[0.0, math.pi / 2, -math.pi / 2, 0.7, math.pi / 2 + 1e-13, -2.1, 0.0],
                   a=[0.0, 0.3, 0.0, -0.2, 0.1, 0.0, 0.05], d=[0.1, 0.0, 0.25, 0.0, -0.15, 0.08, 0.0],
                   off=[0.0, 0.4, 0.0, -1.1, 0.0, 0.2, 0.0]),
    "offsets_zero": dict(alpha=[0.3, -math.pi / 2, 0.0, math.pi / 2, -math.pi / 2, 1.0],
                         a=[0.1, 0.0, 0.4, 0.0, 0.0, 0.2], d=[0.0, 0.2, 0.0, 0.3, 0.0, 0.1],
                         off=[0.0] * 6),
    # a spherical wrist with nothing after it: the last origins are the tool point itself
    "wrist_centre": dict(alpha=[0.0, -math.pi / 2, 0.0, -math.pi / 2, math.pi / 2, -math.pi / 2],
                         a=[0.0, 0.0, 0.3, 0.0, 0.0, 0.0], d=[0.0, 0.02, 0.0, 0.25, 0.0, 0.0],
                         off=[0.0] * 6),
    # first link not the identity, second link the identity (the 4x4 path's skipped factor)
    "identity_second": dict(alpha=[0.5, 0.0, -math.pi / 2, 0.9], a=[0.2, 0.0, 0.1, 0.3],
                            d=[0.0, 0.0, 0.1, 0.2], off=[0.0, 0.0, 0.3, 0.0]),
}
TOOLS = {
    "none": None,
    "rotated": make_pose(torch.tensor([0.01, -0.02, 0.1], dtype=F64), torch.tensor([0.3, -0.2, 1.0], dtype=F64)),
}


def _elem(kind: str, v: torch.Tensor) -> torch.Tensor:
    """Elementary homogeneous transforms, (...,) -> (..., 4, 4): RotX, RotZ, TransX, TransZ."""
    T = torch.zeros(v.shape + (4, 4), dtype=v.dtype)
    T[..., 0, 0] = T[..., 1, 1] = T[..., 2, 2] = T[..., 3, 3] = 1.0
    c, s = v.cos(), v.sin()
    if kind == "rx":
        T[..., 1, 1], T[..., 1, 2], T[..., 2, 1], T[..., 2, 2] = c, -s, s, c
    elif kind == "rz":
        T[..., 0, 0], T[..., 0, 1], T[..., 1, 0], T[..., 1, 1] = c, -s, s, c
    elif kind == "tx":
        T[..., 0, 3] = v
    else:
        T[..., 2, 3] = v
    return T


def reference_frames(q, arm, convention, tool=None):
    """Independent FK: products of elementary matrices. q (..., n) -> frames (..., n+1, 4, 4), tool pose."""
    full = lambda x: torch.full(q.shape[:-1], float(x), dtype=q.dtype)  # noqa: E731
    T = torch.eye(4, dtype=q.dtype).expand(q.shape[:-1] + (4, 4))
    frames = [T]
    for i in range(q.shape[-1]):
        th = q[..., i] + arm["off"][i]
        if convention is DHConvention.MODIFIED:
            L = _elem("rx", full(arm["alpha"][i])) @ _elem("tx", full(arm["a"][i])) @ _elem("rz", th) @ _elem(
                "tz", full(arm["d"][i]))
        else:
            L = _elem("rz", th) @ _elem("tz", full(arm["d"][i])) @ _elem("tx", full(arm["a"][i])) @ _elem(
                "rx", full(arm["alpha"][i]))
        T = T @ L
        frames.append(T)
    tool_T = T if tool is None else T @ tool
    return torch.stack(frames, -3), tool_T


def params(arm, as_tensors: bool):
    keys = ("alpha", "a", "d", "off")
    if as_tensors:
        return tuple(torch.tensor(arm[k], dtype=F64) for k in keys)
    return tuple(list(arm[k]) for k in keys)


def reference_jacobian(q, arm, convention, tool):
    """Autograd of the reference FK: (B, n) -> (B, 6, n), rows [dp/dq; omega]."""
    out = []
    for qb in q:
        jp = torch.autograd.functional.jacobian(lambda x: reference_frames(x, arm, convention, tool)[1][:3, 3], qb)
        dR = torch.autograd.functional.jacobian(lambda x: reference_frames(x, arm, convention, tool)[1][:3, :3], qb)
        R = reference_frames(qb, arm, convention, tool)[1][:3, :3]
        W = torch.einsum("ijk,lj->ilk", dR, R)
        out.append(torch.cat((jp, torch.stack((W[2, 1], W[0, 2], W[1, 0]))), 0))
    return torch.stack(out)


def joint_batch(n: int, shape, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(tuple(shape) + (n,), generator=g, dtype=F64) - 0.5) * 6.0


CASES = [(arm, conv, tool) for arm in ARMS for conv in DHConvention for tool in TOOLS]


@pytest.mark.parametrize("arm, convention, tool", CASES)
@pytest.mark.parametrize("shape", [(), (4,), (5,), (2, 2), (2, 3)])
def test_fk_equals_the_elementary_product_for_every_batch_shape_and_path(arm, convention, tool, shape):
    """Batches <= _FEW take the 4x4 path, larger ones the column walk; constants fold, tensors
    do not: every combination against the independent reference."""
    A, T_tool = ARMS[arm], TOOLS[tool]
    q = joint_batch(len(A["alpha"]), shape, seed=len(shape) * 10 + sum(shape))
    frames_ref, T_ref = reference_frames(q, A, convention, T_tool)
    for as_tensors in (False, True):
        T = fk_chain(q, *params(A, as_tensors), convention, T_tool)
        assert T.shape == tuple(shape) + (4, 4)
        assert torch.allclose(T, T_ref, rtol=0, atol=CHAIN_TOL), as_tensors
        T2, frames = fk_chain(q, *params(A, as_tensors), convention, T_tool, all_frames=True)
        assert frames.shape == tuple(shape) + (len(A["alpha"]) + 1, 4, 4)
        assert torch.allclose(T2, T_ref, rtol=0, atol=CHAIN_TOL)
        assert torch.allclose(frames, frames_ref, rtol=0, atol=CHAIN_TOL)


@pytest.mark.parametrize("arm, convention, tool", CASES)
def test_jacobians_equal_autograd_of_the_reference(arm, convention, tool):
    A, T_tool = ARMS[arm], TOOLS[tool]
    n = len(A["alpha"])
    q = joint_batch(n, (4,), seed=7)
    J_ref = reference_jacobian(q, A, convention, T_tool)
    _, T_ref = reference_frames(q, A, convention, T_tool)
    for as_tensors in (False, True):
        P = params(A, as_tensors)
        J = jacobian_chain(q, *P, convention, T_tool)
        assert J.shape == (4, 6, n)
        assert torch.allclose(J, J_ref, rtol=0, atol=JAC_TOL), as_tensors
        T2, J2 = fk_and_jacobian(q, *P, convention, T_tool)
        assert torch.allclose(T2, T_ref, rtol=0, atol=CHAIN_TOL) and torch.allclose(J2, J_ref, rtol=0, atol=JAC_TOL)
        p, Jp = position_jacobian_columns(q, *P, convention, T_tool)
        assert p.shape == (3, 4) and Jp.shape == (3, n, 4)
        assert torch.allclose(p.t(), T_ref[:, :3, 3], rtol=0, atol=CHAIN_TOL)
        assert torch.allclose(Jp.permute(2, 0, 1), J_ref[:, :3], rtol=0, atol=JAC_TOL)
        # several batch dimensions
        Jb = jacobian_chain(q.reshape(2, 2, n), *P, convention, T_tool)
        assert Jb.shape == (2, 2, 6, n) and torch.allclose(Jb.reshape(4, 6, n), J, rtol=0, atol=1e-15)


@pytest.mark.parametrize("arm, convention, tool", CASES)
def test_jacobian_with_gradients_enabled_equals_without(arm, convention, tool):
    """The autograd path (cross products not written in place) gives the same numbers, and its
    gradient flows back to q and to tensor DH parameters."""
    A, T_tool = ARMS[arm], TOOLS[tool]
    q = joint_batch(len(A["alpha"]), (5,), seed=8)
    want = jacobian_chain(q, *params(A, False), convention, T_tool)
    qg = q.clone().requires_grad_(True)
    P = tuple(t.requires_grad_(True) for t in params(A, True))
    J = jacobian_chain(qg, *P, convention, T_tool)
    assert torch.allclose(J, want, rtol=0, atol=1e-14)
    J.square().sum().backward()
    assert qg.grad is not None and bool(torch.isfinite(qg.grad).all()) and bool(qg.grad.abs().sum() > 0)
    p, Jp = position_jacobian_columns(qg, *params(A, False), convention, T_tool)
    assert torch.allclose(Jp.permute(2, 0, 1), want[:, :3], rtol=0, atol=1e-14)


def test_zero_lever_arm_columns_are_exactly_zero():
    """Spherical wrist with the tool at its centre: the wrist joints do not move the tool point."""
    A = ARMS["wrist_centre"]
    q = joint_batch(6, (7,), seed=9)
    for conv in (DHConvention.MODIFIED,):
        for grad in (False, True):
            qq = q.clone().requires_grad_(grad)
            J = jacobian_chain(qq, *params(A, False), conv)
            assert torch.all(J[:, :3, 3:] == 0)
            p, Jp = position_jacobian_columns(qq, *params(A, False), conv)
            assert torch.all(Jp[:, 3:] == 0)


@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
@pytest.mark.parametrize("B", [2, 9])
def test_dh_kernels_keep_the_input_dtype(dtype, B):
    A = ARMS["folded"]
    q = joint_batch(7, (B,), seed=10).to(dtype)
    for as_tensors in (False, True):
        P = params(A, as_tensors)
        assert fk_chain(q, *P, DHConvention.MODIFIED, TOOLS["rotated"]).dtype == dtype
        assert fk_chain(q, *P, DHConvention.STANDARD, None, all_frames=True)[1].dtype == dtype
        T, J = fk_and_jacobian(q, *P, DHConvention.MODIFIED, TOOLS["rotated"])
        assert T.dtype == J.dtype == dtype
    if dtype is torch.float32:
        ref = fk_chain(q.double(), *params(A, False), DHConvention.MODIFIED, TOOLS["rotated"])
        got = fk_chain(q, *params(A, False), DHConvention.MODIFIED, TOOLS["rotated"])
        assert torch.allclose(got.double(), ref, atol=1e-5)


@pytest.mark.parametrize("B", [2, 9])
def test_dh_kernels_keep_the_input_device(B):
    """The meta device stands in for an accelerator (a constant made on the CPU would clash)."""
    A = ARMS["folded"]
    q = torch.zeros(B, 7, device="meta")
    tool = TOOLS["rotated"].to("meta")
    for as_tensors in (False, True):
        P = params(A, as_tensors)
        P = tuple(p.to("meta") for p in P) if as_tensors else P
        for conv in DHConvention:
            assert fk_chain(q, *P, conv, tool).device.type == "meta"
            assert fk_chain(q, *P, conv, tool, all_frames=True)[1].device.type == "meta"
            assert jacobian_chain(q, *P, conv, tool).device.type == "meta"
            assert position_jacobian_columns(q, *P, conv, tool)[1].device.type == "meta"


def test_constant_caches_return_the_same_objects_per_dtype_and_device():
    """Building the 4x4 path's constants costs more than a batch-1 FK: they are built once per
    (parameters, dtype, device) and reused."""
    A = ARMS["folded"]
    args = (*params(A, False), DHConvention.MODIFIED)
    c64 = dh._few_constants(*args, torch.float64, torch.device("cpu"))
    assert dh._few_constants(*args, torch.float64, torch.device("cpu")) is c64
    c32 = dh._few_constants(*args, torch.float32, torch.device("cpu"))
    assert c32 is not c64 and c32[1].dtype == torch.float32 and c64[1].dtype == torch.float64
    b = dh._basis(torch.float64, torch.device("cpu"))
    assert dh._basis(torch.float64, torch.device("cpu")) is b
    assert dh._basis(torch.float32, torch.device("cpu"))[0].dtype == torch.float32


@pytest.mark.parametrize(
    "q, err, message",
    [
        ([0.0] * 6, TypeError, r"q must be a torch\.Tensor of shape \(\.\.\., 6\), got list"),
        (torch.tensor(0.0), ValueError, r"q must have shape \(\.\.\., 6\) for this 6-joint arm, got \(\)"),
        (torch.zeros(2, 5), ValueError, r"q must have shape \(\.\.\., 6\) for this 6-joint arm, got \(2, 5\)"),
        (torch.zeros(2, 7), ValueError, r"got \(2, 7\)"),
        (torch.zeros(2, 6, dtype=torch.long), TypeError,
         r"q must be a floating-point tensor \(float32 or float64\), got torch\.int64"),
    ],
)
def test_joint_shape_errors_name_the_problem(q, err, message):
    with pytest.raises(err, match=message):
        check_joint_shape(q, 6)
    A = ARMS["wrist_centre"]
    # (a list reaches fk_chain's `q.shape` before the check: AttributeError, reported in issue 16's notes)
    for fn in (fk_chain, jacobian_chain) if isinstance(q, torch.Tensor) else ():
        with pytest.raises(err, match=message):
            fn(q, *params(A, False), DHConvention.MODIFIED)
    check_joint_shape(torch.zeros(6), 6)
    check_joint_shape(torch.zeros(2, 3, 6, dtype=torch.float16), 6)


def test_position_jacobian_columns_wants_one_batch_dimension():
    A = ARMS["wrist_centre"]
    for shape in ((6,), (2, 3, 6)):
        with pytest.raises(ValueError, match=rf"q must be \(B, n\), got shape {re.escape(str(shape))}$"):
            position_jacobian_columns(torch.zeros(shape, dtype=F64), *params(A, False), DHConvention.MODIFIED)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_rotation_log_near_pi_about_a_coordinate_axis(axis, sign):
    """About a coordinate axis the skew part has exact zeros: the sign must come from the one
    nonzero component (a ratio or a NaN there would lose it)."""
    for angle in (math.pi - 0.05, math.pi - 1e-4):
        w = torch.zeros(3, dtype=F64)
        w[axis] = sign * angle
        got = rotation_log(exp_so3(w))
        assert torch.allclose(got, w, rtol=0, atol=LOG_TOL), (axis, sign, angle, got)


def test_rotation_log_is_accurate_to_a_few_ulp_away_from_pi():
    """Below the near-pi switch the skew-part formula is used: a few ulp accurate (the symmetric
    part, which is exact in theory, would lose ~30x that at small angles)."""
    g = torch.Generator().manual_seed(11)
    axis = torch.randn(500, 3, generator=g, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    for angle in (0.1, 0.15, 0.2, 0.3):
        w = axis * angle
        err = (rotation_log(exp_so3(w)) - w).abs().max().item()
        assert err < 1e-15, (angle, err)


@pytest.mark.parametrize("shape", [(), (7,), (2, 3)])
def test_pose_error_for_every_batch_rank(shape):
    """Unbatched, one and two batch dimensions: the transpose must be of the last two axes."""
    g = torch.Generator().manual_seed(12)
    T = make_pose(torch.randn(shape + (3,), generator=g, dtype=F64), torch.randn(shape + (3,), generator=g, dtype=F64))
    w = axis_angles(torch.rand(shape, generator=g, dtype=F64) * 2.0, seed=13)
    T_goal = T.clone()
    T_goal[..., :3, :3] = exp_so3(w) @ T[..., :3, :3]
    dp, dw = pose_error(T, T_goal)
    assert dw.shape == shape + (3,)
    assert torch.allclose(dw, w, rtol=0, atol=LOG_TOL)
    assert torch.all(dp == 0)


def test_fk_chain_names_the_type_of_a_non_tensor_q():
    """A list of angles gets the named TypeError before anything reads ``q.shape``."""
    from dhlearn import load_robot
    from dhlearn.kinematics.dh import fk_chain

    r = load_robot("paper6r")
    with pytest.raises(TypeError, match=r"q must be a torch.Tensor of shape \(\.\.\., 6\), got list"):
        fk_chain([0.0] * 6, r.alpha, r.a, r.d, r.theta_offset, r.convention)
