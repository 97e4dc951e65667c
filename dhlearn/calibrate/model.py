"""The identification model: DH table, tool point and device frame, its residuals and its
identification Jacobian.

What is identified (the *parameters*, in this order, which is also the order of preference
when two of them move the measurements the same way, see :mod:`.identify`):

- ``dev_rx, dev_ry, dev_rz, dev_tx, dev_ty, dev_tz``: the device-to-base transform,
  ``p_dev = R_dev p_base + t_dev``; the rotation is updated as ``R_dev <- exp([w]) R_dev``
  (a local log/exp parametrisation: no Euler-angle singularities);
- ``tool_x, tool_y, tool_z`` (m): the tool point in the last DH frame;
- ``tool_rx, tool_ry, tool_rz`` (rad): the tool's orientation, ``R_tool <- R_tool exp([v])``
  (observable only from orientation measurements);
- per joint ``i = 1..n``: ``alpha{i}, a{i}, theta_offset{i}, d{i}``, the joint's row of the
  robot YAML (for modified DH ``alpha{i}, a{i}`` are Craig's alpha_{i-1}, a_{i-1}).

The Jacobian is analytic, from the frames of one batched FK pass (:func:`dhlearn.kinematics.fk_chain`
with ``all_frames=True``): a change of a DH length moves the tool point along that frame axis;
a change of a DH angle turns everything after it about that axis. tests/test_calibrate.py checks
it against autograd through the FK kernel and against central finite differences, in float64.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor

from dhlearn.convention import DHConvention
from dhlearn.kinematics import fk_chain, make_pose, rotation_log

__all__ = ["Geometry", "param_names", "DEVICE_PARAMS", "TOOL_PARAMS", "TOOL_ROT_PARAMS", "DH_KINDS",
           "so3_exp", "rigid_fit", "quat_to_matrix", "matrix_to_quat"]

DEVICE_PARAMS = ("dev_rx", "dev_ry", "dev_rz", "dev_tx", "dev_ty", "dev_tz")
TOOL_PARAMS = ("tool_x", "tool_y", "tool_z")
TOOL_ROT_PARAMS = ("tool_rx", "tool_ry", "tool_rz")
DH_KINDS = ("alpha", "a", "theta_offset", "d")  # per joint, in this order
_ROW = {"alpha": 0, "a": 1, "d": 2, "theta_offset": 3}  # row of Geometry.dh


def param_names(n: int) -> list[str]:
    """Every parameter of an n-joint arm, in the model's (and preference) order."""
    return list(DEVICE_PARAMS + TOOL_PARAMS + TOOL_ROT_PARAMS) + [f"{k}{i + 1}" for i in range(n) for k in DH_KINDS]


