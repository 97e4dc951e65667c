"""The LM search's per-iteration rules (``_Search.iterate`` in dhlearn/ik/lm.py) at their edges.

``_Search`` is driven as a unit on a stub arm whose FK is the same pose for every q (so each slot's
error is set exactly by its goal) and whose Jacobian is zero unless a test asks otherwise (so the
step is exactly 0 and every slot stays where it was put; its distance outside the limits is set by
its angles). The module constants ``_NEAR_E`` and ``_DUD_MARGIN`` are patched to powers of two, so
that the boundary cases land exactly on them: a position error of 2**-7 m gives E == 2**-14 ==
``_NEAR_E``, and an angle 0.125 rad past a limit of 1 rad is outside by exactly ``_DUD_MARGIN``.
Checked: the weighted error E, in-limit slots (on a limit included), the first of equal keys kept,
the iteration budget (max_iter, 3 x max_iter for slow close seeds), the early re-seed of close
seeds far outside the limits, the at-limit rescue's mask, and the tail widening's bounds; and, on
the real paper6r arm, that the at-limit rescue solves a warm start just past a limit with its
first seed.

Small and fast: mutation testing runs these once per mutant of dhlearn/ik/lm.py.
"""

from __future__ import annotations

import math

import pytest
import torch

import dhlearn
import dhlearn.ik.lm as lm
from dhlearn.ik.lm import LMOptions, _Search, solve_lm

F64 = torch.float64
NEAR_E = 2.0**-14  # m^2: patched _NEAR_E, E of a position error of 2**-7 m exactly
DUD_MARGIN = 0.125  # rad: patched _DUD_MARGIN, exactly representable
LIMIT = 1.0  # rad: the stub's joint limits are [-LIMIT, LIMIT]
PE_NEAR = 2.0**-7  # m: E == NEAR_E exactly
PE_CLOSE = 2.0**-8  # m: E == 2**-16 < NEAR_E, still far above the position tolerance
PE_FAR = 1.0  # m: E == 1, far from the goal
E_RTOL = 1e-12  # relative: the rotation log of a z turn equals its angle to a few ulps
PAST = 1e-6  # rad: the real-arm warm start's distance past the limit (converged: < 1e-5 m, rad)


class StubArm:
    """Two revolute joints with limits [-LIMIT, LIMIT]; FK is the identity pose for every q, and the
    Jacobian (P, 6, 2) is ``J`` (zero by default: every step is exactly 0)."""

    n_joints = 2

    def __init__(self, J: torch.Tensor | None = None) -> None:
        self.lower = torch.full((2,), -LIMIT, dtype=F64)
        self.upper = torch.full((2,), LIMIT, dtype=F64)
        self.J = torch.zeros(6, 2, dtype=F64) if J is None else J

    def fk(self, q: torch.Tensor) -> torch.Tensor:
        return torch.eye(4, dtype=F64).expand(q.shape[:-1] + (4, 4)).clone()

    def fk_and_jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # fresh tensors: the step scales the Jacobian's rotation rows in place
        return self.fk(q), self.J.expand(q.shape[:-1] + (6, 2)).clone()


@pytest.fixture(autouse=True)
def exact_constants(monkeypatch):
    monkeypatch.setattr(lm, "_NEAR_E", NEAR_E)
    monkeypatch.setattr(lm, "_DUD_MARGIN", DUD_MARGIN)


def _positions(pe) -> torch.Tensor:
    """(G, 3) position goals at distance pe[g] (m) from the stub's tool (the origin), along x."""
    goal = torch.zeros(len(pe), 3, dtype=F64)
    goal[:, 0] = torch.tensor(pe, dtype=F64)
    return goal


def _search(goal, q0, robot=None, is_pose=False, **opts) -> _Search:
    """A seeded _Search, one slot per target (the warm start q0 (G, 2) rad), max_seeds=1 unless given."""
    opts.setdefault("max_seeds", 1)
    s = _Search(robot or StubArm(), goal, torch.Size([goal.shape[0]]), is_pose, LMOptions(**opts),
                torch.Generator().manual_seed(0))
    s.seed_pool(torch.tensor(q0, dtype=F64))
    return s


