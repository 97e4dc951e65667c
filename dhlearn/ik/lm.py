"""Batched Levenberg-Marquardt IK on the analytic Jacobian, for any revolute DH arm.

Each target gets random seeds within the joint limits (and an optional warm start ``q0``).
The solver keeps a pool of *slots* (one seed of one target each) and iterates them all at
once; a step is the damped least-squares step

    dq = J_w^T (J_w J_w^T + lambda I)^-1 e_w,     lambda = lambda_scale |e_w|^2 + lambda_min

on the fused FK + Jacobian, with the log-map rotation error ``e = [p_goal - p; log(R_goal R^T)]``
(rotation rows weighted by ``rot_weight``). The damping follows the error (Sugihara's choice):
large far from the goal (robust steps), vanishing near it (Gauss-Newton's quadratic
convergence), so no step is ever rejected and no extra FK is spent on line searches.

Joint limits. Steps are free (clamping each step stalls the solver on the limits); when a seed
converges, its angles are shifted by multiples of 2 pi into ``[lower, lower + 2 pi)``. If that
lands inside the limits the target is solved. A seed that converges just outside (within
``_DUD_MARGIN``, measured to the nearer limit going either way round the circle) is moved onto
the nearer limit and gets up to ``_AT_LIMIT_ITERS`` projected (clamped) LM steps there: a
solution with a joint exactly at a limit is reached so, which free steps keep crossing (the
same rule as the C core, csrc/fastkin.c). Otherwise the seed found an out-of-limit branch and
is re-seeded. Seeds that head for an out-of-limit branch are re-seeded early, as soon as they
are close to a solution and still far outside the limits. Only unsolved targets are re-seeded;
solved targets leave the pool. When the pool gets small (a tail of hard targets), those targets
get several seeds in parallel, since a small batch costs about the same per iteration.
Targets that no seed solves get a few projected (clamped) iterations from their best in-limit
candidate, and return that with ``converged=False``: returned ``q`` is always within limits.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Optional

import torch
from torch import Tensor

from dhlearn.ik.result import IKResult
from dhlearn.kinematics import rotation_log

__all__ = ["solve_lm", "LMOptions", "check_target", "flatten_target", "DEFAULT_POS_TOL", "DEFAULT_ROT_TOL"]

DEFAULT_POS_TOL = 1e-5  # m
DEFAULT_ROT_TOL = 1e-5  # rad
_TWO_PI = 2.0 * math.pi
_LAMBDA_MIN_F64 = 1e-9  # damping floor (m^2) in float64
_LAMBDA_MIN_F32 = 1e-6  # and in float32, whose rounding is 1e-7 relative
_DUD_MARGIN = 0.1  # rad outside the limits that marks a seed close to a solution as a dud
_AT_LIMIT_ITERS = 10  # projected steps tried from a seed that converged just outside a limit (as csrc/fastkin.c)
_NEAR_E = 1e-4  # m^2: squared weighted error below which a seed has chosen its solution branch
_ROTATION_TOL = 1e-4  # how far |R^T R - I| may be from 0 for a target to count as a pose


def check_target(target: Tensor, pose_only: bool = False) -> bool:
    """Validate an IK target; return True for poses (..., 4, 4), False for positions (..., 3).

    Raises:
        TypeError: not a float32 or float64 tensor (float16 and bfloat16 pass no solver: their
            linear solves are not implemented).
        ValueError: wrong shape, NaN or infinite entries, or a pose that is not rigid.
    """
    if not isinstance(target, Tensor):
        raise TypeError(f"IK target must be a torch.Tensor, got {type(target).__name__}")
    if target.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"IK target must be float32 or float64, got {target.dtype}")
    is_pose = target.ndim >= 2 and tuple(target.shape[-2:]) == (4, 4)
    if not is_pose and (pose_only or target.ndim == 0 or target.shape[-1] != 3):
        want = "(..., 4, 4) poses" if pose_only else "(..., 4, 4) poses or (..., 3) positions"
        raise ValueError(f"IK target must have shape {want}, got {tuple(target.shape)}")
    finite = torch.isfinite(target)
    if not bool(finite.all()):
        bad = int((~finite).flatten(-2 if is_pose else -1).any(-1).sum()) if target.ndim > (2 if is_pose else 1) else 1
        raise ValueError(f"IK target has NaN or infinite entries ({bad} target(s)); nothing was solved")
    if is_pose:
        R = target[..., :3, :3]
        eye = torch.eye(3, dtype=target.dtype, device=target.device)
        ortho = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-1, -2))
        det = (torch.linalg.cross(R[..., :, 0], R[..., :, 1], dim=-1) * R[..., :, 2]).sum(-1)
        bottom = target[..., 3, :] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=target.dtype, device=target.device)
        bad = (ortho > _ROTATION_TOL) | (det < 0) | (bottom.abs().amax(-1) > _ROTATION_TOL)
        if bool(bad.any()):
            raise ValueError(
                f"IK target poses must be rigid transforms (orthonormal rotation, det +1, last row 0 0 0 1); "
                f"{int(bad.sum())} are not"
            )
    return is_pose


def flatten_target(target: Tensor, dtype: torch.dtype | None = None) -> tuple[bool, torch.Size, Tensor]:
    """:func:`check_target`, then the targets as one flat, detached batch for a solver.

    Args:
        target: (..., 4, 4) poses or (..., 3) positions (m).
        dtype: compute dtype (default: the target's).
    Returns:
        ``(is_pose, batch, goal)``: ``batch`` the leading shape, ``goal`` (G, 4, 4) or (G, 3).
    """
    is_pose = check_target(target)
    batch = target.shape[:-2] if is_pose else target.shape[:-1]
    goal = target.detach().to(dtype or target.dtype).reshape((-1, 4, 4) if is_pose else (-1, 3))
    return is_pose, batch, goal


def _wrap_into(q: Tensor, lo: Tensor) -> Tensor:
    """Each angle's representative in [lo, lo + 2 pi)."""
    return lo + torch.remainder(q - lo, _TWO_PI)


def _outside(qw: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor]:
    """For wrapped angles qw (P, n) in [lo, lo + 2 pi): ``(over (P,), q_near (P, n))``: how far
    (rad) the farthest joint is outside its limits, going either way round the circle to the
    nearer limit (<= 0: inside; an angle just below ``lo`` wraps to just below ``lo + 2 pi`` and
    is that little outside, not ``2 pi - span``), and qw with each joint outside moved onto that
    nearer limit."""
    above, below = qw - hi, lo + _TWO_PI - qw  # distances to hi going up, to lo going round
    out = torch.minimum(above, below)  # <= 0 inside (above <= 0 there, below > 0)
    near = torch.where(above <= below, hi, lo).expand_as(qw)
    return out.amax(-1), torch.where(out > 0, near, qw)


def _rot_log(R: Tensor) -> Tensor:
    """SO(3) log (..., 3, 3) -> (..., 3): the cheap formula, with the exact log map
    (:func:`dhlearn.kinematics.rotation_log`) where the angle is near pi."""
    v = 0.5 * torch.stack((R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]), -1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    s = torch.linalg.vector_norm(v, dim=-1)
    theta = torch.atan2(s, c)
    # theta / sin(theta), equal to 1 + theta^2 / 6 to rounding for tiny angles
    scale = torch.where(s > 1e-7, theta / s.clamp_min(1e-300), 1.0 + theta * theta / 6.0)
    w = v * scale.unsqueeze(-1)
    near_pi = c < -0.99
    if bool(near_pi.any()):
        idx = near_pi.nonzero().squeeze(-1) if R.ndim == 3 else None
        if idx is not None:
            w = w.index_copy(0, idx, rotation_log(R[idx]))
        else:  # pragma: no cover - callers flatten
            w = torch.where(near_pi.unsqueeze(-1), rotation_log(R), w)
    return w


def _errors(T: Tensor, goal: Tensor, is_pose: bool) -> tuple[Tensor, Optional[Tensor]]:
    """``(dp (P, 3), dw (P, 3) or None)`` for poses T (P, 4, 4) and goals (P, 4, 4) or (P, 3)."""
    if not is_pose:
        return goal - T[:, :3, 3], None
    dp = goal[:, :3, 3] - T[:, :3, 3]
    dw = _rot_log(goal[:, :3, :3] @ T[:, :3, :3].transpose(-1, -2))
    return dp, dw


def _step(
    J: Tensor, dp: Tensor, dw: Optional[Tensor], rot_weight: float, lam_scale: float, lam_min: float,
    lam: Optional[Tensor] = None,
) -> Tensor:
    """Damped least-squares step (P, n) from J (P, 6, n) (rotation rows scaled in place) and
    the errors (P, 3); damping ``lam_scale |e_w|^2 + lam_min``, or ``lam`` (P,) if given."""
    if dw is None:
        Jw, e = J[:, :3], dp
    else:
        if rot_weight != 1.0:
            J[:, 3:] *= rot_weight
            dw = dw * rot_weight
        Jw, e = J, torch.cat((dp, dw), -1)
    if lam is None:
        lam = torch.addcmul(torch.full_like(e[:, 0], lam_min), (e * e).sum(-1), torch.full_like(e[:, 0], lam_scale))
    A = Jw @ Jw.transpose(-1, -2)
    A.diagonal(dim1=-2, dim2=-1).add_(lam.unsqueeze(-1))
    y = torch.linalg.solve_ex(A, e.unsqueeze(-1), check_errors=False)[0]
    return (Jw.transpose(-1, -2) @ y).squeeze(-1)


def _measure(robot, q: Tensor, goal: Tensor, is_pose: bool, rw: float):
    """FK, Jacobian and errors at q (P, n): ``(J, dp, dw, pe, re, E)``."""
    T, J = robot.fk_and_jacobian(q)
    dp, dw = _errors(T, goal, is_pose)
    pe = torch.linalg.vector_norm(dp, dim=-1)
    re = torch.linalg.vector_norm(dw, dim=-1) if dw is not None else torch.zeros_like(pe)
    return J, dp, dw, pe, re, pe * pe + (rw * re) ** 2


def _refine(robot, q: Tensor, goal: Tensor, is_pose: bool, rw: float, lo: Tensor, hi: Tensor,
            pos_tol: float, rot_tol: float, iters: int, lambda_min: float, steps: Optional[list] = None):
    """Monotone projected LM from in-limit q (P, n): steps are clamped into the limits and kept
    only if they lower the error (else the damping grows), so the error never rises.
    Returns ``(q (P, n), pe (P,), re (P,), converged (P,))``; q is within the limits. ``steps``,
    if given, gets the number of iterations run appended."""
    J, dp, dw, pe, re, E = _measure(robot, q, goal, is_pose, rw)
    lam = torch.full_like(E, 1e-2)
    k = 0
    for k in range(iters):
        done = (pe <= pos_tol) & (re <= rot_tol)
        if bool(done.all()):
            break
        # classic LM: damping lam adapted by the accept test, so the error never rises
        qn = (q + _step(J.clone(), dp, dw, rw, 0.0, 0.0, lam)).clamp(lo, hi)
        Jn, dpn, dwn, pen, ren, En = _measure(robot, qn, goal, is_pose, rw)
        acc = (En < E) & ~done
        a1 = acc.unsqueeze(-1)
        q = torch.where(a1, qn, q)
        J = torch.where(a1.unsqueeze(-1), Jn, J)
        dp = torch.where(a1, dpn, dp)
        dw = torch.where(a1, dwn, dw) if dw is not None else None
        pe, re, E = torch.where(acc, pen, pe), torch.where(acc, ren, re), torch.where(acc, En, E)
        lam = torch.where(acc, (lam / 3.0).clamp_min(lambda_min), (lam * 4.0).clamp_max(1e6))
    else:
        k = iters
    if steps is not None:
        steps.append(k)
    conv = (pe <= pos_tol) & (re <= rot_tol)
    return q, pe, re, conv


@dataclass(frozen=True)
class LMOptions:
    """The settings of :func:`solve_lm` (each can also be given to it as a keyword).

    Attributes:
        pos_tol: position tolerance (m) on ``|p_goal - p|``.
        rot_tol: rotation tolerance (rad) on ``|log(R_goal R^T)|``; ignored for positions.
        rot_weight: weight (m/rad) of the rotation rows in the least-squares step.
        max_seeds: most initial configurations per target (the warm start counts as one).
        max_iter: most iterations per seed.
        initial_seeds: seeds per target in the first round.
        tail_pool: when fewer slots than this remain, unsolved targets get parallel seeds.
        max_parallel: most seeds of one target in the pool at once (in the tail).
        lambda_scale, lambda_min: damping ``lambda = lambda_scale |e|^2 + lambda_min``; the
            floor defaults to 1e-9 (float64) or 1e-6 (float32): small enough that seeds near a
            singularity still converge, large enough to keep the 6x6 systems well posed.
        early_reseed: re-seed seeds that near an out-of-limit solution before they converge.
        refine_iters: monotone clamped LM iterations for targets no seed solved (from their best
            in-limit point): the closest in-limit configuration for unreachable targets.
        polish: one extra step on the solutions (errors drop from the tolerance to rounding).
    """

    pos_tol: float = DEFAULT_POS_TOL
    rot_tol: float = DEFAULT_ROT_TOL
    rot_weight: float = 1.0
    max_seeds: int = 64
    max_iter: int = 30
    initial_seeds: int = 1
    tail_pool: int = 2048
    max_parallel: int = 16
    lambda_scale: float = 0.01
    lambda_min: Optional[float] = None
    early_reseed: bool = True
    refine_iters: int = 30
    polish: bool = True

    def __post_init__(self) -> None:
        if self.max_seeds < 1 or self.max_iter < 1 or self.initial_seeds < 1:
            raise ValueError("max_seeds, max_iter and initial_seeds must be >= 1")

    def damping_floor(self, dtype: torch.dtype) -> float:
        """``lambda_min``, or its default for the compute dtype."""
        if self.lambda_min is not None:
            return self.lambda_min
        return _LAMBDA_MIN_F64 if dtype == torch.float64 else _LAMBDA_MIN_F32


class _Search:
    """One solve: the per-target results and the pool of slots (one seed of one target each).

    The steps of :func:`solve_lm`, in order: :meth:`seed_pool`, :meth:`iterate` until the pool
    is empty, :meth:`polish`, :meth:`fall_back`, :meth:`result`.
    """

    def __init__(self, robot, goal: Tensor, batch: torch.Size, is_pose: bool, opts: LMOptions,
                 generator: Optional[torch.Generator]) -> None:
        self.robot, self.goal, self.batch, self.is_pose, self.o = robot, goal, batch, is_pose, opts
        self.generator = generator
        self.n = n = robot.n_joints
        self.cdt, self.device = cdt, device = goal.dtype, goal.device
        self.G = G = goal.shape[0]
        self.lo = robot.lower.to(dtype=cdt, device=device)
        self.hi = robot.upper.to(dtype=cdt, device=device)
        self.span = self.hi - self.lo
        self.rw = float(opts.rot_weight) if is_pose else 0.0
        self.lambda_min = opts.damping_floor(cdt)
        # ---- per-target state
        self.solved = torch.zeros(G, dtype=torch.bool, device=device)
        self.q_sol = torch.zeros((G, n), dtype=cdt, device=device)
        self.pe_sol = torch.full((G,), math.inf, dtype=cdt, device=device)
        self.re_sol = torch.full((G,), math.inf, dtype=cdt, device=device)
        self.best_E = torch.full((G,), math.inf, dtype=cdt, device=device)  # best weighted error of an in-limit end
        self.best_q = self.lo.expand(G, n).clone() if G else torch.zeros((0, n), dtype=cdt, device=device)
        self.any_E = torch.full((G,), math.inf, dtype=cdt, device=device)  # best end of any seed (for the fallback)
        self.any_q = self.best_q.clone()
        self.seeds_used = torch.zeros(G, dtype=torch.long, device=device)
        self.iters_used = torch.zeros(G, dtype=torch.long, device=device)

    def random_q(self, k: int) -> Tensor:
        """k uniform in-limit configurations (drawn in float64 so both dtypes see the same seeds)."""
        u = torch.rand((k, self.n), generator=self.generator, dtype=torch.float64)
        return (self.lo + u.to(dtype=self.cdt, device=self.device) * self.span)

    # ------------------------------------------------------------------ the pool
    def seed_pool(self, q0: Optional[Tensor]) -> None:
        """The first slots: ``initial_seeds`` per target, the warm start ``q0`` first."""
        n, G, cdt, device = self.n, self.G, self.cdt, self.device
        initial = self.o.initial_seeds
        gi = torch.arange(G, device=device).repeat_interleave(initial)
        q = self.random_q(gi.numel())
        if q0 is not None:
            if not isinstance(q0, Tensor) or q0.shape[-1:] != (n,):
                raise ValueError(f"q0 must be a tensor of shape (..., {n}), got {getattr(q0, 'shape', type(q0))}")
            if not bool(torch.isfinite(q0).all()):
                raise ValueError("q0 has NaN or infinite entries")
            q_start = torch.broadcast_to(q0.detach().to(dtype=cdt, device=device), self.batch + (n,)).reshape(G, n)
            q = q.view(G, initial, n)
            q[:, 0] = q_start
            q = q.view(-1, n)
        self.seeds_used += initial
        self.gi, self.q = gi, q
        self.it = torch.zeros(gi.numel(), dtype=torch.long, device=device)
        self.g_slot = self.goal[gi]
        self.s_E = torch.full((gi.numel(),), math.inf, dtype=cdt, device=device)  # each seed's best in-limit point
        self.s_q = q.clone()

    @property
    def pool_size(self) -> int:
        return self.gi.numel()

    def iterate(self) -> None:
        """One LM iteration of every slot: measure, record solutions and ended seeds, step,
        re-seed or drop the ended slots, and widen the tail."""
        o, G, gi = self.o, self.G, self.gi
        T, J = self.robot.fk_and_jacobian(self.q)
        dp, dw = _errors(T, self.g_slot, self.is_pose)
        pe = torch.linalg.vector_norm(dp, dim=-1)
        conv = pe <= o.pos_tol
        if dw is not None:
            re = torch.linalg.vector_norm(dw, dim=-1)
            conv &= re <= o.rot_tol
            E = pe * pe + (self.rw * re) ** 2
        else:
            re = torch.zeros_like(pe)
            E = pe * pe
        qw = _wrap_into(self.q, self.lo)
        over, q_near = _outside(qw, self.lo, self.hi)  # over > 0: outside the limits by that much (rad)
        inl = over <= 0
        self.iters_used += torch.bincount(gi, minlength=G)
        key = torch.where(inl, E, math.inf)
        better = key < self.s_E
        self.s_E = torch.where(better, key, self.s_E)
        self.s_q = torch.where(better.unsqueeze(-1), qw, self.s_q)
        self.it += 1

        ok = conv & inl
        # a seed that is close and inside the limits but slow (near a singularity, where the
        # damping dominates) gets up to 3 x max_iter before it is given up
        slow_ok = (E < _NEAR_E) & inl & (self.it < 3 * o.max_iter)
        end = conv | ((self.it >= o.max_iter) & ~slow_ok)
        if o.early_reseed:
            # close to a solution (its branch chosen) but outside the limits by more than the margin
            end |= (E < _NEAR_E) & (over > _DUD_MARGIN)
        at_limit = conv & ~inl & (over <= _DUD_MARGIN)
        if bool(at_limit.any()):
            ok = self._try_at_limit(at_limit, ok, q_near, qw, pe, re)
        if bool(ok.any()):
            self._record_solutions(ok, qw, pe, re)
        if bool(end.any()):
            self._record_ends(end, E, qw)
        self.q = self.q + _step(J, dp, dw, self.rw, o.lambda_scale, self.lambda_min)
        self._reseed_or_drop(end)
        if 0 < self.gi.numel() < o.tail_pool:
            self._widen_tail()

    def _try_at_limit(self, at_limit: Tensor, ok: Tensor, q_near: Tensor, qw: Tensor, pe: Tensor,
                      re: Tensor) -> Tensor:
        """Seeds that converged just outside a limit: from their angles moved onto the nearer
        limit, up to ``_AT_LIMIT_ITERS`` projected LM steps (:func:`_refine`). Those that converge
        there become ok slots: ``qw``, ``pe``, ``re`` are overwritten in place for them; returns
        the new ok mask (P,). The others end as converged seeds do (re-seeded)."""
        idx = at_limit.nonzero().squeeze(-1)
        steps: list[int] = []
        qr, per, rer, cr = _refine(self.robot, q_near[idx], self.g_slot[idx], self.is_pose, self.rw, self.lo,
                                   self.hi, self.o.pos_tol, self.o.rot_tol, _AT_LIMIT_ITERS, self.lambda_min, steps)
        self.iters_used.index_add_(0, self.gi[idx], torch.full_like(idx, steps[0]))
        win = idx[cr]
        qw[win], pe[win], re[win] = qr[cr], per[cr], rer[cr]
        ok = ok.clone()
        ok[win] = True
        return ok

    def _record_solutions(self, ok: Tensor, qw: Tensor, pe: Tensor, re: Tensor) -> None:
        """The first ok slot of each unsolved target solves it (deterministic)."""
        gi, G = self.gi, self.G
        slot_ids = torch.arange(gi.numel(), device=self.device)
        first = torch.full((G,), gi.numel(), dtype=torch.long, device=self.device)
        first.scatter_reduce_(0, gi[ok], slot_ids[ok], reduce="amin", include_self=True)
        win = first[first < gi.numel()]
        gw = gi[win]
        new = ~self.solved[gw]
        win, gw = win[new], gw[new]
        self.solved[gw] = True
        self.q_sol[gw] = qw[win]
        self.pe_sol[gw] = pe[win]
        self.re_sol[gw] = re[win]

    def _record_ends(self, end: Tensor, E: Tensor, qw: Tensor) -> None:
        """Remember, per target, the best in-limit point of its ended seeds, and the best end
        point of any seed (the fallback when no seed was ever inside the limits)."""
        G, cdt, device = self.G, self.cdt, self.device
        ends = end.nonzero().squeeze(-1)
        g_e = self.gi[ends]
        for E_store, q_store, E_src, q_src in ((self.best_E, self.best_q, self.s_E, self.s_q),
                                               (self.any_E, self.any_q, E, qw)):
            Es = E_src[ends]
            fin = torch.isfinite(Es)
            sel, gs, Es = ends[fin], g_e[fin], Es[fin]
            if sel.numel() == 0:
                continue
            cand = torch.full((G,), math.inf, dtype=cdt, device=device)
            cand.scatter_reduce_(0, gs, Es, reduce="amin", include_self=True)
            better = cand < E_store
            if bool(better.any()):
                # slot holding the minimum (first one on ties)
                hit = Es == cand[gs]
                pick = torch.full((G,), -1, dtype=torch.long, device=device)
                pick.scatter_reduce_(0, gs[hit], sel[hit], reduce="amin", include_self=False)
                gb = better.nonzero().squeeze(-1)
                E_store[gb] = cand[gb]
                q_store[gb] = q_src[pick[gb]]

    def _reseed_or_drop(self, end: Tensor) -> None:
        """Re-seed ended slots of unsolved targets that still have seeds; drop the rest."""
        gi, device = self.gi, self.device
        alive = ~self.solved[gi]
        if bool(end.any()):
            rs = end & alive
            if bool(rs.any()):
                idx = rs.nonzero().squeeze(-1)
                g_r = gi[idx]
                # seeds are handed out in slot order; a target out of seeds loses the slot
                rank = torch.zeros_like(g_r)
                if idx.numel() > 1:
                    # position of each slot among the re-seeding slots of its target
                    order = torch.argsort(g_r, stable=True)
                    gs = g_r[order]
                    startpos = torch.searchsorted(gs, gs, right=False)
                    rank[order] = torch.arange(gs.numel(), device=device) - startpos
                allowed = self.seeds_used[g_r] + rank < self.o.max_seeds
                give = idx[allowed]
                if give.numel():
                    self.q[give] = self.random_q(give.numel())
                    self.it[give] = 0
                    self.s_E[give] = math.inf
                    self.seeds_used.index_add_(0, g_r[allowed], torch.ones_like(g_r[allowed]))
                alive[idx[~allowed]] = False
        if not bool(alive.all()):
            self.gi, self.q, self.it, self.g_slot = gi[alive], self.q[alive], self.it[alive], self.g_slot[alive]
            self.s_E, self.s_q = self.s_E[alive], self.s_q[alive]

    def _widen_tail(self) -> None:
        """Few slots left: give the unsolved targets parallel seeds (a small batch costs about
        the same per iteration)."""
        o = self.o
        live_g, per = torch.unique(self.gi, return_counts=True)
        room = (o.max_seeds - self.seeds_used[live_g]).clamp_min(0)
        cap = min(o.max_parallel, o.tail_pool // max(live_g.numel(), 1))
        want = torch.minimum(cap - per, room).clamp_min(0)
        if bool((want > 0).any()):
            add_g = live_g.repeat_interleave(want)
            self.seeds_used.index_add_(0, add_g, torch.ones_like(add_g))
            self.gi = torch.cat((self.gi, add_g))
            self.q = torch.cat((self.q, self.random_q(add_g.numel())))
            self.it = torch.cat((self.it, torch.zeros_like(add_g)))
            self.s_E = torch.cat((self.s_E, torch.full((add_g.numel(),), math.inf, dtype=self.cdt, device=self.device)))
            self.s_q = torch.cat((self.s_q, self.q[-add_g.numel():]))
            self.g_slot = torch.cat((self.g_slot, self.goal[add_g]))

    # ------------------------------------------------------------------ after the search
    def polish(self) -> None:
        """One more Gauss-Newton step takes a solution at the tolerance (1e-5) to rounding
        level, nearly free next to the search; kept only if it is better and in limits."""
        if not bool(self.solved.any()):
            return
        robot, is_pose, rw = self.robot, self.is_pose, self.rw
        win = self.solved.nonzero().squeeze(-1)
        qs, gs = self.q_sol[win], self.goal[win]
        T, J = robot.fk_and_jacobian(qs)
        dp, dw = _errors(T, gs, is_pose)
        qn = _wrap_into(qs + _step(J, dp, dw, rw, self.o.lambda_scale, self.lambda_min), self.lo)
        dpn, dwn = _errors(robot.fk(qn), gs, is_pose)
        pen = torch.linalg.vector_norm(dpn, dim=-1)
        ren = torch.linalg.vector_norm(dwn, dim=-1) if dwn is not None else torch.zeros_like(pen)
        take = (qn <= self.hi).all(-1) & (pen <= self.pe_sol[win]) & (ren <= self.re_sol[win])
        self.q_sol[win] = torch.where(take.unsqueeze(-1), qn, qs)
        self.pe_sol[win] = torch.where(take, pen, self.pe_sol[win])
        self.re_sol[win] = torch.where(take, ren, self.re_sol[win])

    def fall_back(self) -> None:
        """Targets no seed solved: the best in-limit end, else the clamped best end, refined by
        monotone clamped LM (:func:`_refine`)."""
        fail = (~self.solved).nonzero().squeeze(-1)
        if not fail.numel():
            return
        use_any = ~torch.isfinite(self.best_E[fail])
        qf = torch.where(use_any.unsqueeze(-1), self.any_q[fail].clamp(self.lo, self.hi), self.best_q[fail])
        o = self.o
        self.q_sol[fail], self.pe_sol[fail], self.re_sol[fail], self.solved[fail] = _refine(
            self.robot, qf, self.goal[fail], self.is_pose, self.rw, self.lo, self.hi, o.pos_tol, o.rot_tol,
            o.refine_iters, self.lambda_min
        )

    def result(self, target: Tensor) -> IKResult:
        """The IKResult in the target's dtype (errors and convergence re-measured, and one step
        taken, in the target's precision where the search ran in another)."""
        robot, is_pose, rw, o = self.robot, self.is_pose, self.rw, self.o
        out_dtype, batch, n = target.dtype, self.batch, self.n
        q_sol, solved, pe_sol, re_sol = self.q_sol, self.solved, self.pe_sol, self.re_sol
        if self.cdt != out_dtype:
            q_out = q_sol.to(out_dtype).clamp(robot.lower.to(out_dtype), robot.upper.to(out_dtype))
            g_out = target.detach().reshape(self.goal.shape)
            J, dp, dw, pe_sol, re_sol, E = _measure(robot, q_out, g_out, is_pose, rw)
            if o.polish:  # one step in the target's precision
                lo_o, hi_o = robot.lower.to(out_dtype), robot.upper.to(out_dtype)
                lam_o = o.damping_floor(out_dtype)  # the user's lambda_min, else the target dtype's floor
                qn = _wrap_into(q_out + _step(J, dp, dw, rw, o.lambda_scale, lam_o), lo_o)
                _, _, _, pen, ren, En = _measure(robot, qn, g_out, is_pose, rw)
                take = (qn <= hi_o).all(-1) & (En < E)
                q_out = torch.where(take.unsqueeze(-1), qn, q_out)
                pe_sol, re_sol = torch.where(take, pen, pe_sol), torch.where(take, ren, re_sol)
            solved = (pe_sol <= o.pos_tol) & (re_sol <= o.rot_tol)
            q_sol = q_out
        return IKResult(
            q=q_sol.to(out_dtype).reshape(batch + (n,)),
            converged=solved.reshape(batch),
            pos_err=pe_sol.to(out_dtype).reshape(batch),
            rot_err=re_sol.to(out_dtype).reshape(batch),
            iterations=self.iters_used.reshape(batch),
            seeds=self.seeds_used.reshape(batch),
        )


def solve_lm(
    robot,
    target: Tensor,
    *,
    q0: Optional[Tensor] = None,
    options: Optional[LMOptions] = None,
    seed: Optional[int] = 0,
    generator: Optional[torch.Generator] = None,
    dtype: Optional[torch.dtype] = None,
    **settings: Any,
) -> IKResult:
    """Batched IK by Levenberg-Marquardt with re-seeding (see the module docstring).

    Args:
        robot: a :class:`~dhlearn.robot.Robot` (any revolute DH arm).
        target: (..., 4, 4) tool poses, or (..., 3) tool positions (position-only mode), in the
            base frame (m). Sets the result's dtype and device.
        q0: optional warm start, (n,) or (..., n) broadcastable to the batch (rad); tried first.
        options: the solver's settings (:class:`LMOptions`; default ``LMOptions()``).
        seed: seed of the random initial configurations (deterministic results); None draws
            from torch's global generator. Ignored when ``generator`` is given.
        generator: a CPU :class:`torch.Generator` for the initial configurations.
        dtype: compute dtype (default: the target's).
        **settings: fields of :class:`LMOptions` that override ``options`` (``pos_tol=1e-6``).
    Returns:
        :class:`~dhlearn.ik.result.IKResult` with batch shape ``target.shape[:-2]`` (poses) or
        ``target.shape[:-1]`` (positions).
    """
    is_pose, batch, goal = flatten_target(target, dtype)
    opts = dataclasses.replace(options or LMOptions(), **settings)
    if generator is None and seed is not None:
        generator = torch.Generator().manual_seed(int(seed))
    search = _Search(robot, goal, batch, is_pose, opts, generator)
    search.seed_pool(q0)
    while search.pool_size > 0:
        search.iterate()
    if opts.polish:
        search.polish()
    search.fall_back()
    return search.result(target)
