"""IK: the closed form of the paper's arm (an oracle, checked against the paper's own FK),
the batched LM solver on two arms (modified and standard DH), bad input, the generic
autograd solver, and the ``dhlearn ik`` command. Budget: about 15 s on 2 shared cores."""

import json
import math

import numpy as np
import pytest
import torch

import dhlearn
from dhlearn.cli import main
from dhlearn.ik import N_BRANCHES, analytic_ik, solve_gradient, solve_lm
from dhlearn.kinematics import make_pose, pose_error
from paper_closed_form import paper_fk

ANALYTIC_TOL = 1e-10  # every entry of T, float64: each closed-form branch reproduces its target
ANALYTIC_TOL_F32 = 1e-4  # the same in float32
RECOVER_TOL = 1e-8  # rad: the configuration a target was made from is one of the branches
# rad: the same on the shoulder-singular cylinder, where theta1 follows sqrt(r^2 - d2^2): one
# rounding (1e-16 m) of the target's position moves it by up to sqrt(2 d2 1e-16) / d2 ~ 1e-7 rad
SINGULAR_RECOVER_TOL = 1e-7
POS_TOL = 1e-5  # m, the solver's tolerance (TRAC-IK's)
ROT_TOL = 1e-5  # rad
MIN_SUCCESS = 0.99  # of random reachable goals (the benchmark measures >= 99.9 % on 10,000)
N_GOALS = 300


@pytest.fixture(scope="module")
def paper():
    return dhlearn.load_robot("paper6r")


@pytest.fixture(scope="module")
def ur5():
    return dhlearn.load_robot("ur5")


def goals(robot, n=N_GOALS, seed=0, dtype=torch.float64):
    q = robot.random_q(n, torch.Generator().manual_seed(seed))
    return q, robot.fk(q).to(dtype)


def verified(robot, q, T_goal):
    """Independent check of returned q: FK in float64 and the log-map error."""
    dp, dw = pose_error(robot.fk(q.double()), T_goal.double())
    return dp.norm(dim=-1), dw.norm(dim=-1)


# ----------------------------------------------------------------------------- analytic


def test_analytic_branches_reproduce_targets_f64(paper):
    q, T = goals(paper, 2000, seed=1)
    sol = analytic_ik(paper, T)
    assert sol.q.shape == (2000, N_BRANCHES, 6)
    assert bool(sol.reachable.all())
    # the paper's own closed-form FK (independent of the DH module) of every branch
    Tb = paper_fk(sol.q.reshape(-1, 6).numpy()).reshape(2000, N_BRANCHES, 4, 4)
    assert np.abs(Tb - T.unsqueeze(1).numpy()).max() < ANALYTIC_TOL
    # the configuration each target came from is one of its in-limit branches
    d = (sol.q - q.unsqueeze(1)).abs().amax(-1)
    d = torch.where(sol.within_limits, d, torch.inf)
    assert bool((d.min(-1).values < RECOVER_TOL).all())


def test_analytic_limit_flags_are_exact(paper):
    _, T = goals(paper, 500, seed=2)
    sol = analytic_ik(paper, T)
    inside = paper.within_limits(sol.q)
    assert torch.equal(inside, sol.within_limits)
    # a flagged-out branch has no 2 pi shift that fits: every shift of some joint is outside
    lo, hi = paper.lower, paper.upper
    out_q = sol.q[~sol.within_limits]
    shifts = torch.tensor([-2 * math.pi, 0.0, 2 * math.pi], dtype=torch.float64)
    fits = ((out_q.unsqueeze(-1) + shifts >= lo.unsqueeze(-1)) & (out_q.unsqueeze(-1) + shifts <= hi.unsqueeze(-1))).any(-1)
    assert not bool(fits.all(-1).any())


