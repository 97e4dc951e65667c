"""The IK limit promise tried where it is hardest: solutions that sit exactly on a joint limit.

"IK solutions are always within the limits" (analytic_ik's ``within_limits`` branches,
solve_analytic's result) is checked on configurations with a joint exactly at its lower or
upper limit, within the limit tolerance of it, and one step past it; the limit fit itself at
``limit +- _LIMIT_TOL`` and one ulp beyond; and branch selection (nearest in-limit branch,
never an out-of-limit one, the tolerance as an inclusive bound, the fallback only for misses).
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import dhlearn
from dhlearn.ik.analytic import _LIMIT_TOL, N_BRANCHES, _fit_limits, analytic_ik
from dhlearn.ik.select import solve_analytic
from dhlearn.kinematics import pose_error

F64 = torch.float64
RECOVER_TOL = 1e-8  # rad: the configuration a target came from is one of its branches (test_ik's)
PAST = 1e-7  # rad: "one step past a limit", far beyond the rounding of FK -> IK (~1e-13)


@pytest.fixture(scope="module")
def paper():
    return dhlearn.load_robot("paper6r")


def wrapped_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Max-norm distance of joint vectors modulo 2 pi: (..., n), (..., n) -> (...)."""
    d = torch.remainder(a - b + math.pi, 2 * math.pi) - math.pi
    return d.abs().amax(-1)


def limit_configurations(robot, offset: float = 0.0) -> tuple[torch.Tensor, list[tuple[int, str]]]:
    """Home with one joint moved to its lower / upper limit (+- offset outward): (2n, n)."""
    qs, labels = [], []
    for j in range(robot.n_joints):
        for side, lim, out in (("lower", robot.lower[j], -1.0), ("upper", robot.upper[j], 1.0)):
            q = robot.home.clone().to(F64)
            q[j] = lim + out * offset
            qs.append(q)
            labels.append((j, side))
    return torch.stack(qs), labels


def test_configurations_exactly_on_a_limit_are_found_inside_the_limits(paper):
    q, labels = limit_configurations(paper)
    sol = analytic_ik(paper, paper.fk(q))
    d = wrapped_distance(sol.q, q.unsqueeze(1))  # (2n, 8)
    for i, (j, side) in enumerate(labels):
        match = d[i] < RECOVER_TOL
        assert bool(match.any()), (j, side)
        # the branch that is the configuration itself is inside the limits ...
        assert bool(sol.within_limits[i][match].all()), (j, side)
    # ... and every in-limit branch is exactly inside [lower, upper] (rounding clamped away)
    ok = sol.within_limits
    assert bool(ok.any(-1).all())
    qin = sol.q[ok]
    assert bool(((qin >= paper.lower) & (qin <= paper.upper)).all())
    assert torch.equal(paper.within_limits(sol.q), ok)


def test_solve_analytic_on_a_limit_returns_that_configuration(paper):
    q, labels = limit_configurations(paper)
    res = solve_analytic(paper, paper.fk(q), q0=q, fallback=False)
    assert bool(res.converged.all())
    assert bool(paper.within_limits(res.q).all())
    assert bool((wrapped_distance(res.q, q) < RECOVER_TOL).all())
    assert bool((res.iterations == 0).all()) and bool((res.seeds == 1).all())


def test_configurations_one_step_past_a_limit_are_not_inside(paper):
    """Past the limit by PAST: the branch that reproduces it is out of limits (no 2 pi shift fits,
    except for a joint whose range is a full turn, where the shifted angle is inside)."""
    q, labels = limit_configurations(paper, PAST)
    sol = analytic_ik(paper, paper.fk(q))
    span = paper.upper - paper.lower
    d = wrapped_distance(sol.q, q.unsqueeze(1))
    for i, (j, side) in enumerate(labels):
        match = d[i] < RECOVER_TOL
        assert bool(match.any()), (j, side)
        full_turn = bool(span[j] + PAST >= 2 * math.pi)
        assert bool(sol.within_limits[i][match].all()) == full_turn, (j, side)
    qin = sol.q[sol.within_limits]
    assert bool(((qin >= paper.lower) & (qin <= paper.upper)).all())
    res = solve_analytic(paper, paper.fk(q), q0=q, fallback=False)
    assert bool(paper.within_limits(res.q[res.converged]).all())


