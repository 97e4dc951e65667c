"""Checks of what a user hands a reach env: goals and actions (one-line ``ValueError``s).

The kernels (:mod:`dhlearn.reach.task`) trust their tensors; the envs call these on what
comes from outside (``reset(options={"goal": ...})``, ``step(action)``) before it reaches a
kernel. A NaN inside an action of the right shape is not refused: the action map holds that
joint (``ActionToTargets.clean``), as the exported graph does on the deployed arm.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from dhlearn.config import RobotConfig, reach_bound

__all__ = ["check_goals", "check_actions"]


def check_goals(config: RobotConfig, goal: Any, batch: int, dtype: torch.dtype) -> Tensor:
    """Goal positions (m) from a user: ``(3,)`` (batch 1) or ``(batch, 3)`` -> ``(batch, 3)`` tensor.

    Raises:
        ValueError: wrong shape, a value not finite, or a goal farther from the base than the
            arm reaches (:func:`dhlearn.config.reach_bound`).
    """
    g = np.asarray(goal, dtype=np.float64)
    if g.shape not in ((batch, 3),) + (((3,),) if batch == 1 else ()):
        want = "3 numbers" if batch == 1 else f"an array of shape ({batch}, 3)"
        raise ValueError(f"goal must be {want} (m), got shape {g.shape}: {goal!r}")
    g = g.reshape(batch, 3)
    if not np.all(np.isfinite(g)):
        raise ValueError(f"goal must be finite, got {g.tolist()}")
    r, bound = np.linalg.norm(g, axis=-1), reach_bound(config)
    far = np.flatnonzero(r > bound)
    if far.size:
        k = int(far[0])
        raise ValueError(f"goal {g[k].round(4).tolist()} m is {r[k]:.3f} m from the base, outside the workspace of "
                         f"{config.name} (reach <= {bound:.3f} m)")
    return torch.as_tensor(g, dtype=dtype)


def check_actions(action: Any, batch: int, n: int) -> Tensor:
    """Actions from a user: ``(n,)`` (batch 1) or ``(batch, n)`` -> ``(batch, n)`` float32 tensor.

    Raises:
        ValueError: any other shape (a flat array of batch * n values is refused too: it says
            nothing about which arm each value is for).
    """
    a = np.asarray(action, dtype=np.float32)
    if a.shape != (batch, n) and not (batch == 1 and a.shape == (n,)):
        want = f"({n},)" if batch == 1 else f"({batch}, {n})"
        raise ValueError(f"action must have shape {want} (one value per joint), got {a.shape}")
    return torch.as_tensor(a.reshape(batch, n))
