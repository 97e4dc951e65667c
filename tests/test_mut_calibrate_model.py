"""The calibration model (dhlearn/calibrate/model.py), each piece against an independent reference.

Fast and focused (mutation testing runs it once per mutant; test_calibrate.py's workflow tests
take tens of seconds): the rotation helpers against matrix_exp and the quaternion formula's
defining properties, the rigid fit on exact data (rotation and reflection cases), the model's
prediction against the robot's own FK, the identification Jacobian against autograd of the
model for both conventions, the order of ``apply``'s parameters against ``value`` and
``param_names``, and the residuals' layout.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

import dhlearn
from dhlearn.calibrate.model import (
    DEVICE_PARAMS,
    DH_KINDS,
    TOOL_PARAMS,
    TOOL_ROT_PARAMS,
    Geometry,
    matrix_to_quat,
    param_names,
    quat_to_matrix,
    rigid_fit,
    so3_exp,
)
from dhlearn.config import ToolConfig, load_robot_config

F64 = torch.float64
EXACT_TOL = 1e-12  # float64 rotations / points of O(1) size through a few products
JAC_AUTOGRAD_TOL = 1e-12  # the analytic identification Jacobian vs autograd (test_calibrate's)
F32_TOL = 1e-5  # a float32 model vs the float64 one: metre-sized points and unit vectors, ~100 ulp
# rigid_fit on points |c| = ~1 km from the origin spread sigma = 0.1 m: centring both sets leaves the
# rounding of the coordinates, eps |c| / sigma ~ 2e-12, in R; 1e-11 is ~5x that (measured <= 2.2e-13
# over 12 seeds); t = cd - R cs inherits R's error times |c|
FAR_FIT_R_TOL = 1e-11
FAR_FIT_T_TOL = 1e-8
TOOL = ToolConfig(xyz=(0.01, -0.02, 0.12), rpy=(0.1, 0.2, -0.3))  # none of them a float32 number


def _skew(w):
    z = torch.zeros((), dtype=w.dtype)
    return torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]), torch.stack([-w[1], w[0], z])])


def _rot_vectors(k: int, seed: int, max_angle: float = 3.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    axis = torch.randn(k, 3, generator=g, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    return axis * (torch.rand(k, 1, generator=g, dtype=F64) * max_angle)


def _q(cfg, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(cfg.lower, dtype=F64), torch.tensor(cfg.upper, dtype=F64)
    return lo + torch.rand(n, cfg.n_joints, generator=g, dtype=F64) * (hi - lo)


def test_so3_exp_is_the_matrix_exponential_of_the_cross_product_matrix():
    w = _rot_vectors(6, seed=1)
    R = so3_exp(w.reshape(2, 3, 3))
    assert R.shape == (2, 3, 3, 3)
    for k, wk in enumerate(w):
        assert torch.allclose(R.reshape(6, 3, 3)[k], torch.linalg.matrix_exp(_skew(wk)), rtol=0, atol=EXACT_TOL)
        v = torch.tensor([0.3, -0.5, 0.8], dtype=F64)
        # skew(w) v = w x v: the first-order term of exp
        assert torch.allclose(_skew(wk) @ v, torch.linalg.cross(wk, v), rtol=0, atol=1e-15)


def test_quaternions_against_axis_angle():
    """(x, y, z, w) = (axis sin(theta/2), cos(theta/2)) is the rotation exp(theta [axis])."""
    w = _rot_vectors(8, seed=2)
    theta = w.norm(dim=-1, keepdim=True)
    quat = torch.cat((w / theta * torch.sin(theta / 2), torch.cos(theta / 2)), -1)
    R = quat_to_matrix(quat.reshape(2, 4, 4))
    assert R.shape == (2, 4, 3, 3)
    assert torch.allclose(R.reshape(8, 3, 3), so3_exp(w), rtol=0, atol=EXACT_TOL)
    # -q is the same rotation
    assert torch.allclose(quat_to_matrix(-quat), so3_exp(w), rtol=0, atol=EXACT_TOL)
    back = matrix_to_quat(so3_exp(w).reshape(2, 4, 3, 3))
    assert back.shape == (2, 4, 4)
    assert torch.allclose(back.reshape(8, 4), quat, rtol=0, atol=1e-9)  # cos(theta/2) > 0 below pi: the same sign


def test_matrix_to_quat_keeps_w_non_negative_and_is_unit():
    """Beyond pi the rotation vector's quaternion has w < 0: the other sign is returned."""
    w = _rot_vectors(20, seed=3, max_angle=math.pi)
    w = torch.cat((w, torch.tensor([[0.0, 0.0, 0.0], [math.pi - 1e-3, 0.0, 0.0], [0.0, 0.0, -(math.pi - 1e-6)]],
                                   dtype=F64)))
    q = matrix_to_quat(so3_exp(w))
    assert bool((q[:, 3] >= 0).all())
    assert torch.allclose(q.norm(dim=-1), torch.ones(len(w), dtype=F64), rtol=0, atol=1e-12)
    assert torch.allclose(quat_to_matrix(q), so3_exp(w), rtol=0, atol=1e-9)
    assert torch.equal(q[20], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64))
    # a rotation whose rotation_log gives a negative w would need the flip: a quaternion with w < 0
    neg = torch.tensor([0.1, -0.2, 0.3, -0.9], dtype=F64)
    neg = neg / neg.norm()
    got = matrix_to_quat(quat_to_matrix(neg))
    assert torch.allclose(got, -neg, rtol=0, atol=1e-9)