def _skew(w: Tensor) -> Tensor:
    """(..., 3) -> (..., 3, 3) with ``skew(w) v = w x v``."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w.unbind(-1)
    return torch.stack((torch.stack((z, -zz, y), -1), torch.stack((zz, z, -x), -1), torch.stack((-y, x, z), -1)), -2)


def so3_exp(w: Tensor) -> Tensor:
    """Rotation vector (..., 3) rad -> rotation (..., 3, 3)."""
    return torch.linalg.matrix_exp(_skew(w))


def quat_to_matrix(quat: Tensor) -> Tensor:
    """Unit quaternions (..., 4) ``(qx, qy, qz, qw)`` -> rotations (..., 3, 3)."""
    x, y, z, w = quat.unbind(-1)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def matrix_to_quat(R: Tensor) -> Tensor:
    """Rotations (..., 3, 3) -> unit quaternions (..., 4) ``(qx, qy, qz, qw)``, ``qw >= 0``."""
    w = rotation_log(R)
    angle = torch.linalg.vector_norm(w, dim=-1, keepdim=True)
    axis = w / angle.clamp_min(1e-300)
    q = torch.cat((axis * torch.sin(angle / 2), torch.cos(angle / 2)), -1)
    return torch.where(q[..., 3:] < 0, -q, q)


def rigid_fit(src: Tensor, dst: Tensor) -> tuple[Tensor, Tensor]:
    """Least-squares rigid transform (Kabsch): ``R src_k + t ~ dst_k``; src, dst (N, 3) -> R (3, 3), t (3,)."""
    cs, cd = src.mean(0), dst.mean(0)
    H = (src - cs).T @ (dst - cd)
    U, _, Vh = torch.linalg.svd(H)
    D = torch.eye(3, dtype=src.dtype)
    D[2, 2] = torch.sign(torch.linalg.det(Vh.T @ U.T))
    R = Vh.T @ D @ U.T
    return R, cd - R @ cs


@dataclass(frozen=True)
class Geometry:
    """A hypothesis of the arm's geometry and of where the measuring device is.

    Attributes:
        dh: (4, n) rows ``alpha, a, d, theta_offset`` (rad, m, m, rad).
        tool_xyz: (3,) tool point in the last DH frame (m); tool_R: (3, 3) tool orientation.
        dev_R, dev_t: (3, 3), (3,): ``p_dev = dev_R p_base + dev_t`` (m).
        convention: the DH convention of ``dh``.
    """

    dh: Tensor
    tool_xyz: Tensor
    tool_R: Tensor
    dev_R: Tensor
    dev_t: Tensor
    convention: DHConvention

    @classmethod
    def from_config(cls, config: Any, dev_R: Tensor | None = None, dev_t: Tensor | None = None) -> "Geometry":
        """The config's DH table and tool, device frame = base frame unless given."""
        f64 = torch.float64
        dh = torch.tensor([[j.alpha, j.a, j.d, j.theta_offset] for j in config.joints], dtype=f64).T.contiguous()
        T = make_pose(torch.tensor(config.tool.xyz, dtype=f64), torch.tensor(config.tool.rpy, dtype=f64))
        return cls(dh=dh, tool_xyz=T[:3, 3].clone(), tool_R=T[:3, :3].clone(),
                   dev_R=torch.eye(3, dtype=f64) if dev_R is None else dev_R,
                   dev_t=torch.zeros(3, dtype=f64) if dev_t is None else dev_t, convention=config.convention)

    @property
    def n_joints(self) -> int:
        return int(self.dh.shape[1])

    # ---------------------------------------------------------------- model
    def _chain(self, q: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Frames ``R (N, n+1, 3, 3)``, origins ``o (N, n+1, 3)`` and the base-frame tool point ``(N, 3)``."""
        alpha, a, d, off = self.dh.unbind(0)
        _, F = fk_chain(q, alpha, a, d, off, self.convention, None, all_frames=True)  # type: ignore[misc]
        R, o = F[..., :3, :3], F[..., :3, 3]
        p = o[:, -1] + (R[:, -1] @ self.tool_xyz.to(q)[:, None]).squeeze(-1)
        return R, o, p

    def base_points(self, q: Tensor) -> Tensor:
        """Tool points in the base frame: q (N, n) rad -> (N, 3) m."""
        return self._chain(q)[2]

    def predict(self, q: Tensor) -> tuple[Tensor, Tensor]:
        """What the device should read: q (N, n) -> ``(p_dev (N, 3) m, R_dev_tool (N, 3, 3))``."""
        R, _, p = self._chain(q)
        R_tool = R[:, -1] @ self.tool_R.to(q)
        dev_R = self.dev_R.to(q)  # dtype and device from q, as the chain's
        return p @ dev_R.T + self.dev_t.to(q), dev_R @ R_tool

    def residuals(self, q: Tensor, p_meas: Tensor, R_meas: Tensor | None = None) -> Tensor:
        """Model minus measurement: (N, 3) m, or (N, 6) with ``log(R_model R_meas^T)`` (rad) appended."""
        p, R = self.predict(q)
        r = p - p_meas
        if R_meas is None:
            return r
        return torch.cat((r, rotation_log(R @ R_meas.transpose(-1, -2))), -1)

    def jacobian(self, q: Tensor) -> Tensor:
        """Identification Jacobian: q (N, n) -> (N, 6, P), rows ``[dp_dev (m); dw_dev (rad)]`` per
        unit of each parameter of :func:`param_names` (m or rad), at this geometry."""
        R, o, p = self._chain(q)
        N, n = q.shape[0], self.n_joints
        zero = torch.zeros_like(p)
        R_tool = R[:, -1] @ self.tool_R.to(q)
        dev_R = self.dev_R.to(q)  # dtype and device from q, as the chain's
        # device frame: p_dev = exp([w]) R_dev p + t
        p_rot = p @ dev_R.T
        eye = torch.eye(3, dtype=q.dtype).expand(N, 3, 3)
        dev_cols = [(torch.linalg.cross(eye[:, :, k], p_rot), eye[:, :, k]) for k in range(3)]
        dev_cols += [(eye[:, :, k], zero) for k in range(3)]
        base_cols: list[tuple[Tensor, Tensor]] = [(R[:, -1, :, k], zero) for k in range(3)]  # tool xyz
        base_cols += [(zero, R_tool[:, :, k]) for k in range(3)]  # tool orientation (right perturbation)
        modified = self.convention is DHConvention.MODIFIED
        for i in range(n):
            if modified:  # F_i = F_{i-1} RotX(alpha) TransX(a) RotZ(theta) TransZ(d)
                ax_al, o_al = R[:, i, :, 0], o[:, i]
                ax_th, o_th = R[:, i + 1, :, 2], o[:, i + 1]
            else:  # F_i = F_{i-1} RotZ(theta) TransZ(d) TransX(a) RotX(alpha)
                ax_th, o_th = R[:, i, :, 2], o[:, i]
                ax_al, o_al = R[:, i + 1, :, 0], o[:, i + 1]
            base_cols += [
                (torch.linalg.cross(ax_al, p - o_al), ax_al),  # alpha
                (ax_al, zero),  # a: along the same x axis
                (torch.linalg.cross(ax_th, p - o_th), ax_th),  # theta_offset
                (ax_th, zero),  # d: along the same z axis
            ]
        out = [torch.cat(c, -1) for c in dev_cols]
        out += [torch.cat((dp @ dev_R.T, dw @ dev_R.T), -1) for dp, dw in base_cols]
        return torch.stack(out, -1)

    # ---------------------------------------------------------------- update
    def apply(self, delta: Tensor) -> "Geometry":
        """The geometry moved by ``delta`` (P,) (the units and order of :func:`param_names`).
        Differentiable in ``delta``."""
        dev_w, dev_t, tool_t, tool_v, dh = delta[:3], delta[3:6], delta[6:9], delta[9:12], delta[12:]
        dh = dh.reshape(self.n_joints, 4)  # per joint: alpha, a, theta_offset, d
        rows = torch.stack([dh[:, DH_KINDS.index(k)] for k in ("alpha", "a", "d", "theta_offset")])
        return replace(
            self,
            dh=self.dh + rows,
            tool_xyz=self.tool_xyz + tool_t,
            tool_R=self.tool_R @ so3_exp(tool_v),
            dev_R=so3_exp(dev_w) @ self.dev_R,
            dev_t=self.dev_t + dev_t,
        )

    def value(self, name: str) -> float:
        """The current value of a named DH or tool-point parameter (m or rad)."""
        if name in TOOL_PARAMS:
            return float(self.tool_xyz[TOOL_PARAMS.index(name)])
        for k in DH_KINDS:
            # joints count from 1: "d0" or "d7" of a 6-joint arm is no parameter (not d6 by wrap-around)
            if name.startswith(k) and name[len(k):].isdigit() and 1 <= int(name[len(k):]) <= self.n_joints:
                return float(self.dh[_ROW[k], int(name[len(k):]) - 1])
        raise KeyError(name)
