"""The pose task's ``lm_ik`` feature: full-pose batched LM IK of each goal pose, solved once at reset.

The same answer format and choice as the position feature (:mod:`dhlearn.reach.goal_ik`): of
the in-limit answers from ``GOAL_IK_SEEDS`` warm starts (the start first), the one the joints
reach soonest, ``q_ik (B, n + 1)`` = the angles then 1.0 where LM converged (else 0.0 and the
start). Only the target differs: the goal's 4x4 pose, so :func:`dhlearn.ik.lm.solve_lm` matches
the orientation too (to ``GOAL_IK_ROT_TOL``), and the joints at ``q_ik`` put the tool on the goal pose.
"""

from __future__ import annotations

import torch
from torch import Tensor

from dhlearn.reach.goal_ik import GOAL_IK_RESEEDS, GOAL_IK_SEEDS, GOAL_IK_TOL, solve_goal_ik
from dhlearn.reach.pose import unpack_goal

__all__ = ["solve_goal_ik_pose", "goal_pose_matrix", "GOAL_IK_ROT_TOL"]

GOAL_IK_ROT_TOL = 1e-7  # rad: orientation tolerance of the answer (far below the 0.5 deg figure)


def goal_pose_matrix(goal: Tensor) -> Tensor:
    """(B, 12) pose goal -> (B, 4, 4) homogeneous transform, float64."""
    p, R = unpack_goal(goal.detach().to(torch.float64))
    T = torch.zeros((goal.shape[0], 4, 4), dtype=torch.float64)
    T[:, :3, :3] = R
    T[:, :3, 3] = p
    T[:, 3, 3] = 1.0
    return T


def solve_goal_ik_pose(robot, goal: Tensor, q_start: Tensor, generator: torch.Generator | None = None,
                       seeds: int = GOAL_IK_SEEDS, *, reseeds: int = GOAL_IK_RESEEDS, tol: float = GOAL_IK_TOL,
                       rot_tol: float = GOAL_IK_ROT_TOL) -> Tensor:
    """In-limit full-pose IK answer of each goal nearest in travel time from ``q_start``.

    Args:
        robot: a :class:`dhlearn.robot.Robot`.
        goal: (B, 12) goal poses (:func:`dhlearn.reach.pose.pack_goal`); q_start: (B, n) rad.
        generator: CPU generator of the random warm starts (None: a fixed seed).
        seeds, reseeds, tol: as :func:`dhlearn.reach.goal_ik.solve_goal_ik`; rot_tol: orientation
            tolerance (rad). An exported policy records them (``policy.json`` ``goal_ik``).
    Returns:
        (B, n + 1): the answer (rad) and its valid flag, dtype of q_start.
    """
    return solve_goal_ik(robot, goal_pose_matrix(goal), q_start, generator, seeds, reseeds=reseeds, tol=tol,
                         rot_tol=rot_tol)