@pytest.mark.parametrize("joint", range(6))
def test_fit_limits_at_and_one_ulp_past_the_tolerance(paper, joint):
    lo, hi = float(paper.lower[joint]), float(paper.upper[joint])
    full_turn = hi - lo + 2 * _LIMIT_TOL >= 2 * math.pi
    x = torch.tensor([lo, hi, lo - _LIMIT_TOL, hi + _LIMIT_TOL, lo + 1.0, hi - 1.0], dtype=F64)
    want = torch.tensor([lo, hi, lo, hi, lo + 1.0, hi - 1.0], dtype=F64)
    for keep in (True, False):
        xw, out = _fit_limits(x, 0.0, lo, hi, keep_out_of=keep)
        assert not bool(out.any())
        # inside the tolerance the value is clamped onto the limit, never left past it
        assert bool(((xw >= lo) & (xw <= hi)).all())
        if full_turn:  # both ends are the same angle: either representative
            assert float(wrapped_distance(xw, want)) <= 2 * _LIMIT_TOL
        else:
            assert torch.equal(xw, want)
    if full_turn:
        return  # every angle has a representative inside
    past = torch.tensor([math.nextafter(lo - _LIMIT_TOL, -math.inf), math.nextafter(hi + _LIMIT_TOL, math.inf)],
                        dtype=F64)
    xw, out = _fit_limits(past, 0.0, lo, hi)
    assert out.tolist() == [True, True]
    assert not bool(((xw >= lo) & (xw <= hi)).any())  # kept as it is: outside
    xc, outc = _fit_limits(past, 0.0, lo, hi, keep_out_of=False)
    assert outc.tolist() == [True, True]
    assert bool(((xc >= lo) & (xc <= hi)).all())  # clamped


def test_fit_limits_shifts_by_whole_turns_and_subtracts_the_offset():
    lo, hi = -1.0, 2.0
    x = torch.tensor([0.5, 0.5 + 2 * math.pi, 0.5 - 4 * math.pi, 2.5, -1.5], dtype=F64)
    xw, out = _fit_limits(x, 0.0, lo, hi)
    assert torch.allclose(xw[:3], torch.full((3,), 0.5, dtype=F64), atol=1e-12)
    assert out.tolist() == [False, False, False, True, True]
    # an offset: the joint value is theta - offset
    xo, outo = _fit_limits(torch.tensor([1.3], dtype=F64), 0.8, lo, hi)
    assert torch.allclose(xo, torch.tensor([0.5], dtype=F64), atol=1e-15) and not bool(outo.any())
    # limits as tensors (the wrist-centre path) agree with floats
    xt, outt = _fit_limits(x, torch.zeros(5, dtype=F64), torch.full((5,), lo, dtype=F64),
                           torch.full((5,), hi, dtype=F64), keep_out_of=False)
    xf, outf = _fit_limits(x, 0.0, lo, hi, keep_out_of=False)
    assert torch.equal(xt, xf) and torch.equal(outt, outf)


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_ik_limit_promise_with_joints_snapped_to_limits(paper, data):
    """Random configurations, some joints snapped onto a limit: the configuration is an
    in-limit branch, and every in-limit branch is inside the limits."""
    seed = data.draw(st.integers(0, 2**31 - 1))
    snaps = data.draw(st.lists(st.tuples(st.integers(0, 5), st.sampled_from(["lower", "upper"])), max_size=3))
    q = paper.random_q(1, torch.Generator().manual_seed(seed))[0].to(F64)
    for j, side in snaps:
        q[j] = getattr(paper, side)[j]
    sol = analytic_ik(paper, paper.fk(q))
    if not bool(sol.reachable.any()):  # pragma: no cover - every FK pose is reachable
        pytest.fail("FK pose reported unreachable")
    d = wrapped_distance(sol.q, q)
    match = d < 1e-6  # a snapped wrist may sit near a singularity: looser recovery
    if bool(match.any()):
        assert bool(sol.within_limits[match].any())
    qin = sol.q[sol.within_limits]
    assert bool(((qin >= paper.lower) & (qin <= paper.upper)).all())


# ---------------------------------------------------------------- branch selection


def test_nearest_in_limit_branch_to_q0_is_chosen(paper):
    q = paper.random_q(40, torch.Generator().manual_seed(3)).to(F64)
    T = paper.fk(q)
    sol = analytic_ik(paper, T)
    for b in range(N_BRANCHES):
        ok = sol.within_limits[:, b]
        if not bool(ok.any()):
            continue
        res = solve_analytic(paper, T[ok], q0=sol.q[ok, b], fallback=False)
        assert torch.allclose(res.q, sol.q[ok, b], atol=1e-12, rtol=0)