def test_wrist_centre_ik_places_the_wrist_and_flags_limits_exactly(paper):
    """The 4 arm branches (joints 1..3), checked with the paper's own FK: each valid branch puts
    the wrist centre on the target whatever the wrist joints are (each branch is valid for some
    goals, so every formula is exercised), the generating configuration is one of the valid
    branches, and ``valid`` is exactly "inside the limits of joints 1..3"."""
    from dhlearn.ik import wrist_centre_ik

    q, T = goals(paper, 1000, seed=5)
    p = T[:, :3, 3]
    q_b, valid = wrist_centre_ik(paper, p)
    assert q_b.shape == (1000, 4, 3) and valid.shape == (1000, 4) and bool(torch.isfinite(q_b).all())
    full = torch.cat([q_b, q[:, None, 3:].expand(-1, 4, 3)], -1)  # any wrist: use the target's
    Tb = paper_fk(full.reshape(-1, 6).numpy()).reshape(1000, 4, 4, 4)
    assert bool((valid.sum(0) > 50).all())
    assert np.abs(Tb[..., :3, 3] - p.unsqueeze(1).numpy())[valid.numpy()].max() < ANALYTIC_TOL
    d = (q_b - q[:, None, :3]).abs().amax(-1)
    assert bool((torch.where(valid, d, torch.inf).min(-1).values < RECOVER_TOL).all())
    assert bool(((full >= paper.lower) & (full <= paper.upper)).all())  # out-of-limit branches are clamped
    # valid == "joints 1..3 of that branch fit the limits", as the full-pose closed form (its own
    # limit code) finds for the same arm branch (index 4 s + 2 e + wrist 0)
    arm = analytic_ik(paper, T).q[:, 0::2, :3]
    inside = ((arm >= paper.lower[:3]) & (arm <= paper.upper[:3])).all(-1)
    assert torch.equal(inside, valid)
    # out of reach: no valid branch, but finite angles (the reach policy's feature relies on it)
    far = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    q_far, v_far = wrist_centre_ik(paper, far)
    assert not bool(v_far.any()) and bool(torch.isfinite(q_far).all())
    with pytest.raises(ValueError, match="paper's"):
        wrist_centre_ik(dhlearn.load_robot("ur5"), p)


def test_analytic_near_singular_targets(paper):
    q = paper.random_q(300, torch.Generator().manual_seed(3))
    q[:100, 4] = 0.0  # wrist singular: only theta4 + theta6 defined
    q[100:200, 2] = -math.pi / 2  # elbow fully stretched
    q[200:, 4] = 1e-9
    T = paper.fk(q)
    sol = analytic_ik(paper, T)
    assert bool(sol.reachable.all()) and bool(sol.within_limits.any(-1).all())
    Tb = paper.fk(sol.q)
    assert (Tb - T.unsqueeze(1)).abs().max() < ANALYTIC_TOL


def test_analytic_wrist_centre_on_the_shoulder_cylinder(paper):
    # r = a2 c2 - d4 s23 = 0 puts the wrist centre at p_x^2 + p_y^2 = d2^2 (shoulder singular):
    # the two shoulder branches coincide
    a2, d4 = float(paper.a[2]), float(paper.d[3])
    th2 = -1.2
    th3 = math.pi - math.asin(a2 * math.cos(th2) / d4) - th2 - 2 * math.pi
    q = torch.tensor([0.3, th2, th3, 0.4, 0.9, -0.2], dtype=torch.float64)
    assert bool(paper.within_limits(q))
    T = paper.fk(q)
    assert abs(math.hypot(T[0, 3], T[1, 3]) - float(paper.d[1])) < 1e-15
    sol = analytic_ik(paper, T)
    assert bool(sol.reachable.all()) and bool(sol.within_limits.any())
    assert (paper.fk(sol.q) - T).abs().max() < ANALYTIC_TOL
    assert (sol.q - q).abs().amax(-1).min() < SINGULAR_RECOVER_TOL


def test_analytic_float32(paper):
    _, T = goals(paper, 500, seed=4, dtype=torch.float32)
    sol = analytic_ik(paper, T)
    assert sol.q.dtype == torch.float32
    ok = sol.within_limits
    assert (paper.fk(sol.q.double())[ok] - T.double().unsqueeze(1).expand(-1, 8, 4, 4)[ok]).abs().max() < ANALYTIC_TOL_F32


def test_analytic_unreachable_and_other_arms(paper, ur5):
    T = make_pose(torch.tensor([[2.0, 0, 0], [0.0, 0.0, 0.0]], dtype=torch.float64), torch.zeros(2, 3, dtype=torch.float64))
    sol = analytic_ik(paper, T)
    assert not bool(sol.reachable.any()) and not bool(sol.within_limits.any())
    assert bool(torch.isnan(sol.q).all())
    with pytest.raises(ValueError, match="structure|paper"):
        analytic_ik(ur5, T)


def test_analytic_with_tool_offset(paper):
    from dataclasses import replace

    from dhlearn.config import ToolConfig
    from dhlearn.robot import Robot

    robot = Robot(replace(paper.config, tool=ToolConfig(xyz=(0.01, -0.02, 0.12), rpy=(0.1, 0.2, -0.3))))
    _, T = goals(robot, 300, seed=5)
    sol = analytic_ik(robot, T)
    assert bool(sol.within_limits.any(-1).all())
    assert (robot.fk(sol.q) - T.unsqueeze(1)).abs().max() < ANALYTIC_TOL


