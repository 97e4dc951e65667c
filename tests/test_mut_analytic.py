"""The closed-form IK's edges that mutation testing found untested (issue #16, analytic.py run):
the pose-only target check, the outputs' device and dtype (a default device set elsewhere, a
tool with float32 targets), the CPU block loop, every bound of the structure check, the reach
slacks at and one ulp past them (relative to d2^2, d2 = 0, the elbow's outer sphere), theta
offsets on every joint, and the wrist singularity threshold taken exactly. Small batches,
float64 references (FK of the returned branches); about a second in all."""

from __future__ import annotations

import math

import pytest
import torch

import dhlearn
import dhlearn.ik.analytic as analytic
from dhlearn.ik.analytic import (_GEOMETRY_TOL, _REACH_SLACK, _WRIST_SINGULAR, N_BRANCHES, WristGeometry,
                                 analytic_ik, paper6r_geometry, wrist_centre_branches, wrist_centre_ik)
from test_ik import ANALYTIC_TOL, ANALYTIC_TOL_F32, RECOVER_TOL, paper  # noqa: F401  (paper: fixture)
from test_ik_limits import fresh_paper, wrapped_distance

F64 = torch.float64
ULP = 2.0**-52  # spacing of float64 just above 1
# FK of a branch whose wrist is exactly at the singularity threshold: rounding only (~1e-16);
# setting theta4 to 0 there instead would leave an orientation error of about s5 = 1e-12
WRIST_EXACT_TOL = 1e-14
OFFSETS = (0.3, -0.25, 0.4, -0.6, 0.5, 0.7)  # rad, theta offsets of all six joints


