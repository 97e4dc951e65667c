"""dhlearn/ik/lm.py at the edges the other LM tests leave: the log map ``_rot_log`` against the exact
one (``dhlearn.kinematics.rotation_log``) bit for bit on both sides of its switches (the small-angle
series, the near-pi fallback at c = -0.99, one rotation (3, 3) and batches of rank 1 and 2), the
target checks' counts and tolerances (the number of bad targets for pose and position batches of
several ranks, |R^T R - I| and the last row exactly at ``_ROTATION_TOL`` and one ulp past it), and
the result of a search that ran in another dtype than the target's (the one polish step in the
target's precision: its damping floor, its limit test at the target's rounded limit, taken only if
it lowers the error, and the verdict re-taken with inclusive tolerances).

The cross-dtype result is driven as a unit (``_Search.result`` on a set solution) on a linear stub
arm whose step and error after it are known in closed form, and on the real paper6r arm.

Small and fast: mutation testing runs these once per mutant of dhlearn/ik/lm.py.
"""

from __future__ import annotations

import math

import pytest
import torch

import dhlearn.ik.lm as lm
from dhlearn.ik.lm import (
    _LAMBDA_MIN_F32,
    _LAMBDA_MIN_F64,
    _ROTATION_TOL,
    LMOptions,
    _rot_log,
    _Search,
    check_target,
    solve_lm,
)
from dhlearn.kinematics import rotation_log
from test_mut_lm import POLISHED, near, paper  # noqa: F401 - fixtures

F32, F64 = torch.float32, torch.float64
AXIS = (0.3, -0.5, 0.8)  # a rotation axis with no zero component (normalised below)
C_PI = -0.99  # _rot_log's switch to the exact log map: c = cos(angle) < C_PI
S_SMALL = 1e-7  # its switch to the small-angle series: s = sin(angle) <= S_SMALL
REF_TOL = 1e-12  # rad: the log map against the angle and axis a rotation was built from
# rad: _rot_log runs rotation_log on the near-pi rows alone; on another batch layout atan2 may land
# in a SIMD lane instead of the scalar tail (or back), which can move its last bit
LAYOUT_TOL = 4e-15
STUB_SCALE = 1e-3  # m/rad: the linear stub's tool moves this much per radian of its joint 1
FLOOR = {F32: _LAMBDA_MIN_F32, F64: _LAMBDA_MIN_F64}
DIRECTIONS = ["search_f32-target_f64", "search_f64-target_f32"]
STEP_RTOL = 1e-2  # relative: the stub's error after the polish step against its closed form


# ----------------------------------------------------------------------------- _rot_log

def _rotation(angle: float, axis=AXIS) -> torch.Tensor:
    """(3, 3) rotation by ``angle`` (rad) about ``axis``, in float64."""
    a = torch.tensor(axis, dtype=F64)
    a = a / a.norm()
    K = torch.zeros(3, 3, dtype=F64)
    K[0, 1], K[0, 2], K[1, 2] = -a[2], a[1], -a[0]
    return torch.linalg.matrix_exp(angle * (K - K.T))


def _c_of(R: torch.Tensor) -> float:
    """The cosine _rot_log computes for R (its own rounding)."""
    return float(0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0))


def _rotation_at_c(c_want: float) -> torch.Tensor:
    """A rotation about z whose computed cosine is exactly ``c_want`` (searched ulp by ulp)."""
    c = c_want
    for _ in range(64):
        s = math.sqrt(1.0 - c * c)
        R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
        if _c_of(R) == c_want:
            return R
        c = math.nextafter(c, -math.inf if _c_of(R) > c_want else math.inf)
    raise AssertionError(f"no rotation found with c == {c_want!r}")


def _rotation_at_s(s: float) -> torch.Tensor:
    """A rotation about x whose computed sine |v| is exactly ``s`` (v = (R - R^T)/2 is (s, 0, 0))."""
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, math.sqrt(1.0 - s * s), -s], [0.0, s, math.sqrt(1.0 - s * s)]],
                        dtype=F64)


