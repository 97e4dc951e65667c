"""The lm_ik feature's IK answer (dhlearn/reach/goal_ik.py) at its edges, fast.

- ``_nearest_turn``: whole turns only, the in-limit candidate nearest the start, a candidate exactly
  on a limit allowed and one step past it refused, two turns away still found, a tie to the lower
  turn, a nearer turn taken when nearer by a single ulp;
- ``solve_goal_ik``'s choice, through a stub solver whose answers are set by the test: the
  converged answer soonest reached (max over joints of |dq| / v_max, not |dq|), non-converged
  answers never taken, a goal with none gets the start and flag 0; what it asks of LM (the warm
  starts: q_start first, then in-limit draws; one seed each, the last GOAL_IK_RESEEDS; the
  tolerance; no fallback refinement; rot_tol only when given); each goal timed by its own joints;
- the random draws: exactly the given generator's (or one seeded GOAL_IK_RNG_SEED), in a fixed
  order, uniform over the whole box of the limits;
- the real solver on a few goals: in-limit answers on the goal, in q_start's dtype.
"""

from __future__ import annotations

import math

import pytest
import torch

import dhlearn
import dhlearn.reach.goal_ik as goal_ik
from dhlearn.ik.result import IKResult
from dhlearn.reach.goal_ik import (GOAL_IK_RESEEDS, GOAL_IK_RNG_SEED, GOAL_IK_SEEDS, GOAL_IK_TOL, _nearest_turn,
                                  solve_goal_ik)

F64 = torch.float64
TWO_PI = 2 * math.pi
POS_TOL = 10 * GOAL_IK_TOL  # m: FK of the answer vs the goal (test_lm_ik's)


@pytest.fixture(scope="module")
def paper():
    return dhlearn.load_robot("paper6r")


def test_nearest_turn_picks_the_in_limit_turn_nearest_the_start():
    lo = torch.tensor([-6.5, -1.0, -3.0], dtype=F64)
    hi = torch.tensor([6.5, 1.0, 3.0], dtype=F64)
    q = torch.tensor([[-6.2, 0.5, 0.1], [0.3, -0.5, 2.9]], dtype=F64)
    q0 = torch.tensor([[6.4, 0.4, 0.0], [6.3, 0.9, -3.0]], dtype=F64)
    got = _nearest_turn(q, q0, lo, hi)
    # joint 0: -6.2 + 2 turns = 6.366 is in the limits and nearest 6.4; row 1: 0.3 + 1 turn = 6.583 is
    # past 6.5, so 0.3 stays; joints whose other turns leave the limits keep their value
    want = torch.tensor([[-6.2 + 2 * TWO_PI, 0.5, 0.1], [0.3, -0.5, 2.9]], dtype=F64)
    assert torch.allclose(got, want, rtol=0, atol=1e-15)
    # whole turns only: the same angle modulo 2 pi
    assert torch.allclose(torch.remainder(got - q + math.pi, TWO_PI) - math.pi, torch.zeros_like(q), atol=1e-12)


def test_nearest_turn_allows_a_candidate_exactly_on_a_limit_and_refuses_one_step_past():
    q = torch.tensor([[0.5]], dtype=F64)
    lo = torch.tensor([-7.0], dtype=F64)
    q0 = torch.tensor([[6.9]], dtype=F64)
    on = (q + TWO_PI).clone()  # the one-turn candidate, as _nearest_turn computes it
    assert torch.equal(_nearest_turn(q, q0, lo, on[0]), on)
    past = torch.nextafter(on[0], torch.tensor(-10.0, dtype=F64))  # the limit one ulp below the candidate
    assert torch.equal(_nearest_turn(q, q0, lo, past), q)
    # and at the lower limit
    q0 = torch.tensor([[-6.9]], dtype=F64)
    low = (q - TWO_PI).clone()
    hi = torch.tensor([7.0], dtype=F64)
    assert torch.equal(_nearest_turn(q, q0, low[0], hi), low)
    assert torch.equal(_nearest_turn(q, q0, torch.nextafter(low[0], torch.tensor(10.0, dtype=F64)), hi), q)


class _Stub:
    """solve_lm stand-in: call i returns answers[i] (B, n) with converged[i] (B,); records its calls."""

    def __init__(self, answers, converged):
        self.answers, self.converged, self.calls = answers, converged, []

    def __call__(self, robot, g, **kw):
        i = len(self.calls)
        self.calls.append(dict(g=g.clone(), **kw))
        q = self.answers[min(i, len(self.answers) - 1)]
        conv = self.converged[min(i, len(self.converged) - 1)]
        z = torch.zeros(q.shape[0], dtype=q.dtype)
        return IKResult(q=q.clone(), converged=conv.clone(), pos_err=z, rot_err=z,
                        iterations=torch.zeros(q.shape[0], dtype=torch.long),
                        seeds=torch.ones(q.shape[0], dtype=torch.long))


