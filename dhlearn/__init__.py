"""dhlearn: differentiable DH kinematics for learning.

``import dhlearn`` stays light (no torch): names are loaded on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dhlearn._lazy import lazy_getattr

__version__ = "0.1.0"

__all__ = ["load_robot", "Robot", "load_robot_config", "RobotConfig", "ConfigError", "DHConvention", "__version__"]

_LAZY = {
    "load_robot": "dhlearn.robot",
    "Robot": "dhlearn.robot",
    "load_robot_config": "dhlearn.config",
    "RobotConfig": "dhlearn.config",
    "ConfigError": "dhlearn.config",
    "DHConvention": "dhlearn.convention",
}

if TYPE_CHECKING:  # pragma: no cover
    from dhlearn.config import ConfigError, RobotConfig, load_robot_config
    from dhlearn.convention import DHConvention
    from dhlearn.robot import Robot, load_robot


__getattr__ = lazy_getattr(__name__, _LAZY)
