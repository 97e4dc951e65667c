"""Batched, differentiable DH forward kinematics and geometric Jacobian of revolute chains.

All kernels are pure functions of tensors. dtype and device follow the joint tensor ``q``;
DH parameters may be plain tensors or ``nn.Parameter`` (calibration): gradients flow to both.

The chain is composed column by column (x, y, z axes and origin of each frame, each a
``(..., 3)`` tensor) instead of multiplying 4x4 matrices: a DH step only mixes two columns at a
time, so this costs a few fused multiply-adds per joint and runs several times faster than a
chain of batched 4x4 matmuls, for any DH robot.
"""

from __future__ import annotations

import math
from typing import Sequence, Union

import torch
from torch import Tensor

from dhlearn.convention import DHConvention

__all__ = ["dh_transform", "fk_chain", "jacobian_chain", "fk_and_jacobian", "position_jacobian_columns",
           "fk_position", "check_joint_shape"]


def check_joint_shape(q: Tensor, n: int) -> None:
    """Raise a ValueError naming the expected shape unless ``q`` is ``(..., n)``."""
    if not isinstance(q, Tensor):
        raise TypeError(f"q must be a torch.Tensor of shape (..., {n}), got {type(q).__name__}")
    if q.ndim == 0 or q.shape[-1] != n:
        raise ValueError(f"q must have shape (..., {n}) for this {n}-joint arm, got {tuple(q.shape)}")
    if not q.is_floating_point():
        raise TypeError(f"q must be a floating-point tensor (float32 or float64), got {q.dtype}")


