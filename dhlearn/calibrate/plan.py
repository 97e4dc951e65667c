"""Pose planning: N in-limit configurations that make the identification well determined.

Criterion: D-optimality, ``log det(sum_k J_k^T J_k)`` of the identification Jacobian of the
identifiable parameters (columns scaled to unit RMS over the candidates, so metres and radians
weigh alike), at the nominal geometry. Greedy: from a pool of random in-limit candidates, add the
pose that raises the determinant most (a rank-3 update, evaluated for all candidates at once),
then exchange passes swap a chosen pose for a better candidate while that helps. Also reported:
the observability index ``O1 = (s_1 ... s_P)^(1/P) / sqrt(N)`` (Borm and Menq) of the plan and of
N random poses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from dhlearn.calibrate.identify import select_parameters
from dhlearn.calibrate.model import Geometry, param_names

__all__ = ["Plan", "plan_poses", "observability", "DEFAULT_CANDIDATES", "DEFAULT_MARGIN"]

DEFAULT_CANDIDATES = 4000
DEFAULT_MARGIN = 0.05  # fraction of each joint's range kept free at either limit
_RIDGE = 1e-9  # makes the information matrix of the first few poses invertible
_F64 = torch.float64


@dataclass
class Plan:
    q: Tensor  # (N, n) rad
    free: list[str]
    logdet: float
    o1: float
    o1_random: float  # the same index for N random in-limit poses


def observability(A_blocks: Tensor) -> float:
    """O1 of stacked per-pose Jacobians (N, 3, P): geometric mean of the singular values / sqrt(N)."""
    N, _, P = A_blocks.shape
    s = torch.linalg.svdvals(A_blocks.reshape(-1, P))
    return float(torch.exp(torch.log(s.clamp_min(1e-300)).mean()) / math.sqrt(N))


def plan_poses(config: Any, n: int, *, frame: str = "device", seed: int = 0, candidates: int = DEFAULT_CANDIDATES,
               margin: float = DEFAULT_MARGIN, exchange_passes: int = 3) -> Plan:
    """Choose ``n`` poses for calibrating ``config`` (see the module docstring)."""
    if n < 1:
        raise ValueError(f"N must be >= 1, got {n}")
    if not 0 <= margin < 0.5:
        raise ValueError(f"margin must be in [0, 0.5), got {margin}")
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(config.lower, dtype=_F64), torch.tensor(config.upper, dtype=_F64)
    lo, hi = lo + margin * (hi - lo), hi - margin * (hi - lo)
    C = max(candidates, 2 * n)
    qc = lo + torch.rand((C, config.n_joints), generator=gen, dtype=_F64) * (hi - lo)
    g = Geometry.from_config(config)
    free, _ = select_parameters(g, qc, frame=frame)
    names = param_names(config.n_joints)
    J = g.jacobian(qc)[:, :3][..., [names.index(k) for k in free]]  # (C, 3, P)
    J = J / J.pow(2).mean((0, 1)).sqrt()  # unit RMS columns
    P = J.shape[-1]
    JP = J.reshape(-1, P)

    def gains(Minv: Tensor) -> Tensor:
        """log det(I + J_k Minv J_k^T) for every candidate k: (C,). Elementwise 3x3 algebra:
        far faster than batched matmuls and determinants of C tiny matrices."""
        JM = (JP @ Minv).reshape(-1, 3, P)
        G = (JM.unsqueeze(2) * J.unsqueeze(1)).sum(-1)  # (C, 3, 3)
        G = G + torch.eye(3, dtype=_F64)
        det = (G[:, 0, 0] * (G[:, 1, 1] * G[:, 2, 2] - G[:, 1, 2] * G[:, 2, 1])
               - G[:, 0, 1] * (G[:, 1, 0] * G[:, 2, 2] - G[:, 1, 2] * G[:, 2, 0])
               + G[:, 0, 2] * (G[:, 1, 0] * G[:, 2, 1] - G[:, 1, 1] * G[:, 2, 0]))
        return torch.log(det)

    M = _RIDGE * torch.eye(P, dtype=_F64)
    chosen: list[int] = []
    for _ in range(n):
        gain = gains(torch.linalg.inv(M))
        if chosen:
            gain[chosen] = -torch.inf
        k = int(gain.argmax())
        chosen.append(k)
        M = M + J[k].T @ J[k]
    for _ in range(exchange_passes):  # Fedorov-style exchange: drop one, add the best
        changed = False
        for pos in range(n):
            k_old = chosen[pos]
            M_minus = M - J[k_old].T @ J[k_old]
            gain = gains(torch.linalg.inv(M_minus))
            g_old = float(gain[k_old])
            gain[[c for c in chosen if c != k_old]] = -torch.inf
            k_new = int(gain.argmax())
            if k_new != k_old and float(gain[k_new]) > g_old + 1e-9:
                chosen[pos] = k_new
                M = M_minus + J[k_new].T @ J[k_new]
                changed = True
        if not changed:
            break
    rand = torch.randperm(C, generator=gen)[:n]
    return Plan(q=qc[chosen], free=free, logdet=float(torch.logdet(M)), o1=observability(J[chosen]),
                o1_random=observability(J[rand]))
