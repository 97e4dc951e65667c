"""The monotone projected LM (``_refine``) at its edges: the tolerances as inclusive bounds (at the
measured error, and one ulp below it), targets that are done stay exactly where they are, the error
never rises and q never leaves the limits, the rotation is corrected over several steps, and the
convergence rate of LM near a solution (a bound on iterations, measured with float64 references).

Small and fast: mutation testing runs these once per mutant of dhlearn/ik/lm.py.
"""

from __future__ import annotations

import math

import pytest
import torch

import dhlearn
from dhlearn.ik.lm import _LAMBDA_MIN_F64, _errors, _refine

F64 = torch.float64
# LM from ~0.15 rad off a solution reaches 1e-10 m / rad in 10 iterations on these four targets
# (measured: quadratic convergence once the damping has dropped); 2 more allowed for rounding
NEAR_ITERS = 12
TIGHT = 1e-10  # m, rad: a tolerance only a converged LM reaches
POLISHED = 1e-9  # m, rad: errors after the polish step from within the default 1e-5


@pytest.fixture(scope="module")
def paper():
    return dhlearn.load_robot("paper6r")


@pytest.fixture(scope="module")
def near(paper):
    """Four in-limit solutions, their poses, and starts ~0.15 rad from them (in the limits)."""
    lo, hi = paper.lower.to(F64), paper.upper.to(F64)
    g = torch.Generator().manual_seed(5)
    qs = paper.random_q(4, g).to(F64)
    q0 = (qs + 0.15 * (torch.rand(qs.shape, generator=g, dtype=F64) - 0.5)).clamp(lo, hi)
    return qs, paper.fk(qs), q0, lo, hi


def _run(robot, q0, goal, lo, hi, pos_tol, rot_tol, iters, is_pose=True):
    steps: list[int] = []
    q, pe, re, conv = _refine(robot, q0, goal, is_pose, 1.0, lo, hi, pos_tol, rot_tol, iters, _LAMBDA_MIN_F64, steps)
    return q, pe, re, conv, steps[0]


def _measured(robot, q, goal, is_pose=True):
    dp, dw = _errors(robot.fk(q), goal, is_pose)
    pe = torch.linalg.vector_norm(dp, dim=-1)
    re = torch.linalg.vector_norm(dw, dim=-1) if dw is not None else torch.zeros_like(pe)
    return pe, re


def test_refine_converges_near_a_solution_within_the_iteration_bound(paper, near):
    qs, goal, q0, lo, hi = near
    q, pe, re, conv, k = _run(paper, q0, goal, lo, hi, TIGHT, TIGHT, 30)
    assert bool(conv.all()) and k <= NEAR_ITERS, k
    assert bool((pe <= TIGHT).all()) and bool((re <= TIGHT).all())
    # the errors it reports are the errors of the q it returns
    pe_m, re_m = _measured(paper, q, goal)
    assert torch.allclose(pe, pe_m, rtol=0, atol=1e-15) and torch.allclose(re, re_m, rtol=0, atol=1e-15)
    assert torch.allclose(q, qs, rtol=0, atol=1e-8)


def test_refine_corrects_a_rotation_error_alone(paper, near):
    """Same position, the goal turned 0.12 rad about a tilted axis: only the rotation rows move q."""
    qs, goal, _, lo, hi = near
    w = torch.tensor([0.1, -0.06, 0.03], dtype=F64)
    K = torch.tensor([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], dtype=F64)
    turned = goal.clone()
    turned[:, :3, :3] = torch.linalg.matrix_exp(K) @ goal[:, :3, :3]
    q, pe, re, conv, k = _run(paper, qs, turned, lo, hi, TIGHT, TIGHT, 30)
    assert bool(conv.all()), (pe, re)
    assert k > 1  # one step does not do it: the later steps must still see the rotation error