def test_without_q0_the_branch_nearest_home_is_chosen(paper):
    q = paper.random_q(40, torch.Generator().manual_seed(4)).to(F64)
    T = paper.fk(q)
    sol = analytic_ik(paper, T)
    dist = (sol.q - paper.home).abs().amax(-1)
    dist = torch.where(sol.within_limits, dist, torch.inf)
    want = torch.gather(sol.q, 1, dist.argmin(-1)[:, None, None].expand(-1, 1, 6))[:, 0]
    res = solve_analytic(paper, T, fallback=False)
    assert torch.allclose(res.q, want, atol=1e-12, rtol=0)
    assert torch.allclose(solve_analytic(paper, T, q0=paper.home, fallback=False).q, want, atol=1e-12, rtol=0)


def test_an_out_of_limit_branch_is_never_chosen_however_near(paper):
    q = paper.random_q(200, torch.Generator().manual_seed(5)).to(F64)
    T = paper.fk(q)
    sol = analytic_ik(paper, T)
    rows, cols = (~sol.within_limits & sol.reachable).nonzero(as_tuple=True)
    assert rows.numel() > 0
    rows, cols = rows[:30], cols[:30]
    q0 = sol.q[rows, cols]  # exactly an out-of-limit branch: distance 0
    res = solve_analytic(paper, T[rows], q0=q0, fallback=False)
    assert bool(res.converged.all())
    assert bool(paper.within_limits(res.q).all())
    assert bool((wrapped_distance(res.q, q0) > 1e-6).all())


def test_tolerances_are_inclusive_bounds(paper):
    """converged is ``error <= tol``: at exactly the achieved error it converges, one ulp
    below it does not (without the fallback)."""
    q = paper.random_q(64, torch.Generator().manual_seed(6)).to(F64)
    T = paper.fk(q)
    base = solve_analytic(paper, T, q0=q, fallback=False)
    i = int(torch.argmax(base.pos_err))
    k = int(torch.argmax(base.rot_err))
    # the errors of the same targets solved one at a time (a batch of one rounds differently)
    pe = float(solve_analytic(paper, T[i : i + 1], q0=q[i], fallback=False).pos_err[0])
    re = float(solve_analytic(paper, T[k : k + 1], q0=q[k], fallback=False).rot_err[0])
    assert pe > 0 and re > 0
    loose = 1.0
    at = solve_analytic(paper, T[i : i + 1], q0=q[i], pos_tol=pe, rot_tol=loose, fallback=False)
    below = solve_analytic(paper, T[i : i + 1], q0=q[i], pos_tol=math.nextafter(pe, 0), rot_tol=loose, fallback=False)
    assert at.converged.tolist() == [True] and below.converged.tolist() == [False]
    at = solve_analytic(paper, T[k : k + 1], q0=q[k], pos_tol=loose, rot_tol=re, fallback=False)
    below = solve_analytic(paper, T[k : k + 1], q0=q[k], pos_tol=loose, rot_tol=math.nextafter(re, 0), fallback=False)
    assert at.converged.tolist() == [True] and below.converged.tolist() == [False]
    # the errors reported are the independent log-map errors of the returned q
    dp, dw = pose_error(paper.fk(base.q), T)
    assert torch.allclose(base.pos_err, dp.norm(dim=-1), atol=1e-15, rtol=0)
    assert torch.allclose(base.rot_err, dw.norm(dim=-1), atol=1e-12, rtol=0)


def test_unreachable_targets_without_fallback_return_home_not_converged(paper):
    q = paper.random_q(3, torch.Generator().manual_seed(7)).to(F64)
    T = paper.fk(q)
    T[1, :3, 3] = torch.tensor([0.0, 0.0, 5.0], dtype=F64)  # far beyond reach, straight up
    res = solve_analytic(paper, T, q0=q, fallback=False)
    assert res.converged.tolist() == [True, False, True]
    assert torch.equal(res.q[1], paper.home.to(F64))
    assert res.iterations.tolist() == [0, 0, 0] and res.seeds.tolist() == [1, 1, 1]


