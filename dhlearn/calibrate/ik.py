"""IK on a calibrated arm: the nominal arm's closed form seeds Levenberg-Marquardt.

A calibrated DH table no longer has the paper's exact structure (twists of exactly +-90 deg,
zero offsets), so its closed form does not hold; but the nominal arm's closed form lands within
millimetres and fractions of a degree of the calibrated solution, one LM run from it. Of the
nominal solutions inside the limits, the one whose pose on the calibrated arm is nearest the
target seeds :func:`dhlearn.ik.solve_lm`; targets it does not solve get LM's random re-seeding.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["seeded_ik", "closed_form_seed"]


def closed_form_seed(robot: Any, nominal: Any, target: Tensor) -> tuple[Tensor, Tensor]:
    """Seeds for poses (B, 4, 4) on ``robot`` from ``nominal``'s closed form: -> (q0 (B, n) rad,
    found (B,) bool). Where no nominal branch is in the limits, q0 is the home pose."""
    from dhlearn.ik.analytic import analytic_ik
    from dhlearn.kinematics import pose_error

    sol = analytic_ik(nominal, target)
    q = torch.nan_to_num(sol.q.contiguous(), nan=0.0)  # (B, 8, n)
    B, K, n = q.shape
    T = robot.fk(q.reshape(-1, n)).reshape(B, K, 4, 4)
    dp, dw = pose_error(T, target.unsqueeze(1).expand(B, K, 4, 4))
    err = dp.norm(dim=-1) + 0.1 * dw.norm(dim=-1)  # m, with 1 rad ~ 0.1 m
    err = torch.where(sol.within_limits, err, torch.full_like(err, torch.inf))
    best = err.argmin(-1)
    q0 = q[torch.arange(B), best]
    found = sol.within_limits.any(-1)
    home = robot.home.to(q0)
    return torch.where(found.unsqueeze(-1), q0, home), found


def seeded_ik(robot: Any, target: Tensor, nominal: Any = None, **lm_kwargs: Any):
    """Full-pose IK (..., 4, 4) -> :class:`~dhlearn.ik.result.IKResult` on a calibrated ``robot``.

    Args:
        nominal: a :class:`~dhlearn.robot.Robot` with the paper's structure (default: the
            nominal file recorded in the robot's ``calibration:`` section, else ``paper6r``).
        lm_kwargs: passed to :func:`dhlearn.ik.solve_lm` (``pos_tol``, ``rot_tol``, ...).
    """
    from dhlearn.ik import solve_lm
    from dhlearn.robot import load_robot

    if nominal is None:
        rec = robot.config.calibration or {}
        nominal = load_robot(rec.get("nominal", "paper6r"))
    batch = target.shape[:-2]
    T = target.reshape(-1, 4, 4)
    q0, _ = closed_form_seed(robot, nominal, T)
    res = solve_lm(robot, T, q0=q0, **lm_kwargs)
    import dataclasses

    return dataclasses.replace(res, **{f.name: getattr(res, f.name).reshape(batch + getattr(res, f.name).shape[1:])
                                       for f in dataclasses.fields(res)})
