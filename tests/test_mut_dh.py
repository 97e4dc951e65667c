"""The DH kernels where test_kinematics_edges does not reach, each against an independent reference.

Small, fast tests (mutation testing runs them once per mutant of dhlearn/kinematics/dh.py):
- ``fk_position`` (the reach reward's FK) against the elementary-matrix product, for every folded
  constant, both conventions, with and without a tool, constant and tensor parameters, and one
  arm per configuration ((B, n) parameters); its autograd gradient is the position Jacobian;
- ``dh_transform`` itself against the elementary product, for a several-dimensional batch;
- the +-90 deg twist folding at and one step past its tolerance, and far from it;
- one arm per configuration through fk_chain and jacobian_chain (row by row equals one arm each).
The reference (``reference_frames``: products of RotX / TransX / RotZ / TransZ) is
test_kinematics_edges', written from the conventions' definitions, not from the kernel.
"""

from __future__ import annotations

import math

import pytest
import torch

from dhlearn.convention import DHConvention
import dhlearn.kinematics.dh as dh
from dhlearn.kinematics.dh import _HALF_PI, dh_transform, fk_chain, fk_position, jacobian_chain
from test_kinematics_edges import ARMS, CHAIN_TOL, JAC_TOL, TOOLS, _elem, joint_batch, params, reference_frames

F64 = torch.float64
# the folding tolerance of a +-90 deg twist in the kernel (rad); the tests below probe it at, one
# step inside and one step past, and a folding error shows as that angle times a lever arm
FOLD_TOL = 1e-15
# a folded twist differs from the exact one by at most FOLD_TOL: this is what it may cost (m, unitless)
FOLD_COST = 1e-14

def _reference_position(q, alpha, a, d, off, convention, tool):
    """The elementary product with tensor (differentiable) DH parameters: q (B, n) -> (B, 3)."""
    B = q.shape[0]
    T = torch.eye(4, dtype=F64).expand(B, 4, 4)
    for i in range(q.shape[-1]):
        full = lambda v: v.expand(B)  # noqa: E731
        th = q[:, i] + off[i]
        if convention is DHConvention.MODIFIED:
            L = _elem("rx", full(alpha[i])) @ _elem("tx", full(a[i])) @ _elem("rz", th) @ _elem("tz", full(d[i]))
        else:
            L = _elem("rz", th) @ _elem("tz", full(d[i])) @ _elem("tx", full(a[i])) @ _elem("rx", full(alpha[i]))
        T = T @ L
    T = T if tool is None else T @ tool
    return T[:, :3, 3]


CASES = [(arm, conv, tool) for arm in ARMS for conv in DHConvention for tool in TOOLS]


@pytest.mark.parametrize("arm, convention, tool", CASES)
def test_fk_position_equals_the_elementary_product(arm, convention, tool):
    A, T_tool = ARMS[arm], TOOLS[tool]
    n = len(A["alpha"])
    for shape in ((), (3,), (2, 3)):
        q = joint_batch(n, shape, seed=20 + len(shape))
        _, T_ref = reference_frames(q, A, convention, T_tool)
        for as_tensors in (False, True):
            p = fk_position(q, *params(A, as_tensors), convention, T_tool)
            assert p.shape == tuple(shape) + (3,)
            assert torch.allclose(p, T_ref[..., :3, 3], rtol=0, atol=CHAIN_TOL), (shape, as_tensors)


@pytest.mark.parametrize("convention", list(DHConvention))
def test_fk_position_gradient_is_the_position_jacobian(convention):
    """The docstring's promise: d fk_position / dq = the position rows of jacobian_chain, and
    gradients reach tensor DH parameters (they equal autograd of the reference)."""
    A, T_tool = ARMS["folded"], TOOLS["rotated"]
    n = len(A["alpha"])
    q = joint_batch(n, (3,), seed=30)
    J = jacobian_chain(q, *params(A, False), convention, T_tool)
    for qb, Jb in zip(q, J):
        got = torch.autograd.functional.jacobian(
            lambda x: fk_position(x, *params(A, False), convention, T_tool), qb)
        assert torch.allclose(got, Jb[:3], rtol=0, atol=JAC_TOL)
    P = tuple(t.requires_grad_(True) for t in params(A, True))
    fk_position(q, *P, convention, T_tool).sum().backward()
    keys = ("alpha", "a", "d", "off")
    Pr = [torch.tensor(A[k], dtype=F64, requires_grad=True) for k in keys]
    _reference_position(q, *Pr, convention, T_tool).sum().backward()
    for k, p, pr in zip(keys, P, Pr):
        assert torch.allclose(p.grad, pr.grad, rtol=0, atol=JAC_TOL), k