def test_fallback_runs_only_for_the_misses(paper):
    q = paper.random_q(4, torch.Generator().manual_seed(8)).to(F64)
    T = paper.fk(q).reshape(2, 2, 4, 4).clone()
    T[0, 1, :3, 3] = torch.tensor([0.0, 0.0, 5.0], dtype=F64)  # unreachable straight up
    res = solve_analytic(paper, T, q0=q.reshape(2, 2, 6), fallback=True, seed=0)
    assert res.q.shape == (2, 2, 6) and res.converged.shape == (2, 2)
    assert res.converged.tolist() == [[True, False], [True, True]]
    assert res.iterations[0, 0] == 0 and res.iterations[0, 1] > 0
    assert res.seeds[0, 0] == 1 and res.seeds[1, 1] == 1
    assert bool(paper.within_limits(res.q).all()) and bool(torch.isfinite(res.q).all())
    # the LM result is what the misses got: its best in-limit try, not home
    assert not torch.equal(res.q[0, 1], paper.home.to(F64))
    assert float(res.pos_err[0, 1]) > 1.0
    # the hits are untouched by the fallback
    nofb = solve_analytic(paper, T, q0=q.reshape(2, 2, 6), fallback=False)
    assert torch.equal(res.q[1], nofb.q[1]) and torch.equal(res.q[0, 0], nofb.q[0, 0])


def test_selection_batch_shapes_and_float32(paper):
    q = paper.random_q(6, torch.Generator().manual_seed(9))
    T = paper.fk(q).reshape(2, 3, 4, 4)
    res = solve_analytic(paper, T.float(), fallback=False)
    assert res.q.shape == (2, 3, 6) and res.q.dtype == torch.float32
    assert res.pos_err.shape == res.rot_err.shape == res.converged.shape == (2, 3)
    assert res.iterations.shape == res.seeds.shape == (2, 3)
    assert bool(res.converged.all())
    one = solve_analytic(paper, T[1, 2], fallback=False)
    assert one.q.shape == (6,) and one.converged.shape == ()


# ---------------------------------------------------------------- the closed form's own guards

import dhlearn.ik.analytic as analytic  # noqa: E402
from dhlearn.ik.analytic import WristGeometry, paper6r_geometry, wrist_centre_branches, wrist_centre_ik  # noqa: E402

ANALYTIC_TOL = 1e-9  # m / rotation entries: FK of a closed-form branch vs its target (float64)


def fresh_paper():
    return dhlearn.load_robot("paper6r")


def test_geometry_is_read_from_the_robot(paper):
    d2, a2, d4, off = paper6r_geometry(paper)
    assert (d2, a2, d4) == (0.015, 0.312, 0.23)  # SPEC's DH table
    assert off == (0.0,) * 6


def test_other_structures_are_refused_with_a_message():
    with pytest.raises(ValueError, match=r"needs the paper's 6R structure \(modified DH, 6 joints\); ur5 is standard "
                                         r"with 6 joints: use robot\.ik \(Levenberg-Marquardt\)"):
        paper6r_geometry(dhlearn.load_robot("ur5"))
    differs = r"needs the paper's DH structure .* paper6r differs: use robot\.ik"
    for name, j, value in (("alpha", 1, 0.0), ("a", 0, 0.1), ("a", 5, 0.1), ("d", 0, 0.1), ("d", 2, 0.1), ("d", 5, 0.1),
                           ("a", 2, 0.0), ("a", 2, -0.312), ("d", 3, 0.0), ("d", 3, -0.23)):
        r = fresh_paper()
        with torch.no_grad():
            getattr(r, name)[j] = value
        with pytest.raises(ValueError, match=differs):
            paper6r_geometry(r)


@pytest.mark.parametrize("name, j", [("alpha", 1), ("alpha", 4), ("a", 1), ("d", 0), ("d", 4)])
def test_structure_tolerance_at_and_past_its_bound(name, j):
    """A DH entry within _GEOMETRY_TOL of the paper's structure is accepted; twice that is not."""
    for delta, ok in ((0.5 * analytic._GEOMETRY_TOL, True), (2.0 * analytic._GEOMETRY_TOL, False)):
        r = fresh_paper()
        with torch.no_grad():
            getattr(r, name)[j] += delta
        if ok:
            paper6r_geometry(r)
        else:
            with pytest.raises(ValueError, match="differs"):
                paper6r_geometry(r)


def test_float32_robot_buffers_are_compared_at_their_precision():
    r = fresh_paper().float()
    assert paper6r_geometry(r)[1] == pytest.approx(0.312, rel=1e-7)