def _away_from_pi() -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, 3) rotations whose angle is not near pi (c >= C_PI), and their (B,) angles."""
    a_c = math.acos(C_PI)
    angles = [0.0, 1e-9, 5e-8, 9.9e-8, 1.0000001e-7, 0.3, 1.5, 2.5, a_c - 1e-9]
    R = torch.stack([_rotation(a) for a in angles]
                    + [_rotation_at_s(math.nextafter(S_SMALL, 0.0)), _rotation_at_s(math.nextafter(S_SMALL, 1.0)),
                       _rotation_at_c(C_PI)])
    return R, torch.tensor(angles + [math.nextafter(S_SMALL, 0.0), math.nextafter(S_SMALL, 1.0), a_c], dtype=F64)


def _near_pi() -> torch.Tensor:
    """(B, 3, 3) rotations whose angle is near pi (c < C_PI), pi itself included."""
    return torch.stack([_rotation(math.acos(C_PI) + 1e-9), _rotation(math.pi - 1e-3), _rotation(math.pi - 1e-8),
                        _rotation(math.pi), torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64)),
                        _rotation_at_c(math.nextafter(C_PI, -math.inf))])


def test_rot_log_is_the_exact_log_map_bit_for_bit_away_from_pi():
    """Away from pi the cheap formula is rotation_log's own: the same bits, on both sides of the
    small-angle switch (sine one ulp below and above S_SMALL, angles 5e-8 and 9.9e-8 where the
    series' theta^2 / 6 term moves the last bits) and exactly at c == C_PI (still the cheap
    formula); and both are the angle times the axis the rotations were built from."""
    R, angles = _away_from_pi()
    assert _c_of(R[-1]) == C_PI
    w = _rot_log(R)
    assert w.shape == (R.shape[0], 3)
    assert torch.equal(w, rotation_log(R))
    axis = torch.tensor(AXIS, dtype=F64) / torch.tensor(AXIS, dtype=F64).norm()
    ref = angles[:-3, None] * axis
    assert torch.allclose(w[:-3], ref, rtol=0, atol=REF_TOL)
    assert torch.allclose(w[-3:].norm(dim=-1), angles[-3:], rtol=0, atol=REF_TOL)


def test_rot_log_near_pi_is_the_exact_log_map():
    """Near pi (c one ulp below C_PI, pi - 1e-3, pi - 1e-8, pi) the exact log map takes over, for
    the rows that need it only: a batch mixing both kinds is rotation_log (to the last bits of a
    batch layout for the near-pi rows, bit for bit for the others)."""
    near_pi, (away, _) = _near_pi(), _away_from_pi()
    assert all(_c_of(R) < C_PI for R in near_pi)
    R = torch.cat((away[:3], near_pi, away[3:]))
    w, ref = _rot_log(R), rotation_log(R)
    assert torch.allclose(w, ref, rtol=0, atol=LAYOUT_TOL)
    assert torch.equal(w[:3], ref[:3]) and torch.equal(w[3 + len(near_pi):], ref[3 + len(near_pi):])
    # the angles near pi (|w|), and the axis up to its sign at pi
    assert torch.allclose(w[3:5].norm(dim=-1), torch.tensor([math.acos(C_PI) + 1e-9, math.pi - 1e-3], dtype=F64),
                          rtol=0, atol=REF_TOL)


@pytest.mark.parametrize("which", ["small", "moderate", "near_pi", "pi"])
def test_rot_log_of_one_rotation(which):
    """A single (3, 3) rotation -> (3,): the same as rotation_log, near pi included."""
    R = {"small": _rotation(5e-8), "moderate": _rotation(0.7), "near_pi": _rotation(math.pi - 1e-3),
         "pi": _rotation(math.pi)}[which]
    w = _rot_log(R)
    assert w.shape == (3,)
    assert torch.equal(w, rotation_log(R))


def test_rot_log_of_a_rank_two_batch():
    """(2, 3, 3, 3) -> (2, 3, 3), near-pi and other rotations mixed: the same as rotation_log."""
    away, _ = _away_from_pi()
    near_pi = _near_pi()
    R = torch.stack((torch.stack((away[5], near_pi[1], away[2])), torch.stack((near_pi[3], away[7], near_pi[0]))))
    w = _rot_log(R)
    assert w.shape == (2, 3, 3)
    assert torch.equal(w, rotation_log(R))


# ----------------------------------------------------------------------------- check_target

def _pose64() -> torch.Tensor:
    T = torch.eye(4, dtype=F64)
    T[:3, 3] = torch.tensor([0.2, 0.1, 0.3], dtype=F64)
    return T


def _bad_entries(target: torch.Tensor, where: list[tuple]) -> torch.Tensor:
    target = target.clone()
    for k, idx in enumerate(where):
        target[idx] = (math.nan, math.inf, -math.inf)[k % 3]
    return target


@pytest.mark.parametrize(
    "shape, where, count",
    [
        # poses (3, 4, 4): target 0 bad in two rows, target 2 in its last row
        ((3,), [(0, 0, 3), (0, 2, 1), (2, 3, 3)], 2),
        # poses (2, 3, 4, 4): three bad targets, one of them twice
        ((2, 3), [(0, 0, 0, 1), (0, 0, 2, 2), (0, 1, 1, 3), (1, 2, 3, 0)], 3),
        # positions (4, 3): target 0 twice, target 3 once
        ((4,), [(0, 0), (0, 2), (3, 1)], 2),
        # positions (2, 3, 3): three bad targets, one of them twice
        ((2, 3), [(0, 0, 0), (0, 0, 1), (0, 1, 2), (1, 2, 0)], 3),
        # one pose, one position, each bad twice: one target
        ((), [(0, 3), (2, 2)], 1),
        ((), [(0,), (2,)], 1),
    ],
    ids=["poses_3", "poses_2x3", "positions_4", "positions_2x3", "one_pose", "one_position"],
)
def test_the_nan_count_is_the_number_of_bad_targets(shape, where, count):
    """The message counts targets with at least one non-finite entry, not entries or rows."""
    is_pose = len(where[0]) == len(shape) + 2
    one = _pose64() if is_pose else torch.tensor([0.2, 0.1, 0.3], dtype=F64)
    target = _bad_entries(one.expand(shape + one.shape), where)
    with pytest.raises(ValueError, match=rf"^IK target has NaN or infinite entries \({count} target\(s\)\); nothing"):
        check_target(target)


def _rigid_message(count: int) -> str:
    return (r"^IK target poses must be rigid transforms \(orthonormal rotation, det \+1, last row 0 0 0 1\); "
            rf"{count} are not$")


def test_rigidity_exactly_at_the_tolerance_and_one_ulp_past():
    """|R^T R - I| exactly _ROTATION_TOL (an off-diagonal product R[0,0] R[0,1] = 1 * tol, exact) and a
    last row off by exactly _ROTATION_TOL are rigid; one ulp more is not."""
    for off in (_ROTATION_TOL, math.nextafter(_ROTATION_TOL, 1.0)):
        T = _pose64()
        T[0, 1] = off
        RtR = T[:3, :3].T @ T[:3, :3]
        assert float((RtR - torch.eye(3, dtype=F64)).abs().max()) == off  # the exact bound is what is tried
        B = _pose64()
        B[3, 0] = off
        if off == _ROTATION_TOL:
            assert check_target(T) is True and check_target(B) is True
        else:
            for bad in (T, B):
                with pytest.raises(ValueError, match=_rigid_message(1)):
                    check_target(bad)


def test_the_rigidity_count_counts_only_the_bad_poses():
    """One pose of three with a bad last row: 1 is not rigid (each pose's own last row decides)."""
    T = torch.stack([_pose64()] * 3)
    T[1, 3, 2] = 1.1 * _ROTATION_TOL
    with pytest.raises(ValueError, match=_rigid_message(1)):
        check_target(T)
    T = torch.stack([_pose64()] * 6).reshape(2, 3, 4, 4)
    T[0, 2, 3, 0] = -1.1 * _ROTATION_TOL
    T[1, 1, 3, 3] = 1.0 + 1.1 * _ROTATION_TOL
    with pytest.raises(ValueError, match=_rigid_message(2)):
        check_target(T)


# ----------------------------------------------------------------------------- _Search.result across dtypes

class LinearArm:
    """Two revolute joints, limits [lower0, 1.1] and [-1, 1] rad (1.1 rounds up in float32); the tool is
    at (STUB_SCALE * q1, 0, 0) with the identity rotation, in q's dtype: joint 0 moves nothing (its
    step is exactly 0), and for a position goal at x the LM step with damping lam leaves the error
    e * lam / (STUB_SCALE^2 + lam) exactly (the 3x3 system is diagonal)."""

    n_joints = 2

    def __init__(self, lower0: float = -1.1) -> None:
        self.lower = torch.tensor([lower0, -1.0], dtype=F64)
        self.upper = torch.tensor([1.1, 1.0], dtype=F64)

    def fk(self, q: torch.Tensor) -> torch.Tensor:
        T = torch.eye(4, dtype=q.dtype).expand(q.shape[:-1] + (4, 4)).clone()
        T[..., 0, 3] = STUB_SCALE * q[..., 1]
        return T

    def fk_and_jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        J = torch.zeros(q.shape[:-1] + (6, 2), dtype=q.dtype)
        J[..., 0, 1] = STUB_SCALE
        return self.fk(q), J


def _solved_search(robot, q_sol: torch.Tensor, goal: torch.Tensor, is_pose: bool, **opts) -> _Search:
    """A _Search in goal's dtype whose every target is solved at q_sol (the errors left unset:
    result re-measures them when the target's dtype differs)."""
    s = _Search(robot, goal, torch.Size([goal.shape[0]]), is_pose, LMOptions(**opts), None)
    s.solved[:] = True
    s.q_sol[:] = q_sol.to(goal.dtype)
    return s


def _stub_goal(q1: float, e: float, dtype) -> torch.Tensor:
    """(1, 3) position goal e (m) beyond the stub's tool at joint 1 = q1, in dtype."""
    return torch.tensor([[STUB_SCALE * q1 + e, 0.0, 0.0]], dtype=dtype)


@pytest.mark.parametrize("search, out", [(F32, F64), (F64, F32)], ids=DIRECTIONS)
def test_the_cross_dtype_polish_step_uses_the_targets_damping_floor(search, out):
    """A position target in one dtype, solved in the other, 1e-6 m off: the one step in the target's
    precision is damped by the target dtype's floor (1e-6 in float32 halves the step on this arm,
    whose J J^T is 1e-6; 1e-9 in float64 leaves 1e-3 of the error), and it is taken (it lowers the
    error); the outputs are in the target's dtype and the verdict is re-taken."""
    e, q1 = 1e-6, 0.5
    arm = LinearArm()
    q_sol = torch.tensor([[0.0, q1]], dtype=F64)
    target = _stub_goal(q1, e, out)
    res = _solved_search(arm, q_sol, _stub_goal(q1, e, search), False).result(target)
    assert res.q.dtype == res.pos_err.dtype == res.rot_err.dtype == out
    e0 = float(target[0, 0]) - STUB_SCALE * q1
    lam = FLOOR[out] + 0.01 * e0 * e0
    want = e0 * lam / (STUB_SCALE**2 + lam)
    assert float(res.pos_err[0]) == pytest.approx(want, rel=STEP_RTOL), (float(res.pos_err[0]), want)
    assert float(res.q[0, 0]) == 0.0 and bool(res.converged[0])


def test_a_joint_exactly_on_the_float32_limit_is_inside_for_the_polish_step():
    """The search in float64 with joint 0 on its upper limit 1.1; in the float32 target's precision
    that is 1.1 rounded up (above the float64 limit), which is the float32 limit itself: the polish
    step (joint 0 does not move) stays inside the limits and is taken."""
    arm = LinearArm()
    hi32 = arm.upper.to(F32)
    assert float(hi32[0]) > float(arm.upper[0])  # the rounded limit is above the float64 one
    e, q1 = 1e-6, 0.5
    q_sol = torch.tensor([[float(arm.upper[0]), q1]], dtype=F64)
    target = _stub_goal(q1, e, F32)
    res = _solved_search(arm, q_sol, _stub_goal(q1, e, F64), False).result(target)
    assert torch.equal(res.q[0, 0], hi32[0])
    e0 = float(target[0, 0]) - STUB_SCALE * q1
    lam = _LAMBDA_MIN_F32 + 0.01 * e0 * e0
    assert float(res.pos_err[0]) == pytest.approx(e0 * lam / (STUB_SCALE**2 + lam), rel=STEP_RTOL)


@pytest.mark.parametrize("search, out", [(F32, F64), (F64, F32)], ids=DIRECTIONS)
def test_an_exact_solution_is_returned_as_it_is(search, out):
    """The goal exactly at the solution's tool: the polish step is zero, its error no lower, so it is
    not taken, and q comes back bit for bit (taking it would re-wrap joint 0 = 0.9 into the limits,
    which moves it by an ulp: (0.9 - lower) + lower != 0.9 in the target's dtype; for a float32 0.9
    in float64 with a lower limit of -1.3, whose last bit the sum drops)."""
    arm = LinearArm(lower0=-1.3)
    q_out = torch.tensor([[0.9, 0.5]], dtype=search).to(out)  # the search's solution, in the target's dtype
    assert not torch.equal(lm._wrap_into(q_out, arm.lower.to(out)), q_out)  # what taking it would do
    target = arm.fk(q_out)[:, :3, 3]
    res = _solved_search(arm, q_out, target.to(search), False).result(target)
    assert torch.equal(res.q, q_out) and float(res.pos_err[0]) == 0.0 and bool(res.converged[0])


def test_the_cross_dtype_polish_never_leaves_the_limits(paper):
    """float32 targets solved in float64. Target 0's exact solution is 0.01 rad past joint 1's upper
    limit and its solution sits on the limit: the step in float32 (towards the exact solution) would
    lower the error but leave the limits, so it is not taken. Target 1 is an ordinary solution 1e-4
    rad off: its step is taken (its error drops below what the re-measure alone gives)."""
    hi = paper.upper.to(F64)
    q_star = paper.home.to(F64).repeat(2, 1)
    q_star[0, 1] = float(hi[1]) + 0.01
    goal = paper.fk(q_star)
    q_sol = q_star.clone()
    q_sol[0, 1] = float(hi[1])
    q_sol[1] += 1e-4
    target = goal.to(F32)
    res = _solved_search(paper, q_sol, goal, True).result(target)
    plain = _solved_search(paper, q_sol, goal, True, polish=False).result(target)
    assert bool((res.q <= paper.upper.to(F32)).all()) and bool((res.q >= paper.lower.to(F32)).all())
    assert torch.equal(res.q[0], plain.q[0]) and float(res.pos_err[0]) == float(plain.pos_err[0])
    assert float(res.pos_err[1]) < 0.01 * float(plain.pos_err[1])
    assert float(res.rot_err[1]) < 0.01 * float(plain.rot_err[1])


def test_a_float64_pose_target_solved_in_float32_is_polished_to_float64_rounding(paper, near):
    """The search in float32 leaves errors at float32 rounding; the one float64 step on position
    and rotation together takes both to float64 rounding (below POLISHED); without it they stay."""
    qs, goal, q0, lo, hi = near
    shiny = solve_lm(paper, goal, q0=q0, dtype=F32, seed=0)
    plain = solve_lm(paper, goal, q0=q0, dtype=F32, seed=0, polish=False)
    assert shiny.q.dtype == F64 and bool(shiny.converged.all())
    assert float(shiny.pos_err.max()) < POLISHED and float(shiny.rot_err.max()) < POLISHED
    assert float(plain.pos_err.max()) > 10 * POLISHED and float(plain.rot_err.max()) > 10 * POLISHED


def test_the_cross_dtype_verdict_takes_both_tolerances_inclusively(paper, near):
    """A float64 pose target, solved in float32, re-measured in float64 (no polish): converged when
    both errors are exactly the tolerances; not when either tolerance is one ulp tighter."""
    qs, goal, _, lo, hi = near
    q_sol = qs[:1].to(F32)
    q_out = q_sol.to(F64).clamp(paper.lower, paper.upper)
    _, _, _, pe, re, _ = lm._measure(paper, q_out, goal[:1], True, 1.0)
    pt, rt = float(pe[0]), float(re[0])
    assert pt > 0.0 and rt > 0.0  # the float32 rounding of q leaves both errors
    for tols, want in (((pt, rt), True), ((math.nextafter(pt, 0.0), rt), False), ((pt, math.nextafter(rt, 0.0)), False)):
        res = _solved_search(paper, q_sol, goal[:1].to(F32), True, polish=False, pos_tol=tols[0],
                             rot_tol=tols[1]).result(goal[:1])
        assert float(res.pos_err[0]) == pt and float(res.rot_err[0]) == rt
        assert bool(res.converged[0]) is want, tols


@pytest.mark.parametrize("search, out", [(F32, F64), (F64, F32)], ids=DIRECTIONS)
def test_the_cross_dtype_polish_step_takes_the_users_damping_floor(search, out):
    """lambda_min given: the one step in the target's precision is damped by it, as every step of
    the search and its polish are (not by the target dtype's default floor)."""
    e, q1, lam_min = 1e-6, 0.5, 1e-7
    arm = LinearArm()
    q_sol = torch.tensor([[0.0, q1]], dtype=F64)
    target = _stub_goal(q1, e, out)
    res = _solved_search(arm, q_sol, _stub_goal(q1, e, search), False, lambda_min=lam_min).result(target)
    e0 = float(target[0, 0]) - STUB_SCALE * q1
    lam = lam_min + 0.01 * e0 * e0
    want = e0 * lam / (STUB_SCALE**2 + lam)
    assert float(res.pos_err[0]) == pytest.approx(want, rel=STEP_RTOL), (float(res.pos_err[0]), want)
    assert lam_min != FLOOR[out]  # a floor the default would not give
