"""The result of a batched IK query."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

__all__ = ["IKResult"]


@dataclass(frozen=True)
class IKResult:
    """Solutions of a batch of IK targets with batch shape ``(...)``.

    Attributes:
        q: (..., n) joint angles (rad), always within the joint limits. Where ``converged`` is
            False, the closest in-limit configuration found.
        converged: (...,) bool, both errors within their tolerances.
        pos_err: (...,) position error ``|p_goal - p(q)|`` (m).
        rot_err: (...,) rotation error ``|log(R_goal R(q)^T)|`` (rad); 0 in position-only mode.
        iterations: (...,) int64, solver iterations spent on the target (summed over its seeds).
        seeds: (...,) int64, initial configurations tried for the target.
    """

    q: Tensor
    converged: Tensor
    pos_err: Tensor
    rot_err: Tensor
    iterations: Tensor
    seeds: Tensor

    @property
    def success_rate(self) -> float:
        """Fraction of targets that converged."""
        return float(self.converged.float().mean()) if self.converged.numel() else 1.0

    def __len__(self) -> int:
        return self.converged.numel()