def _targets(robot, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    q = robot.random_q(n, torch.Generator().manual_seed(seed)).to(F64)
    return q, robot.fk(q)


def _robot(**values) -> dhlearn.Robot:
    """The paper's arm with some DH entries replaced: name=(index, value) or name=[all values]."""
    r = fresh_paper()
    with torch.no_grad():
        for name, v in values.items():
            if isinstance(v, tuple):
                getattr(r, name)[v[0]] = v[1]
            else:
                getattr(r, name).copy_(torch.as_tensor(v, dtype=getattr(r, name).dtype))
    return r


def _fk_err(robot, sol, T) -> float:
    """Largest entry of FK(branch) - target over the reachable branches (float64)."""
    Tb = robot.fk(sol.q.double())
    ok = sol.reachable
    return float((Tb - T.double().unsqueeze(-3))[ok].abs().max())


# ----------------------------------------------------------------------------- input and output


def test_positions_are_refused_even_when_they_fill_whole_poses(paper):
    # 16 positions hold 48 numbers = three 4 x 4 blocks: without the pose-only check they would
    # be solved as garbage poses
    with pytest.raises(ValueError, match=r"IK target must have shape \(\.\.\., 4, 4\) poses, got \(16, 3\)"):
        analytic_ik(paper, torch.zeros(16, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"poses, got \(3,\)"):
        analytic_ik(paper, torch.zeros(3, dtype=F64))


def test_outputs_follow_the_target_not_the_default_device(paper):
    """Every buffer is allocated on the target's device, whatever torch's default device is."""
    _, T = _targets(paper, 6, seed=1)
    T[2, :3, 3] = torch.tensor([0.0, 0.0, 2.0], dtype=F64)  # one unreachable: the NaN fill runs
    want = analytic_ik(paper, T)
    with torch.device("meta"):
        got = analytic_ik(paper, T)
    for a, b in zip(got, want):
        assert a.device == T.device
        assert torch.equal(a, b) if a.dtype == torch.bool else torch.allclose(a, b, rtol=0, atol=0, equal_nan=True)


def test_wrist_centre_branches_follow_the_positions_device(paper):
    g = WristGeometry.of(paper)
    b = g.row_bounds(F64, "meta")
    assert b.device.type == "meta" and b.shape == (3, 8, 1)
    _, T = _targets(paper, 5, seed=2)
    p = T[:, :3, 3]
    x, out_of, reach = wrist_centre_branches(paper, p.to("meta"))  # bounds built on p's device
    assert x.device.type == out_of.device.type == reach.device.type == "meta" and x.shape == (8, 5)
    want = wrist_centre_branches(paper, p)
    with torch.device("meta"):  # the default device is not where p is
        got = wrist_centre_branches(paper, p)
    for a, w in zip(got, want):
        assert a.device == p.device and torch.equal(a, w)


def test_cpu_batches_are_solved_in_blocks_each_pose_once(paper, monkeypatch):
    """On CPU a batch goes through the kernel in consecutive blocks of _BLOCK poses (the cache
    blocking the kernel relies on), every pose exactly once, with the one-pass answer."""
    _, T = _targets(paper, 11, seed=3)
    whole = analytic_ik(paper, T)
    sizes = []
    real = analytic._block

    def spy(Tb, *args):
        sizes.append(Tb.shape[0])
        return real(Tb, *args)

    monkeypatch.setattr(analytic, "_BLOCK", 4)
    monkeypatch.setattr(analytic, "_block", spy)
    blocked = analytic_ik(paper, T)
    assert sizes == [4, 4, 3]
    assert torch.equal(blocked.q, whole.q) and torch.equal(blocked.within_limits, whole.within_limits)


def test_tool_with_float32_targets(paper):
    """The tool transform is cast to the target's dtype (the robot's buffers are float64)."""
    from dataclasses import replace

    from dhlearn.config import ToolConfig
    from dhlearn.robot import Robot

    robot = Robot(replace(paper.config, tool=ToolConfig(xyz=(0.01, -0.02, 0.12), rpy=(0.1, 0.2, -0.3))))
    _, T = _targets(robot, 50, seed=4)
    sol = analytic_ik(robot, T.float())
    assert sol.q.dtype == torch.float32 and bool(sol.within_limits.any(-1).all())
    ok = sol.within_limits
    err = (robot.fk(sol.q.double()) - T.unsqueeze(1))[ok].abs().max()
    assert float(err) < ANALYTIC_TOL_F32


# ----------------------------------------------------------------------------- structure check


@pytest.mark.parametrize("name, j", [("alpha", 0), ("a", 0), ("a", 3), ("a", 4), ("d", 0), ("d", 5)])
def test_structure_bound_is_exclusive(name, j):
    """An entry that should be 0 and is exactly _GEOMETRY_TOL (or -_GEOMETRY_TOL) off is refused;
    every zero entry of a and d is checked (a[3], a[4] included)."""
    for v in (_GEOMETRY_TOL, -_GEOMETRY_TOL, 0.1):
        with pytest.raises(ValueError, match="differs"):
            paper6r_geometry(_robot(**{name: (j, v)}))
    paper6r_geometry(_robot(**{name: (j, 0.5 * _GEOMETRY_TOL)}))


def test_float32_structure_bound_is_eight_epsilons():
    eps = torch.finfo(torch.float32).eps
    for v, ok in ((7.5 * eps, True), (8.5 * eps, False)):  # both exact in float32
        r = fresh_paper().float()
        with torch.no_grad():
            r.a[0] = v
        assert float(r.a[0]) == v
        if ok:
            paper6r_geometry(r)
        else:
            with pytest.raises(ValueError, match="differs"):
                paper6r_geometry(r)


# ----------------------------------------------------------------------------- reach slacks


def _reach(g: WristGeometry, p) -> list[bool]:
    return wrist_centre_branches(g, torch.tensor(p, dtype=F64).reshape(-1, 3))[2].tolist()


def _geometry(d2: float, a2: float, d4: float) -> WristGeometry:
    return WristGeometry(d2, a2, d4, (0.0,) * 3, (-math.pi,) * 3, (math.pi,) * 3)


def test_shoulder_slack_is_relative_to_d2_squared(paper):
    """Inside the shoulder cylinder by half the slack (relative to d2^2): reachable, and the
    returned branches reproduce the pose; by twice the slack: not."""
    g = WristGeometry.of(paper)
    rows = []
    for shrink in (0.5 * _REACH_SLACK, 2.0 * _REACH_SLACK):
        rho = g.d2 * math.sqrt(1.0 - shrink)
        rows.append([rho * math.cos(0.7), rho * math.sin(0.7), 0.35])
    assert _reach(g, rows) == [True, False]
    T = paper.fk(paper.home.to(F64)).repeat(2, 1, 1)
    T[:, :3, 3] = torch.tensor(rows, dtype=F64)
    sol = analytic_ik(paper, T)
    assert sol.reachable[:, 0].tolist() == [True, False]
    assert _fk_err(paper, sol, T) < ANALYTIC_TOL


def test_on_the_column_axis_of_an_arm_without_shoulder_offset(paper):
    """d2 = 0: the wrist centre on the axis of joint 1 is reachable (any theta1 does)."""
    assert _reach(_geometry(0.0, 0.312, 0.23), [0.0, 0.0, 0.35]) == [True]
    robot = _robot(d=(1, 0.0))
    T = paper.fk(paper.home.to(F64)).clone()
    T[:3, 3] = torch.tensor([0.0, 0.0, 0.35], dtype=F64)
    sol = analytic_ik(robot, T)
    assert bool(sol.reachable.all()) and bool(sol.within_limits.any())
    assert _fk_err(robot, sol, T) < ANALYTIC_TOL


def test_shoulder_slack_bound_is_inclusive():
    """The wrist centre on the axis, d2 chosen so that px^2 + py^2 - d2^2 = -d2^2 equals the
    bound -slack (d2^2 + 1e-300) exactly: reachable; the next d2 (one ulp of d2^2 more): not."""
    def bound(dd: float) -> float:
        return -_REACH_SLACK * (dd + 1e-300)

    d2 = math.sqrt(-bound(0.0))
    for _ in range(10_000):
        if -(d2 * d2) == bound(d2 * d2):
            break
        d2 = math.nextafter(d2, math.inf if -(d2 * d2) > bound(d2 * d2) else 0.0)
    assert -(d2 * d2) == bound(d2 * d2)
    past = d2
    while past * past == d2 * d2:
        past = math.nextafter(past, math.inf)
    assert -(past * past) < bound(past * past)
    assert [_reach(_geometry(v, 0.312, 0.23), [0.0, 0.0, 0.35])[0] for v in (d2, past)] == [True, False]


def test_elbow_slack_bound_is_inclusive():
    """a2 = d4 = 0.5, d2 = 0 (every step exact): the wrist centre at s3 = -(1 + slack) exactly,
    beyond the stretched arm, is reachable; one ulp of p_z^2 further: not."""
    g = _geometry(0.0, 0.5, 0.5)
    assert 1.0 + _REACH_SLACK == 1.0 + 4504 * ULP  # s3 = (0.5 - p_z^2) / 0.5 = -(1 + 4504 ulp)
    pz = math.sqrt(1.0 + 2252 * ULP)
    assert pz * pz == 1.0 + 2252 * ULP
    past = math.nextafter(pz, math.inf)
    assert past * past > pz * pz
    assert _reach(g, [[0.0, 0.0, pz], [0.0, 0.0, past]]) == [True, False]


# ----------------------------------------------------------------------------- theta offsets


def test_theta_offsets_of_every_joint(paper):
    """The joint value is theta - offset on every joint: FK of every reachable branch reproduces
    the target, and the generating configuration is an in-limit branch."""
    robot = _robot(theta_offset=list(OFFSETS))
    q, T = _targets(robot, 200, seed=5)
    sol = analytic_ik(robot, T)
    assert bool(sol.reachable.all())
    assert _fk_err(robot, sol, T) < ANALYTIC_TOL
    d = torch.where(sol.within_limits, wrapped_distance(sol.q, q.unsqueeze(1)), torch.inf)
    assert bool((d.min(-1).values < RECOVER_TOL).all())


def test_theta_offsets_in_the_wrist_centre_ik(paper):
    robot = _robot(theta_offset=list(OFFSETS))
    g = WristGeometry.of(robot)
    assert g == WristGeometry(0.015, 0.312, 0.23, OFFSETS[:3], g.lower, g.upper) and len(g.offset) == 3
    q, T = _targets(robot, 200, seed=6)
    q_b, valid = wrist_centre_ik(robot, T[:, :3, 3])
    full = torch.cat([q_b, q[:, None, 3:].expand(-1, 4, 3)], -1)  # any wrist: the target's
    err = (robot.fk(full)[..., :3, 3] - T[:, None, :3, 3]).abs()[valid]
    assert bool(valid.any(-1).all()) and float(err.max()) < ANALYTIC_TOL
    d = torch.where(valid, wrapped_distance(q_b, q[:, None, :3]), torch.inf)
    assert bool((d.min(-1).values < RECOVER_TOL).all())


# ----------------------------------------------------------------------------- wrist singularity


def test_wrist_exactly_at_the_singularity_threshold_is_solved_as_regular():
    """s5 = _WRIST_SINGULAR exactly is not singular: theta4 comes from (M22, -M02), and the
    branch reproduces the pose to rounding. An arm with dyadic lengths makes branch 0's
    theta1..3 exactly 0 for the wrist centre (a2, d2, -d4), so M = R_0_3^T R has M02 = R02 = 0
    and M22 = R12 = 1e-12 exactly."""
    d2, a2, d4 = 2.0**-6, 0.3125, 0.25
    robot = _robot(d=(1, d2))
    with torch.no_grad():
        robot.a[2], robot.d[3] = a2, d4
    e = _WRIST_SINGULAR
    T = torch.tensor([[1.0, 0.0, 0.0, a2], [0.0, -1.0, e, d2], [0.0, -e, -1.0, -d4], [0.0, 0.0, 0.0, 1.0]], dtype=F64)
    sol = analytic_ik(robot, T)
    assert sol.q[0, :3].tolist() == [0.0, 0.0, 0.0]  # the premise: R_0_3 is exact
    assert bool(sol.reachable.all())
    for b in (0, 1):  # both wrist branches of that arm branch
        err = (robot.fk(sol.q[b]) - T).abs().max()
        assert float(err) < WRIST_EXACT_TOL, (b, float(err))
    assert sol.q.shape == (N_BRANCHES, 6)