def test_wrist_geometry_refuses_a_joint_spanning_more_than_a_turn():
    r = fresh_paper()
    with torch.no_grad():
        r.lower[0], r.upper[0] = -math.pi, math.pi  # exactly one turn: allowed
    WristGeometry.of(r)
    with torch.no_grad():
        r.lower[1], r.upper[1] = -3.5, 3.5
    with pytest.raises(ValueError, match=r"joint 2 of paper6r spans 7\.000 rad > 2 pi: the wrist-centre IK keeps one"):
        WristGeometry.of(r)


def test_wrist_geometry_row_bounds(paper):
    g = WristGeometry.of(paper)
    assert g.lower == tuple(paper.lower.tolist()[:3]) and g.upper == tuple(paper.upper.tolist()[:3])
    b = g.row_bounds()
    assert b.shape == (3, 8, 1) and b.dtype == F64
    rows = (0, 0, 1, 1, 1, 1, 2, 2)
    assert b[1, :, 0].tolist() == [g.lower[j] for j in rows] and b[2, :, 0].tolist() == [g.upper[j] for j in rows]
    assert g.row_bounds(torch.float32).dtype == torch.float32
    # a WristGeometry stands for its robot
    p = paper.fk(paper.random_q(5, torch.Generator().manual_seed(11)))[:, :3, 3]
    qa, va = wrist_centre_ik(paper, p)
    qb, vb = wrist_centre_ik(g, p)
    assert torch.equal(qa, qb) and torch.equal(va, vb)
    x, out_of, reach = wrist_centre_branches(g, p, b)
    assert x.shape == out_of.shape == (8, 5) and reach.shape == (5,) and bool(reach.all())


def test_blocks_give_the_same_solutions_as_one_pass(paper, monkeypatch):
    q = paper.random_q(11, torch.Generator().manual_seed(12)).to(F64)
    T = paper.fk(q)
    T[4, :3, 3] = torch.tensor([0.0, 0.0, 2.0], dtype=F64)  # one unreachable in the middle block
    whole = analytic_ik(paper, T)
    monkeypatch.setattr(analytic, "_BLOCK", 4)
    blocked = analytic_ik(paper, T)
    assert torch.equal(blocked.reachable, whole.reachable) and torch.equal(blocked.within_limits, whole.within_limits)
    assert torch.allclose(blocked.q, whole.q, equal_nan=True, rtol=0, atol=0)
    assert bool(torch.isnan(whole.q[4]).all()) and not bool(whole.reachable[4].any())
    assert not bool(torch.isnan(whole.q[[0, 1, 2, 3, 5, 6, 7, 8, 9, 10]]).any())


def test_workspace_boundary_at_and_one_step_past(paper):
    """Elbow straight (s3 = -1): the wrist centre on the outer sphere is reachable; pushed out
    by 1e-9 relative along the same direction, it is not."""
    q = paper.home.clone().to(F64)
    q[2] = -math.pi / 2
    T = paper.fk(q)
    sol = analytic_ik(paper, T)
    assert bool(sol.reachable.all()) and bool(sol.within_limits.any())
    assert (paper.fk(sol.q[sol.within_limits]) - T).abs().max() < ANALYTIC_TOL
    # the wrist centre is the tool point for this arm (no tool, spherical wrist)
    T_out = T.clone()
    T_out[:3, 3] *= 1 + 1e-9
    out = analytic_ik(paper, T_out)
    assert not bool(out.reachable.any()) and bool(torch.isnan(out.q).all())


def test_inside_the_shoulder_cylinder_is_unreachable(paper):
    """The wrist centre must keep d2 from the column's axis: on the axis it cannot be reached."""
    T = paper.fk(paper.home.to(F64)).clone()
    T[:3, 3] = torch.tensor([0.0, 0.5 * float(paper.d[1]), 0.3], dtype=F64)
    sol = analytic_ik(paper, T)
    assert not bool(sol.reachable.any())


def test_exactly_singular_wrist_sets_theta4_to_zero(paper):
    q = paper.home.clone().to(F64)
    q[3], q[4], q[5] = 0.7, 0.0, -0.4  # s5 = 0: only theta4 + theta6 is defined
    T = paper.fk(q)
    sol = analytic_ik(paper, T)
    assert bool(sol.reachable.all())
    ok = sol.within_limits
    assert (paper.fk(sol.q[ok]) - T).abs().max() < ANALYTIC_TOL
    wrist0 = sol.q[0::2][ok[0::2]]  # wrist branch 0 (s5 >= 0)
    assert torch.allclose(wrist0[:, 3], torch.zeros_like(wrist0[:, 3]), atol=1e-12)
    match = wrapped_distance(sol.q, q) < RECOVER_TOL
    assert not bool(match.any())  # the original split of theta4 + theta6 cannot be recovered
    assert bool((torch.remainder(sol.q[0::2][:, 3] + sol.q[0::2][:, 5] - 0.3 + math.pi, 2 * math.pi) - math.pi
                 ).abs().min() < 1e-9)