@pytest.mark.parametrize("convention", list(DHConvention))
def test_one_arm_per_configuration_equals_each_arm_alone(convention):
    """(B, n) DH parameters with q (B, n): row b is arm b (domain randomization over the table)."""
    A, T_tool = ARMS["offsets_zero"], TOOLS["rotated"]
    n, B = len(A["alpha"]), 5
    g = torch.Generator().manual_seed(31)
    q = joint_batch(n, (B,), seed=32)
    P = [torch.tensor(A[k], dtype=F64) + 0.05 * torch.randn(B, n, generator=g, dtype=F64)
         for k in ("alpha", "a", "d", "off")]
    p = fk_position(q, *P, convention, T_tool)
    T = fk_chain(q, *P, convention, T_tool)
    J = jacobian_chain(q, *P, convention, T_tool)
    assert p.shape == (B, 3) and T.shape == (B, 4, 4) and J.shape == (B, 6, n)
    for b in range(B):
        arm_b = dict(alpha=P[0][b].tolist(), a=P[1][b].tolist(), d=P[2][b].tolist(), off=P[3][b].tolist())
        _, T_ref = reference_frames(q[b], arm_b, convention, T_tool)
        assert torch.allclose(p[b], T_ref[:3, 3], rtol=0, atol=CHAIN_TOL), b
        assert torch.allclose(T[b], T_ref, rtol=0, atol=CHAIN_TOL), b
        J_one = jacobian_chain(q[b:b + 1], *(t[b] for t in P), convention, T_tool)
        assert torch.allclose(J[b], J_one[0], rtol=0, atol=1e-14), b


@pytest.mark.parametrize("convention", list(DHConvention))
def test_dh_transform_equals_the_elementary_product(convention):
    """One link, broadcast over a (2, 3) batch of all four parameters."""
    g = torch.Generator().manual_seed(33)
    theta, d, a, alpha = ((torch.rand(2, 3, generator=g, dtype=F64) - 0.5) * 4 for _ in range(4))
    T = dh_transform(theta, d, a, alpha, convention)
    if convention is DHConvention.MODIFIED:
        ref = _elem("rx", alpha) @ _elem("tx", a) @ _elem("rz", theta) @ _elem("tz", d)
    else:
        ref = _elem("rz", theta) @ _elem("tz", d) @ _elem("tx", a) @ _elem("rx", alpha)
    assert T.shape == (2, 3, 4, 4)
    assert torch.allclose(T, ref, rtol=0, atol=1e-15)
    # broadcasting: a scalar twist against a (2, 3) angle
    T2 = dh_transform(theta, d, a, torch.tensor(0.4, dtype=F64), convention)
    assert torch.allclose(T2[1, 2], dh_transform(theta[1, 2], d[1, 2], a[1, 2], torch.tensor(0.4, dtype=F64),
                                                 convention), rtol=0, atol=0)


def test_dh_transform_names_an_unknown_convention():
    z = torch.zeros(2, dtype=F64)
    with pytest.raises(ValueError, match=r"^unknown DH convention 'craig'$"):
        dh_transform(z, z, z, z, "craig")  # type: ignore[arg-type]


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("step", [0.0, 0.5 * FOLD_TOL, 4 * FOLD_TOL, 1e-9, 0.3, 0.9999, 1.5])
@pytest.mark.parametrize("convention", list(DHConvention))
def test_twist_folding_at_and_past_its_tolerance(sign, step, convention):
    """A twist of +-(90 deg + step): folded into a column swap only within FOLD_TOL of +-90 deg,
    and right (to what folding may cost) at, inside and past that tolerance, and far from it."""
    alpha = sign * (_HALF_PI + step)
    A = dict(alpha=[0.2, alpha, -0.4], a=[0.1, 0.3, 0.2], d=[0.25, 0.1, 0.15], off=[0.0, 0.0, 0.0])
    q = joint_batch(3, (6,), seed=34)
    _, T_ref = reference_frames(q, A, convention, None)
    T = fk_chain(q, *params(A, False), convention)
    tol = FOLD_COST if step <= FOLD_TOL else CHAIN_TOL
    assert torch.allclose(T, T_ref, rtol=0, atol=tol), (alpha, float((T - T_ref).abs().max()))
    p = fk_position(q, *params(A, False), convention)
    assert torch.allclose(p, T_ref[..., :3, 3], rtol=0, atol=tol)


def test_fk_position_keeps_dtype_and_device():
    A = ARMS["folded"]
    for dtype in (torch.float32, torch.float64):
        q = joint_batch(7, (3,), seed=35).to(dtype)
        for as_tensors in (False, True):
            assert fk_position(q, *params(A, as_tensors), DHConvention.MODIFIED, TOOLS["rotated"]).dtype == dtype
    q = torch.zeros(3, 7, device="meta")
    for as_tensors in (False, True):
        P = tuple(p.to("meta") for p in params(A, True)) if as_tensors else params(A, False)
        for conv in DHConvention:
            assert fk_position(q, *P, conv, TOOLS["rotated"].to("meta")).device.type == "meta"
            assert fk_position(q, *P, conv).device.type == "meta"