def test_rigid_fit_recovers_an_exact_rigid_motion():
    g = torch.Generator().manual_seed(4)
    src = torch.randn(12, 3, generator=g, dtype=F64)
    R_true = so3_exp(torch.tensor([0.4, -1.1, 2.0], dtype=F64))
    t_true = torch.tensor([0.5, -0.25, 1.5], dtype=F64)
    R, t = rigid_fit(src, src @ R_true.T + t_true)
    assert torch.allclose(R, R_true, rtol=0, atol=EXACT_TOL) and torch.allclose(t, t_true, rtol=0, atol=EXACT_TOL)
    assert R.dtype == F64


def test_rigid_fit_returns_a_rotation_for_a_mirrored_point_set():
    """The best orthogonal map of a mirrored set is a reflection (det -1): the fit must return the
    best proper rotation instead (Kabsch's sign correction)."""
    g = torch.Generator().manual_seed(5)
    src = torch.randn(10, 3, generator=g, dtype=F64) * torch.tensor([1.0, 0.7, 0.4], dtype=F64)
    mirror = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64))
    R, t = rigid_fit(src, src @ mirror.T)
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=F64), rtol=0, atol=EXACT_TOL)
    assert abs(float(torch.linalg.det(R)) - 1.0) < EXACT_TOL
    # and it is the optimum among rotations: no worse than the identity or the reflection's nearest turn
    err = (src @ R.T + t - src @ mirror.T).norm()
    for other in (torch.eye(3, dtype=F64), torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64)),
                  torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=F64))):
        c = (src @ mirror.T).mean(0) - other @ src.mean(0)
        assert float(err) <= float((src @ other.T + c - src @ mirror.T).norm()) + 1e-12


def test_rigid_fit_in_float32():
    src = torch.randn(8, 3, generator=torch.Generator().manual_seed(6))
    R_true = so3_exp(torch.tensor([0.2, 0.3, -0.4], dtype=F64)).float()
    R, t = rigid_fit(src, src @ R_true.T)
    assert R.dtype == torch.float32 and torch.allclose(R, R_true, atol=1e-5)


@pytest.mark.parametrize("name", ["paper6r", "ur5"])  # modified and standard DH
def test_prediction_is_the_robots_fk_seen_from_the_device(name):
    """from_config + predict == Robot.fk (tool included), moved into a device frame."""
    cfg = load_robot_config(name)
    robot = dhlearn.load_robot(name)
    q = _q(cfg, 5, seed=7)
    dev_R = so3_exp(torch.tensor([0.3, -0.1, 0.7], dtype=F64))
    dev_t = torch.tensor([1.0, 2.0, -0.5], dtype=F64)
    T = robot.fk(q)
    for geom, R_d, t_d in ((Geometry.from_config(cfg), torch.eye(3, dtype=F64), torch.zeros(3, dtype=F64)),
                           (Geometry.from_config(cfg, dev_R, dev_t), dev_R, dev_t)):
        p, R = geom.predict(q)
        assert torch.allclose(p, T[:, :3, 3] @ R_d.T + t_d, rtol=0, atol=EXACT_TOL)
        assert torch.allclose(R, R_d @ T[:, :3, :3], rtol=0, atol=EXACT_TOL)
        assert torch.allclose(geom.base_points(q), T[:, :3, 3], rtol=0, atol=EXACT_TOL)
    g0 = Geometry.from_config(cfg)
    assert g0.n_joints == cfg.n_joints == 6
    assert torch.equal(g0.dh, torch.tensor([[j.alpha, j.a, j.d, j.theta_offset] for j in cfg.joints], dtype=F64).T)
    assert g0.dh.is_contiguous()
    assert torch.equal(g0.dev_R, torch.eye(3, dtype=F64)) and torch.equal(g0.dev_t, torch.zeros(3, dtype=F64))
    assert g0.convention is cfg.convention


