import math

import numpy as np
import pytest
import torch

import dhlearn
from dhlearn.config import RobotConfig
from dhlearn.convention import DHConvention
from dhlearn.kinematics import fast
from dhlearn.kinematics import (
    dh_transform,
    fk_chain,
    make_pose,
    matrix_to_rpy,
    rotation_angle,
    rotation_log,
    rpy_to_matrix,
)
from paper_closed_form import paper_fk

CLOSED_FORM_TOL = 1e-12  # m and unitless rotation entries, float64 vs the paper's equations
AUTOGRAD_TOL = 1e-10  # analytic Jacobian vs autograd, float64
N_RANDOM = 10_000
FD_STEP = 1e-6  # rad, central differences in float64
FD_TOL = 1e-7  # their truncation (h^2) and rounding (eps / h) error on O(1) second derivatives


@pytest.fixture(scope="module")
def robot():
    return dhlearn.load_robot("paper6r")


def edge_cases(robot) -> torch.Tensor:
    """Zeros, home, each joint at each limit, and +-pi on every joint."""
    lo, hi = robot.lower, robot.upper
    rows = [torch.zeros(6, dtype=torch.float64), robot.home.clone(), lo.clone(), hi.clone()]
    for i in range(6):
        for v in (lo[i], hi[i], math.pi, -math.pi):
            q = robot.home.clone()
            q[i] = v
            rows.append(q)
    rows += [torch.full((6,), math.pi, dtype=torch.float64), torch.full((6,), -math.pi, dtype=torch.float64)]
    return torch.stack(rows)


def random_q(robot, n=N_RANDOM, seed=0):
    return robot.random_q(n, torch.Generator().manual_seed(seed))


def test_matches_paper_closed_form(robot):
    q = torch.cat([random_q(robot), edge_cases(robot)])
    T = robot.fk(q).numpy()
    T_ref = paper_fk(q.numpy())
    assert np.abs(T - T_ref).max() < CLOSED_FORM_TOL


def test_dh_transform_matches_elementary_products():
    g = torch.Generator().manual_seed(1)
    th, d, a, al = (torch.rand(50, generator=g, dtype=torch.float64) * 4 - 2 for _ in range(4))

    def rot(axis, ang):
        c, s = torch.cos(ang), torch.sin(ang)
        T = torch.eye(4, dtype=torch.float64).repeat(ang.shape[0], 1, 1)
        i, j = (1, 2) if axis == "x" else (0, 1)
        T[:, i, i], T[:, i, j], T[:, j, i], T[:, j, j] = c, -s, s, c
        return T

    def trans(axis, v):
        T = torch.eye(4, dtype=torch.float64).repeat(v.shape[0], 1, 1)
        T[:, "xyz".index(axis), 3] = v
        return T

    std = rot("z", th) @ trans("z", d) @ trans("x", a) @ rot("x", al)
    mod = rot("x", al) @ trans("x", a) @ rot("z", th) @ trans("z", d)
    assert torch.allclose(dh_transform(th, d, a, al, DHConvention.STANDARD), std, atol=1e-15)
    assert torch.allclose(dh_transform(th, d, a, al, DHConvention.MODIFIED), mod, atol=1e-15)


def _random_arm(convention: DHConvention, seed: int, tool=True) -> RobotConfig:
    rng = np.random.default_rng(seed)
    joints = []
    for i in range(7):
        joints.append(
            dict(name=f"q{i}", alpha=float(rng.uniform(-3, 3)), a=float(rng.uniform(-0.3, 0.3)),
                 d=float(rng.uniform(-0.3, 0.3)), theta_offset=float(rng.uniform(-1, 1)),
                 lower=-3.0, upper=3.0, velocity=1.0)
        )
    data = dict(name=f"random_{convention.value}", convention=convention.value, joints=joints)
    if tool:
        data["tool"] = dict(xyz=[0.01, -0.02, 0.1], rpy=[0.3, -0.2, 1.0])
    return RobotConfig.from_dict(data)


