"""The reach policy's observation and action map, as exportable torch modules.

Both are pure functions of tensors (FK and the position Jacobian inside), batched over the first
axis, with no data-dependent Python control flow and only elementwise ops, small reductions and
the DH kernels: they trace into one ONNX graph (opset 17) together with the policy MLP, so a
deployed controller feeds the raw joint state and the goal and gets joint targets back, with no
observation code of its own.

Observation layout (``obs_dim = 4 n + 13``, ``+ 7`` with the IK feature, ``+ 13`` with ``pose``,
``+ 2 n + 1`` with ``lm_ik``; all dimensionless;
:func:`observation_layout` is the same table as data, used by the env's bounds and the export):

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
``ik_step``               3      only with ``ik_feature``: ``clip((q_ik - q_target)_{1..3} / step,
                                 -1, 1)``, q_ik the closed-form wrist-centre IK solution nearest
                                 in travel time (below)
``ik_fine``               3      the same divided by ``IK_FINE`` (0.1) before clipping: resolves
                                 the last millimetres
``ik_valid``              1      1 if the goal has an in-limit IK solution, else 0 (then both IK
                                 slices are 0)
``goal_rot``              6      only with ``pose``: the goal rotation's x and y axes (its first two
                                 columns, base frame)
``rot_error``             3      ``w / pi``, w the rotation vector of ``R_goal R^T`` (base frame; its
                                 norm is the geodesic angle)
``rot_error_fine``        3      ``clip(w / 4 deg, -1, 1)``: amplifies sub-degree errors (as ``error_mm``)
``log_angle``             1      ``log10(|w| + 1e-4 rad) / 4``
``lm_ik_step``            n      only with ``lm_ik``: ``clip((q_ik - q_target) / step, -1, 1)`` for
                                 every joint, q_ik the LM IK answer solved at reset (below)
``lm_ik_fine``            n      the same divided by ``IK_FINE`` before clipping
``lm_ik_valid``           1      1 if LM converged for the goal, else 0 (then both slices are 0)
========================  =====  ===============================================================

Pose reach (``pose``, :mod:`dhlearn.reach.pose`): the goal is a tool pose ``(B, 12)`` (position,
then the rotation matrix row by row); the position slices read its position, the four orientation
slices (``+ 13``) follow the closed-form IK ones, and ``lm_ik``'s answer solves the full pose
(:func:`dhlearn.reach.goal_ik_pose.solve_goal_ik_pose`), so the joints at q_ik put the tool on the
goal pose. ``dls`` and ``dls_unit`` stay the position step. Exported, the goal pose enters as two
graph inputs, ``goal`` (B, 3) and ``goal_rot`` (B, 9) (``policy.json`` ``goal_pose``), concatenated
into the ``(B, 12)`` goal in the graph.

The ``lm_ik`` feature is the closed-form one for any DH arm: q_ik comes from batched LM IK
(:func:`dhlearn.reach.goal_ik.solve_goal_ik`, the in-limit answer nearest in travel time),
solved once when the goal is set and passed to :meth:`ReachObservation.forward` as ``q_ik``
(B, n + 1) (the answer and its valid flag); the task carries it in its state. The exported ONNX
graph of such a run takes ``q_ik`` as an extra input, which the deploy host solves once when a goal
is set (``policy.json`` ``goal_ik``, :mod:`dhlearn.policy.goal_inputs`); the MCU cannot run LM, so
such policies deploy in host mode only.

``dls`` is ``J^T (J J^T + lambda^2 I)^-1 e`` with J the (3, n) position Jacobian at the tool
point, solved in closed form (3x3 adjugate): the resolved-rate step a kinematic controller would
take. The policy still chooses the joint targets; the feature makes the linear part of the
answer easy to learn, and the policy's job becomes precision and the cases where that greedy step
runs into a joint limit.

That greedy step fails on goals behind the arm: it turns the base toward the goal until joint 1
pins at its limit, where the answer is to keep the base near 0 and reach back over the top. The
optional IK feature gives the policy the global answer instead. For the paper's arm (spherical
wrist, tool point at the wrist centre) joints 1..3 alone place the tool point, and
:func:`dhlearn.ik.analytic.wrist_centre_ik` gives their 4 closed-form branches (shoulder x
elbow). Of the in-limit ones the feature takes the branch the joints reach soonest,
``min_b max_j |q_b,j - q_j| / v_max,j`` (a straight joint-space move stays in the box of the
limits, so every in-limit branch is reachable without a detour), and reports the target change
that leads there. The choice is stable along the way: moving toward a branch only makes it
nearer. It is on by default (``ik_feature=None``) where it exists: the paper's DH structure
and a tool offset of zero.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from dhlearn.actuator import clamp_targets
from dhlearn.config import reach_bound
from dhlearn.ik.analytic import WristGeometry, wrist_centre_branches
from dhlearn.kinematics.dh import fk_chain, fk_position, position_jacobian_columns
from dhlearn.reach.pose import ANGLE_EPS, ROT_ERROR_SCALE, rotation_error
from dhlearn.robot import Robot

__all__ = ["ReachObservation", "ActionToTargets", "obs_dim", "observation_layout", "ik_feature_available",
           "resolve_ik_feature", "observation_bounds", "pose_slices", "check_slices", "SLICE_NAMES", "ERROR_SCALE", "DLS_DAMPING",
           "IK_FINE", "IK_JOINTS"]

ERROR_SCALE = 0.01  # m: errors are amplified by 1/ERROR_SCALE (100x) before clipping
DIRECTION_EPS = 1e-4  # m: smooths the unit direction and the log distance at zero error
DLS_DAMPING = 0.01  # m/rad: lambda of the damped least-squares feature (keeps singular poses finite)
IK_FINE = 0.1  # fraction of the action step at which ik_fine saturates
IK_JOINTS = 3  # joints placed by the wrist-centre IK (the wrist does not move the tool point)
_NO_BRANCH = 1e6  # s: travel time added to invalid IK branches (finite: no inf arithmetic in the graph)

_LAYOUT: tuple[tuple[str, str, float | None, str], ...] = (
    # name, size ("n" or a number), |bound| of the Box (None: unbounded), meaning
    ("q_norm", "n", 1.0, "joint positions mapped to [-1, 1] over the limits"),
    ("lag", "n", 1.0, "(q_target - q) / step, clipped to [-1, 1]"),
    ("goal", "3", 1.0, "goal position / reach"),
    ("error", "3", 2.0, "(goal - p) / reach, p the tool point"),
    ("error_mm", "3", 1.0, "clip((goal - p) / 1 cm, -1, 1)"),
    ("direction", "3", 1.0, "(goal - p) / (|goal - p| + 0.1 mm)"),
    ("log_distance", "1", None, "log10(|goal - p| + 0.1 mm) / 4"),
    ("dls", "n", 1.0, "damped least-squares joint step to the goal / step, max-abs <= 1"),
    ("dls_unit", "n", 1.0, "the same scaled so its largest component is +-1"),
)
_IK_LAYOUT: tuple[tuple[str, str, float | None, str], ...] = (
    ("ik_step", str(IK_JOINTS), 1.0, f"clip((q_ik - q_target)[:{IK_JOINTS}] / step, -1, 1), q_ik the in-limit "
     "wrist-centre IK branch the joints reach soonest"),
    ("ik_fine", str(IK_JOINTS), 1.0, f"clip((q_ik - q_target)[:{IK_JOINTS}] / ({IK_FINE:g} step), -1, 1)"),
    ("ik_valid", "1", 1.0, "1 if an in-limit IK branch exists, else 0 (then the IK slices are 0)"),
)
_POSE_LAYOUT: tuple[tuple[str, str, float | None, str], ...] = (
    ("goal_rot", "6", 1.0, "the goal rotation's first two columns (its x and y axes), base frame"),
    ("rot_error", "3", 1.0, "rotation vector of R_goal R^T / pi (base frame)"),
    ("rot_error_fine", "3", 1.0, "clip(rotation vector / 4 deg, -1, 1): amplifies sub-degree errors"),
    ("log_angle", "1", None, "log10(angle + 1e-4 rad) / 4"),
)
_LM_IK_LAYOUT: tuple[tuple[str, str, float | None, str], ...] = (
    ("lm_ik_step", "n", 1.0, "clip((q_ik - q_target) / step, -1, 1), q_ik the LM IK answer solved at reset"),
    ("lm_ik_fine", "n", 1.0, f"clip((q_ik - q_target) / ({IK_FINE:g} step), -1, 1)"),
    ("lm_ik_valid", "1", 1.0, "1 if LM converged for the goal, else 0 (then the lm_ik slices are 0)"),
)


SLICE_NAMES = tuple(row[0] for row in _LAYOUT)  # the slices a layout may choose from (besides the IK ones)


def check_slices(slices: Any) -> tuple[str, ...] | None:
    """None (every slice) or a non-empty tuple of known slice names, in the table's order; else ValueError."""
    if slices is None:
        return None
    names = tuple(slices)
    bad = [x for x in names if x not in SLICE_NAMES]
    if bad or not names:
        raise ValueError(f"observation slices must be a non-empty subset of {', '.join(SLICE_NAMES)}; got {list(names)}")
    return tuple(x for x in SLICE_NAMES if x in names)


