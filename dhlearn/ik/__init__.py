"""Inverse kinematics: batched Levenberg-Marquardt (any DH arm), a generic autograd solver,
and the closed form of the paper's arm.

``solve(robot, target, method=...)`` (also :meth:`dhlearn.robot.Robot.ik`) dispatches:

* ``"lm"`` (default): :func:`solve_lm`, damped least squares with re-seeding, any arm;
* ``"analytic"``: :func:`solve_analytic`, the closed form (paper's arm), LM fallback;
* ``"gradient"``: :func:`solve_gradient`, autograd + ``torch.optim``, any objective.
"""

from __future__ import annotations

from torch import Tensor

from dhlearn.ik.analytic import N_BRANCHES, AnalyticSolutions, analytic_ik, wrist_centre_ik
from dhlearn.ik.gradient import pose_loss, solve_gradient
from dhlearn.ik.lm import DEFAULT_POS_TOL, DEFAULT_ROT_TOL, LMOptions, check_target, solve_lm
from dhlearn.ik.result import IKResult
from dhlearn.ik.select import solve_analytic

__all__ = [
    "IKResult",
    "solve",
    "solve_lm",
    "LMOptions",
    "solve_gradient",
    "solve_analytic",
    "pose_loss",
    "analytic_ik",
    "wrist_centre_ik",
    "AnalyticSolutions",
    "N_BRANCHES",
    "check_target",
    "DEFAULT_POS_TOL",
    "DEFAULT_ROT_TOL",
]

_METHODS = {"lm": solve_lm, "analytic": solve_analytic, "gradient": solve_gradient}


def solve(robot, target: Tensor, method: str = "lm", **kwargs) -> IKResult:
    """IK for a batch of targets: (..., 4, 4) poses or (..., 3) positions -> :class:`IKResult`.

    ``method`` is ``"lm"``, ``"analytic"`` or ``"gradient"``; ``kwargs`` go to that solver.
    """
    try:
        fn = _METHODS[method]
    except KeyError:
        raise ValueError(f"unknown IK method {method!r} (choose from {', '.join(_METHODS)})") from None
    return fn(robot, target, **kwargs)