def _run_out(s: _Search, most: int) -> int:
    """iterate() until the pool is empty (at most ``most`` calls); the number of calls."""
    calls = 0
    while s.pool_size and calls < most:
        s.iterate()
        calls += 1
    assert s.pool_size == 0, "the pool did not empty"
    return calls


def _spy_at_limit(monkeypatch) -> list[torch.Tensor]:
    """The at_limit masks _Search._try_at_limit is called with (the original still runs)."""
    masks: list[torch.Tensor] = []
    real = _Search._try_at_limit

    def spy(self, at_limit, *args):
        masks.append(at_limit.clone())
        return real(self, at_limit, *args)

    monkeypatch.setattr(_Search, "_try_at_limit", spy)
    return masks


# ---------------------------------------------------------------------------------- the error E
def test_weighted_error_of_a_pose_slot():
    """Goal 0.25 m along x and turned 0.5 rad about z from the tool, rot_weight 3:
    E = 0.25^2 + (3 x 0.5)^2 (the slot is in the limits, so its key s_E is E)."""
    pe, angle, rw = 0.25, 0.5, 3.0
    goal = torch.eye(4, dtype=F64).unsqueeze(0)
    goal[0, 0, 3] = pe
    c, s_ = math.cos(angle), math.sin(angle)
    goal[0, :2, :2] = torch.tensor([[c, -s_], [s_, c]], dtype=F64)
    s = _search(goal, [[0.0, 0.0]], is_pose=True, rot_weight=rw)
    s.iterate()
    want = pe * pe + (rw * angle) ** 2
    assert math.isclose(float(s.s_E[0]), want, rel_tol=E_RTOL), (float(s.s_E[0]), want)


# ------------------------------------------------------------------------------- in the limits
def test_a_slot_exactly_on_a_limit_is_inside(monkeypatch):
    """Target 0 far from its goal with joint 0 exactly on the upper limit: its key is E (finite).
    Target 1 converged there: a solution at once, without the at-limit rescue."""
    s = _search(_positions([PE_FAR, 0.0]), [[LIMIT, 0.0], [LIMIT, -LIMIT]], max_iter=5)
    masks = _spy_at_limit(monkeypatch)
    s.iterate()
    assert s.pool_size == 1 and s.gi.tolist() == [0]  # target 1 solved and left the pool
    assert float(s.s_E[0]) == PE_FAR**2
    assert s.solved.tolist() == [False, True] and s.q_sol[1].tolist() == [LIMIT, -LIMIT]
    assert masks == [], "an on-limit solution went through the at-limit rescue"


def test_the_first_of_equal_keys_is_kept():
    """FK is the same for every q, so the key stays E while the steps move q: s_q is the first point."""
    J = torch.zeros(6, 2, dtype=F64)
    J[0, 0] = 1.0  # x moves with joint 0: the step moves q by about pe along joint 0
    s = _search(_positions([0.25]), [[0.0, 0.0]], robot=StubArm(J), max_iter=10)
    s.iterate()
    q1 = s.q.clone()
    s.iterate()
    assert 0.1 < float(q1[0, 0]) < LIMIT and not torch.equal(s.q, q1)  # q moved, in the limits
    assert float(s.s_E[0]) == 0.25**2
    assert s.s_q[0].tolist() == [0.0, 0.0], s.s_q[0].tolist()


# --------------------------------------------------------------------------- iteration budget
@pytest.mark.parametrize("max_iter", [1, 4])
def test_a_far_seed_gets_exactly_max_iter_iterations(max_iter):
    """E = 1, in the limits, never converged: the seed ends after exactly max_iter iterations."""
    s = _search(_positions([PE_FAR]), [[0.0, 0.0]], max_iter=max_iter)
    for k in range(1, max_iter):
        s.iterate()
        assert s.pool_size == 1 and s.it.tolist() == [k]
    assert _run_out(s, 10 * max_iter) == 1
    assert s.iters_used.tolist() == [max_iter] and s.seeds_used.tolist() == [1]