def test_the_converged_answer_reached_soonest_is_kept(paper, monkeypatch):
    """Times are max_j |dq_j| / v_j (paper6r: shoulder and elbow 1.5 rad/s, wrist 2.0-2.5): an
    answer that moves a fast wrist joint further can still be sooner than one that moves a slow
    shoulder joint less."""
    n = paper.n_joints
    v = paper.velocity_limit.to(F64)
    q_start = paper.home.to(F64).repeat(3, 1)
    # goal 0: answer A moves j1 (v 1.5) by 0.3 -> 0.2 s; answer B moves j6 (v 2.5) by 0.45 -> 0.18 s: B.
    # goal 1: the nearest answer (C) has not converged: the converged D is kept.
    # goal 2: nothing converges: the start and flag 0.
    A, B, C, D = (q_start.clone() for _ in range(4))
    A[0, 0] += 0.3
    B[0, 5] += 0.45
    C[1, 1] += 0.01
    D[1, 1] += 0.2
    for X in (A, B, C, D):
        X[2] += 0.05
    t = lambda dq: float((dq.abs() / v).amax())  # noqa: E731
    assert t(B[0] - q_start[0]) < t(A[0] - q_start[0]) and float((B[0] - q_start[0]).abs().max()) > 0.3
    # later calls: goal 0's mirror image of B (j6 by -0.45, the same time): a tie is no improvement
    Bm = q_start.clone()
    Bm[0, 5] -= 0.45
    answers = [A, B, C, D] + [Bm] * (GOAL_IK_SEEDS - 4)
    converged = [torch.tensor(c) for c in ([True, False, False], [True, False, False], [False, False, False],
                                           [False, True, False])] + [torch.tensor([True, False, False])] * (GOAL_IK_SEEDS - 4)
    stub = _Stub(answers, converged)
    monkeypatch.setattr(goal_ik, "solve_lm", stub)
    goal = torch.zeros(3, 3, dtype=F64)
    out = solve_goal_ik(paper, goal, q_start, torch.Generator().manual_seed(1))
    assert out.shape == (3, n + 1) and out.dtype == F64
    assert torch.allclose(out[0, :n], B[0], rtol=0, atol=1e-15) and float(out[0, n]) == 1.0
    assert torch.allclose(out[1, :n], D[1], rtol=0, atol=1e-15) and float(out[1, n]) == 1.0
    assert torch.equal(out[2, :n], q_start[2]) and float(out[2, n]) == 0.0
    assert len(stub.calls) == GOAL_IK_SEEDS


def test_what_it_asks_of_lm(paper, monkeypatch):
    n, Bn = paper.n_joints, 4
    q_start = paper.home.to(F64).repeat(Bn, 1)
    stub = _Stub([q_start], [torch.zeros(Bn, dtype=torch.bool)])
    monkeypatch.setattr(goal_ik, "solve_lm", stub)
    goal = torch.full((Bn, 3), 0.1, dtype=torch.float32, requires_grad=True)
    out = solve_goal_ik(paper, goal, q_start.float(), torch.Generator().manual_seed(2), seeds=5)
    assert out.dtype == torch.float32 and torch.equal(out[:, :n], q_start.float()) and bool((out[:, n] == 0).all())
    assert len(stub.calls) == 5
    lo, hi = paper.lower.to(F64), paper.upper.to(F64)
    for i, c in enumerate(stub.calls):
        assert c["g"].dtype == F64 and torch.equal(c["g"], goal.detach().double()) and not c["g"].requires_grad
        assert c["pos_tol"] == GOAL_IK_TOL and c["refine_iters"] == 0
        assert c["max_seeds"] == (GOAL_IK_RESEEDS if i == 4 else 1)
        assert isinstance(c["seed"], int) and 0 <= c["seed"] < 2**31 - 1
        q0 = c["q0"]
        assert q0.shape == (Bn, n) and q0.dtype == F64
        if i == 0:
            assert torch.equal(q0, q_start.float().double())  # q_start as given (float32 here)
        else:  # uniform in-limit draws, different each time
            assert bool(((q0 >= lo) & (q0 <= hi)).all()) and not torch.equal(q0, stub.calls[i - 1]["q0"])
    # the seeds come from the generator: the same generator seed, the same calls
    stub2 = _Stub([q_start], [torch.zeros(Bn, dtype=torch.bool)])
    monkeypatch.setattr(goal_ik, "solve_lm", stub2)
    solve_goal_ik(paper, goal, q_start.float(), torch.Generator().manual_seed(2), seeds=5)
    assert [c["seed"] for c in stub2.calls] == [c["seed"] for c in stub.calls]
    assert all(torch.equal(a["q0"], b["q0"]) for a, b in zip(stub.calls, stub2.calls))
    # no generator: one seeded with GOAL_IK_RNG_SEED (what a deploy host reproduces)
    stub3, stub4 = (_Stub([q_start], [torch.zeros(Bn, dtype=torch.bool)]) for _ in range(2))
    monkeypatch.setattr(goal_ik, "solve_lm", stub3)
    solve_goal_ik(paper, goal, q_start, None)
    monkeypatch.setattr(goal_ik, "solve_lm", stub4)
    solve_goal_ik(paper, goal, q_start, torch.Generator().manual_seed(GOAL_IK_RNG_SEED))
    assert len(stub3.calls) == GOAL_IK_SEEDS
    assert [c["seed"] for c in stub3.calls] == [c["seed"] for c in stub4.calls]
    assert all(torch.equal(a["q0"], b["q0"]) for a, b in zip(stub3.calls, stub4.calls))
    # the re-seeds of the last start and the tolerance are handed on as given
    stub5 = _Stub([q_start], [torch.zeros(Bn, dtype=torch.bool)])
    monkeypatch.setattr(goal_ik, "solve_lm", stub5)
    solve_goal_ik(paper, goal, q_start, None, seeds=3, reseeds=7, tol=3e-6)
    assert [c["max_seeds"] for c in stub5.calls] == [1, 1, 7] and all(c["pos_tol"] == 3e-6 for c in stub5.calls)