def test_prediction_with_a_tool_offset_and_a_turned_tool():
    """A tool point off the flange and a turned tool: p = o_n + R_n tool_xyz, R = R_n tool_R."""
    cfg = load_robot_config("paper6r")
    g = Geometry.from_config(cfg)
    P = len(param_names(6))
    delta = torch.zeros(P, dtype=F64)
    delta[6:9] = torch.tensor([0.01, -0.02, 0.1], dtype=F64)
    delta[9:12] = torch.tensor([0.2, 0.0, -0.3], dtype=F64)
    moved = g.apply(delta)
    q = _q(cfg, 4, seed=8)
    T = dhlearn.load_robot("paper6r").fk(q)  # the paper's tool is the identity
    p, R = moved.predict(q)
    assert torch.allclose(p, T[:, :3, 3] + (T[:, :3, :3] @ delta[6:9]), rtol=0, atol=EXACT_TOL)
    assert torch.allclose(R, T[:, :3, :3] @ so3_exp(delta[9:12]), rtol=0, atol=EXACT_TOL)


@pytest.mark.parametrize("name", ["paper6r", "ur5"])
def test_identification_jacobian_equals_autograd_of_the_model(name):
    """The analytic (N, 6, P) Jacobian against autograd of the residuals through apply(delta), at a
    geometry moved off the config (so no parameter is zero) and with a device frame."""
    cfg = load_robot_config(name)
    P = len(param_names(cfg.n_joints))
    g = Geometry.from_config(cfg, so3_exp(torch.tensor([0.3, -0.2, 0.5], dtype=F64)),
                             torch.tensor([0.4, 0.1, -0.2], dtype=F64))
    g = g.apply(0.05 * torch.randn(P, dtype=F64, generator=torch.Generator().manual_seed(9)))
    q = _q(cfg, 3, seed=10)
    J = g.jacobian(q)
    assert J.shape == (3, 6, P)
    p_meas, R_meas = g.predict(q)
    J_ad = torch.autograd.functional.jacobian(lambda d: g.apply(d).residuals(q, p_meas, R_meas),
                                              torch.zeros(P, dtype=F64))
    assert float((J - J_ad).abs().max()) < JAC_AUTOGRAD_TOL


def test_apply_moves_each_named_parameter_by_its_own_delta():
    """delta[k] moves exactly the parameter param_names()[k]: value() sees it, nothing else moves."""
    cfg = load_robot_config("paper6r")
    g = Geometry.from_config(cfg)
    names = param_names(6)
    assert names[:12] == list(DEVICE_PARAMS + TOOL_PARAMS + TOOL_ROT_PARAMS)
    assert names[12:16] == [f"{k}1" for k in DH_KINDS] and len(names) == 12 + 4 * 6
    for k, name in enumerate(names):
        delta = torch.zeros(len(names), dtype=F64)
        delta[k] = 0.125
        moved = g.apply(delta)
        if k >= 6 and name not in TOOL_ROT_PARAMS:  # DH rows and the tool point have a value()
            assert moved.value(name) == pytest.approx(g.value(name) + 0.125, abs=1e-15), name
            for other in names[6:9] + names[12:]:
                if other != name:
                    assert moved.value(other) == g.value(other), (name, other)
        if k < 3:
            assert torch.allclose(moved.dev_R, so3_exp(delta[:3]) @ g.dev_R, rtol=0, atol=1e-15)
        elif k < 6:
            assert torch.equal(moved.dev_t, g.dev_t + delta[3:6])
        elif 9 <= k < 12:
            assert torch.allclose(moved.tool_R, g.tool_R @ so3_exp(delta[9:12]), rtol=0, atol=1e-15)
        else:
            assert torch.equal(moved.dev_R, g.dev_R) and torch.equal(moved.dev_t, g.dev_t)


def test_value_reads_the_config_and_refuses_unknown_names():
    cfg = load_robot_config("paper6r")
    g = Geometry.from_config(cfg)
    for i, j in enumerate(cfg.joints, 1):
        assert g.value(f"alpha{i}") == j.alpha and g.value(f"a{i}") == j.a
        assert g.value(f"d{i}") == j.d and g.value(f"theta_offset{i}") == j.theta_offset
    assert [g.value(n) for n in TOOL_PARAMS] == list(cfg.tool.xyz)
    # joints count 1..n: one step past either end is no parameter (d0 once read d6 by wrap-around)
    assert g.value("d1") == cfg.joints[0].d and g.value("d6") == cfg.joints[5].d
    for bad in ("alpha", "alpha7x", "dev_rx", "dev_tx", "tool_rx", "b1", "d0", "d7", "theta_offset0", "a7"):
        with pytest.raises(KeyError, match=f"^'{bad}'$"):
            g.value(bad)