def test_slow_close_seeds_get_three_times_max_iter():
    """In the limits, not converged: E = 2**-16 < _NEAR_E gets 3 x max_iter iterations;
    E == _NEAR_E exactly is not close (max_iter), nor is E = 1."""
    max_iter = 4
    s = _search(_positions([PE_CLOSE, PE_NEAR, PE_FAR]), [[0.0, 0.0]] * 3, max_iter=max_iter)
    assert float((s.g_slot[1] ** 2).sum()) == NEAR_E  # the boundary case is exact
    _run_out(s, 10 * max_iter)
    assert s.iters_used.tolist() == [3 * max_iter, max_iter, max_iter]
    assert s.solved.tolist() == [False] * 3


# ------------------------------------------------------------------------------ early re-seed
def test_close_seeds_far_outside_the_limits_end_early():
    """After one iteration (max_iter 5), the slots that ended (max_seeds 1: dropped): only a close
    one (E < _NEAR_E) outside by more than _DUD_MARGIN. E == _NEAR_E, or outside by exactly the
    margin, does not end early."""
    just_below = PE_NEAR * (1 - 2.0**-20)  # E just below _NEAR_E
    goal = _positions([PE_CLOSE, PE_NEAR, just_below, PE_CLOSE, PE_CLOSE, PE_FAR])
    q0 = [[LIMIT + 2 * DUD_MARGIN, 0.0],  # close, outside by 2 margins: ends
          [LIMIT + 2 * DUD_MARGIN, 0.0],  # E == _NEAR_E: stays
          [LIMIT + 2 * DUD_MARGIN, 0.0],  # E just below _NEAR_E: ends
          [LIMIT + DUD_MARGIN, 0.0],  # outside by exactly the margin: stays
          [0.0, LIMIT + DUD_MARGIN + 2.0**-20],  # just past the margin: ends
          [LIMIT + 2 * DUD_MARGIN, 0.0]]  # far: stays
    s = _search(goal, q0, max_iter=5)
    over, _ = lm._outside(lm._wrap_into(s.q, s.lo), s.lo, s.hi)
    assert float(over[3]) == DUD_MARGIN and float(over[4]) == DUD_MARGIN + 2.0**-20  # the boundaries are exact
    assert float((s.g_slot[1] ** 2).sum()) == NEAR_E and float((s.g_slot[2] ** 2).sum()) < NEAR_E
    s.iterate()
    assert s.gi.tolist() == [1, 3, 5]
    assert s.it.tolist() == [1, 1, 1]


def test_no_early_reseed_when_it_is_off():
    s = _search(_positions([PE_CLOSE]), [[LIMIT + 2 * DUD_MARGIN, 0.0]], max_iter=5, early_reseed=False)
    s.iterate()
    assert s.pool_size == 1


# --------------------------------------------------------------------------- at-limit rescue
def test_the_at_limit_rescue_takes_exactly_the_converged_slots_just_outside(monkeypatch):
    """The mask the rescue gets: converged and outside by at most _DUD_MARGIN (exactly the margin
    included); not a converged slot inside or on a limit, nor one farther out, nor an unconverged one.
    The rescued slots are solved on the limit; the one farther out is not solved."""
    masks = _spy_at_limit(monkeypatch)
    goal = _positions([0.0, 0.0, 0.0, 0.0, PE_FAR, 0.0])
    q0 = [[0.0, 0.0],  # converged inside
          [LIMIT + DUD_MARGIN, 0.0],  # converged, outside by exactly the margin
          [0.0, -LIMIT - DUD_MARGIN / 2],  # converged, half the margin below the lower limit
          [LIMIT + 2 * DUD_MARGIN, 0.0],  # converged, outside by 2 margins
          [LIMIT + DUD_MARGIN / 2, 0.0],  # not converged, just outside
          [LIMIT, 0.0]]  # converged, on the limit
    s = _search(goal, q0, max_iter=5)
    s.iterate()
    assert len(masks) == 1, "the rescue did not run once"
    assert masks[0].tolist() == [False, True, True, False, False, False]
    assert s.solved.tolist() == [True, True, True, False, False, True]
    assert s.q_sol[1].tolist() == [LIMIT, 0.0] and s.q_sol[2].tolist() == [0.0, -LIMIT]
    assert s.iters_used.tolist() == [1] * 6  # the rescue's refine was done before any step
    assert s.gi.tolist() == [4]  # converged outside (target 3) ended; max_seeds 1: dropped


