"""The batched torch LM (dhlearn/ik/lm.py) on goals whose solution has a joint exactly at a limit.

Free LM steps cross a limit the solution sits on, so such a seed converges just outside it; the
solver measures that distance to the nearer limit going either way round the circle and takes
projected steps from the limit (the C core's rule, csrc/fastkin.c). Before that port, 18-19 of
2,000 such paper6r goals were missed by the torch path while the C core solved them.
"""

from __future__ import annotations

import math

import torch

import dhlearn
from dhlearn.ik.lm import _DUD_MARGIN, _outside
from dhlearn.kinematics import fast

IK_TOL = 1e-5  # m and rad: the tolerance
N_GOALS = 1000
F64 = torch.float64


def _goals_at_a_limit(robot, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """n random in-limit configurations with one random joint set exactly to its lower or upper limit."""
    g = torch.Generator().manual_seed(seed)
    q = robot.random_q(n, g)
    j = torch.randint(0, robot.n_joints, (n,), generator=g)
    lower = torch.rand(n, generator=g, dtype=F64) < 0.5
    q[torch.arange(n), j] = torch.where(lower, robot.lower[j], robot.upper[j])
    return q, robot.fk(q)


def test_distance_outside_is_measured_to_the_nearer_limit():
    lo = torch.tensor([-2.0, -math.pi], dtype=F64)
    hi = torch.tensor([1.0, math.pi], dtype=F64)  # a joint of span 3 rad, and a full circle
    eps = 1e-9
    # just below the lower limit: wrapped to just below lo + 2 pi, outside by eps (not 2 pi - 3)
    qw = torch.tensor([[lo[0] + 2 * math.pi - eps, 0.0], [hi[0] + 1e-3, 0.0], [0.5, 3.0]], dtype=F64)
    over, near = _outside(qw, lo, hi)
    assert abs(float(over[0]) - eps) < 1e-12 and float(near[0, 0]) == float(lo[0])
    assert abs(float(over[1]) - 1e-3) < 1e-12 and float(near[1, 0]) == float(hi[0])
    assert float(over[2]) <= 0 and torch.equal(near[2], qw[2])  # inside: unchanged
    assert float(over[0]) < _DUD_MARGIN  # so that seed is projected, not dropped as a dud


def test_torch_lm_solves_goals_with_a_joint_exactly_at_a_limit():
    robot = dhlearn.load_robot("paper6r")
    q, T = _goals_at_a_limit(robot, N_GOALS, seed=7)
    with fast.disabled():  # the torch path, not the C core
        res = robot.ik(T, pos_tol=IK_TOL, rot_tol=IK_TOL)
    assert bool(res.converged.all()), f"{int((~res.converged).sum())} of {N_GOALS} missed"
    assert bool(robot.within_limits(res.q).all())
    # independent of the solver's own error report: FK of the answers against the goals
    Tq = robot.fk(res.q)
    assert float((Tq[:, :3, 3] - T[:, :3, 3]).norm(dim=-1).max()) <= IK_TOL
    R = Tq[:, :3, :3].transpose(-1, -2) @ T[:, :3, :3]
    angle = torch.arccos(((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    assert float(angle.max()) <= IK_TOL


def test_torch_lm_at_a_limit_position_only_and_float32():
    robot = dhlearn.load_robot("paper6r")
    q, T = _goals_at_a_limit(robot, 200, seed=8)
    with fast.disabled():
        res = robot.ik(T[:, :3, 3], pos_tol=IK_TOL)
        res32 = robot.ik(T.float(), pos_tol=1e-4, rot_tol=1e-4)
    assert bool(res.converged.all()) and bool(robot.within_limits(res.q).all())
    assert float(res32.converged.float().mean()) >= 0.99 and bool(robot.within_limits(res32.q).all())  # in float32 limits