@pytest.mark.parametrize("convention", list(DHConvention))
def test_chain_equals_product_of_link_transforms(convention):
    cfg = _random_arm(convention, seed=3)
    robot = dhlearn.Robot(cfg)
    q = robot.random_q(200, torch.Generator().manual_seed(2))
    T = torch.eye(4, dtype=torch.float64).expand(200, 4, 4)
    for i, j in enumerate(cfg.joints):
        th = q[:, i] + j.theta_offset
        f = lambda v: torch.full_like(th, v)  # noqa: E731
        T = T @ dh_transform(th, f(j.d), f(j.a), f(j.alpha), convention)
    T = T @ robot.T_last_tool
    assert torch.allclose(robot.fk(q), T, atol=1e-13)
    # the tensor path (no constant folding) agrees with the folded one
    T_tensor = fk_chain(q, robot.alpha, robot.a, robot.d, robot.theta_offset, convention, robot.T_last_tool)
    assert torch.allclose(T_tensor, T, atol=1e-13)


@pytest.mark.parametrize("name, convention", [("paper6r", None), ("rand_std", DHConvention.STANDARD), ("rand_mod", DHConvention.MODIFIED)])
def test_jacobian_matches_autograd(name, convention):
    robot = dhlearn.load_robot(name) if convention is None else dhlearn.Robot(_random_arm(convention, seed=5))
    q = robot.random_q(20, torch.Generator().manual_seed(4))
    J = robot.jacobian(q)
    n = robot.n_joints
    assert J.shape == (20, 6, n)
    for b in range(q.shape[0]):
        jp = torch.autograd.functional.jacobian(lambda x: robot.fk(x)[:3, 3], q[b])
        # angular part: d(R)/dq_i R^T = skew(omega_i)
        dR = torch.autograd.functional.jacobian(lambda x: robot.fk(x)[:3, :3], q[b])  # (3,3,n)
        R = robot.fk(q[b])[:3, :3]
        W = torch.einsum("ijk,lj->ilk", dR, R)  # (3, 3, n): skew matrices
        omega = torch.stack((W[2, 1], W[0, 2], W[1, 0]))
        assert torch.allclose(J[b, :3], jp, atol=AUTOGRAD_TOL)
        assert torch.allclose(J[b, 3:], omega, atol=AUTOGRAD_TOL)
    T2, J2 = robot.fk_and_jacobian(q)
    assert torch.equal(J2, J) and torch.allclose(T2, robot.fk(q))
    # the components-first variant the reach env uses: same numbers, rows of B
    p_rows, Jp_rows = robot.position_jacobian_columns(q)
    assert p_rows.shape == (3, 20) and Jp_rows.shape == (3, n, 20)
    with fast.disabled():  # at batch 20 robot.fk_and_jacobian would use the C core (test_fastkin)
        T2, J2 = robot.fk_and_jacobian(q)
    assert torch.equal(p_rows.t(), T2[:, :3, 3])  # the same walk and cross products: bit for bit
    assert torch.equal(Jp_rows.permute(2, 0, 1), J2[:, :3])


def test_batch_shapes_all_frames_and_errors(robot):
    q = robot.random_q((2, 3, 4), torch.Generator().manual_seed(0))
    T = robot.fk(q)
    assert T.shape == (2, 3, 4, 4, 4)
    assert torch.allclose(T[1, 2, 3], robot.fk(q[1, 2, 3]))
    assert robot.fk(q[0, 0, 0]).shape == (4, 4)
    T_tool, frames = robot.fk(q, all_frames=True)
    assert frames.shape == (2, 3, 4, 7, 4, 4)
    assert torch.allclose(frames[..., 0, :, :], torch.eye(4, dtype=torch.float64).expand_as(frames[..., 0, :, :]))
    assert torch.allclose(frames[..., -1, :, :] @ robot.T_last_tool, T_tool)
    assert robot.jacobian(q).shape == (2, 3, 4, 6, 6)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 6\)"):
        robot.fk(torch.zeros(5, 7))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 6\)"):
        robot.jacobian(torch.zeros(()))
    with pytest.raises(TypeError, match="floating-point"):
        robot.fk(torch.zeros(6, dtype=torch.long))


def test_dtype_follows_input(robot):
    q = robot.random_q(10, torch.Generator().manual_seed(0))
    assert robot.fk(q.float()).dtype == torch.float32
    assert robot.jacobian(q.float()).dtype == torch.float32
    assert robot.fk(q).dtype == torch.float64
    assert torch.allclose(robot.fk(q.float()).double(), robot.fk(q), atol=1e-6)