def test_real_answers_are_in_limit_solutions_of_the_goal(paper):
    g = torch.Generator().manual_seed(3)
    lo, hi = paper.lower.to(F64), paper.upper.to(F64)
    q_goal = lo + torch.rand(4, 6, generator=g, dtype=F64) * (hi - lo)
    q_start = lo + torch.rand(4, 6, generator=g, dtype=F64) * (hi - lo)
    goal = paper.fk_position(q_goal)
    out = solve_goal_ik(paper, goal, q_start.float(), torch.Generator().manual_seed(0), seeds=2)
    assert out.dtype == torch.float32 and bool((out[:, 6] == 1.0).all())
    ans = solve_goal_ik(paper, goal, q_start, torch.Generator().manual_seed(0), seeds=2)
    q = ans[:, :6]
    assert float((paper.fk_position(q) - goal).norm(dim=-1).max()) < POS_TOL
    assert bool(((q >= lo) & (q <= hi)).all())


def test_a_tie_goes_to_the_lower_turn():
    """Exactly half a turn from the start, two turns are equally near: the lower one is taken (the
    first of equal distances), whichever side LM's own answer is on."""
    lo, hi = torch.tensor([-7.0], dtype=F64), torch.tensor([7.0], dtype=F64)
    q = torch.zeros(1, 1, dtype=F64)
    pi = torch.tensor([[math.pi]], dtype=F64)
    # candidates 0 and 2 pi are both pi from q0 = pi (exactly: 2 pi is twice the float pi)
    assert float((TWO_PI - pi).abs()) == float(pi.abs())
    assert torch.equal(_nearest_turn(q, pi, lo, hi), q)  # LM's own, the lower of the two
    assert torch.equal(_nearest_turn(q, -pi, lo, hi), q - TWO_PI)  # -2 pi, below LM's own


def test_the_nearest_turn_wins_by_a_single_ulp():
    """The distances are compared as they are: a candidate nearer by one ulp is taken, even where
    adding 1 rad to both would round them equal (no offset on in-limit candidates)."""
    lo, hi = torch.tensor([-7.0], dtype=F64), torch.tensor([7.0], dtype=F64)
    q = torch.zeros(1, 1, dtype=F64)
    q0 = torch.tensor([[math.pi]], dtype=F64)
    up = torch.tensor(10.0, dtype=F64)
    for _ in range(4):  # a start a few ulp past pi: 2 pi is nearer than 0, by a few ulp
        q0 = torch.nextafter(q0, up)
        d_own, d_turn = float(q0 - 0.0), float(TWO_PI - q0)
        if d_turn < d_own and d_own + 1.0 == d_turn + 1.0:
            break
    assert d_turn < d_own and d_own + 1.0 == d_turn + 1.0, "no start found where +1 rad rounds the distances equal"
    assert torch.equal(_nearest_turn(q, q0, lo, hi), q + TWO_PI)


def _draws(gen, B, n, lo, hi, seeds, calls):
    """The warm starts and LM seeds solve_goal_ik should draw from ``gen``, in its order: the
    seeds - 1 uniform float64 (B, n) fields in the limits, then one LM seed in [0, 2**31 - 1) per call."""
    starts = [lo + torch.rand((B, n), generator=gen, dtype=F64) * (hi - lo) for _ in range(seeds - 1)]
    return starts, [int(torch.randint(0, 2**31 - 1, (1,), generator=gen)) for _ in range(calls)]


