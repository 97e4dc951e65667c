"""``Robot``: a DH arm as a torch module over the pure kernels in :mod:`dhlearn.kinematics`.

DH parameters, limits and the tool transform are registered buffers (or ``nn.Parameter`` with
``learnable=True``, for calibration from measured poses), so ``robot.to(device)`` moves them
and ``state_dict()`` saves them. Kernels take dtype and device from ``q``.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from dhlearn.config import RobotConfig, load_robot_config
from dhlearn.convention import DHConvention
from dhlearn.ik import solve
from dhlearn.kinematics import fast
from dhlearn.kinematics.dh import (check_joint_shape, fk_and_jacobian, fk_chain, fk_position, jacobian_chain,
                                  position_jacobian_columns)
from dhlearn.kinematics.rotations import make_pose
from dhlearn.urdf import robot_to_urdf

__all__ = ["Robot", "load_robot"]


class Robot(nn.Module):
    """A serial revolute arm described by a DH table (standard or modified, see
    :class:`~dhlearn.convention.DHConvention`).

    Args:
        config: the validated robot config (the one source of truth).
        learnable: make ``alpha, a, d, theta_offset`` trainable ``nn.Parameter`` s.
    """

    def __init__(self, config: RobotConfig, learnable: bool = False) -> None:
        super().__init__()
        self.config = config
        self.convention: DHConvention = config.convention
        f64 = torch.float64
        dh = {
            "alpha": [j.alpha for j in config.joints],
            "a": [j.a for j in config.joints],
            "d": [j.d for j in config.joints],
            "theta_offset": [j.theta_offset for j in config.joints],
        }
        for name, values in dh.items():
            t = torch.tensor(values, dtype=f64)
            if learnable:
                self.register_parameter(name, nn.Parameter(t))
            else:
                self.register_buffer(name, t)
        self.register_buffer("lower", torch.tensor(config.lower, dtype=f64))
        self.register_buffer("upper", torch.tensor(config.upper, dtype=f64))
        self.register_buffer("velocity_limit", torch.tensor(config.velocity, dtype=f64))
        self.register_buffer("home", torch.tensor(config.home, dtype=f64))
        T_tool = make_pose(torch.tensor(config.tool.xyz, dtype=f64), torch.tensor(config.tool.rpy, dtype=f64))
        self.register_buffer("T_last_tool", T_tool)
        self._const_key: tuple | None = None
        self._const: tuple = ()

    # ------------------------------------------------------------------ properties
    @property
    def n_joints(self) -> int:
        return self.config.n_joints

    @property
    def name(self) -> str:
        return self.config.name

    @property
    def joint_limits(self) -> tuple[Tensor, Tensor]:
        """``(lower, upper)``: (n,) joint position limits (rad), float64 buffers."""
        return self.lower, self.upper

    def _dh(self) -> tuple:
        """DH parameters for the kernels: the tensors themselves when they need gradients,
        else Python floats that the kernel folds as constants, re-read whenever a buffer's
        values change (however they were written)."""
        ts = (self.alpha, self.a, self.d, self.theta_offset)
        if any(t.requires_grad for t in ts):
            return ts
        self._refresh_constants()
        return self._const[:4]

    def _tool(self) -> Tensor | None:
        """The tool transform, or None when it is the identity (skips its multiply-adds)."""
        if self.T_last_tool.requires_grad:
            return self.T_last_tool
        self._refresh_constants()
        return self._const[4]

    def _refresh_constants(self) -> None:
        ts = (self.alpha, self.a, self.d, self.theta_offset, self.T_last_tool)
        # keyed on the values themselves: writes through .data or a numpy view keep _version
        key = tuple(tuple(t.detach().reshape(-1).tolist()) for t in ts)
        if key != self._const_key:
            dh = key[:4]
            T = self.T_last_tool
            identity = bool(torch.equal(T.detach().cpu().double(), torch.eye(4, dtype=torch.float64)))
            self._const = dh + (None if identity else T,)
            self._const_key = key

    # ------------------------------------------------------------------ kinematics
    def fk(self, q: Tensor, all_frames: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """Tool pose ``T_base_tool``: q (..., n) rad -> (..., 4, 4) (m).

        With ``all_frames=True`` also returns ``T_base_frames``: (..., n+1, 4, 4), DH frames
        0 (base) to n (before the tool transform).
        """
        T = None if all_frames else fast.try_fk(self, q)  # small batches: the C core
        if T is not None:
            return T
        return fk_chain(q, *self._dh(), self.convention, self._tool(), all_frames=all_frames)

    def fk_position(self, q: Tensor) -> Tensor:
        """Tool point only (differentiable): q (..., n) rad -> (..., 3) m (see :func:`dhlearn.kinematics.fk_position`)."""
        return fk_position(q, *self._dh(), self.convention, self._tool())

    def jacobian(self, q: Tensor) -> Tensor:
        """Geometric Jacobian at the tool point in the base frame: q (..., n) -> (..., 6, n),
        rows ``[v (m/rad); omega (rad/rad)]``."""
        J = fast.try_jacobian(self, q)  # small batches: the C core
        if J is not None:
            return J
        return jacobian_chain(q, *self._dh(), self.convention, self._tool())

    def fk_and_jacobian(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """``(T_base_tool (..., 4, 4), J (..., 6, n))`` in one pass."""
        TJ = fast.try_fk_and_jacobian(self, q)  # small batches: the C core
        if TJ is not None:
            return TJ
        return fk_and_jacobian(q, *self._dh(), self.convention, self._tool())

    def position_jacobian_columns(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """Tool point and position Jacobian, components-first: q (B, n) -> ``(p (3, B) m,
        Jp (3, n, B) m/rad)`` (see :func:`dhlearn.kinematics.position_jacobian_columns`)."""
        return position_jacobian_columns(q, *self._dh(), self.convention, self._tool())

    def forward(self, q: Tensor) -> Tensor:
        """Same as :meth:`fk`: q (..., n) -> (..., 4, 4)."""
        return self.fk(q)  # type: ignore[return-value]

    def ik(self, target: Tensor, **kwargs):
        """Inverse kinematics: (..., 4, 4) poses or (..., 3) positions (m) -> ``IKResult``
        (``q`` (..., n) always within the limits, ``converged``, ``pos_err`` (m), ``rot_err``
        (rad), ``iterations``). ``method="lm"`` (default), ``"analytic"`` or ``"gradient"``;
        other keyword arguments go to the solver (see :mod:`dhlearn.ik`). A few LM goals on the
        CPU go to the C core (:mod:`dhlearn.kinematics.fast`)."""
        res = fast.try_ik(self, target, kwargs)
        if res is not None:
            return res
        return solve(self, target, **kwargs)

    # ------------------------------------------------------------------ joint space
    def within_limits(self, q: Tensor, tol: float = 0.0) -> Tensor:
        """q (..., n) -> (...,) bool: every joint within ``[lower - tol, upper + tol]``."""
        check_joint_shape(q, self.n_joints)
        lo, hi = self.lower.to(q), self.upper.to(q)
        return ((q >= lo - tol) & (q <= hi + tol)).all(-1)

    def clamp(self, q: Tensor) -> Tensor:
        """Clip q (..., n) into the joint limits."""
        check_joint_shape(q, self.n_joints)
        return q.clamp(self.lower.to(q), self.upper.to(q))

    def random_q(
        self,
        shape: int | tuple[int, ...],
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> Tensor:
        """Uniform random joint angles within the limits: -> (*shape, n) (rad)."""
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        u = torch.rand(shape + (self.n_joints,), generator=generator, dtype=dtype, device=device)
        lo, hi = self.lower.to(u), self.upper.to(u)
        return lo + u * (hi - lo)

    # ------------------------------------------------------------------ export
    def to_urdf(self) -> str:
        """URDF text of this arm (see :mod:`dhlearn.urdf`)."""
        if any(isinstance(getattr(self, k), nn.Parameter) for k in ("alpha", "a", "d", "theta_offset")):
            raise RuntimeError("to_urdf() writes the config's DH table; write calibrated values to a config first")

        return robot_to_urdf(self.config)

    def extra_repr(self) -> str:
        return f"name={self.name!r}, convention={self.convention.value}, n_joints={self.n_joints}"


def load_robot(name_or_path: str | Path = "paper6r", learnable: bool = False) -> Robot:
    """Load a robot by name (``"paper6r"`` -> ``configs/robots/paper6r.yaml``) or YAML path."""
    return Robot(load_robot_config(name_or_path), learnable=learnable)