def test_gradients_reach_dh_parameters():
    """Learnable DH parameters: autograd gradient equals a central finite difference."""
    robot = dhlearn.load_robot("paper6r", learnable=True)
    assert {n for n, _ in robot.named_parameters()} == {"alpha", "a", "d", "theta_offset"}
    q = robot.random_q(64, torch.Generator().manual_seed(9))
    target = torch.randn(64, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 0.1

    def loss_fn():
        return ((robot.fk(q)[..., :3, 3] - target) ** 2).sum()

    loss_fn().backward()
    eps = 1e-6
    for name in ("alpha", "a", "d", "theta_offset"):
        p = getattr(robot, name)
        for i in range(6):
            with torch.no_grad():
                p[i] += eps
                up = loss_fn().item()
                p[i] -= 2 * eps
                down = loss_fn().item()
                p[i] += eps
            assert p.grad[i].item() == pytest.approx((up - down) / (2 * eps), rel=1e-5, abs=1e-7), (name, i)


def test_calibration_recovers_perturbed_lengths():
    """The point of differentiable DH parameters: fit them to measured tool positions."""
    truth = dhlearn.load_robot("paper6r")
    model = dhlearn.load_robot("paper6r", learnable=True)
    with torch.no_grad():
        model.a[2] += 0.004
        model.d[3] -= 0.003
    q = truth.random_q(256, torch.Generator().manual_seed(3))
    measured = truth.fk(q)[..., :3, 3]
    opt = torch.optim.LBFGS(
        [model.a, model.d], max_iter=200, tolerance_grad=1e-14, tolerance_change=1e-16, line_search_fn="strong_wolfe"
    )

    def closure():
        opt.zero_grad()
        loss = ((model.fk(q)[..., :3, 3] - measured) ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    assert abs(model.a[2].item() - 0.312) < 1e-7
    assert abs(model.d[3].item() - 0.230) < 1e-7


def test_constants_refresh_when_buffers_change():
    robot = dhlearn.load_robot("paper6r")
    q = robot.home.unsqueeze(0)
    before = robot.fk(q)
    with torch.no_grad():
        robot.d[3] += 0.1
    after = robot.fk(q)
    assert not torch.allclose(before, after)
    robot2 = dhlearn.load_robot("paper6r")
    robot2.load_state_dict(robot.state_dict())
    assert torch.allclose(robot2.fk(q), after)


def test_rotation_helpers():
    g = torch.Generator().manual_seed(0)
    rpy = (torch.rand(1000, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([6.2, 3.1, 6.2], dtype=torch.float64)
    R = rpy_to_matrix(rpy)
    assert torch.allclose(rpy_to_matrix(matrix_to_rpy(R)), R, atol=1e-12)
    # log map: exp(log(R)) = R, including angles near pi
    w = torch.randn(1000, 3, generator=g, dtype=torch.float64)
    w = w / w.norm(dim=-1, keepdim=True) * torch.linspace(0.0, math.pi - 1e-9, 1000, dtype=torch.float64)[:, None]
    K = torch.zeros(1000, 3, 3, dtype=torch.float64)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K = K - K.transpose(-1, -2)
    R = torch.linalg.matrix_exp(K)
    assert torch.allclose(rotation_log(R), w, atol=1e-7)
    assert torch.allclose(rotation_angle(R), w.norm(dim=-1), atol=1e-9)
    T = make_pose(torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    assert torch.equal(T[:3, 3], torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)) and T[3, 3] == 1


@pytest.mark.parametrize("convention", list(DHConvention))
def test_small_batch_path_equals_column_walk(convention):
    """Batches of <= dh._FEW configurations take the 4x4-product path; it must agree."""
    import dhlearn.kinematics.dh as dh

    robot = dhlearn.Robot(_random_arm(convention, seed=13))
    q = robot.random_q(50, torch.Generator().manual_seed(6))
    big = robot.fk(q)
    for B in range(1, dh._FEW + 1):
        assert torch.allclose(robot.fk(q[:B]), big[:B], atol=1e-13)
    assert torch.allclose(robot.fk(q[0]), big[0], atol=1e-13)
    assert torch.allclose(robot.fk(q[:2].float()).double(), big[:2], atol=1e-5)
    paper = dhlearn.load_robot("paper6r")
    qp = paper.random_q(3, torch.Generator().manual_seed(1))
    assert np.abs(paper.fk(qp).numpy() - paper_fk(qp.numpy())).max() < CLOSED_FORM_TOL


def test_jacobian_with_autograd_equals_without():
    """The Jacobian takes a different write path when gradients are needed; both must agree."""
    robot = dhlearn.load_robot("paper6r", learnable=True)
    q = robot.random_q(300, torch.Generator().manual_seed(12))
    with torch.no_grad():
        J_plain = robot.jacobian(q)
    J = robot.jacobian(q)
    assert J.requires_grad
    assert torch.allclose(J, J_plain, atol=1e-15)
    J.sum().backward()
    assert robot.a.grad is not None and torch.isfinite(robot.a.grad).all()
    qg = q.clone().requires_grad_(True)
    J_q = dhlearn.load_robot("paper6r").jacobian(qg)
    assert torch.allclose(J_q, J_plain, atol=1e-15)
    # the gradient through the Jacobian (second derivatives of FK) against central differences
    g = torch.autograd.grad(J_q.square().sum(), qg)[0]
    fd = torch.zeros_like(g)
    plain = dhlearn.load_robot("paper6r")
    for k in range(q.shape[-1]):
        dq = torch.zeros_like(q)
        dq[:, k] = FD_STEP
        with torch.no_grad():
            fd[:, k] = (plain.jacobian(q + dq).square().sum((-1, -2)) - plain.jacobian(q - dq).square().sum((-1, -2))) / (2 * FD_STEP)
    assert g.abs().max() > 0.1  # not a vanishing gradient
    torch.testing.assert_close(g, fd, rtol=0, atol=FD_TOL)


def test_fk_and_jacobian_export_to_onnx(tmp_path):
    """The kernels trace into ONNX (the deployed policy graph has them inside) and ONNX Runtime
    gives the same pose and Jacobian."""
    import warnings

    import onnxruntime as ort

    robot = dhlearn.load_robot("paper6r")

    class Kin(torch.nn.Module):
        def forward(self, q):
            T, J = robot.fk_and_jacobian(q)
            return T, J, robot.jacobian(q)

    q = robot.random_q(64, torch.Generator().manual_seed(3)).float()
    path = tmp_path / "kin.onnx"
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(Kin(), (q[:4],), str(path), dynamo=False, opset_version=17, input_names=["q"],
                          output_names=["T", "J", "J_only"], dynamic_axes={"q": {0: "b"}, "T": {0: "b"}, "J": {0: "b"}, "J_only": {0: "b"}})
    T, J, J_only = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"q": q.numpy()})
    T_ref, J_ref = robot.fk_and_jacobian(q)
    assert np.abs(T - T_ref.numpy()).max() < 1e-5
    assert np.abs(J - J_ref.numpy()).max() < 1e-5
    assert np.abs(J_only - J_ref.numpy()).max() < 1e-5


def test_numpy_rotations_match_the_torch_ones():
    """dhlearn.rotations (numpy, torch-free: URDF, ROS) against dhlearn.kinematics (torch)."""
    from dhlearn import rotations as npr
    from dhlearn.kinematics import matrix_to_rpy, rpy_to_matrix

    rng = np.random.default_rng(3)
    rpy = rng.uniform([-np.pi, -np.pi / 2, -np.pi], [np.pi, np.pi / 2, np.pi], (200, 3))
    R_t = rpy_to_matrix(torch.as_tensor(rpy)).numpy()
    for k in range(len(rpy)):
        R = npr.rpy_to_matrix(rpy[k])
        assert np.abs(R - R_t[k]).max() < CLOSED_FORM_TOL
        assert np.abs(np.array(npr.matrix_to_rpy(R)) - matrix_to_rpy(torch.as_tensor(R)).numpy()).max() < 1e-9
        q = npr.matrix_to_quaternion(R)
        assert abs(np.linalg.norm(q) - 1) < CLOSED_FORM_TOL
        assert np.abs(npr.quaternion_to_matrix(q) - R).max() < CLOSED_FORM_TOL
    a = 0.7
    assert np.abs(npr.rot_x(a) - npr.rpy_to_matrix((a, 0, 0))).max() < CLOSED_FORM_TOL
    assert np.abs(npr.rot_z(a) - npr.rpy_to_matrix((0, 0, a))).max() < CLOSED_FORM_TOL
