"""Learning through the differentiable kinematics: an analytic-policy-gradient trainer.

- :mod:`dhlearn.learn.surrogate`: straight-through clamps (exact forward, gradient passes);
- :mod:`dhlearn.learn.rollout`: the reach task as a differentiable batched rollout (FK, the
  :class:`dhlearn.actuator.ActuatorModel`, reward), with domain randomization over the actuator
  options and the DH parameters;
- :mod:`dhlearn.learn.apg`: the trainer (truncated windows, gradient clipping) and its recipe.

Nothing heavy is imported until a name is used.
"""

from __future__ import annotations

from dhlearn._lazy import lazy_getattr

__all__ = ["st_clamp", "ApgConfig", "load_apg_config", "train_apg"]

_LAZY = {
    "st_clamp": "dhlearn.learn.surrogate",
    "ApgConfig": "dhlearn.learn.config",
    "load_apg_config": "dhlearn.learn.config",
    "train_apg": "dhlearn.learn.apg",
}

__getattr__ = lazy_getattr(__name__, _LAZY)
