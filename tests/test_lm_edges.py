"""The LM solver's checks at their edges: target validation (every message, the rigidity
tolerance at and past its bound), the options' lower bounds, the log map it uses against the
exact one, and the promises of the result (converged exactly when both errors are within the
tolerances, q always within the limits, errors re-measured independently) on a batch that
mixes solvable, unreachable and float32 targets.
"""

from __future__ import annotations

import math

import pytest
import torch

import dhlearn
from dhlearn.ik.lm import (
    _ROTATION_TOL,
    LMOptions,
    _errors,
    _rot_log,
    _wrap_into,
    check_target,
    flatten_target,
    solve_lm,
)
from dhlearn.kinematics import pose_error, rotation_log

F64 = torch.float64


@pytest.fixture(scope="module")
def paper():
    return dhlearn.load_robot("paper6r")


def _pose(scale_rot: float = 1.0, bottom: float = 0.0, flip: bool = False) -> torch.Tensor:
    T = torch.eye(4, dtype=F64)
    T[:3, :3] *= scale_rot
    if flip:
        T[2, 2] = -1.0
    T[3, 0] = bottom
    T[:3, 3] = torch.tensor([0.2, 0.1, 0.3], dtype=F64)
    return T


@pytest.mark.parametrize(
    "target, pose_only, err, message",
    [
        ([0.1, 0.2, 0.3], False, TypeError, r"^IK target must be a torch\.Tensor, got list$"),
        (torch.zeros(3, dtype=torch.int32), False, TypeError, r"^IK target must be float32 or float64, got torch\.int32$"),
        (torch.zeros(3, dtype=torch.float16), False, TypeError, r"^IK target must be float32 or float64, got torch\.float16$"),
        (torch.eye(4, dtype=torch.bfloat16), True, TypeError, r"^IK target must be float32 or float64, got torch\.bfloat16$"),
        (torch.zeros(2, 4), False, ValueError,
         r"^IK target must have shape \(\.\.\., 4, 4\) poses or \(\.\.\., 3\) positions, got \(2, 4\)$"),
        (torch.tensor(1.0), False, ValueError, r"positions, got \(\)$"),
        (torch.zeros(3), True, ValueError, r"^IK target must have shape \(\.\.\., 4, 4\) poses, got \(3,\)$"),
        (torch.zeros(3, 4), True, ValueError, r"poses, got \(3, 4\)$"),
        (torch.tensor([0.1, math.nan, 0.0]), False, ValueError,
         r"^IK target has NaN or infinite entries \(1 target\(s\)\); nothing was solved$"),
        (torch.tensor([[0.1, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, -math.inf]]), False, ValueError,
         r"\(2 target\(s\)\)"),
    ],
)
def test_target_errors_name_the_problem(target, pose_only, err, message):
    with pytest.raises(err, match=message):
        check_target(target, pose_only=pose_only)


def test_a_half_precision_target_is_refused_before_any_solve(paper):
    """float16 / bfloat16 targets passed the check before and failed deep inside the LM solve
    (no LU for them); now every solver refuses them up front, naming the dtype."""
    T = paper.fk(paper.home.to(F64)[None])
    for dt in (torch.float16, torch.bfloat16):
        with pytest.raises(TypeError, match=rf"^IK target must be float32 or float64, got {dt}$"):
            solve_lm(paper, T.to(dt))
        with pytest.raises(TypeError, match=rf"^IK target must be float32 or float64, got {dt}$"):
            solve_lm(paper, T.to(dt), dtype=torch.float32)  # the search could run, the result could not


def test_nan_count_of_a_pose_batch():
    T = torch.stack([_pose(), _pose(), _pose()])
    T[0, 0, 3] = math.nan
    T[2, 1, 1] = math.inf
    with pytest.raises(ValueError, match=r"\(2 target\(s\)\)"):
        check_target(T)
    with pytest.raises(ValueError, match=r"\(1 target\(s\)\)"):
        check_target(T[0])


def test_rigidity_tolerance_at_and_past_its_bound():
    """|R^T R - I| and the last row may be off by up to _ROTATION_TOL (float32 targets)."""
    # R scaled by s: R^T R - I = (s^2 - 1) I
    s_in = math.sqrt(1.0 + 0.9 * _ROTATION_TOL)
    s_out = math.sqrt(1.0 + 1.1 * _ROTATION_TOL)
    assert check_target(_pose(s_in)) is True
    assert check_target(_pose(bottom=0.9 * _ROTATION_TOL)) is True
    assert check_target(_pose(bottom=-0.9 * _ROTATION_TOL)) is True
    rigid = r"^IK target poses must be rigid transforms \(orthonormal rotation, det \+1, last row 0 0 0 1\); 1 are not$"
    for bad in (_pose(s_out), _pose(math.sqrt(1.0 - 1.1 * _ROTATION_TOL)), _pose(bottom=1.1 * _ROTATION_TOL),
                _pose(bottom=-1.1 * _ROTATION_TOL), _pose(flip=True)):
        with pytest.raises(ValueError, match=rigid):
            check_target(bad)
    T = torch.stack([_pose(), _pose(flip=True), _pose(s_out), _pose()])
    with pytest.raises(ValueError, match=r"; 2 are not$"):
        check_target(T)
    # last row: its 1 counts as well
    T = _pose()
    T[3, 3] = 1.0 + 1.1 * _ROTATION_TOL
    with pytest.raises(ValueError, match=rigid):
        check_target(T)