# ----------------------------------------------------------------------------- LM


@pytest.mark.parametrize("name", ["paper6r", "ur5"])
def test_lm_random_reachable_goals(name):
    robot = dhlearn.load_robot(name)
    _, T = goals(robot, seed=10)
    res = robot.ik(T, pos_tol=POS_TOL, rot_tol=ROT_TOL)
    assert res.q.shape == (N_GOALS, 6) and res.converged.shape == (N_GOALS,)
    assert bool(robot.within_limits(res.q).all())
    pe, re = verified(robot, res.q, T)
    ok = (pe <= POS_TOL) & (re <= ROT_TOL)
    assert torch.equal(ok, res.converged)
    assert res.success_rate >= MIN_SUCCESS
    # the reported errors are the true ones
    assert torch.allclose(res.pos_err, pe, atol=1e-12) and torch.allclose(res.rot_err, re, atol=1e-9)


def test_lm_position_only(paper, ur5):
    for robot in (paper, ur5):
        _, T = goals(robot, 200, seed=11)
        p = T[:, :3, 3]
        res = solve_lm(robot, p, pos_tol=POS_TOL)
        assert res.success_rate >= MIN_SUCCESS
        assert bool((res.rot_err == 0).all()) and bool(robot.within_limits(res.q).all())
        pe = (robot.fk(res.q)[:, :3, 3] - p).norm(dim=-1)
        assert bool((pe[res.converged] <= POS_TOL).all())


def test_lm_unreachable_returns_best_in_limit_configuration(paper):
    # reach of the stretched arm: sqrt((a2 + d4)^2 + d2^2) from the base axis
    reach = math.hypot(0.312 + 0.230, 0.015)
    far = torch.tensor([[1.0, 0.0, 0.0], [0.0, -0.8, 0.1]], dtype=torch.float64)
    _, T = goals(paper, 20, seed=12)
    near = T[:, :3, 3]
    res = solve_lm(paper, torch.cat([far, near]))
    assert not bool(res.converged[:2].any()) and bool(res.converged[2:].all())
    assert bool(paper.within_limits(res.q).all()) and bool(torch.isfinite(res.q).all())
    best = far.norm(dim=-1) - reach  # closest possible distance
    assert bool((res.pos_err[:2] >= best - 1e-9).all()) and bool((res.pos_err[:2] <= best + 1e-3).all())
    # an unreachable full pose: no exception, honest error
    Tf = make_pose(far, torch.zeros(2, 3, dtype=torch.float64))
    r2 = solve_lm(paper, Tf, max_seeds=8)
    assert not bool(r2.converged.any()) and bool(paper.within_limits(r2.q).all())
    pe, _ = verified(paper, r2.q, Tf)
    assert torch.allclose(r2.pos_err, pe, atol=1e-12)


@pytest.mark.parametrize(
    "bad, err",
    [
        (torch.full((4, 4), math.nan, dtype=torch.float64), ValueError),
        (torch.tensor([0.3, math.inf, 0.0]), ValueError),
        (torch.zeros(3, 4), ValueError),
        (torch.zeros(2, 4, 5), ValueError),
        (torch.zeros(5), ValueError),
        (torch.eye(4) * 2, ValueError),  # not a rigid transform
        (torch.zeros(3, dtype=torch.long), TypeError),
        ([0.3, 0.0, 0.1], TypeError),
    ],
)
def test_bad_targets_raise_clear_errors(paper, bad, err):
    with pytest.raises(err, match="IK target"):
        paper.ik(bad)


def test_nan_in_one_target_of_a_batch_is_rejected(paper):
    _, T = goals(paper, 10, seed=13)
    T[3, 0, 3] = math.nan
    with pytest.raises(ValueError, match="1 target"):
        paper.ik(T)
    with pytest.raises(ValueError, match="q0"):
        paper.ik(T[:2], q0=torch.zeros(5))


def test_lm_deterministic_for_a_seed(paper):
    _, T = goals(paper, 100, seed=14)
    a = solve_lm(paper, T, seed=3)
    b = solve_lm(paper, T, seed=3)
    c = solve_lm(paper, T, seed=4)
    assert torch.equal(a.q, b.q) and torch.equal(a.iterations, b.iterations)
    assert not torch.equal(a.q, c.q)


