"""Generic gradient IK: autograd through the DH module and a ``torch.optim`` optimiser.

Slower and less precise than :func:`dhlearn.ik.lm.solve_lm`, but it minimises *any*
differentiable objective of the joint angles and the tool pose (a pose error plus a posture
term, a distance to an obstacle, a learned cost, ...). Joint limits hold by construction: the
optimiser moves free variables ``u`` and the angles are ``q = mid + half * sin(u)``, inside
``[lower, upper]`` for every ``u``.

The seeds of all targets are optimised together; with Adam or SGD (per-parameter updates) the
summed loss keeps them independent problems.
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import torch
from torch import Tensor

from dhlearn.ik.lm import DEFAULT_POS_TOL, DEFAULT_ROT_TOL, _errors, flatten_target
from dhlearn.ik.result import IKResult

__all__ = ["solve_gradient", "pose_loss"]

Objective = Callable[[Tensor, Tensor, Tensor], Tensor]


def pose_loss(q: Tensor, T: Tensor, goal: Tensor, rot_weight: float = 1.0) -> Tensor:
    """Default objective: ``|p_goal - p|^2 + rot_weight^2 |log(R_goal R^T)|^2``.

    Args:
        q: (P, n) joint angles (rad), unused here (part of the objective signature).
        T: (P, 4, 4) tool poses.
        goal: (P, 4, 4) target poses or (P, 3) positions (then the rotation term is dropped).
    Returns:
        (P,) loss (m^2).
    """
    dp, dw = _errors(T, goal, goal.ndim == 3)
    loss = (dp * dp).sum(-1)
    if dw is not None:
        loss = loss + (rot_weight * rot_weight) * (dw * dw).sum(-1)
    return loss


def solve_gradient(
    robot,
    target: Tensor,
    *,
    objective: Optional[Objective] = None,
    q0: Optional[Tensor] = None,
    num_seeds: int = 8,
    steps: int = 300,
    lr: float = 0.05,
    optimizer: str = "adam",
    pos_tol: float = DEFAULT_POS_TOL,
    rot_tol: float = DEFAULT_ROT_TOL,
    rot_weight: float = 1.0,
    seed: Optional[int] = 0,
    dtype: Optional[torch.dtype] = None,
) -> IKResult:
    """Minimise an objective over joint angles with autograd and a torch optimiser.

    Args:
        robot: a :class:`~dhlearn.robot.Robot`.
        target: (..., 4, 4) poses or (..., 3) positions (m): the goal passed to the objective
            and the reference for the reported errors and ``converged``.
        objective: ``f(q (P, n), T (P, 4, 4), goal (P, 4, 4) or (P, 3)) -> (P,)`` loss to
            minimise, P = targets x seeds; default :func:`pose_loss`.
        q0: optional warm start (n,) or (..., n), used as the first seed.
        num_seeds: seeds per target (random within the limits).
        steps: optimiser steps; the learning rate decays (cosine) to 1e-4 ``lr``.
        lr: initial learning rate (per unit of ``u``, about rad).
        optimizer: ``"adam"`` or ``"sgd"`` (momentum 0.9).
        pos_tol, rot_tol: tolerances (m, rad) for ``converged``.
        seed: seed of the random initial configurations; None uses torch's global generator.
        dtype: compute dtype (default: the target's).
    Returns:
        :class:`~dhlearn.ik.result.IKResult`: per target the seed with the lowest objective.
    """
    is_pose, batch, goal = flatten_target(target, dtype)
    n = robot.n_joints
    out_dtype, device, cdt = target.dtype, target.device, goal.dtype
    G, S = goal.shape[0], int(num_seeds)
    if S < 1 or steps < 1:
        raise ValueError("num_seeds and steps must be >= 1")
    gen = torch.Generator().manual_seed(int(seed)) if seed is not None else None
    lo = robot.lower.to(dtype=cdt, device=device)
    hi = robot.upper.to(dtype=cdt, device=device)
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    q_init = lo + torch.rand((G, S, n), generator=gen, dtype=torch.float64).to(dtype=cdt, device=device) * (hi - lo)
    if q0 is not None:
        if not isinstance(q0, Tensor) or q0.shape[-1:] != (n,) or not bool(torch.isfinite(q0).all()):
            raise ValueError(f"q0 must be a finite tensor of shape (..., {n})")
        q_init[:, 0] = torch.broadcast_to(q0.detach().to(dtype=cdt, device=device), batch + (n,)).reshape(G, n)
        q_init[:, 0] = torch.minimum(torch.maximum(q_init[:, 0], lo), hi)
    # u = asin((q - mid) / half), kept off +-pi/2 where sin' = 0 would freeze the joint
    ratio = ((q_init - mid) / half.clamp_min(1e-12)).clamp(-0.999, 0.999)
    u = torch.asin(ratio).reshape(G * S, n).requires_grad_(True)
    goal_p = goal.repeat_interleave(S, 0)
    f = objective or (lambda q, T, g: pose_loss(q, T, g, rot_weight))
    if optimizer == "adam":
        opt = torch.optim.Adam([u], lr=lr)
    elif optimizer == "sgd":
        opt = torch.optim.SGD([u], lr=lr, momentum=0.9)
    else:
        raise ValueError(f"optimizer must be 'adam' or 'sgd', got {optimizer!r}")
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=1e-4 * lr)
    with torch.enable_grad():
        for _ in range(steps):
            opt.zero_grad(set_to_none=True)
            q = mid + half * torch.sin(u)
            loss = f(q, robot.fk(q), goal_p)
            if loss.shape != (G * S,):
                raise ValueError(f"objective must return shape ({G * S},), got {tuple(loss.shape)}")
            loss.sum().backward()
            opt.step()
            sched.step()
    with torch.no_grad():
        q = (mid + half * torch.sin(u)).clamp(lo, hi)
        T = robot.fk(q)
        loss = f(q, T, goal_p).reshape(G, S)
        loss = torch.where(torch.isfinite(loss), loss, torch.full_like(loss, math.inf))
        best = loss.argmin(-1)
        pick = torch.arange(G, device=device) * S + best
        qb, Tb = q[pick], T[pick]
        dp, dw = _errors(Tb, goal, is_pose)
        pe = torch.linalg.vector_norm(dp, dim=-1)
        re = torch.linalg.vector_norm(dw, dim=-1) if dw is not None else torch.zeros_like(pe)
        conv = (pe <= pos_tol) & ((re <= rot_tol) if dw is not None else torch.ones_like(pe, dtype=torch.bool))
    return IKResult(
        q=qb.to(out_dtype).reshape(batch + (n,)),
        converged=conv.reshape(batch),
        pos_err=pe.to(out_dtype).reshape(batch),
        rot_err=re.to(out_dtype).reshape(batch),
        iterations=torch.full((G,), steps, dtype=torch.long, device=device).reshape(batch),
        seeds=torch.full((G,), S, dtype=torch.long, device=device).reshape(batch),
    )