def test_tolerances_are_inclusive_bounds(paper, near):
    """Errors exactly at the tolerances: done before any step, q returned as given, converged.
    One ulp tighter (either tolerance): not done, so at least one step is tried."""
    qs, goal, _, lo, hi = near
    shifted = goal.clone()
    shifted[:, :3, 3] += torch.tensor([2e-6, -1e-6, 1e-6], dtype=F64)
    shifted[:, :3, :3] = shifted[:, :3, :3] @ torch.linalg.matrix_exp(
        torch.tensor([[0.0, -3e-6, 0.0], [3e-6, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=F64))
    pe0, re0 = _measured(paper, qs, shifted)
    pt, rt = float(pe0.max()), float(re0.max())
    q, pe, re, conv, k = _run(paper, qs, shifted, lo, hi, pt, rt, 5)
    assert k == 0 and torch.equal(q, qs) and bool(conv.all())
    assert torch.equal(pe, pe0) and torch.equal(re, re0)
    for tols in ((math.nextafter(pt, 0.0), rt), (pt, math.nextafter(rt, 0.0))):
        q, pe, re, conv, k = _run(paper, qs, shifted, lo, hi, *tols, 5)
        assert k >= 1, tols
        # converged means within both tolerances, at every outcome
        assert torch.equal(conv, (pe <= tols[0]) & (re <= tols[1]))
    # with no iterations allowed, the verdict is still taken at the tolerances
    q, pe, re, conv, k = _run(paper, qs, shifted, lo, hi, pt, rt, 0)
    assert k == 0 and bool(conv.all())


def test_targets_that_are_done_stay_exactly_where_they_are(paper, near):
    """Rows converge at different iterations; a row that is done is never stepped again: its
    result after k iterations is the same bits for every larger k."""
    _, goal, q0, lo, hi = near
    runs = [_run(paper, q0, goal, lo, hi, TIGHT, TIGHT, k) for k in range(1, NEAR_ITERS + 1)]
    first = [None] * 4
    for k, (q, pe, re, conv, _) in enumerate(runs):
        for b in range(4):
            if bool(conv[b]) and first[b] is None:
                first[b] = k
    assert all(f is not None for f in first) and len(set(first)) > 1, first  # really at different times
    for b, f in enumerate(first):
        for q, pe, re, conv, _ in runs[f:]:
            assert torch.equal(q[b], runs[f][0][b]) and torch.equal(pe[b], runs[f][1][b]), b


def test_error_never_rises_and_q_stays_within_the_limits(paper):
    """A goal beyond reach straight up and poses of configurations past a limit: the weighted
    error after k iterations is non-increasing in k, and q is always inside [lo, hi]."""
    lo, hi = paper.lower.to(F64), paper.upper.to(F64)
    past = paper.home.to(F64).repeat(3, 1)
    past[0, 1] = float(hi[1]) + 0.4  # shoulder past its upper limit
    past[1, 4] = float(lo[4]) - 0.3  # wrist past its lower limit
    goal = paper.fk(past).clone()
    goal[2, :3, 3] = torch.tensor([0.0, 0.0, 2.0], dtype=F64)  # beyond reach straight up
    q0 = paper.home.to(F64).repeat(3, 1)
    prev = None
    for k in range(0, 9):
        q, pe, re, conv, _ = _run(paper, q0, goal, lo, hi, TIGHT, TIGHT, k)
        assert bool((q >= lo).all()) and bool((q <= hi).all()), k
        assert not bool(conv.any())
        E = pe * pe + re * re
        if prev is not None:
            assert bool((E <= prev).all()), (k, E, prev)
        prev = E
    assert bool((E < _measured(paper, q0, goal)[0] ** 2 + _measured(paper, q0, goal)[1] ** 2).all())


def test_positions_only(paper, near):
    qs, goal, q0, lo, hi = near
    q, pe, re, conv, k = _run(paper, q0, goal[:, :3, 3].contiguous(), lo, hi, TIGHT, 0.0, 30, is_pose=False)
    assert bool(conv.all()) and bool((re == 0).all()) and k <= NEAR_ITERS
    assert torch.allclose(paper.fk(q)[:, :3, 3], goal[:, :3, 3], rtol=0, atol=TIGHT)


def test_polish_takes_solutions_from_the_tolerance_to_rounding(paper, near):
    """With polish the errors of solved targets drop far below the tolerance (one Gauss-Newton
    step from within 1e-5); without it they sit between rounding and the tolerance; q in limits."""
    from dhlearn.ik.lm import DEFAULT_POS_TOL, DEFAULT_ROT_TOL, solve_lm

    qs, goal, q0, lo, hi = near
    plain = solve_lm(paper, goal, q0=q0, polish=False, seed=0)
    shiny = solve_lm(paper, goal, q0=q0, polish=True, seed=0)
    assert bool(plain.converged.all()) and bool(shiny.converged.all())
    assert bool((plain.pos_err <= DEFAULT_POS_TOL).all()) and bool((plain.rot_err <= DEFAULT_ROT_TOL).all())
    assert bool((shiny.pos_err <= plain.pos_err).all()) and bool((shiny.rot_err <= plain.rot_err).all())
    # one Gauss-Newton step from an error e <= 1e-5 leaves ~ curvature * e^2 (measured <= 1.4e-11 here)
    assert float(shiny.pos_err.max()) < POLISHED and float(shiny.rot_err.max()) < POLISHED
    assert float(plain.pos_err.max()) > 10 * POLISHED  # without it: not there (the test could fail)
    # the errors reported are those of the q returned
    pe, re = _measured(paper, shiny.q, goal)
    assert torch.allclose(pe, shiny.pos_err, rtol=0, atol=1e-15) and torch.allclose(re, shiny.rot_err, rtol=0, atol=1e-15)
    assert bool(paper.within_limits(shiny.q).all())


@pytest.mark.parametrize("polish", [False, True])
def test_a_float32_target_solved_in_float64_is_remeasured_in_float32(paper, near, polish):
    """The search in float64, the result in the target's float32: errors and the verdict re-taken
    in float32 (converged exactly when both re-measured errors are within the tolerances)."""
    from dhlearn.ik.lm import solve_lm

    qs, goal, q0, lo, hi = near
    T32 = goal.float()
    res = solve_lm(paper, T32, q0=q0, dtype=F64, seed=0, polish=polish, pos_tol=1e-4, rot_tol=1e-4)
    assert res.q.dtype == res.pos_err.dtype == res.rot_err.dtype == torch.float32
    pe, re = _measured(paper, res.q, T32)
    assert torch.allclose(res.pos_err, pe, rtol=0, atol=1e-7) and torch.allclose(res.rot_err, re, rtol=0, atol=1e-7)
    assert torch.equal(res.converged, (res.pos_err <= 1e-4) & (res.rot_err <= 1e-4))
    assert bool(res.converged.all())
    assert bool((res.q >= paper.lower.float()).all()) and bool((res.q <= paper.upper.float()).all())


def test_iterations_count_every_search_iteration(paper, near, monkeypatch):
    """One target, one seed, no re-seeding: the reported iterations are the search iterations run
    (counted by wrapping _Search.iterate), not the last one's."""
    import dhlearn.ik.lm as lm

    qs, goal, q0, lo, hi = near
    calls = []
    real = lm._Search.iterate
    monkeypatch.setattr(lm._Search, "iterate", lambda self: calls.append(1) or real(self))
    res = lm.solve_lm(paper, goal[:1], q0=q0[:1], max_seeds=1, seed=0)
    assert bool(res.converged[0]) and len(calls) > 1
    assert int(res.iterations[0]) == len(calls) and int(res.seeds[0]) == 1


def test_the_search_takes_its_tolerances_as_inclusive_bounds(paper, near):
    """A warm start whose errors are exactly the tolerances is a solution at the first iteration
    (no step, no re-seed, no fallback); one ulp tighter in either, it is not: the seed has to step
    (a seed this close gets up to 3 x max_iter iterations) before it is accepted."""
    from dhlearn.ik.lm import solve_lm

    qs, goal, _, lo, hi = near
    shifted = goal[:1].clone()
    shifted[:, :3, 3] += torch.tensor([2e-6, -1e-6, 1e-6], dtype=F64)
    shifted[:, :3, :3] = shifted[:, :3, :3] @ torch.linalg.matrix_exp(
        torch.tensor([[0.0, -3e-6, 0.0], [3e-6, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=F64))
    T, _ = paper.fk_and_jacobian(qs[:1])  # the search measures with the one-pass FK
    dp, dw = _errors(T, shifted, True)
    pt, rt = float(dp.norm(dim=-1)), float(dw.norm(dim=-1))
    kw = dict(q0=qs[:1], max_seeds=1, max_iter=1, refine_iters=0, polish=False, seed=0)
    res = solve_lm(paper, shifted, pos_tol=pt, rot_tol=rt, **kw)
    assert bool(res.converged[0]) and int(res.iterations[0]) == 1 and int(res.seeds[0]) == 1
    assert float(res.pos_err[0]) == pt and float(res.rot_err[0]) == rt
    for tols in ((math.nextafter(pt, 0.0), rt), (pt, math.nextafter(rt, 0.0))):
        res = solve_lm(paper, shifted, pos_tol=tols[0], rot_tol=tols[1], **kw)
        assert int(res.iterations[0]) > 1, tols
        assert bool(res.converged[0]) == (float(res.pos_err[0]) <= tols[0] and float(res.rot_err[0]) <= tols[1])


def test_polish_never_takes_a_step_out_of_the_limits(paper):
    """Target 0's exact solution is 0.01 rad past joint 1's upper limit and its solution sits on the
    limit: the polish step (towards the exact solution) would lower both errors but leave the limits,
    so it is not taken. Target 1 is an ordinary solution a little off: its polish is taken."""
    from dhlearn.ik.lm import LMOptions, _Search

    hi = paper.upper.to(F64)
    q_star = paper.home.to(F64).repeat(2, 1)
    q_star[0, 1] = float(hi[1]) + 0.01
    goal = paper.fk(q_star)
    q_sol = q_star.clone()
    q_sol[0, 1] = float(hi[1])  # on the limit
    q_sol[1] += 1e-4  # near its (in-limit) solution
    s = _Search(paper, goal, torch.Size([2]), True, LMOptions(), None)
    pe0, re0 = _measured(paper, q_sol, goal)
    s.solved[:] = True
    s.q_sol[:] = q_sol
    s.pe_sol[:], s.re_sol[:] = pe0, re0
    s.polish()
    assert torch.equal(s.q_sol[0], q_sol[0]) and float(s.pe_sol[0]) == float(pe0[0])
    assert bool((s.q_sol <= hi).all()) and bool((s.q_sol >= paper.lower.to(F64)).all())
    assert not torch.equal(s.q_sol[1], q_sol[1]) and float(s.pe_sol[1]) < float(pe0[1])