def test_the_random_starts_and_lm_seeds_are_the_given_generators_draws(paper, monkeypatch):
    """What a deploy host reproduces: from a generator seeded s (or none: GOAL_IK_RNG_SEED) the
    starts and LM's seeds are exactly these draws, and the given generator is the one advanced."""
    n, Bn, seeds = paper.n_joints, 3, 4
    lo, hi = paper.lower.to(F64), paper.upper.to(F64)
    q_start = paper.home.to(F64).repeat(Bn, 1)
    goal = torch.zeros(Bn, 3, dtype=F64)
    for seed, given in ((7, True), (GOAL_IK_RNG_SEED, False)):
        stub = _Stub([q_start], [torch.zeros(Bn, dtype=torch.bool)])
        monkeypatch.setattr(goal_ik, "solve_lm", stub)
        gen = torch.Generator().manual_seed(seed)
        solve_goal_ik(paper, goal, q_start, gen if given else None, seeds=seeds)
        ref = torch.Generator().manual_seed(seed)
        starts, lm_seeds = _draws(ref, Bn, n, lo, hi, seeds, seeds)
        assert [c["seed"] for c in stub.calls] == lm_seeds
        assert all(torch.equal(c["q0"], s) for c, s in zip(stub.calls[1:], starts, strict=True))
        if given:  # the caller's generator was used: it is exactly as far on as the reference
            assert torch.equal(torch.rand(4, generator=gen), torch.rand(4, generator=ref))
    # a different generator seed gives different draws (the generator is not ignored)
    assert lm_seeds != _draws(torch.Generator().manual_seed(7), Bn, n, lo, hi, seeds, seeds)[1]


def test_the_random_starts_span_the_limits(paper, monkeypatch):
    """Uniform over the whole box of the limits: over 2000 draws every joint comes within 2 % of
    the range of both its limits (a uniform draw misses one such band with probability
    0.98**2000 < 3e-18)."""
    Bn = 2000
    lo, hi = paper.lower.to(F64), paper.upper.to(F64)
    q_start = paper.home.to(F64).repeat(Bn, 1)
    stub = _Stub([q_start], [torch.zeros(Bn, dtype=torch.bool)])
    monkeypatch.setattr(goal_ik, "solve_lm", stub)
    solve_goal_ik(paper, torch.zeros(Bn, 3, dtype=F64), q_start, torch.Generator().manual_seed(5), seeds=2)
    q0 = stub.calls[1]["q0"]
    assert bool(((q0 >= lo) & (q0 <= hi)).all())
    assert bool((q0.amin(0) < lo + 0.02 * (hi - lo)).all()) and bool((q0.amax(0) > hi - 0.02 * (hi - lo)).all())


def test_rot_tol_reaches_lm_only_when_given(paper, monkeypatch):
    Bn = 2
    q_start = paper.home.to(F64).repeat(Bn, 1)
    for rot_tol, want in ((None, {}), (0.0125, {"rot_tol": 0.0125})):
        stub = _Stub([q_start], [torch.zeros(Bn, dtype=torch.bool)])
        monkeypatch.setattr(goal_ik, "solve_lm", stub)
        solve_goal_ik(paper, torch.zeros(Bn, 3, dtype=F64), q_start, None, seeds=2, rot_tol=rot_tol)
        for c in stub.calls:
            rest = {k: v for k, v in c.items() if k not in ("g", "q0", "max_seeds", "pos_tol", "refine_iters", "seed")}
            assert rest == want


def test_each_goal_is_timed_by_its_own_joints(paper, monkeypatch):
    """t is the max over a goal's own joints, not over the batch: goal 0's far answers must not
    decide goal 1's choice."""
    n = paper.n_joints
    v = paper.velocity_limit.to(F64)
    q_start = paper.home.to(F64).repeat(2, 1)
    first, second = q_start.clone(), q_start.clone()
    first[0, 0] += 1.0 * v[0]  # goal 0: 1.0 s, then 0.5 s: the second
    second[0, 0] += 0.5 * v[0]
    first[1, 1] += 0.1 * v[1]  # goal 1: 0.1 s, then 0.2 s: the first
    second[1, 1] += 0.2 * v[1]
    ok = torch.ones(2, dtype=torch.bool)
    stub = _Stub([first, second], [ok, ok])
    monkeypatch.setattr(goal_ik, "solve_lm", stub)
    out = solve_goal_ik(paper, torch.zeros(2, 3, dtype=F64), q_start, None, seeds=2)
    assert torch.equal(out[0, :n], second[0]) and torch.equal(out[1, :n], first[1])
    assert torch.equal(out[:, n], torch.ones(2, dtype=F64))