def test_residuals_are_model_minus_measurement():
    cfg = load_robot_config("paper6r")
    g = Geometry.from_config(cfg)
    q = _q(cfg, 4, seed=11)
    p, R = g.predict(q)
    dp = torch.tensor([1e-3, -2e-3, 5e-4], dtype=F64)
    w = torch.tensor([0.01, 0.02, -0.03], dtype=F64)
    r3 = g.residuals(q, p - dp)
    assert r3.shape == (4, 3) and torch.allclose(r3, dp.expand(4, 3), rtol=0, atol=EXACT_TOL)
    # R_meas = exp(-w) R_model: log(R_model R_meas^T) = w
    r6 = g.residuals(q, p - dp, so3_exp(-w) @ R)
    assert r6.shape == (4, 6)
    assert torch.allclose(r6[:, :3], dp.expand(4, 3), rtol=0, atol=EXACT_TOL)
    assert torch.allclose(r6[:, 3:], w.expand(4, 3), rtol=0, atol=1e-12)


def test_matrix_to_quat_of_half_turns_in_float32():
    """A half turn's rotation vector has norm float32(pi) > pi, so cos(angle / 2) = -4.4e-8 < 0:
    the flip to w >= 0 is taken, and the result is still that rotation."""
    axes = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.6, 0.0, 0.8]], dtype=F64)
    R = (2 * axes[:, :, None] * axes[:, None, :] - torch.eye(3, dtype=F64)).float()  # 2 a a^T - I
    q = matrix_to_quat(R)
    assert q.dtype == torch.float32 and bool((q[:, 3] >= 0).all())
    assert torch.allclose(quat_to_matrix(q), R, rtol=0, atol=F32_TOL)
    assert torch.allclose(q[:, :3].abs(), axes.float().abs(), rtol=0, atol=F32_TOL)


def test_rigid_fit_far_from_the_origin():
    """Centring both point sets keeps the fit's error at the rounding of the coordinates: with
    points ~1 km away, spread over 0.1 m, R comes back to ~eps |c| / sigma, not (|c| / sigma)^2."""
    R_true = so3_exp(torch.tensor([0.4, -1.1, 2.0], dtype=F64))
    t_true = torch.tensor([-400.0, 250.0, 900.0], dtype=F64)
    for seed in (0, 1):
        g = torch.Generator().manual_seed(seed)
        src = 0.1 * torch.randn(12, 3, generator=g, dtype=F64) + torch.tensor([300.0, -800.0, 500.0], dtype=F64)
        R, t = rigid_fit(src, src @ R_true.T + t_true)
        assert float((R - R_true).abs().max()) < FAR_FIT_R_TOL
        assert float((t - t_true).abs().max()) < FAR_FIT_T_TOL


def test_from_config_takes_the_tool_in_float64():
    """A config with a tool off the flange and turned: every field of the geometry is float64 and
    the prediction is the robot's FK to rounding (a float32 step on the way costs ~1e-9)."""
    cfg = dataclasses.replace(load_robot_config("paper6r"), tool=TOOL)
    g = Geometry.from_config(cfg)
    for field in (g.dh, g.tool_xyz, g.tool_R, g.dev_R, g.dev_t):
        assert field.dtype == F64
    assert torch.equal(g.tool_xyz, torch.tensor(TOOL.xyz, dtype=F64))
    q = _q(cfg, 4, seed=12)
    T = dhlearn.Robot(cfg).fk(q)
    p, R = g.predict(q)
    assert torch.allclose(p, T[:, :3, 3], rtol=0, atol=EXACT_TOL)
    assert torch.allclose(R, T[:, :3, :3], rtol=0, atol=EXACT_TOL)


@pytest.mark.parametrize("dev_dtype", [torch.float32, F64], ids=["float32_device_frame", "float64_device_frame"])
def test_a_float32_model_follows_q(dev_dtype):
    """dtype comes from q: float32 poses, with a float32 device frame or the float64 one from_config
    makes by default, give float32 points, readings and Jacobian (the float64 tool and device frame
    are cast to q), within float32 rounding of the float64 model."""
    cfg = dataclasses.replace(load_robot_config("ur5"), tool=TOOL)
    dev_R = so3_exp(torch.tensor([0.3, -0.1, 0.7], dtype=F64))
    dev_t = torch.tensor([1.0, 2.0, -0.5], dtype=F64)
    g64 = Geometry.from_config(cfg, dev_R, dev_t)
    g = Geometry.from_config(cfg, dev_R.to(dev_dtype), dev_t.to(dev_dtype))
    assert g.dev_R.dtype == g.dev_t.dtype == dev_dtype
    q = _q(cfg, 3, seed=13)
    got = (g.base_points(q.float()), *g.predict(q.float()), g.jacobian(q.float()))
    want = (g64.base_points(q), *g64.predict(q), g64.jacobian(q))
    for a, b in zip(got, want, strict=True):
        assert a.dtype == torch.float32 and a.shape == b.shape
        assert torch.allclose(a.double(), b, rtol=0, atol=F32_TOL)