def dh_transform(theta: Tensor, d: Tensor, a: Tensor, alpha: Tensor, convention: DHConvention) -> Tensor:
    """One DH link transform ``T_{i-1,i}``, broadcast over all arguments.

    Standard: ``RotZ(theta) TransZ(d) TransX(a) RotX(alpha)``::

        [[ct, -st ca,  st sa, a ct],
         [st,  ct ca, -ct sa, a st],
         [ 0,     sa,     ca,    d],
         [ 0,      0,      0,    1]]

    Modified (Craig): ``RotX(alpha) TransX(a) RotZ(theta) TransZ(d)``::

        [[ct,    -st,    0,     a],
         [st ca,  ct ca, -sa, -sa d],
         [st sa,  ct sa,  ca,  ca d],
         [ 0,      0,     0,    1]]

    Args:
        theta, d, a, alpha: broadcastable tensors (rad, m, m, rad).
    Returns:
        (..., 4, 4) homogeneous transform.
    """
    theta, d, a, alpha = torch.broadcast_tensors(theta, d, a, alpha)
    ct, st, ca, sa = theta.cos(), theta.sin(), alpha.cos(), alpha.sin()
    zero, one = torch.zeros_like(ct), torch.ones_like(ct)
    if convention is DHConvention.STANDARD:
        rows = [
            [ct, -st * ca, st * sa, a * ct],
            [st, ct * ca, -ct * sa, a * st],
            [zero, sa, ca, d],
        ]
    elif convention is DHConvention.MODIFIED:
        rows = [
            [ct, -st, zero, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
        ]
    else:  # pragma: no cover - enum is closed
        raise ValueError(f"unknown DH convention {convention!r}")
    rows.append([zero, zero, zero, one])
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


Param = Union[Tensor, Sequence[float]]
_HALF_PI = math.pi / 2


_BASIS_CACHE: dict[tuple[torch.dtype, torch.device], tuple[Tensor, ...]] = {}


def _basis(dtype: torch.dtype, device: torch.device) -> tuple[Tensor, ...]:
    """Constant columns (3, 1): e_x, e_y, e_z and 0.

    Cached per dtype/device because building them costs more than a batch-1 FK. They are never
    written to (every update in the chain makes a new tensor).
    """
    key = (dtype, device)
    if key not in _BASIS_CACHE:
        eye = torch.eye(3, dtype=dtype, device=device).unsqueeze(-1)
        zero = torch.zeros((3, 1), dtype=dtype, device=device)
        _BASIS_CACHE[key] = (eye[0], eye[1], eye[2], zero)
    return _BASIS_CACHE[key]


def _to_batch_major(x: Tensor) -> Tensor:
    """(C, B) -> (B, C) contiguous: the transposition between the two layouts.

    Done as an NCHW -> channels-last conversion of a (1, C, B, 1) image, whose kernel is
    a blocked transpose: 1.5-3x faster here than ``x.t().contiguous()`` at B = 100k.
    """
    C, B = x.shape
    y = x.reshape(1, C, B, 1).contiguous(memory_format=torch.channels_last)
    return y.permute(0, 2, 3, 1).reshape(B, C)


def _assemble(x: Tensor, y: Tensor, z: Tensor, p: Tensor, batch: torch.Size) -> Tensor:
    """Columns (3, B) (or (3, 1)) x4 -> (*batch, 4, 4).

    Built components-first as a contiguous (4 rows, 4 columns, B) block, then transposed once.
    """
    B = math.prod(batch)
    buf = x.new_empty((4, 4, B))
    for k, col in enumerate((x, y, z, p)):
        buf[:3, k] = col
    buf[3, :3] = 0.0
    buf[3, 3] = 1.0
    return _to_batch_major(buf.reshape(16, B)).reshape(batch + (4, 4))


def _cross(u: Tensor, v: Tensor) -> Tensor:
    """u x v for (3, ...) columns (component-wise; faster than linalg.cross on this layout)."""
    return torch.stack(
        (
            torch.addcmul(u[1] * v[2], u[2], v[1], value=-1.0),
            torch.addcmul(u[2] * v[0], u[0], v[2], value=-1.0),
            torch.addcmul(u[0] * v[1], u[1], v[0], value=-1.0),
        )
    )


def _is_const(v: Param) -> bool:
    return not isinstance(v, Tensor)


def _add_scaled(p: Tensor, k, v: Tensor) -> Tensor:
    """p + k v, folding constant k (a Python float): 0 -> nothing, otherwise one fused add."""
    if isinstance(k, float):
        return p if k == 0.0 else torch.add(p, v, alpha=k)
    return p + k * v


def _rot_x(y: Tensor, z: Tensor, alpha) -> tuple[Tensor, Tensor]:
    """Columns y, z of R RotX(alpha): y' = ca y + sa z, z' = ca z - sa y."""
    if isinstance(alpha, float):
        if alpha == 0.0:
            return y, z
        if abs(alpha - _HALF_PI) < 1e-15:
            return z, -y
        if abs(alpha + _HALF_PI) < 1e-15:
            return -z, y
        ca, sa = math.cos(alpha), math.sin(alpha)
        return torch.add(ca * y, z, alpha=sa), torch.add(ca * z, y, alpha=-sa)
    ca, sa = alpha.cos(), alpha.sin()
    return ca * y + sa * z, ca * z - sa * y


def _rot_z(x: Tensor, y: Tensor, c: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
    """Columns x, y of R RotZ(theta); columns (3, B), c and s (B,)."""
    return torch.addcmul(c * x, s, y), torch.addcmul(c * y, s, x, value=-1.0)


def _walk(
    q: Tensor,
    alpha: Param,
    a: Param,
    d: Param,
    theta_offset: Param,
    convention: DHConvention,
    T_last_tool: Tensor | None,
    want_frames: bool,
    want_jacobian: bool,
    want_pose: bool = True,
):
    """Compose the chain over the flattened batch.

    Frame columns are kept components-first, ``(3, B)``, so that the per-joint cosines
    ``(B,)`` broadcast along the contiguous axis (several times faster than ``(B, 3)``).

    Parameters given as Python floats are constants and folded (zero offsets and lengths skip
    their terms, +-90 deg twists become column swaps); tensors are used as they are, so
    gradients reach them.

    Returns ``(x, y, z, p)`` of the tool, the list of frames (if asked) and the joint axes and
    origins (if asked), each column ``(3, B)`` (or ``(3,)`` before the first joint).
    """
    n = alpha.shape[-1] if isinstance(alpha, Tensor) else len(alpha)  # (n,) or (B, n)
    check_joint_shape(q, n)
    dtype, device = q.dtype, q.device
    alpha_, a_, d_, off_ = (
        [float(v) for v in t] if _is_const(t) else t.to(dtype=dtype, device=device).unbind(-1)  # type: ignore[union-attr]
        for t in (alpha, a, d, theta_offset)
    )
    qt = torch.stack(q.reshape(-1, n).unbind(-1))  # (n, B); faster than .t().contiguous()
    if _is_const(theta_offset):
        if any(off_):
            qt = qt + torch.tensor(off_, dtype=dtype, device=device).unsqueeze(-1)
    else:
        off_t = theta_offset.to(dtype=dtype, device=device)  # type: ignore[union-attr]
        # (n,) one arm: a column; (B, n) one arm per configuration: its transpose
        qt = qt + (off_t.unsqueeze(-1) if off_t.dim() == 1 else off_t.reshape(-1, n).t())
    cs, ss = qt.cos().unbind(0), qt.sin().unbind(0)

    x, y, z, p = _basis(dtype, device)  # (3, 1) each: broadcast over B
    frames = [(x, y, z, p)] if want_frames else None
    axes: list[Tensor] = []
    origins: list[Tensor] = []
    modified = convention is DHConvention.MODIFIED
    for i in range(n):
        c, s = cs[i], ss[i]
        if modified:
            # T <- T RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)
            p = _add_scaled(p, a_[i], x)
            y, z = _rot_x(y, z, alpha_[i])
            # the last RotZ only turns x and y, which a Jacobian-only call never reads
            if want_pose or want_frames or T_last_tool is not None or i < n - 1:
                x, y = _rot_z(x, y, c, s)
            p = _add_scaled(p, d_[i], z)
            if want_jacobian:
                axes.append(z)
                origins.append(p)
        else:
            # T <- T RotZ(theta_i) TransZ(d_i) TransX(a_i) RotX(alpha_i); joint i turns about z_{i-1}
            if want_jacobian:
                axes.append(z)
                origins.append(p)
            x, y = _rot_z(x, y, c, s)
            p = _add_scaled(_add_scaled(p, d_[i], z), a_[i], x)
            y, z = _rot_x(y, z, alpha_[i])
        if want_frames:
            frames.append((x, y, z, p))  # type: ignore[union-attr]
    if T_last_tool is not None:
        Tt = T_last_tool.to(dtype=dtype, device=device)
        R, t = Tt[:3, :3], Tt[:3, 3]
        p = p + t[0] * x + t[1] * y + t[2] * z
        x, y, z = [R[0, k] * x + R[1, k] * y + R[2, k] * z for k in range(3)]
    return (x, y, z, p), frames, axes, origins


def _fill_linear(buf: Tensor, axes: list[Tensor], origins: list[Tensor], p: Tensor) -> None:
    """Write the linear Jacobian columns ``z_i x (p - o_i)`` into rows 0..2 of buf (3 or 6, n, B).

    (buf is the base tensor, not a view: the ONNX tracer records writes into it, not into views of views.)

    An origin that *is* the tool-point tensor ``p`` (the chain added no offset after joint i:
    a spherical wrist with the tool at its centre) has a zero lever arm: its column is exactly
    zero and the cross product is skipped.
    """
    B = buf.shape[-1]
    p_tool = p.expand(3, B)
    # without autograd, the cross products are written straight into the block; not while
    # tracing (ONNX export), where out= writes into views are not recorded faithfully
    direct = not torch.jit.is_tracing() and (
        not torch.is_grad_enabled() or not (p.requires_grad or any(z.requires_grad for z in axes))
    )
    for i, (z, o) in enumerate(zip(axes, origins)):
        if o is p:
            buf[:3, i] = 0.0
        elif direct:
            z, r = z.expand(3, B), p_tool - o
            for k, (u, v) in enumerate(((1, 2), (2, 0), (0, 1))):
                torch.addcmul(z[u] * r[v], z[v], r[u], value=-1.0, out=buf[k, i])
        else:
            buf[:3, i] = _cross(z.expand(3, B), p_tool - o)


def _jacobian(axes: list[Tensor], origins: list[Tensor], p: Tensor, batch: torch.Size) -> Tensor:
    """Columns ``[z_i x (p - o_i); z_i]`` from (3, B) axes and origins -> (*batch, 6, n).

    ``p`` is the tool point as the walk left it. Each column is written into a contiguous
    (6, n, B) block, then one transposing copy.
    """
    B = math.prod(batch)
    n = len(axes)
    buf = p.new_empty((6, n, B))
    _fill_linear(buf, axes, origins, p)
    for i, z in enumerate(axes):
        buf[3:, i] = z
    return _to_batch_major(buf.reshape(6 * n, B)).reshape(batch + (6, n))


def position_jacobian_columns(
    q: Tensor,
    alpha: Param,
    a: Param,
    d: Param,
    theta_offset: Param,
    convention: DHConvention,
    T_last_tool: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Tool point and position Jacobian in the kernel's own components-first layout.

    For consumers that work on rows of the batch (the reach env's observation): no 4x4
    assembly, no angular rows and no transposition to batch-major.

    Args:
        q: (B, n) joint angles (rad); other arguments as :func:`fk_chain`.
    Returns:
        ``p_base_tool`` (3, B) (m) and ``Jp`` (3, n, B) (m/rad): ``Jp[k, i]`` is the k-th
        component of the tool point's velocity per unit velocity of joint i.
    """
    if q.dim() != 2:
        raise ValueError(f"q must be (B, n), got shape {tuple(q.shape)}")
    (_, _, _, p), _, axes, origins = _walk(q, alpha, a, d, theta_offset, convention, T_last_tool, False, True,
                                           want_pose=False)
    B = q.shape[0]
    buf = q.new_empty((3, len(axes), B))
    _fill_linear(buf, axes, origins, p)
    return p.expand(3, B), buf


def fk_position(
    q: Tensor,
    alpha: Param,
    a: Param,
    d: Param,
    theta_offset: Param,
    convention: DHConvention,
    T_last_tool: Tensor | None = None,
) -> Tensor:
    """Tool point only: q (..., n) rad -> (..., 3) m, differentiable in q and in tensor DH parameters.

    The cheapest FK for a loss on positions (a reach reward, backpropagated through a rollout): no
    4x4 assembly, and with no tool transform the last joint's rotation is skipped. The DH
    parameters may be (n,) (one arm) or (B, n) with ``q`` (B, n) (one arm per configuration:
    domain randomization over the DH table). Its gradient in q is the position rows of
    :func:`jacobian_chain` (``position_jacobian_columns`` gives them without autograd).
    """
    (_, _, _, p), _, _, _ = _walk(q, alpha, a, d, theta_offset, convention, T_last_tool, False, False,
                                  want_pose=False)
    batch = q.shape[:-1]
    return p.expand(3, math.prod(batch)).t().reshape(batch + (3,))


# Below this many configurations, with constant DH parameters, FK is a product of 4x4 matrices
# with the constant parts pre-multiplied: ~20 torch dispatches instead of ~65, which is what
# bounds latency at batch 1. Larger batches use the column walk (far less memory traffic).
_FEW = 4
_FEW_CACHE: dict[tuple, tuple] = {}


def _few_constants(alpha, a, d, off, convention: DHConvention, dtype, device):
    """Constant factors of ``T = C_0 Rz(theta_1) C_1 ... Rz(theta_n) C_n`` and the Rz basis."""
    key = (tuple(alpha), tuple(a), tuple(d), tuple(off), convention, dtype, device)
    hit = _FEW_CACHE.get(key)
    if hit is not None:
        return hit
    n = len(alpha)
    f64 = torch.float64
    zero = torch.zeros(n, dtype=f64)
    t = lambda v: torch.tensor(v, dtype=f64)  # noqa: E731
    # the link transform at theta = 0 split around the joint rotation:
    # modified: RotX TransX | RotZ | TransZ;  standard: | RotZ | TransZ TransX RotX
    if convention is DHConvention.MODIFIED:
        left = dh_transform(zero, zero, t(a), t(alpha), convention)
        right = dh_transform(zero, t(d), zero, zero, convention)
    else:
        left = torch.eye(4, dtype=f64).expand(n, 4, 4)
        right = dh_transform(zero, t(d), t(a), t(alpha), convention)
    C = torch.empty(n + 1, 4, 4, dtype=f64)
    C[0] = left[0]
    for i in range(n):
        C[i + 1] = right[i] @ left[i + 1] if i + 1 < n else right[i]
    Ec = torch.zeros(4, 4, dtype=f64)
    Ec[0, 0] = Ec[1, 1] = 1.0
    Es = torch.zeros(4, 4, dtype=f64)
    Es[1, 0], Es[0, 1] = 1.0, -1.0
    E0 = torch.zeros(4, 4, dtype=f64)
    E0[2, 2] = E0[3, 3] = 1.0
    cast = lambda t: t.to(dtype=dtype, device=device)  # noqa: E731
    # None marks factors that are identities (skipped: each torch call costs ~2 us at batch 1)
    C0 = None if torch.equal(C[0], torch.eye(4, dtype=f64)) else cast(C[0])
    off_t = cast(torch.tensor(off, dtype=f64)) if any(off) else None
    out = (C0, cast(C[1:]), off_t, cast(Ec), cast(Es), cast(E0))
    _FEW_CACHE[key] = out
    return out


def _fk_few(q: Tensor, alpha, a, d, off, convention: DHConvention, T_last_tool: Tensor | None) -> Tensor:
    """FK for a handful of configurations: q (..., n) -> (..., 4, 4); constant parameters only."""
    C0, C_rest, off_t, Ec, Es, E0 = _few_constants(alpha, a, d, off, convention, q.dtype, q.device)
    theta = (q if off_t is None else q + off_t)[..., None, None]  # (..., n, 1, 1)
    Rz = torch.addcmul(torch.addcmul(E0, theta.cos(), Ec), theta.sin(), Es)  # (..., n, 4, 4)
    Ms = (Rz @ C_rest).unbind(-3)
    T = Ms[0] if C0 is None else C0 @ Ms[0]
    for M in Ms[1:]:
        T = T @ M
    if T_last_tool is not None:
        T = T @ T_last_tool.to(dtype=q.dtype, device=q.device)
    return T


def fk_chain(
    q: Tensor,
    alpha: Param,
    a: Param,
    d: Param,
    theta_offset: Param,
    convention: DHConvention,
    T_last_tool: Tensor | None = None,
    all_frames: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Forward kinematics of a revolute DH chain.

    Args:
        q: (..., n) joint angles (rad). Sets dtype and device of the result.
        alpha, a, d, theta_offset: (n,) DH parameters (rad, m, m, rad) in ``convention``:
            tensors (differentiable, e.g. ``nn.Parameter``) or sequences of Python floats
            (constants, folded into the kernel: faster).
        T_last_tool: (4, 4) tool transform after the last DH frame, or None for identity.
        all_frames: also return every DH frame.

    Returns:
        ``T_base_tool``: (..., 4, 4); with ``all_frames``, also ``T_base_frames``:
        (..., n+1, 4, 4) holding frames 0 (the base) to n (before the tool transform).
    """
    if not isinstance(q, Tensor):  # before q.shape: a list gets the named TypeError, not an AttributeError
        check_joint_shape(q, alpha.shape[-1] if isinstance(alpha, Tensor) else len(alpha))
    batch = q.shape[:-1]
    if not all_frames and all(map(_is_const, (alpha, a, d, theta_offset))) and math.prod(batch) <= _FEW:
        check_joint_shape(q, len(alpha))
        return _fk_few(q, alpha, a, d, theta_offset, convention, T_last_tool)
    (x, y, z, p), frames, _, _ = _walk(q, alpha, a, d, theta_offset, convention, T_last_tool, all_frames, False)
    T = _assemble(x, y, z, p, batch)
    if not all_frames:
        return T
    Ts = [_assemble(*f, batch) for f in frames]  # type: ignore[union-attr]
    return T, torch.stack(Ts, dim=-3)


def fk_and_jacobian(
    q: Tensor,
    alpha: Param,
    a: Param,
    d: Param,
    theta_offset: Param,
    convention: DHConvention,
    T_last_tool: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Tool pose and geometric Jacobian in one pass (the IK inner loop).

    Returns:
        ``T_base_tool``: (..., 4, 4) and ``J``: (..., 6, n), rows ``[v; omega]`` of the tool
        point's linear (m/rad) and the tool's angular (rad/rad) velocity in the base frame.
    """
    (x, y, z, p), _, axes, origins = _walk(q, alpha, a, d, theta_offset, convention, T_last_tool, False, True)
    batch = q.shape[:-1]
    return _assemble(x, y, z, p, batch), _jacobian(axes, origins, p, batch)


def jacobian_chain(
    q: Tensor,
    alpha: Param,
    a: Param,
    d: Param,
    theta_offset: Param,
    convention: DHConvention,
    T_last_tool: Tensor | None = None,
) -> Tensor:
    """Geometric Jacobian at the tool point in the base frame: q (..., n) -> (..., 6, n).

    Column i is ``[z_i x (p_tool - o_i); z_i]`` with z_i, o_i the axis and a point of joint i.
    """
    (_, _, _, p), _, axes, origins = _walk(q, alpha, a, d, theta_offset, convention, T_last_tool, False, True,
                                           want_pose=False)
    batch = q.shape[:-1]
    return _jacobian(axes, origins, p, batch)
