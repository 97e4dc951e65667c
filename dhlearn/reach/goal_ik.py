"""The ``lm_ik`` observation feature's IK answer: batched LM IK of each goal, solved once at reset.

Any DH arm (no closed form): :func:`dhlearn.ik.lm.solve_lm` (position-only; its answers are
always within the joint limits) runs from ``GOAL_IK_SEEDS`` warm starts per goal, the start
configuration first and then uniform in-limit draws, and of the converged answers the one the
joints reach soonest, ``max_j |q_ik,j - q_j| / v_max,j``, is kept (as the closed-form feature
picks its branch), each joint taken a whole number of turns from LM's wrapped angle to the
in-limit value nearest the start. A straight joint-space move to an in-limit answer stays in the box of the
limits, so it is reachable without a detour. The goal is fixed for the episode, so the answer is
carried in the task state: ``q_ik (B, n + 1)``, the n angles then 1.0 where a seed converged (else
0.0 and the angles are the start, so the feature's slices are 0).

The answer is the nominal arm's: with per-arm DH randomization in training it is off by the
randomized error, which the ``dls`` slice and the policy correct.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dhlearn.ik.lm import solve_lm

__all__ = ["solve_goal_ik", "GOAL_IK_SEEDS", "GOAL_IK_TOL", "GOAL_IK_RESEEDS", "GOAL_IK_RNG_SEED"]

GOAL_IK_SEEDS = 6  # warm starts per goal (the start + 5 random); each is one LM seed
GOAL_IK_RESEEDS = 32  # random re-seeds of the last warm start
GOAL_IK_TOL = 1e-7  # m: position tolerance of the answer (far below the 1 mm figure)
GOAL_IK_RNG_SEED = 0  # seed of the warm starts when no generator is given (a deploy host's goal-time solve)


def _nearest_turn(q: Tensor, q0: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Each joint of q shifted by a whole number of turns (the tool point does not change) to the
    in-limit value nearest q0: LM wraps its angles, and on arms with +-2 pi limits (UR5) the
    wrapped answer can be a turn away from the start; of two turns equally near (exactly half a
    turn from q0) the lower is taken. (B, n) rad -> (B, n) rad."""
    k = torch.arange(-2, 3, dtype=q.dtype).view(5, 1, 1) * (2 * torch.pi)
    cand = q.unsqueeze(0) + k  # (5, B, n); k = 0 (LM's own, in limits) is always a candidate
    far = (cand - q0).abs() + torch.where((cand >= lo) & (cand <= hi), 0.0, torch.inf)
    return cand.gather(0, far.argmin(0, keepdim=True)).squeeze(0)


def solve_goal_ik(robot, goal: Tensor, q_start: Tensor, generator: torch.Generator | None = None,
                  seeds: int = GOAL_IK_SEEDS, *, reseeds: int = GOAL_IK_RESEEDS, tol: float = GOAL_IK_TOL,
                  rot_tol: float | None = None) -> Tensor:
    """In-limit IK answer of each goal nearest in travel time from ``q_start``.

    Args:
        robot: a :class:`dhlearn.robot.Robot`.
        goal: (B, 3) goal positions (m), or (B, 4, 4) goal poses (full-pose LM;
            :func:`dhlearn.reach.goal_ik_pose.solve_goal_ik_pose`); q_start: (B, n) current joints (rad).
        generator: CPU generator of the random warm starts (None: seeded with ``GOAL_IK_RNG_SEED``).
        seeds: warm starts per goal; ``reseeds``: random re-seeds of the last one;
            ``tol``: position tolerance (m). An exported policy records all three
            (``policy.json`` ``goal_ik``) and the host passes them back here.
        rot_tol: LM's rotation tolerance (rad) for pose goals (None: its default).
    Returns:
        (B, n + 1): the answer (rad) and its valid flag, dtype of q_start.
    """
    B, n = q_start.shape
    gen = generator if generator is not None else torch.Generator().manual_seed(GOAL_IK_RNG_SEED)
    lo = robot.lower.to(torch.float64)
    hi = robot.upper.to(torch.float64)
    v = robot.velocity_limit.to(torch.float64)
    q0 = q_start.detach().to(torch.float64)
    starts = [q0] + [lo + torch.rand((B, n), generator=gen, dtype=torch.float64) * (hi - lo) for _ in range(seeds - 1)]
    g = goal.detach().to(torch.float64)
    extra = {} if rot_tol is None else {"rot_tol": rot_tol}
    best_t = torch.full((B,), torch.inf, dtype=torch.float64)
    best_q = q0.clone()
    with torch.no_grad():
        for i, s in enumerate(starts):  # a few warm starts, each a batched solve over all B goals
            # the last one re-seeds up to GOAL_IK_RESEEDS times, so hard goals still get an answer
            res = solve_lm(robot, g, q0=s, max_seeds=reseeds if i == len(starts) - 1 else 1,
                           pos_tol=tol, refine_iters=0, seed=int(torch.randint(0, 2**31 - 1, (1,), generator=gen)),
                           **extra)
            q = _nearest_turn(res.q, q0, lo, hi)
            t = ((q - q0).abs() / v).amax(-1)
            t = torch.where(res.converged, t, torch.full_like(t, torch.inf))
            better = t < best_t
            best_t = torch.where(better, t, best_t)
            best_q = torch.where(better.unsqueeze(-1), q, best_q)
    ok = torch.isfinite(best_t).to(torch.float64).unsqueeze(-1)
    return torch.cat((best_q, ok), -1).to(q_start.dtype)
