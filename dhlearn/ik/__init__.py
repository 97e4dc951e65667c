"""Inverse kinematics: batched Levenberg-Marquardt (any DH arm), a generic autograd solver,
and the closed form of the paper's arm."""

from dhlearn.ik.analytic import AnalyticSolutions, analytic_ik
from dhlearn.ik.lm import DEFAULT_POS_TOL, DEFAULT_ROT_TOL, check_target, solve_lm
from dhlearn.ik.result import IKResult

__all__ = [
    "IKResult",
    "solve_lm",
    "analytic_ik",
    "AnalyticSolutions",
    "check_target",
    "DEFAULT_POS_TOL",
    "DEFAULT_ROT_TOL",
]
