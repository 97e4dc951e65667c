"""The reach policy's observation and action map, as exportable torch modules.

Both are pure functions of tensors (FK and the position Jacobian inside), batched over the first
axis, with no data-dependent Python control flow and only elementwise ops, small reductions and
the DH kernels: they trace into one ONNX graph (opset 17) together with the policy MLP, so a
deployed controller feeds the raw joint state and the goal and gets joint targets back, with no
observation code of its own.

Observation layout (``obs_dim = 4 n + 13``; all dimensionless):

========================  =====  ===============================================================
slice                     size   meaning
========================  =====  ===============================================================
``q_norm``                n      joint positions mapped to [-1, 1] over the limits
``lag``                   n      ``(q_target - q) / step``, clipped to [-1, 1]
``goal``                  3      goal position / reach
``error``                 3      ``(goal - p) / reach`` (p: tool point)
``error_mm``              3      ``clip((goal - p) / 1 cm, -1, 1)``: amplifies millimetre errors
``direction``             3      ``(goal - p) / (|goal - p| + 0.1 mm)``: unit direction
``log_distance``          1      ``log10(|goal - p| + 0.1 mm) / 4``: -1 at 0, about 0 at 1 m
``dls``                   n      damped least-squares joint step toward the goal, in units of the
                                 action step, scaled so its largest component is at most 1
``dls_unit``              n      its direction: the same scaled so its largest component is
                                 +-1, as informative at 1 mm as at 1 m
========================  =====  ===============================================================

``dls`` is ``J^T (J J^T + lambda^2 I)^-1 e`` with J the (3, n) position Jacobian at the tool
point, solved in closed form (3x3 adjugate): the resolved-rate step a kinematic controller would
take. The policy still chooses the joint targets; the feature makes the linear part of the
answer easy to learn, and the policy's job becomes precision and the cases where that greedy step
runs into a joint limit.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from dhlearn.actuator import clamp_targets
from dhlearn.robot import Robot

__all__ = ["ReachObservation", "ActionToTargets", "obs_dim", "reach_of", "ERROR_SCALE", "DLS_DAMPING"]

ERROR_SCALE = 0.01  # m: errors are amplified by 1/ERROR_SCALE (100x) before clipping
DIRECTION_EPS = 1e-4  # m: smooths the unit direction and the log distance at zero error
DLS_DAMPING = 0.01  # m/rad: lambda of the damped least-squares feature (keeps singular poses finite)


def obs_dim(n_joints: int) -> int:
    """Length of the observation vector for an ``n_joints`` arm."""
    return 4 * n_joints + 13


def reach_of(robot: Robot) -> float:
    """An upper bound of the tool point's distance from the base (m): the sum of link lengths."""
    c = robot.config
    return sum(abs(j.a) + abs(j.d) for j in c.joints) + math.sqrt(sum(v * v for v in c.tool.xyz))


def _dls_step(Jp: tuple[Tensor, Tensor, Tensor], e: Tensor, damping: float) -> Tensor:
    """Damped least-squares joint step ``Jp^T (Jp Jp^T + damping^2 I)^-1 e``.

    The 3x3 system is solved by its adjugate (elementwise ops only, so it exports to any ONNX
    runtime; its determinant is >= damping^6 > 0).

    Args:
        Jp: the three rows of the position Jacobian, each (B, n) (m/rad).
        e: (B, 3) position error (m).
    Returns:
        (B, n) joint step (rad).
    """
    J0, J1, J2 = Jp
    lam2 = damping * damping
    a00 = (J0 * J0).sum(-1) + lam2
    a11 = (J1 * J1).sum(-1) + lam2
    a22 = (J2 * J2).sum(-1) + lam2
    a01 = (J0 * J1).sum(-1)
    a02 = (J0 * J2).sum(-1)
    a12 = (J1 * J2).sum(-1)
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    b0, b1, b2 = e[:, 0], e[:, 1], e[:, 2]
    x0 = ((c00 * b0 + c01 * b1 + c02 * b2) / det).unsqueeze(-1)
    x1 = ((c01 * b0 + c11 * b1 + c12 * b2) / det).unsqueeze(-1)
    x2 = ((c02 * b0 + c12 * b1 + c22 * b2) / det).unsqueeze(-1)
    return J0 * x0 + J1 * x1 + J2 * x2


class ReachObservation(nn.Module):
    """``(q, q_target, goal) -> obs``: the reach policy's observation, FK inside.

    Args:
        robot: the arm (its FK, Jacobian and limits are used).
        step: (n,) joint-target change per control period at action 1 (rad).

    Forward:
        q: (B, n) joint positions (rad); q_target: (B, n) joint targets (rad);
        goal: (B, 3) goal position in the base frame (m). -> (B, 4 n + 13), dtype of q.
    """

    def __init__(self, robot: Robot, step: Tensor) -> None:
        super().__init__()
        self.robot = robot
        self.reach = reach_of(robot)
        lo, hi = robot.lower, robot.upper
        self.register_buffer("center", (lo + hi) / 2)
        self.register_buffer("half_range", ((hi - lo) / 2).clamp(min=1e-9))
        self.register_buffer("step", step.to(torch.float64))

    def forward(self, q: Tensor, q_target: Tensor, goal: Tensor) -> Tensor:
        step = self.step.to(q)
        T, J = self.robot.fk_and_jacobian(q)  # (B, 4, 4), (B, 6, n)
        e = goal - T[:, :3, 3]  # (B, 3) m
        dist = e.square().sum(-1, keepdim=True).sqrt()  # (B, 1)
        inv_reach = 1.0 / self.reach
        r = _dls_step((J[:, 0], J[:, 1], J[:, 2]), e, DLS_DAMPING) / step  # (B, n) action units
        m = r.abs().amax(-1, keepdim=True)
        feats = [
            (q - self.center.to(q)) / self.half_range.to(q),
            ((q_target - q) / step).clamp(-1.0, 1.0),
            goal * inv_reach,
            e * inv_reach,
            (e / ERROR_SCALE).clamp(-1.0, 1.0),
            e / (dist + DIRECTION_EPS),
            torch.log10(dist + DIRECTION_EPS) / 4.0,
            r / m.clamp(min=1.0),  # the step itself, saturated to the action range
            r / m.clamp(min=1e-12),  # its direction, largest component +-1 at any error size
        ]
        return torch.cat(feats, dim=-1)


class ActionToTargets(nn.Module):
    """``(q_target, action) -> new q_target``: normalised increments to joint targets.

    ``q_target + clip(action, -1, 1) * step``, clipped to the joint limits. NaN components of the
    action count as 0 (hold the target), so NaN never reaches a motor.

    Args:
        lower, upper: (n,) joint limits (rad). step: (n,) increment at action 1 (rad).

    Forward:
        q_target: (B, n) rad; action: (B, n) dimensionless -> (B, n) rad, dtype of q_target.
    """

    def __init__(self, lower: Tensor, upper: Tensor, step: Tensor) -> None:
        super().__init__()
        self.register_buffer("lower", lower.to(torch.float64))
        self.register_buffer("upper", upper.to(torch.float64))
        self.register_buffer("step", step.to(torch.float64))

    def forward(self, q_target: Tensor, action: Tensor) -> Tensor:
        a = action.to(q_target.dtype)
        a = torch.where(torch.isnan(a), torch.zeros_like(a), a).clamp(-1.0, 1.0)
        return clamp_targets(q_target + a * self.step.to(q_target), self.lower.to(q_target), self.upper.to(q_target))