def test_fk_position_names_a_wrong_joint_shape():
    A = ARMS["wrist_centre"]
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 6\) for this 6-joint arm, got \(2, 5\)"):
        fk_position(torch.zeros(2, 5, dtype=F64), *params(A, False), DHConvention.MODIFIED)


def test_twist_exactly_half_pi_is_folded_exactly():
    """At exactly +-90 deg the fold is a column swap: no cos(pi/2) ~ 6e-17 residue in the frame."""
    for sign in (1.0, -1.0):
        A = dict(alpha=[sign * math.pi / 2], a=[0.0], d=[0.0], off=[0.0])
        q = torch.zeros(5, 1, dtype=F64)
        T = fk_chain(q, *params(A, False), DHConvention.MODIFIED)
        assert torch.equal(T[0, :3, :3], torch.tensor([[1.0, 0, 0], [0, 0, -sign], [0, sign, 0]], dtype=F64))


@pytest.mark.parametrize("B", [2, 9])  # the 4x4 path (<= _FEW configurations) and the column walk
def test_the_tool_transform_follows_q_device_and_dtype(B):
    """q decides dtype and device: a float64 CPU tool transform with a float32 meta q is moved to
    q's device and dtype (the meta device stands in for an accelerator)."""
    A, tool = ARMS["folded"], TOOLS["rotated"]
    assert tool.device.type == "cpu" and tool.dtype == F64
    q = torch.zeros(B, 7, device="meta")
    for conv in DHConvention:
        T = fk_chain(q, *params(A, False), conv, tool)
        assert T.device.type == "meta" and T.dtype == torch.float32
        assert fk_position(q, *params(A, False), conv, tool).device.type == "meta"
        assert jacobian_chain(q, *params(A, False), conv, tool).device.type == "meta"


@pytest.mark.parametrize("shape", [(), (3,), (2, 3)])
def test_fk_and_jacobian_for_every_batch_rank(shape):
    """The one-pass pose and Jacobian keep the whole batch shape (not only its first axis)."""
    A, tool = ARMS["folded"], TOOLS["rotated"]
    q = joint_batch(7, shape, seed=36)
    for conv in DHConvention:
        T, J = dh.fk_and_jacobian(q, *params(A, False), conv, tool)
        assert T.shape == tuple(shape) + (4, 4) and J.shape == tuple(shape) + (6, 7)
        _, T_ref = reference_frames(q, A, conv, tool)
        assert torch.allclose(T, T_ref, rtol=0, atol=CHAIN_TOL)
        assert torch.allclose(J, jacobian_chain(q, *params(A, False), conv, tool), rtol=0, atol=1e-15)


@pytest.mark.parametrize("kind", ["floats", "one_arm", "per_configuration"])
def test_a_list_q_is_refused_naming_the_arms_joint_count(kind):
    """A list of angles gets the named TypeError with the arm's n, whatever form the DH table has:
    Python floats, (n,) tensors, or (B, n) tensors (one arm per configuration, B != n here)."""
    A = ARMS["offsets_zero"]  # n = 6
    P = params(A, kind != "floats")
    if kind == "per_configuration":
        P = tuple(p.expand(4, 6) for p in P)
    with pytest.raises(TypeError, match=r"^q must be a torch\.Tensor of shape \(\.\.\., 6\), got list$"):
        fk_chain([0.0] * 6, *P, DHConvention.MODIFIED)


@pytest.mark.parametrize("convention", list(DHConvention))
def test_lengths_of_exactly_one_metre_and_zero(convention):
    """Constant lengths are folded: 0 adds nothing, anything else (1.0 m included) is added once."""
    A = dict(alpha=[0.3, -0.7, 1.1], a=[1.0, 0.0, 1.0], d=[0.0, 1.0, -1.0], off=[0.0, 0.0, 0.0])
    q = joint_batch(3, (6,), seed=37)
    _, T_ref = reference_frames(q, A, convention, None)
    assert torch.allclose(fk_chain(q, *params(A, False), convention), T_ref, rtol=0, atol=CHAIN_TOL)
    assert torch.allclose(fk_position(q, *params(A, False), convention), T_ref[:, :3, 3], rtol=0, atol=CHAIN_TOL)


def test_one_arm_per_configuration_follows_q_dtype():
    """float64 (B, n) DH parameters with a float32 q: the result is float32 (q decides), and equals
    the float32 parameters' result to float32 rounding."""
    A, tool = ARMS["offsets_zero"], TOOLS["rotated"]
    q = joint_batch(6, (5,), seed=38).float()
    P64 = tuple(p.expand(5, 6).clone() for p in params(A, True))
    for conv in DHConvention:
        T = fk_chain(q, *P64, conv, tool)
        p = fk_position(q, *P64, conv, tool)
        J = jacobian_chain(q, *P64, conv, tool)
        assert T.dtype == p.dtype == J.dtype == torch.float32
        T32 = fk_chain(q, *(t.float() for t in P64), conv, tool)
        assert torch.allclose(T, T32, atol=1e-5)