# ---------------------------------------------------------------- solve_analytic's fallback and inputs


def test_solve_analytic_takes_poses_only(paper):
    with pytest.raises(ValueError, match=r"IK target must have shape \(\.\.\., 4, 4\) poses, got \(3,\)"):
        solve_analytic(paper, torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match=r"poses, got \(2, 3\)"):
        solve_analytic(paper, torch.zeros(2, 3, dtype=F64))


def _unreachable_batch(paper, n_miss: int):
    q = paper.random_q(5, torch.Generator().manual_seed(13)).to(F64)
    T = paper.fk(q).clone()
    for i in range(n_miss):
        T[2 * i, :3, 3] = torch.tensor([0.0, 0.0, 5.0 + i], dtype=F64)  # straight up, far beyond reach
    return q, T


def test_fallback_is_on_by_default(paper):
    q, T = _unreachable_batch(paper, 1)
    res = solve_analytic(paper, T, q0=q)
    assert int(res.iterations[0]) > 0 and not bool(res.converged[0])
    assert not torch.equal(res.q[0], paper.home.to(F64))


def test_fallback_with_several_misses(paper):
    q, T = _unreachable_batch(paper, 3)
    res = solve_analytic(paper, T, q0=q, seed=0)
    assert res.converged.tolist() == [False, True, False, True, False]
    assert bool((res.iterations[[0, 2, 4]] > 0).all()) and bool((res.iterations[[1, 3]] == 0).all())
    assert bool(paper.within_limits(res.q).all())


def test_no_lm_call_when_every_target_is_solved(paper, monkeypatch):
    import dhlearn.ik.select as select

    calls = []
    real = select.solve_lm
    monkeypatch.setattr(select, "solve_lm", lambda *a, **k: calls.append(1) or real(*a, **k))
    q = paper.random_q(5, torch.Generator().manual_seed(14)).to(F64)
    res = solve_analytic(paper, paper.fk(q), q0=q)
    assert bool(res.converged.all()) and calls == []
    _, T = _unreachable_batch(paper, 1)
    solve_analytic(paper, T, q0=q)
    assert calls == [1]


def test_fallback_gets_the_tolerances_and_the_solver_settings(paper):
    """A goal 0.5 mm beyond reach: converged with pos_tol = 1 mm (handed to LM), not with the
    default; LM's own settings (max_seeds, max_iter) are handed on too."""
    q = paper.home.clone().to(F64)
    q[2] = -math.pi / 2  # elbow straight: the wrist centre on the workspace boundary
    T = paper.fk(q).clone()
    T[:3, 3] *= 1 + 0.0005 / float(T[:3, 3].norm())
    T = T.unsqueeze(0)
    strict = solve_analytic(paper, T, q0=q, seed=0)
    assert not bool(strict.converged[0]) and float(strict.pos_err[0]) > 1e-4
    loose = solve_analytic(paper, T, q0=q, pos_tol=1e-3, rot_tol=1e-2, seed=0)
    assert bool(loose.converged[0]) and float(loose.pos_err[0]) <= 1e-3 and float(loose.rot_err[0]) <= 1e-2
    few = solve_analytic(paper, T, q0=q, seed=0, max_seeds=1, max_iter=1, refine_iters=1)
    assert int(few.seeds[0]) == 1 and int(few.iterations[0]) <= 2


def test_fallback_gets_the_rotation_tolerance(paper):
    """The rotation tolerance reaches the fallback too: with rot_tol = 0 nothing converges (no
    error is exactly zero), where LM's default tolerance would have accepted the same q."""
    q = paper.home.clone().to(F64)
    q[2] = -math.pi / 2
    T = paper.fk(q).clone()
    T[:3, 3] *= 1 + 0.0005 / float(T[:3, 3].norm())
    res = solve_analytic(paper, T.unsqueeze(0), q0=q, pos_tol=1e-3, rot_tol=0.0, seed=0)
    assert not bool(res.converged[0]) and float(res.rot_err[0]) > 0.0