def test_lm_float32(paper, ur5):
    for robot in (paper, ur5):
        _, T = goals(robot, 200, seed=15, dtype=torch.float32)
        res = robot.ik(T)
        assert res.q.dtype == torch.float32 and res.pos_err.dtype == torch.float32
        assert res.success_rate >= MIN_SUCCESS
        assert bool(robot.within_limits(res.q).all())
        pe, re = verified(robot, res.q, T)
        # float32 rounding of q and of the target adds about 1e-7
        assert bool((pe[res.converged] <= 2 * POS_TOL).all()) and bool((re[res.converged] <= 2 * ROT_TOL).all())
    # float32 arithmetic for float64 targets: errors and convergence are reported in float64
    _, T = goals(paper, 200, seed=15)
    res = paper.ik(T, dtype=torch.float32)
    assert res.q.dtype == torch.float64 and res.success_rate >= MIN_SUCCESS
    pe, re = verified(paper, res.q, T)
    assert torch.equal((pe <= POS_TOL) & (re <= ROT_TOL), res.converged)


def test_lm_warm_start_and_batch_shape(paper):
    q, T = goals(paper, 12, seed=16)
    res = paper.ik(T.reshape(3, 4, 4, 4), q0=q.reshape(3, 4, 6))
    assert res.q.shape == (3, 4, 6) and res.converged.shape == (3, 4)
    assert bool(res.converged.all()) and bool((res.seeds == 1).all())
    assert (res.q.reshape(12, 6) - q).abs().max() < 1e-6
    one = paper.ik(T[0])
    assert one.q.shape == (6,) and one.converged.shape == () and bool(one.converged)


def test_analytic_method_and_fallback(paper):
    q, T = goals(paper, 50, seed=17)
    far = make_pose(torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    res = paper.ik(torch.cat([T, far[None]]), method="analytic", q0=q.mean(0))
    assert bool(res.converged[:50].all()) and not bool(res.converged[50])
    assert bool(paper.within_limits(res.q).all())
    pe, re = verified(paper, res.q[:50], T)
    assert pe.max() < ANALYTIC_TOL and re.max() < ANALYTIC_TOL
    with pytest.raises(ValueError, match="method"):
        paper.ik(T, method="nope")


# ----------------------------------------------------------------------------- autograd solver


def test_gradient_solver_positions_and_custom_objective(ur5):
    _, T = goals(ur5, 8, seed=18)
    p = T[:, :3, 3]
    res = solve_gradient(ur5, p, num_seeds=4, steps=200, lr=0.2, pos_tol=1e-3)
    assert bool(ur5.within_limits(res.q).all())
    assert res.success_rate >= 0.75
    pe = (ur5.fk(res.q)[:, :3, 3] - p).norm(dim=-1)
    assert torch.allclose(pe, res.pos_err, atol=1e-12)

    # any differentiable objective: here the elbow towards a set angle, shoulder pan to a limit
    def objective(q, T, goal):
        return (q[:, 2] - 1.0) ** 2 + (q[:, 0] - 10.0) ** 2

    r2 = solve_gradient(ur5, p[:2], objective=objective, num_seeds=2, steps=150, lr=0.1)
    assert (r2.q[:, 2] - 1.0).abs().max() < 1e-2
    assert (r2.q[:, 0] - ur5.upper[0]).abs().max() < 1e-2  # pulled to the limit, never past it
    assert bool(ur5.within_limits(r2.q).all())


# ----------------------------------------------------------------------------- CLI


def test_cli_ik_pose_all_json(capsys, paper):
    q = paper.home
    T = paper.fk(q)
    from dhlearn.kinematics import matrix_to_rpy

    xyz = [f"{v:.12f}" for v in T[:3, 3].tolist()]
    rpy = [f"{v:.12f}" for v in matrix_to_rpy(T[:3, :3]).tolist()]
    assert main(["ik", "--xyz", *xyz, "--rpy", *rpy, "--all", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["found"] and out["mode"] == "pose"
    sols = out["solutions"]
    assert 1 <= len(sols) <= 8
    assert sols[0]["distance_from_home_rad"] < 1e-9  # home itself, nearest first
    for s in sols:
        assert s["pos_err_m"] < 1e-9 and s["rot_err_rad"] < 1e-9
    assert main(["ik", "--xyz", *xyz, "--rpy", *rpy]) == 0
    assert "solution(s) within the joint limits" in capsys.readouterr().out


def test_cli_ik_position_and_unreachable(capsys):
    assert main(["ik", "--xyz", "0.3", "0.1", "-0.2", "--robot", "ur5"]) == 0
    assert "pos_err=" in capsys.readouterr().out
    assert main(["ik", "--xyz", "3", "0", "0", "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert not out["found"] and out["solutions"][0]["pos_err_m"] > 2.0