def test_the_rescue_is_not_called_when_no_slot_needs_it(monkeypatch):
    masks = _spy_at_limit(monkeypatch)
    s = _search(_positions([0.0, PE_FAR]), [[0.0, 0.0], [LIMIT + DUD_MARGIN / 2, 0.0]], max_iter=5)
    s.iterate()
    assert masks == [] and s.solved.tolist() == [True, False]


def test_real_arm_warm_start_just_past_a_limit_is_solved_by_its_first_seed():
    """paper6r: the goal's solution has joint 1 exactly at its upper limit; the warm start is that
    solution with joint 1 PAST rad beyond it (converged by the tolerances, outside the limits).
    The rescue moves it onto the limit: converged, in the limits, with the first seed (without the
    rescue the slot ends and a second seed is drawn)."""
    paper = dhlearn.load_robot("paper6r")
    lo, hi = paper.lower.to(F64), paper.upper.to(F64)
    q_star = paper.home.to(F64).clone().unsqueeze(0)
    q_star[0, 1] = hi[1]
    goal = paper.fk(q_star)
    q0 = q_star.clone()
    q0[0, 1] = hi[1] + PAST
    res = solve_lm(paper, goal, q0=q0, seed=0, max_seeds=2)
    assert bool(res.converged[0]) and int(res.seeds[0]) == 1, (res.converged, res.seeds)
    assert bool(((res.q >= lo) & (res.q <= hi)).all()), res.q
    assert float(res.pos_err[0]) <= lm.DEFAULT_POS_TOL and float(res.rot_err[0]) <= lm.DEFAULT_ROT_TOL
    # independent of the solver's report: FK of its answer against the goal
    assert float((paper.fk(res.q)[0, :3, 3] - goal[0, :3, 3]).norm()) <= lm.DEFAULT_POS_TOL


# ---------------------------------------------------------------------------- the tail widening
def test_a_single_remaining_slot_is_widened_to_max_parallel():
    """One target, one slot, seeds left: the tail gets max_parallel slots of it after one iteration."""
    s = _search(_positions([PE_FAR]), [[0.0, 0.0]], max_iter=5, max_seeds=8, max_parallel=4, tail_pool=16)
    s.iterate()
    assert s.pool_size == 4 and s.gi.tolist() == [0] * 4 and s.seeds_used.tolist() == [4]


def test_a_pool_of_exactly_tail_pool_slots_is_not_widened():
    """tail_pool 4 and 4 slots (three of target 0, one of target 1): not widened. (At one slot fewer
    than tail_pool it would be: target 1 would get a second slot, to tail_pool // 2.)"""
    s = _search(_positions([PE_FAR, PE_FAR]), [[0.0, 0.0]] * 2, max_iter=5, max_seeds=8, max_parallel=4,
                tail_pool=4, initial_seeds=2)
    s.gi = torch.tensor([0, 0, 0, 1])
    s.g_slot = s.goal[s.gi]
    s.seeds_used = torch.tensor([3, 1])
    s.iterate()
    assert s.gi.tolist() == [0, 0, 0, 1] and s.seeds_used.tolist() == [3, 1]
    # the control: one slot of target 0 gone (3 slots < tail_pool 4), target 1 gets its second
    s.gi, s.q, s.it, s.g_slot = s.gi[1:], s.q[1:], s.it[1:], s.g_slot[1:]
    s.s_E, s.s_q = s.s_E[1:], s.s_q[1:]
    s.iterate()
    assert s.gi.tolist() == [0, 0, 1, 1] and s.seeds_used.tolist() == [3, 2]