def observation_layout(n: int, ik_feature: bool = False, slices: Any = None, lm_ik: bool = False,
                       pose: bool = False) -> list[dict[str, Any]]:
    """The observation's slices: ``name``, ``start``, ``size``, ``bound`` (Box bound, +-; None: unbounded) and ``meaning``.

    ``slices``: only these (names of the table, kept in its order); None: all of them.
    ``pose``: append the orientation slices (after the closed-form IK ones). ``lm_ik``: append the
    LM IK slices (last)."""
    keep = check_slices(slices)
    out, start = [], 0
    for name, size, bound, meaning in (_LAYOUT + (_IK_LAYOUT if ik_feature else ()) + (_POSE_LAYOUT if pose else ())
                                       + (_LM_IK_LAYOUT if lm_ik else ())):
        if keep is not None and name in SLICE_NAMES and name not in keep:
            continue
        k = n if size == "n" else int(size)
        out.append({"name": name, "start": start, "size": k, "bound": bound, "meaning": meaning})
        start += k
    return out



def observation_bounds(layout: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds of an :func:`observation_layout`: (obs_dim,) low and high, float32."""
    high = np.concatenate([np.full(part["size"], np.inf if part["bound"] is None else part["bound"]) for part in layout]).astype(np.float32)
    return -high, high


def obs_dim(n_joints: int, ik_feature: bool = False, slices: Any = None, lm_ik: bool = False, pose: bool = False) -> int:
    """Length of the observation vector for an ``n_joints`` arm (``4 n + 13``, ``+ 7`` with the IK feature,
    ``+ 13`` with ``pose``, ``+ 2 n + 1`` with ``lm_ik``; less with ``slices``)."""
    return sum(part["size"] for part in observation_layout(n_joints, ik_feature, slices, lm_ik, pose))


def ik_feature_available(robot: Robot) -> str | None:
    """None if the IK feature works for this arm, else the reason it does not."""
    try:
        WristGeometry.of(robot)
    except ValueError as e:
        return str(e)
    tool = robot._tool()  # the live (4, 4) buffer FK uses, or None for identity
    if tool is not None and bool((tool[:3, 3] != 0).any()):
        return (f"{robot.config.name} has a tool offset {tool[:3, 3].tolist()} m: the wrist-centre IK "
                "places the wrist, not the tool point")
    if any(p.requires_grad for p in (robot.alpha, robot.a, robot.d, robot.theta_offset)):
        return (f"{robot.config.name} has learnable DH parameters: the IK feature reads its geometry once, "
                "at construction, and would go stale while FK follows the parameters")
    return None


def resolve_ik_feature(robot: Robot, ik_feature: bool | None) -> bool:
    """``None`` -> whether the arm supports the IK feature; ``True`` on an arm without it -> ValueError."""
    why = ik_feature_available(robot)
    if ik_feature is None:
        return why is None
    if ik_feature and why is not None:
        raise ValueError(f"ik_feature: not available for this arm: {why}")
    return bool(ik_feature)


def _dls_step(Jp: Tensor, e: Tensor, damping: float) -> Tensor:
    """Damped least-squares joint step ``Jp^T (Jp Jp^T + damping^2 I)^-1 e``, components-first.

    The 3x3 system is solved by its adjugate (elementwise ops only, so it exports to any ONNX
    runtime; its determinant is >= damping^6 > 0). Every op runs over contiguous rows of B.

    Args:
        Jp: (3, n, B) position Jacobian (m/rad), as :meth:`Robot.position_jacobian_columns` gives it.
        e: (3, B) position error (m).
    Returns:
        (n, B) joint step (rad).
    """
    J0, J1, J2 = Jp.unbind(0)  # (n, B) each
    lam2 = damping * damping
    a00 = (J0 * J0).sum(0) + lam2
    a11 = (J1 * J1).sum(0) + lam2
    a22 = (J2 * J2).sum(0) + lam2
    a01 = (J0 * J1).sum(0)
    a02 = (J0 * J2).sum(0)
    a12 = (J1 * J2).sum(0)
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    inv_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    b0, b1, b2 = e.unbind(0)
    x0 = (c00 * b0 + c01 * b1 + c02 * b2) * inv_det
    x1 = (c01 * b0 + c11 * b1 + c12 * b2) * inv_det
    x2 = (c02 * b0 + c12 * b1 + c22 * b2) * inv_det
    return J0 * x0 + J1 * x1 + J2 * x2


class ReachObservation(nn.Module):
    """``(q, q_target, goal) -> obs``: the reach policy's observation, FK inside.

    Args:
        robot: the arm (its FK, Jacobian and limits are used).
        step: (n,) joint-target change per control period at action 1 (rad).
        ik_feature: append the IK slices (see the module docstring); None: where the arm has them.
        slices: compute only these slices of the table (None: all); without ``dls`` and ``dls_unit``
            no Jacobian is computed, only the tool point.
        lm_ik: append the LM IK slices; forward then needs ``q_ik``.
        pose: a pose goal (:mod:`dhlearn.reach.pose`): append the orientation slices; the position
            slices read the goal's position.

    Forward:
        q: (B, n) joint positions (rad); q_target: (B, n) joint targets (rad);
        goal: (B, 3) goal position in the base frame (m), or with ``pose`` (B, 12) the goal pose
        ``[p, R row-major]`` (:func:`dhlearn.reach.pose.pack_goal`); q_ik: (B, n + 1) with ``lm_ik``, the LM IK
        answer and its valid flag (:func:`dhlearn.reach.goal_ik.solve_goal_ik`, or
        :func:`dhlearn.reach.goal_ik_pose.solve_goal_ik_pose` with ``pose``). -> (B, obs_dim), dtype of q.
    """

    def __init__(self, robot: Robot, step: Tensor, ik_feature: bool | None = None, slices: Any = None,
                 lm_ik: bool = False, pose: bool = False) -> None:
        super().__init__()
        self.robot = robot
        self.ik_feature = resolve_ik_feature(robot, ik_feature)
        self.lm_ik = bool(lm_ik)
        self.pose = bool(pose)
        self.slices = check_slices(slices)
        self.layout = observation_layout(robot.config.n_joints, self.ik_feature, self.slices, self.lm_ik, self.pose)
        self._names = frozenset(self.slices if self.slices is not None else SLICE_NAMES)
        self.reach = reach_bound(robot.config)
        lo, hi = robot.lower, robot.upper
        self.register_buffer("center", (lo + hi) / 2)
        self.register_buffer("half_range", ((hi - lo) / 2).clamp(min=1e-9))
        self.register_buffer("step", step.to(torch.float64))
        if self.ik_feature:
            self._wrist = WristGeometry.of(robot)  # fixed at construction, like the limits above
            self.register_buffer("ik_bounds", self._wrist.row_bounds())  # (3, 8, 1)
            self._v_ik = tuple(float(v) for v in robot.velocity_limit.tolist()[:IK_JOINTS])  # rad/s

    def ik_target(self, q: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
        """The in-limit wrist-centre IK branch the joints reach soonest.

        Args:
            q: (B, n) joint positions (rad); goal: (B, 3) goal position (m).
        Returns:
            ``(q_ik (B, 3) rad, ok (B, 1))``: joints 1..3 of that branch, and 1.0 where one
            exists (else 0.0, and q_ik is a meaningless angle set, finite for a finite goal). dtype of q.
        """
        x, out_of, reach = wrist_centre_branches(self._wrist, goal, self.ik_bounds.to(q))  # (8, B) rows
        # travel time of each row's joint (s), then of branch (s, e): its slowest joint
        v1, v2, v3 = self._v_ik
        t = torch.cat(((x[0:2] - q[:, 0]).abs() * (1.0 / v1), (x[2:6] - q[:, 1]).abs() * (1.0 / v2),
                       (x[6:8] - q[:, 2]).abs() * (1.0 / v3)), 0)
        t = torch.addcmul(t, out_of.to(t.dtype), torch.full_like(t[:1, :1], _NO_BRANCH))  # out-of-limit rows
        t00, t01, t10, t11 = (torch.maximum(torch.maximum(t[s], t[2 + 2 * s + e]), t[6 + e]) for s in (0, 1) for e in (0, 1))
        # argmin over the 4 branches as comparisons on rows of B (a reduction over the leading
        # axis is 20x slower on CPU); ties go to the lower index, as argmin's do
        e0 = t01 < t00  # best elbow for shoulder 0
        e1 = t11 < t10
        best0, best1 = torch.minimum(t00, t01), torch.minimum(t10, t11)
        s = best1 < best0
        e = (s & e1) | (~s & e0)  # (ONNX Runtime has no bool Where)
        q_ik = torch.stack((
            torch.where(s, x[1], x[0]),
            torch.where(s, torch.where(e1, x[5], x[4]), torch.where(e0, x[3], x[2])),
            torch.where(e, x[7], x[6]),
        ), -1)  # (B, 3)
        ok = reach & (torch.minimum(best0, best1) < _NO_BRANCH)
        return q_ik, ok.unsqueeze(-1).to(q.dtype)

    def ik_slices(self, q: Tensor, q_target: Tensor, goal: Tensor) -> list[Tensor]:
        """The IK feature: ``[ik_step (B, 3), ik_fine (B, 3), ik_valid (B, 1)]`` (see the module docstring)."""
        k = IK_JOINTS
        q_ik, ok = self.ik_target(q, goal)
        delta = (q_ik - q_target[:, :k]) / self.step[:k].to(q) * ok
        return [delta.clamp(-1.0, 1.0), (delta / IK_FINE).clamp(-1.0, 1.0), ok]

    def forward(self, q: Tensor, q_target: Tensor, goal: Tensor, dh: tuple[Tensor, ...] | None = None,
                q_ik: Tensor | None = None) -> Tensor:
        """``dh``: optional per-arm DH parameters ``(alpha, a, d, theta_offset)``, each (B, n), for a
        batch of different arms (domain randomization); None: the robot's own."""
        step = self.step.to(q)
        want = self._names
        need_j = "dls" in want or "dls_unit" in want
        need_p = need_j or bool(want & {"error", "error_mm", "direction", "log_distance"})
        if dh is not None and self.ik_feature:
            raise ValueError("the IK feature reads one arm's geometry: it cannot take per-arm DH parameters")
        args = (self.robot._dh() if dh is None else dh)
        goal_pose = goal
        if self.pose:
            goal = goal_pose[:, :3]  # the position slices read the goal's position
        # the kernels' components-first layout (rows of B): no 4x4 assembly, no transposes
        if need_j:
            p, Jp = position_jacobian_columns(q, *args, self.robot.convention, self.robot._tool())  # (3, B), (3, n, B)
        elif need_p:
            p = fk_position(q, *args, self.robot.convention, self.robot._tool()).t()  # (3, B) m, no Jacobian
        inv_reach = 1.0 / self.reach
        feats = []
        if "q_norm" in want:
            feats.append((q - self.center.to(q)) / self.half_range.to(q))
        if "lag" in want:
            feats.append(((q_target - q) / step).clamp(-1.0, 1.0))
        if "goal" in want:
            feats.append(goal * inv_reach)
        if need_p:
            e_rows = goal.t() - p  # (3, B) m
            e = e_rows.t()  # (B, 3) view
            dist = e_rows.square().sum(0).sqrt().unsqueeze(-1)  # (B, 1)
            if "error" in want:
                feats.append(e * inv_reach)
            if "error_mm" in want:
                feats.append((e / ERROR_SCALE).clamp(-1.0, 1.0))
            if "direction" in want:
                feats.append(e / (dist + DIRECTION_EPS))
            if "log_distance" in want:
                feats.append(torch.log10(dist + DIRECTION_EPS) / 4.0)
        if need_j:
            r = (_dls_step(Jp, e_rows, DLS_DAMPING) / step.unsqueeze(-1)).t()  # (B, n) action units
            m = r.abs().amax(-1, keepdim=True)
            if "dls" in want:
                feats.append(r / m.clamp(min=1.0))  # the step itself, saturated to the action range
            if "dls_unit" in want:
                feats.append(r / m.clamp(min=1e-12))  # its direction, largest component +-1 at any error size
        if self.ik_feature:
            feats += self.ik_slices(q, q_target, goal)
        if self.pose:
            feats += pose_slices(q, goal_pose, args, self.robot)
        if self.lm_ik:
            if q_ik is None:
                raise ValueError("the lm_ik feature needs q_ik (B, n + 1): the goal's LM IK answer, solved at reset")
            n = q.shape[-1]
            ok = q_ik[:, n:].to(q)
            delta = (q_ik[:, :n].to(q) - q_target) / step * ok
            feats += [delta.clamp(-1.0, 1.0), (delta / IK_FINE).clamp(-1.0, 1.0), ok]
        return torch.cat(feats, dim=-1)


def pose_slices(q: Tensor, goal: Tensor, dh: tuple, robot: Robot) -> list[Tensor]:
    """The orientation slices ``[goal_rot (B, 6), rot_error (B, 3), rot_error_fine (B, 3), log_angle (B, 1)]``.

    q: (B, n) rad; goal: (B, 12) pose goal; dh: the kernels' DH arguments (one arm or per arm)."""
    R = fk_chain(q, *dh, robot.convention, robot._tool())[:, :3, :3]  # type: ignore[index]
    R_goal = goal[:, 3:].reshape(goal.shape[0], 3, 3)
    w, theta = rotation_error(R_goal, R)
    return [R_goal[:, :, :2].transpose(-1, -2).reshape(goal.shape[0], 6), w * (1.0 / math.pi),
            (w / ROT_ERROR_SCALE).clamp(-1.0, 1.0), (torch.log10(theta + ANGLE_EPS) / 4.0).unsqueeze(-1)]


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

    @staticmethod
    def clean(action: Tensor) -> Tensor:
        """The action as applied: NaN -> 0, then clipped to [-1, 1] (+-inf -> +-1). (B, n) -> (B, n)."""
        return torch.nan_to_num(action, nan=0.0).clamp(-1.0, 1.0)

    def apply(self, q_target: Tensor, clean_action: Tensor) -> Tensor:
        """:meth:`forward` for an action already passed through :meth:`clean`."""
        return clamp_targets(q_target + clean_action * self.step.to(q_target), self.lower.to(q_target),
                             self.upper.to(q_target))

    def forward(self, q_target: Tensor, action: Tensor) -> Tensor:
        return self.apply(q_target, self.clean(action.to(q_target.dtype)))
