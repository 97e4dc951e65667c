"""Straight-through surrogates: the forward pass of the real op, a gradient that does not stop.

A clip stops gradients wherever it binds: an arm whose velocity limit binds every period, or whose
action saturates, gives the policy no gradient at all through the rollout. :func:`st_clamp`
returns exactly ``x.clamp(lo, hi)`` (the same op, so the rollout is bit for bit the real model)
and passes the incoming gradient to ``x`` unchanged, as if the clip were the identity.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["st_clamp"]


class _StraightThroughClamp(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, x: Tensor, lo: Any, hi: Any) -> Tensor:  # type: ignore[override]
        return x.clamp(lo, hi)

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None, None]:  # type: ignore[override]
        return grad, None, None


def st_clamp(x: Tensor, lo: Any = None, hi: Any = None) -> Tensor:
    """``x.clamp(lo, hi)`` forward (identical result), identity backward (to ``x`` only).

    x: (...) tensor; lo, hi: floats, None or tensors broadcastable to x -> same shape as x.
    """
    return _StraightThroughClamp.apply(x, lo, hi)
