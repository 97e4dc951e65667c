"""st_clamp at its edges (issue 16): the forward pass is exactly ``clamp`` with each bound alone,
both, tensor bounds and values sitting on a bound; the backward pass is the identity to ``x``
(also where the clip binds, also at a bound) and nothing to the bounds."""

from __future__ import annotations

import pytest
import torch

from dhlearn.learn.surrogate import st_clamp

X = torch.tensor([-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0], dtype=torch.float64)


@pytest.mark.parametrize("lo, hi", [(-1.0, 1.0), (-1.0, None), (None, 1.0), (0.0, 0.0), (-0.5, 2.0)])
def test_forward_is_clamp_bit_for_bit(lo, hi):
    got = st_clamp(X, lo, hi)
    assert torch.equal(got, X.clamp(lo, hi)) and got.dtype == X.dtype


def test_each_bound_defaults_to_none():
    assert torch.equal(st_clamp(X, -1.0), X.clamp(-1.0, None))
    assert torch.equal(st_clamp(X, hi=1.0), X.clamp(None, 1.0))
    with pytest.raises(RuntimeError):  # like clamp: at least one bound
        st_clamp(X)


def test_tensor_bounds_broadcast():
    lo = torch.tensor([-1.0, 0.0, -3.0, 0.25, 0.5, 1.5, -9.0], dtype=torch.float64)
    hi = lo + 1.0
    assert torch.equal(st_clamp(X, lo, hi), torch.clamp(X, lo, hi))
    b = X.expand(3, -1)
    assert torch.equal(st_clamp(b, lo, hi), torch.clamp(b, lo, hi))


def test_gradient_passes_unchanged_where_the_clip_binds_and_at_the_bound():
    x = X.clone().requires_grad_(True)
    w = torch.arange(1.0, 8.0, dtype=torch.float64)
    (st_clamp(x, -1.0, 1.0) * w).sum().backward()
    assert torch.equal(x.grad, w)  # the real clamp's gradient is 0 at -2 and 2: here it is w
    x2 = X.clone().requires_grad_(True)
    (x2.clamp(-1.0, 1.0) * w).sum().backward()
    assert x2.grad[0] == 0 and x2.grad[-1] == 0  # what the surrogate is for


def test_no_gradient_reaches_tensor_bounds():
    lo = torch.full_like(X, -1.0).requires_grad_(True)
    hi = torch.full_like(X, 1.0).requires_grad_(True)
    x = X.clone().requires_grad_(True)
    st_clamp(x, lo, hi).sum().backward()
    assert lo.grad is None and hi.grad is None and torch.equal(x.grad, torch.ones_like(X))
