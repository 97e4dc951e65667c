"""A simulated true arm and measuring device, to try the calibration workflow without hardware.

- :func:`perturb_config`: a "built" arm: the nominal config with random DH errors (uniform in
  +-``length_m`` on ``a, d`` and +-``angle_rad`` on ``alpha, theta_offset``) and a tool-point
  error of ``tool_m`` in a random direction; limits unchanged.
- :class:`SimulatedDevice`: a laser tracker or camera: it sits in its own frame (a random
  rotation, about 2 m away, from its seed) and reads the true arm's tool point with Gaussian
  noise of ``noise_m`` per axis (and optionally its orientation with ``noise_rad``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from dhlearn.calibrate.io import Measurements
from dhlearn.calibrate.model import Geometry, matrix_to_quat, so3_exp

__all__ = ["perturb_config", "SimulatedDevice", "DEFAULT_NOISE_M", "DEFAULT_LENGTH_ERR_M", "DEFAULT_ANGLE_ERR_RAD",
           "DEFAULT_TOOL_ERR_M"]

DEFAULT_NOISE_M = 0.05e-3  # m per axis: a laser tracker over an arm's workspace
DEFAULT_LENGTH_ERR_M = 2e-3  # m: an assembled arm's a, d errors
DEFAULT_ANGLE_ERR_RAD = math.radians(0.5)  # rad: its alpha, theta_offset errors
DEFAULT_TOOL_ERR_M = 1e-3  # m: the tool point's error
_F64 = torch.float64


def perturb_config(config: Any, *, seed: int = 0, length_m: float = DEFAULT_LENGTH_ERR_M,
                   angle_rad: float = DEFAULT_ANGLE_ERR_RAD, tool_m: float = DEFAULT_TOOL_ERR_M, name: str | None = None):
    """The nominal :class:`~dhlearn.config.RobotConfig` with random geometric errors (see the module docstring)."""
    rng = np.random.default_rng(seed)
    joints = []
    for j in config.joints:
        u = [float(v) for v in rng.uniform(-1.0, 1.0, 4)]
        joints.append(replace(j, alpha=j.alpha + angle_rad * u[0], a=j.a + length_m * u[1], d=j.d + length_m * u[2],
                              theta_offset=j.theta_offset + angle_rad * u[3]))
    v = rng.normal(size=3)
    xyz = tuple(float(a + b) for a, b in zip(config.tool.xyz, (tool_m * v / np.linalg.norm(v)).tolist()))
    tool = replace(config.tool, xyz=xyz)
    return replace(config, joints=tuple(joints), tool=tool, name=name or f"{config.name}_true",
                   source=f"perturb_config({config.name}, seed={seed})")


@dataclass
class SimulatedDevice:
    """A measuring device looking at the true arm ``true_config`` from its own frame.

    Args:
        true_config: the arm as built (e.g. :func:`perturb_config`).
        noise_m: Gaussian noise per axis of the point (m); noise_rad: of the orientation (rad),
            used with ``orientation=True`` in :meth:`measure`.
        seed: sets the device frame (a random rotation, ~2 m away) and the noise stream.
    """

    true_config: Any
    noise_m: float = DEFAULT_NOISE_M
    noise_rad: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (self.noise_m >= 0 and self.noise_rad >= 0):
            raise ValueError("noise_m and noise_rad must be >= 0")
        g = torch.Generator().manual_seed(self.seed)
        w = torch.randn(3, generator=g, dtype=_F64)
        w = w / torch.linalg.vector_norm(w) * (torch.rand(1, generator=g, dtype=_F64) * math.pi)
        t = torch.randn(3, generator=g, dtype=_F64)
        t = t / torch.linalg.vector_norm(t) * 2.0
        self.dev_R, self.dev_t = so3_exp(w), t
        self._geom = Geometry.from_config(self.true_config, self.dev_R, self.dev_t)
        self._noise = torch.Generator().manual_seed(self.seed + 1)

    @property
    def geometry(self) -> Geometry:
        """The truth: the built arm and where the device is (for checking a calibration)."""
        return self._geom

    def exact(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free reading: q (N, n) rad -> (p (N, 3) m, R (N, 3, 3)) in the device frame."""
        p, R = self._geom.predict(torch.as_tensor(np.asarray(q, dtype=np.float64)))
        return p.numpy(), R.numpy()

    def measure(self, q: np.ndarray, orientation: bool = False, source: str = "<simulated device>") -> Measurements:
        """Noisy readings of the poses q (N, n): :class:`Measurements` in the device frame."""
        q = np.asarray(q, dtype=np.float64).reshape(-1, self.true_config.n_joints)
        p, R = self._geom.predict(torch.as_tensor(q))
        p = p + self.noise_m * torch.randn(p.shape, generator=self._noise, dtype=_F64)
        quat = None
        if orientation:
            dw = self.noise_rad * torch.randn(p.shape, generator=self._noise, dtype=_F64)
            quat = matrix_to_quat(so3_exp(dw) @ R).numpy()
        return Measurements(q=q, p=p.numpy(), quat=quat, rows=np.arange(2, q.shape[0] + 2), source=source)
