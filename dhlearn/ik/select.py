"""Pick one closed-form solution per target and return it as an :class:`IKResult`."""

from __future__ import annotations

from typing import Optional

import torch
from torch import Tensor

from dhlearn.ik.analytic import analytic_ik, paper6r_geometry
from dhlearn.ik.lm import DEFAULT_POS_TOL, DEFAULT_ROT_TOL, _errors, check_target, solve_lm
from dhlearn.ik.result import IKResult
from dhlearn.ik.seeded import nominal_closed_form, seeded_ik

__all__ = ["solve_analytic"]


def solve_analytic(
    robot,
    target: Tensor,
    *,
    q0: Optional[Tensor] = None,
    pos_tol: float = DEFAULT_POS_TOL,
    rot_tol: float = DEFAULT_ROT_TOL,
    fallback: bool = True,
    **lm_kwargs,
) -> IKResult:
    """Closed-form IK of the paper's arm, one solution per target.

    Of the in-limit branches, takes the one nearest (max-norm, rad) to ``q0``, or to the
    robot's home pose when ``q0`` is None. Targets with no in-limit branch (unreachable, or
    every branch outside the limits) go to :func:`~dhlearn.ik.lm.solve_lm` when ``fallback``
    (which returns the closest in-limit configuration it finds), else they come back with
    ``converged=False`` and ``q`` = home.

    A calibrated arm (no exact closed form) whose config's ``calibration:`` section names a
    nominal arm with one goes to :func:`~dhlearn.ik.seeded.seeded_ik`: the nominal closed form
    seeds LM (``q0`` and ``fallback`` are then unused: every target is solved by LM).

    Args:
        target: (..., 4, 4) tool poses (m).
        q0: (n,) or (..., n) reference configuration (rad).
    Returns:
        :class:`IKResult`; ``iterations`` is 0 and ``seeds`` 1 for closed-form solutions.
    """
    check_target(target, pose_only=True)
    try:
        paper6r_geometry(robot)
    except ValueError:
        nominal = nominal_closed_form(robot)
        if nominal is None:
            raise
        return seeded_ik(robot, target, nominal, pos_tol=pos_tol, rot_tol=rot_tol, **lm_kwargs)
    batch = target.shape[:-2]
    n = robot.n_joints
    dtype, device = target.dtype, target.device
    sol = analytic_ik(robot, target)
    ref = robot.home if q0 is None else q0
    ref = torch.broadcast_to(ref.detach().to(dtype=dtype, device=device), batch + (n,))
    dist = (torch.nan_to_num(sol.q, nan=0.0) - ref.unsqueeze(-2)).abs().amax(-1)
    dist = torch.where(sol.within_limits, dist, torch.full_like(dist, torch.inf))
    best = dist.argmin(-1, keepdim=True)  # (..., 1)
    found = sol.within_limits.any(-1)
    q = torch.gather(torch.nan_to_num(sol.q, nan=0.0), -2, best.unsqueeze(-1).expand(batch + (1, n))).squeeze(-2)
    home = robot.home.to(dtype=dtype, device=device)
    q = torch.where(found.unsqueeze(-1), q, home)
    dp, dw = _errors(robot.fk(q).reshape(-1, 4, 4), target.reshape(-1, 4, 4), True)
    pe = torch.linalg.vector_norm(dp, dim=-1).reshape(batch)
    re = torch.linalg.vector_norm(dw, dim=-1).reshape(batch)
    conv = found & (pe <= pos_tol) & (re <= rot_tol)
    iters = torch.zeros(batch, dtype=torch.long, device=device)
    seeds = torch.ones(batch, dtype=torch.long, device=device)
    if fallback and not bool(conv.all()):
        miss = (~conv).reshape(-1).nonzero().squeeze(-1)
        r = solve_lm(robot, target.reshape(-1, 4, 4)[miss], pos_tol=pos_tol, rot_tol=rot_tol, **lm_kwargs)
        q, pe, re, conv = (t.reshape((-1,) + t.shape[len(batch):]).clone() for t in (q, pe, re, conv))
        iters, seeds = iters.reshape(-1).clone(), seeds.reshape(-1).clone()
        q[miss], pe[miss], re[miss], conv[miss] = r.q, r.pos_err, r.rot_err, r.converged
        iters[miss], seeds[miss] = r.iterations, r.seeds
        q, pe, re, conv = q.reshape(batch + (n,)), pe.reshape(batch), re.reshape(batch), conv.reshape(batch)
        iters, seeds = iters.reshape(batch), seeds.reshape(batch)
    return IKResult(q=q, converged=conv, pos_err=pe, rot_err=re, iterations=iters, seeds=seeds)
