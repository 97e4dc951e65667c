"""IK on a calibrated arm: the nominal arm's closed form seeds Levenberg-Marquardt.

A calibrated DH table no longer has the paper's exact structure (twists of exactly +-90 deg,
zero offsets), so its closed form does not hold; but the nominal arm's closed form lands within
millimetres and fractions of a degree of the calibrated solution, one LM run from it. Of the
nominal solutions inside the limits, the one whose pose on the calibrated arm is nearest the
target seeds :func:`~dhlearn.ik.lm.solve_lm`; targets it does not solve get LM's random
re-seeding. ``robot.ik(T, method="analytic")`` comes here for an arm whose config's
``calibration:`` section names a nominal arm with the paper's structure
(:func:`nominal_closed_form`); ``dhlearn.calibrate.ik`` re-exports these functions.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from dhlearn.config import ConfigError, load_robot_config
from dhlearn.ik.analytic import analytic_ik, paper6r_geometry
from dhlearn.ik.lm import solve_lm
from dhlearn.ik.result import IKResult
from dhlearn.kinematics import pose_error

__all__ = ["seeded_ik", "closed_form_seed", "nominal_closed_form", "ROT_WEIGHT_M_PER_RAD"]

ROT_WEIGHT_M_PER_RAD = 0.1  # choosing the seed: 1 rad of orientation error counts as 0.1 m


def closed_form_seed(robot: Any, nominal: Any, target: Tensor) -> tuple[Tensor, Tensor]:
    """Seeds for poses (B, 4, 4) on ``robot`` from ``nominal``'s closed form: -> (q0 (B, n) rad,
    found (B,) bool). Where no nominal branch is in the limits, q0 is the home pose."""
    sol = analytic_ik(nominal, target)
    q = torch.nan_to_num(sol.q.contiguous(), nan=0.0)  # (B, 8, n)
    B, K, n = q.shape
    T = robot.fk(q.reshape(-1, n)).reshape(B, K, 4, 4)
    dp, dw = pose_error(T, target.unsqueeze(1).expand(B, K, 4, 4))
    err = dp.norm(dim=-1) + ROT_WEIGHT_M_PER_RAD * dw.norm(dim=-1)
    err = torch.where(sol.within_limits, err, torch.full_like(err, torch.inf))
    best = err.argmin(-1)
    q0 = q[torch.arange(B, device=q.device), best]
    found = sol.within_limits.any(-1)
    home = robot.home.to(q0)
    return torch.where(found.unsqueeze(-1), q0, home), found


@functools.lru_cache(maxsize=8)
def _load_nominal(path: str, robot_class: type) -> Any:
    return robot_class(load_robot_config(path))


def nominal_closed_form(robot: Any) -> Any | None:
    """The nominal arm recorded in ``robot``'s ``calibration:`` section (``nominal:``: a file, as
    given or relative to the calibrated YAML's folder, or a robot name; the file's stem as a
    robot name where the file has moved), if it has the paper's closed form; else None. Only a
    seed comes from it (LM on ``robot`` decides), so any nominal of that structure serves.
    Loaded once per file."""
    rec = getattr(robot.config, "calibration", None) or {}
    src = rec.get("nominal")
    if not isinstance(src, str):
        return None
    here = Path(str(robot.config.source)).parent
    for name in (src, str(here / src), Path(src).stem):
        try:
            nominal = _load_nominal(name, type(robot))
        except (ConfigError, OSError, ValueError):
            continue
        if nominal.n_joints != robot.n_joints:
            return None
        try:
            paper6r_geometry(nominal)
        except ValueError:
            return None
        return nominal
    return None


def seeded_ik(robot: Any, target: Tensor, nominal: Any = None, **lm_kwargs: Any) -> IKResult:
    """Full-pose IK (..., 4, 4) -> :class:`~dhlearn.ik.result.IKResult` on a calibrated ``robot``.

    Args:
        nominal: a :class:`~dhlearn.robot.Robot` with the paper's structure (default: the
            nominal arm recorded in the robot's ``calibration:`` section, else ``paper6r``).
        lm_kwargs: passed to :func:`~dhlearn.ik.lm.solve_lm` (``pos_tol``, ``rot_tol``, ...).
    """
    if nominal is None:
        nominal = nominal_closed_form(robot) or _load_nominal("paper6r", type(robot))
    batch = target.shape[:-2]
    T = target.reshape(-1, 4, 4)
    q0, _ = closed_form_seed(robot, nominal, T)
    res = solve_lm(robot, T, q0=q0, **lm_kwargs)
    return dataclasses.replace(res, **{f.name: getattr(res, f.name).reshape(batch + getattr(res, f.name).shape[1:])
                                       for f in dataclasses.fields(res)})