def test_poses_and_positions_are_told_apart():
    assert check_target(torch.zeros(3)) is False
    assert check_target(torch.zeros(2, 5, 3)) is False
    assert check_target(_pose()) is True
    assert check_target(torch.stack([_pose()] * 3).reshape(3, 1, 4, 4).float()) is True
    is_pose, batch, goal = flatten_target(torch.stack([_pose()] * 6).reshape(2, 3, 4, 4).requires_grad_(True), F64)
    assert is_pose and batch == (2, 3) and goal.shape == (6, 4, 4) and not goal.requires_grad
    is_pose, batch, goal = flatten_target(torch.zeros(2, 3, 3), torch.float32)
    assert not is_pose and batch == (2, 3) and goal.shape == (6, 3) and goal.dtype == torch.float32


def test_wrap_into_gives_the_representative_in_lo_lo_plus_two_pi():
    lo = torch.tensor([-1.0, 0.5], dtype=F64)
    q = torch.tensor([[-1.0, 0.5], [-1.0 + 2 * math.pi, 0.5 - 2 * math.pi], [5.0, 10.0]], dtype=F64)
    w = _wrap_into(q, lo)
    assert bool(((w >= lo) & (w < lo + 2 * math.pi)).all())
    assert torch.allclose(w[0], lo) and torch.allclose(w[1], lo, atol=1e-15)
    assert torch.allclose(torch.remainder(w - q, 2 * math.pi).min(torch.remainder(q - w, 2 * math.pi)),
                          torch.zeros_like(q), atol=1e-12)


def test_solver_log_map_equals_the_exact_one_everywhere():
    g = torch.Generator().manual_seed(0)
    axis = torch.randn(400, 3, generator=g, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angles = torch.cat([torch.tensor([0.0, 1e-12, 1e-9, 5e-8, 1e-7, 2e-7], dtype=F64),
                        torch.linspace(1e-3, math.pi - 1e-9, 394, dtype=F64)])
    w = axis * angles[:, None]
    K = torch.zeros(400, 3, 3, dtype=F64)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    R = torch.linalg.matrix_exp(K - K.transpose(-1, -2))
    got = _rot_log(R)
    assert torch.allclose(got, rotation_log(R), rtol=0, atol=1e-9)
    assert torch.allclose(got, w, rtol=0, atol=1e-7)
    # tiny angles: the series, not twice it
    assert torch.allclose(got[:6], w[:6], rtol=0, atol=1e-15)


def test_errors_of_poses_and_positions(paper):
    q = paper.random_q(5, torch.Generator().manual_seed(1)).to(F64)
    T = paper.fk(q)
    G = paper.fk(paper.random_q(5, torch.Generator().manual_seed(2)).to(F64))
    dp, dw = _errors(T, G, True)
    dp_ref, dw_ref = pose_error(T, G)
    assert torch.allclose(dp, dp_ref, atol=1e-15) and torch.allclose(dw, dw_ref, atol=1e-9)
    dp, none = _errors(T, G[:, :3, 3], False)
    assert none is None and torch.allclose(dp, G[:, :3, 3] - T[:, :3, 3], atol=0)


@pytest.mark.parametrize("field", ["max_seeds", "max_iter", "initial_seeds"])
def test_options_lower_bounds(field):
    LMOptions(**{field: 1})
    with pytest.raises(ValueError, match=r"^max_seeds, max_iter and initial_seeds must be >= 1$"):
        LMOptions(**{field: 0})
    assert LMOptions().damping_floor(torch.float64) == 1e-9
    assert LMOptions().damping_floor(torch.float32) == 1e-6
    assert LMOptions(lambda_min=3e-5).damping_floor(torch.float64) == 3e-5


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_result_promises_on_a_mixed_batch(paper, dtype):
    """converged == (pos_err <= pos_tol) & (rot_err <= rot_tol), exactly; q within the limits;
    errors are those of the returned q, measured independently; unreachable targets not converged."""
    q = paper.random_q(12, torch.Generator().manual_seed(3)).to(F64)
    T = paper.fk(q).clone()
    T[3, :3, 3] = torch.tensor([0.0, 0.0, 0.9], dtype=F64)  # beyond reach straight up
    T[7, :3, 3] = torch.tensor([0.7, 0.0, 0.0], dtype=F64)  # beyond reach sideways
    tol = 1e-5
    res = solve_lm(paper, T.to(dtype), pos_tol=tol, rot_tol=tol, seed=0, max_seeds=8)
    assert res.q.dtype == dtype and res.q.shape == (12, 6)
    assert torch.equal(res.converged, (res.pos_err <= tol) & (res.rot_err <= tol))
    assert not bool(res.converged[3]) and not bool(res.converged[7])
    assert int(res.converged.sum()) >= 9
    assert bool(paper.within_limits(res.q.to(F64)).all())
    dp, dw = pose_error(paper.fk(res.q.to(F64)), T)
    slack = 1e-9 if dtype == torch.float64 else 1e-5
    assert torch.allclose(res.pos_err.to(F64), dp.norm(dim=-1), rtol=0, atol=slack)
    assert torch.allclose(res.rot_err.to(F64), dw.norm(dim=-1), rtol=0, atol=slack)
    assert float(res.pos_err[3]) > 0.1  # the closest in-limit configuration is still far
    assert bool((res.seeds >= 1).all()) and bool((res.seeds <= 8).all()) and bool((res.iterations >= 0).all())


def test_positions_only_ignore_rotation(paper):
    q = paper.random_q(6, torch.Generator().manual_seed(4)).to(F64)
    p = paper.fk(q)[:, :3, 3]
    res = solve_lm(paper, p, pos_tol=1e-6, seed=0)
    assert bool(res.converged.all()) and bool((res.rot_err == 0).all())
    assert bool((res.pos_err <= 1e-6).all())
    assert torch.allclose(paper.fk(res.q)[:, :3, 3], p, atol=1e-6)
