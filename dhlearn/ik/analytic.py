"""Closed-form inverse kinematics of the paper's 6R arm: all 8 branches, batched.

The arm (modified DH, the paper's table in configs/robots/paper6r.yaml) is PUMA-like: joint 1 turns the column, joints 2 and 3
are parallel (upper arm ``a2`` and forearm ``d4``), the shoulder is offset by ``d2`` along
z_2, and joints 4, 5, 6 meet in one point (spherical wrist). So the wrist centre fixes
theta_1..theta_3 and the orientation fixes theta_4..theta_6. From the paper's closed-form FK,
with ``r = a2 c2 - d4 s23``::

    p_x = c1 r - d2 s1,   p_y = s1 r + d2 c1      ->  (p_x, p_y) = RotZ(theta1) (r, d2)
    p_z = -a2 s2 - d4 c23
    r^2 + p_z^2 = a2^2 + d4^2 - 2 a2 d4 s3         ->  s3, two elbow branches c3 = +-sqrt(1 - s3^2)
    (r, -p_z) = RotZ(theta2) (a2 - d4 s3, d4 c3)   ->  theta2

    R_3_6 = R_0_3^T R_0_6 = [[c4 c5 c6 - s4 s6, ., -c4 s5],
                             [s5 c6,           -s5 s6,  c5],
                             [.,                 .,  s4 s5]]

so theta5 = atan2(+-sqrt(M02^2 + M22^2), M12) (two wrist branches), theta4 from (M22, -M02),
and theta6 from the first column of ``R_3_5^T M`` (consistent with theta4 even where
s5 -> 0, where only theta4 +- theta6 is defined and theta4 is set to 0).

Branch ``b`` (0..7) is ``4 * shoulder + 2 * elbow + wrist``: shoulder 0 takes r >= 0 (the wrist
centre in front of the column), elbow 0 takes c3 >= 0, wrist 0 takes s5 >= 0.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from dhlearn.convention import DHConvention
from dhlearn.ik.lm import check_target

__all__ = ["AnalyticSolutions", "analytic_ik", "wrist_centre_ik", "wrist_centre_branches", "WristGeometry", "paper6r_geometry", "N_BRANCHES"]

N_BRANCHES = 8
_TWO_PI = 2.0 * math.pi
_HALF_PI = 0.5 * math.pi
_GEOMETRY_TOL = 1e-9  # rad / m: how close a DH table must be to the paper's structure
_REACH_SLACK = 1e-12  # relative slack on the reach conditions (rounding at the workspace boundary)
_WRIST_SINGULAR = 1e-12  # |sin theta5| below which theta4 is set to 0 (only theta4 +- theta6 is defined)
_LIMIT_TOL = 1e-12  # rad: a solution this close outside a limit still counts as inside
_BLOCK = 8192  # poses per block on CPU: the temporaries of a block stay in cache


class AnalyticSolutions(NamedTuple):
    """Every closed-form solution of a batch of targets.

    Attributes:
        q: (..., 8, 6) joint angles (rad), each shifted by a multiple of 2 pi into the joint
            limits where one exists; NaN for unreachable branches. A strided view of a
            joint-major buffer (``.contiguous()`` makes it row-major).
        reachable: (..., 8) bool, the branch exists (target inside the workspace).
        within_limits: (..., 8) bool, the branch is reachable and ``q`` is inside the limits.
    """

    q: Tensor
    reachable: Tensor
    within_limits: Tensor

    @property
    def valid(self) -> Tensor:
        """(..., 8) bool: reachable and within the joint limits (same as ``within_limits``)."""
        return self.within_limits


def paper6r_geometry(robot) -> tuple[float, float, float, tuple[float, ...]]:
    """``(d2, a2, d4, theta_offset)`` of a robot with the paper's DH structure, else ValueError.

    The structure (modified DH): alpha = (0, -90, 0, -90, 90, -90) deg, a = (0, 0, a2, 0, 0, 0),
    d = (0, d2, 0, d4, 0, 0); theta offsets are free.
    """
    cfg = robot.config
    if cfg.convention is not DHConvention.MODIFIED or cfg.n_joints != 6:
        raise ValueError(
            f"analytic IK needs the paper's 6R structure (modified DH, 6 joints); {cfg.name} is "
            f"{cfg.convention.value} with {cfg.n_joints} joints: use robot.ik (Levenberg-Marquardt)"
        )
    # float32 buffers hold -pi/2 only to about 4e-8: compare at the buffers' own precision
    tol = max(_GEOMETRY_TOL, 8.0 * torch.finfo(robot.alpha.dtype).eps)
    alpha = [float(v) for v in robot.alpha.detach().tolist()]
    a = [float(v) for v in robot.a.detach().tolist()]
    d = [float(v) for v in robot.d.detach().tolist()]
    want_alpha = [0.0, -_HALF_PI, 0.0, -_HALF_PI, _HALF_PI, -_HALF_PI]
    ok = all(abs(x - y) < tol for x, y in zip(alpha, want_alpha))
    ok &= all(abs(a[i]) < tol for i in (0, 1, 3, 4, 5))
    ok &= all(abs(d[i]) < tol for i in (0, 2, 4, 5))
    ok &= a[2] > 0 and d[3] > 0
    if not ok:
        raise ValueError(
            f"analytic IK needs the paper's DH structure (alpha 0,-90,0,-90,90,-90 deg; only a2, d2, d4 "
            f"nonzero); {cfg.name} differs: use robot.ik (Levenberg-Marquardt)"
        )
    off = tuple(float(v) for v in robot.theta_offset.detach().tolist())
    return d[1], a[2], d[3], off


def analytic_ik(robot, target: Tensor) -> AnalyticSolutions:
    """All closed-form IK solutions of the paper's arm for a batch of tool poses.

    Args:
        robot: a :class:`~dhlearn.robot.Robot` with the paper's DH structure (any d2, a2, d4,
            theta offsets, tool transform and limits).
        target: (..., 4, 4) tool poses in the base frame (m). Sets dtype and device.
    Returns:
        :class:`AnalyticSolutions` with ``q`` (..., 8, 6), ``reachable`` and ``within_limits``
        (..., 8).
    Raises:
        ValueError: wrong shape, non-finite target, or a robot without the paper's structure.
    """
    check_target(target, pose_only=True)
    d2, a2, d4, off = paper6r_geometry(robot)
    batch = target.shape[:-2]
    dtype, device = target.dtype, target.device
    T = target.reshape(-1, 4, 4)
    B = T.shape[0]
    tool = robot._tool()
    tool = None if tool is None else tool.detach().to(dtype=dtype, device=device)
    lo = [float(v) for v in robot.lower.tolist()]
    hi = [float(v) for v in robot.upper.tolist()]
    # joint-major output (6, B, 8): each joint is one contiguous write (a (B, 8, 6) buffer would
    # be swept once per joint); q is returned as the (B, 8, 6) view of it. Large batches go in
    # blocks that stay in cache (memory bandwidth, not arithmetic, limits this kernel on CPU).
    out = torch.empty((6, B, N_BRANCHES), dtype=dtype, device=device)
    inside = torch.empty((B, N_BRANCHES), dtype=torch.bool, device=device)
    reach = torch.empty((B,), dtype=torch.bool, device=device)
    step = B if device.type != "cpu" else _BLOCK
    for s0 in range(0, B, step):
        s1 = min(B, s0 + step)
        _block(T[s0:s1], tool, d2, a2, d4, off, lo, hi, out[:, s0:s1], inside[s0:s1], reach[s0:s1])
    if not bool(reach.all()):
        out.masked_fill_(~reach[None, :, None], math.nan)
    q = out.permute(1, 2, 0)  # (B, 8, 6), strided view
    reachable = reach.unsqueeze(-1).expand(-1, N_BRANCHES)
    return AnalyticSolutions(
        q=q.reshape(batch + (N_BRANCHES, 6)),
        reachable=reachable.reshape(batch + (N_BRANCHES,)),
        within_limits=(reachable & inside).reshape(batch + (N_BRANCHES,)),
    )


def _fit_limits(x: Tensor, offset: float | Tensor, lo: float | Tensor, hi: float | Tensor,
                keep_out_of: bool = True) -> tuple[Tensor, Tensor]:
    """Raw DH angle -> (joint value shifted by k 2 pi into [lo - tol, lo - tol + 2 pi), outside mask).

    The joint value is ``theta - offset``; rounding-level excursions past a limit are clamped.
    Out-of-limit branches keep their angle, or with ``keep_out_of=False`` are clamped too (no
    torch.where: on CPU a where over a large block costs more than the rest of a kernel).
    Elementwise only (exportable). Shapes: x (...) rad; offset, lo, hi floats or tensors that
    broadcast against x.
    """
    if isinstance(offset, Tensor) or offset:
        x = x - offset
    k = torch.floor(x * (1.0 / _TWO_PI) - (lo - _LIMIT_TOL) / _TWO_PI)
    xw = torch.addcmul(x, k, torch.full_like(x, -_TWO_PI))
    out_of = xw > hi + _LIMIT_TOL
    if not keep_out_of:
        return torch.minimum(torch.maximum(xw, lo), hi) if isinstance(lo, Tensor) else xw.clamp(lo, hi), out_of
    return torch.where(out_of, xw, xw.clamp(lo, hi)), out_of


_ROW_JOINT = (0, 0, 1, 1, 1, 1, 2, 2)  # joint of each row of wrist_centre_branches' (8, B) block


class WristGeometry(NamedTuple):
    """What :func:`wrist_centre_ik` needs of an arm with the paper's structure (m, rad)."""

    d2: float
    a2: float
    d4: float
    offset: tuple[float, float, float]  # theta offsets of joints 1..3
    lower: tuple[float, float, float]  # limits of joints 1..3
    upper: tuple[float, float, float]

    @classmethod
    def of(cls, robot) -> "WristGeometry":
        """From a :class:`~dhlearn.robot.Robot`; ValueError without the paper's structure."""
        d2, a2, d4, off = paper6r_geometry(robot)
        lo = tuple(float(v) for v in robot.lower.tolist()[:3])
        hi = tuple(float(v) for v in robot.upper.tolist()[:3])
        for j, (l, h) in enumerate(zip(lo, hi)):
            if h - l > _TWO_PI:  # then two representatives of an angle fit, and one is kept
                raise ValueError(f"joint {j + 1} of {robot.config.name} spans {h - l:.3f} rad > 2 pi: the wrist-centre "
                                 "IK keeps one 2 pi representative per angle")
        return cls(d2, a2, d4, off[:3], lo, hi)  # type: ignore[arg-type]

    def row_bounds(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """(3, 8, 1): offset, lower, upper of each row of :func:`wrist_centre_branches`' block."""
        rows = [[v[j] for j in _ROW_JOINT] for v in (self.offset, self.lower, self.upper)]
        return torch.tensor(rows, dtype=dtype, device=device).unsqueeze(-1)


def wrist_centre_ik(robot, p: Tensor) -> tuple[Tensor, Tensor]:
    """theta1..theta3 of the paper's arm for a wrist-centre position, all 4 arm branches.

    Joints 4..6 do not move the wrist centre (spherical wrist), so these three angles alone
    place it. Branch ``b = 2 * shoulder + elbow`` (as in :func:`analytic_ik`, without the wrist
    bit). Pure and traceable: the reach policy's observation exports it into its ONNX graph.

    Args:
        robot: a :class:`~dhlearn.robot.Robot` with the paper's DH structure, or its
            :class:`WristGeometry` (callers in a loop build that once).
        p: (B, 3) wrist-centre positions in the base frame (m); sets dtype and device.
    Returns:
        ``(q (B, 4, 3) rad, valid (B, 4) bool)``: joint values shifted by multiples of 2 pi
        into the limits where possible; ``valid`` is reachable and inside the limits of joints
        1..3. Invalid branches hold meaningless angles, clamped into the limits (finite for finite p).
    Raises:
        ValueError: a robot without the paper's structure.
    """
    x, out_of, reach = wrist_centre_branches(robot, p)
    s_row, e_row = [0, 0, 1, 1], [6, 7, 6, 7]  # theta1 and theta3 rows of branch b = 2 s + e
    q = torch.stack((x[s_row], x[2:6], x[e_row]), -1)  # (4, B, 3)
    bad = out_of[s_row] | out_of[2:6] | out_of[e_row]
    return q.transpose(0, 1), (~bad & reach).transpose(0, 1)


def wrist_centre_branches(robot, p: Tensor, bounds: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`wrist_centre_ik` as one branch-major block, for callers that choose a branch
    without building (B, 4, 3) (every op then runs over contiguous rows of B).

    Args:
        robot: a :class:`~dhlearn.robot.Robot` with the paper's structure, or its :class:`WristGeometry`.
        p: (B, 3) wrist-centre positions (m).
        bounds: :meth:`WristGeometry.row_bounds` in p's dtype (callers in a loop keep it).
    Returns:
        ``(x (8, B) rad, out_of (8, B) bool, reachable (B,))``. Rows of x: theta1 of shoulder
        0, 1; theta2 of (shoulder, elbow) (0, 0), (0, 1), (1, 0), (1, 1); theta3 of elbow 0, 1.
        Joint values are shifted into the limits where a 2 pi shift fits; ``out_of`` marks
        those that do not, whose values are clamped to the limits (meaningless, finite).
        Branch (s, e) is rows ``(s, 2 + 2 s + e, 6 + e)``.
    """
    g = robot if isinstance(robot, WristGeometry) else WristGeometry.of(robot)
    if bounds is None:
        bounds = g.row_bounds(p.dtype, p.device)
    th1, th2, th3, reach = _arm_angles(p, g.d2, g.a2, g.d4, branch_major=True)
    x = torch.cat((th1, th2.reshape(4, -1), th3), 0)  # (8, B) raw angles
    x, out_of = _fit_limits(x, bounds[0], bounds[1], bounds[2], keep_out_of=False)
    return x, out_of, reach


def _arm_angles(p: Tensor, d2: float, a2: float, d4: float, branch_major: bool = False) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """theta1..theta3 of every (shoulder, elbow) branch that puts the wrist centre at p.

    Elementwise ops, atan2 and sqrt only (no in-place writes, no data-dependent control flow), so
    it also traces into ONNX inside the reach policy's observation. The second branch of each
    angle comes from the first by ``atan2(y, -x) = pi - atan2(y, x)`` and
    ``atan2(-y, x) = -atan2(y, x)`` (mod 2 pi; the callers shift into the limits anyway), so
    only five atan2 of (B,) are evaluated.

    Args:
        p: (B, 3) wrist centre in the base frame (m).
        branch_major: put the branch axes first, ``(2s, B)``, ``(2s, 2e, B)``, ``(2e, B)``: then
            every broadcast runs over contiguous rows of B (much faster on CPU than size-2 inner axes).
    Returns:
        ``(th1 (B, 2s), th2 (B, 2s, 2e), th3 (B, 2e), reachable (B,))`` in rad, equal mod 2 pi
        to the raw DH angles (not yet shifted into the limits); unreachable rows hold clamped,
        meaningless angles.
    """
    ax = 0 if branch_major else -1
    px, py, pz = p.unbind(-1)  # (B,)

    # --- shoulder: (px, py) = RotZ(theta1) (r, d2) with r = +-sqrt(px^2 + py^2 - d2^2)
    rr2 = px * px + py * py - d2 * d2
    reach_s = rr2 >= -_REACH_SLACK * (d2 * d2 + 1e-300)
    rr = rr2.clamp_min(0.0).sqrt()
    phi = torch.atan2(py, px)
    beta = torch.atan2(torch.full_like(rr, d2), rr)  # r = -rr: atan2(d2, -rr) = pi - beta
    th1 = torch.stack((phi - beta, phi + beta - math.pi), ax)  # (B, 2)

    # --- elbow: s3 from the wrist-centre distance, two branches c3 = +-sqrt(1 - s3^2)
    s3 = (a2 * a2 + d4 * d4 - rr2 - pz * pz) / (2.0 * a2 * d4)  # (B,)
    reach_e = s3.abs() <= 1.0 + _REACH_SLACK
    s3 = s3.clamp(-1.0, 1.0)
    c3 = (1.0 - s3 * s3).clamp_min(0.0).sqrt()
    gam = torch.atan2(s3, c3)  # c3 < 0: pi - gam
    th3 = torch.stack((gam, math.pi - gam), ax)  # (B, 2)

    # --- theta2 for each (shoulder, elbow): (r, -pz) = RotZ(theta2) (a2 - d4 s3, d4 c3)
    delta = torch.atan2(-pz, rr)  # r = -rr: pi - delta
    eps = torch.atan2(d4 * c3, a2 - d4 * s3)  # c3 < 0: -eps
    if branch_major:
        th2 = torch.stack((delta, math.pi - delta), 0).unsqueeze(1) + torch.stack((-eps, eps), 0).unsqueeze(0)
    else:
        th2 = torch.stack((delta, math.pi - delta), -1).unsqueeze(-1) + torch.stack((-eps, eps), -1).unsqueeze(-2)
    return th1, th2, th3, reach_s & reach_e


def _block(T: Tensor, tool, d2: float, a2: float, d4: float, off, lo, hi, out: Tensor, inside: Tensor, reach: Tensor) -> None:
    """Closed form for poses T (B, 4, 4); writes joint-major angles into out (6, B, 8), the
    in-limit mask into inside (B, 8) and the reachable mask into reach (B,)."""
    if tool is not None:  # T_0_6 = T_target T_tool^-1
        Rt, pt = tool[:3, :3], tool[:3, 3]
        R = T[:, :3, :3] @ Rt.transpose(0, 1)
        p = T[:, :3, 3] - R @ pt
    else:
        R, p = T[:, :3, :3], T[:, :3, 3]
    th1, th2, th3, reach_arm = _arm_angles(p, d2, a2, d4)
    th3 = th3.unsqueeze(-2)  # (B, 1, 2e)

    # --- orientation of frame 3: R_0_3 = [[c1 c23, -c1 s23, -s1], [s1 c23, -s1 s23, c1], [-s23, -c23, 0]].
    # M = R_0_3^T R_0_6; the rows of M that involve u2 = (-s1, c1, 0) depend on theta1 alone.
    c1, s1 = th1.cos(), th1.sin()  # (B, 2)
    Rx = [R[:, 0, k].unsqueeze(-1) for k in range(3)]  # (B, 1) entries R[0, k]
    Ry = [R[:, 1, k].unsqueeze(-1) for k in range(3)]
    Rz = [R[:, 2, k].unsqueeze(-1).unsqueeze(-1) for k in range(3)]  # (B, 1, 1)
    h0 = (c1 * Rx[0] + s1 * Ry[0]).unsqueeze(-1)  # (B, 2, 1): (c1, s1, 0) . column 0
    h2 = (c1 * Rx[2] + s1 * Ry[2]).unsqueeze(-1)
    M20 = (c1 * Ry[0] - s1 * Rx[0]).unsqueeze(-1)  # (B, 2, 1)
    M22 = (c1 * Ry[2] - s1 * Rx[2]).unsqueeze(-1)
    th23 = th2 + th3  # (B, 2, 2)
    c23, s23 = th23.cos(), th23.sin()
    M00 = c23 * h0 - s23 * Rz[0]  # (B, 2, 2)
    M02 = c23 * h2 - s23 * Rz[2]
    M10 = -s23 * h0 - c23 * Rz[0]
    M12 = -s23 * h2 - c23 * Rz[2]

    # --- wrist branch 0 (s5 >= 0): c5 = M12, s5 = |(M02, M22)|, (c4, s4) = (-M02, M22) / s5;
    # branch 1 is (theta4 + pi, -theta5, theta6 + pi).
    M22 = M22.expand_as(M02)
    M20 = M20.expand_as(M02)
    s5 = torch.hypot(M02, M22)
    singular = s5 < _WRIST_SINGULAR
    inv = torch.where(singular, torch.zeros_like(s5), 1.0 / torch.where(singular, torch.ones_like(s5), s5))
    c4 = torch.where(singular, torch.ones_like(s5), -M02 * inv)
    s4 = M22 * inv
    th4 = torch.atan2(s4, c4)
    th5 = torch.atan2(s5, M12)
    # first column of R_5_6 = R_3_5^T M is (c6, 0, -s6)
    th6 = torch.atan2(-(s4 * M00 + c4 * M20), (c4 * M00 - s4 * M20) * M12 + s5 * M10)

    o = out.view(6, -1, 2, 2, 2)
    def fit(x: Tensor, j: int) -> tuple[Tensor, Tensor]:
        return _fit_limits(x, off[j], lo[j], hi[j])

    x1, b1 = fit(th1, 0)  # (B, 2)
    x2, b2 = fit(th2, 1)  # (B, 2, 2)
    x3, b3 = fit(th3, 2)  # (B, 1, 2)
    o[0] = x1[:, :, None, None]
    o[1] = x2.unsqueeze(-1)
    o[2] = x3.unsqueeze(-1)
    bad_arm = b1.unsqueeze(-1) | b2 | b3  # (B, 2, 2)
    bad = []
    for w, (a4, a5, a6) in enumerate(((th4, th5, th6), (th4 + math.pi, -th5, th6 + math.pi))):
        x4, b4 = fit(a4, 3)
        x5, b5 = fit(a5, 4)
        x6, b6 = fit(a6, 5)
        o[3, ..., w] = x4
        o[4, ..., w] = x5
        o[5, ..., w] = x6
        bad.append(b4 | b5 | b6 | bad_arm)
    inside.copy_(~torch.stack(bad, -1).reshape(-1, N_BRANCHES))
    reach.copy_(reach_arm)
