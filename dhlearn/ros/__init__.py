"""Optional ROS 1 bridge: the URDF in robot_state_publisher, joint states and goals on ROS
topics, bridged to the microcontroller (docs/ros.md).

ROS is optional. Nothing else in dhlearn imports this package, and importing it needs no ROS:
the pure parts (:mod:`.validate`, :mod:`.goals`, :mod:`.core`) are plain Python + NumPy; only
:mod:`.bridge` (the rospy node) needs ROS, and it calls :func:`require_ros` first, which raises
:class:`RosUnavailable` with the install command when rospy is missing.

Debian ships ROS 1 for its system Python 3 under ``/usr/lib/python3/dist-packages``. A project
virtual environment on the same minor Python version (3.11 here; the ROS Python packages are
pure Python apart from a few 3.11 C extensions) reaches them when that directory is *appended*
to ``sys.path`` -- appended, so the venv's own NumPy, PyYAML, ... keep precedence. This happens
only when the bridge (or the test) asks for ROS, never at import of dhlearn.
"""

from __future__ import annotations

import os
import sys

__all__ = ["RosUnavailable", "ROS_APT_PACKAGES", "ros_dist_packages", "require_ros", "ros_available"]

#: Debian packages the bridge, the launch file and tests/test_ros.py need (bookworm names).
ROS_APT_PACKAGES = (
    "ros-core",
    "python3-rospy",
    "python3-roslaunch",
    "python3-sensor-msgs",
    "python3-trajectory-msgs",
    "python3-geometry-msgs",
    "python3-std-msgs",
    "python3-std-srvs",
    "python3-diagnostic-msgs",
    "python3-tf2-ros",
    "ros-robot-state-publisher",
)

#: The binary Debian's ros-robot-state-publisher installs (it is not on PATH).
ROBOT_STATE_PUBLISHER = "/usr/lib/robot_state_publisher/robot_state_publisher"


class RosUnavailable(ImportError):
    """ROS 1 (rospy and the message packages) cannot be imported."""


def ros_dist_packages() -> str:
    """Where Debian's ROS Python packages live (``DHLEARN_ROS_PYTHONPATH`` overrides)."""
    return os.environ.get("DHLEARN_ROS_PYTHONPATH", "/usr/lib/python3/dist-packages")


def _install_hint() -> str:
    return (
        "install Debian's " + " ".join(ROS_APT_PACKAGES)
        + " (apt-get install -y ...; `bash scripts/setup.sh` does it; see docs/ros.md)"
    )


def require_ros() -> None:
    """Make rospy, tf2_ros and the message modules importable, or raise :class:`RosUnavailable`.

    Appends :func:`ros_dist_packages` to ``sys.path`` if rospy is not already importable.
    """
    try:
        import rospy  # noqa: F401
    except ImportError:
        path = ros_dist_packages()
        if path not in sys.path and os.path.isdir(path):
            sys.path.append(path)
    missing = []
    for mod in ("rospy", "tf2_ros", "sensor_msgs.msg", "trajectory_msgs.msg", "geometry_msgs.msg",
                "std_msgs.msg", "std_srvs.srv", "diagnostic_msgs.msg"):
        try:
            __import__(mod)
        except ImportError as e:
            missing.append(f"{mod} ({e})")
    if missing:
        raise RosUnavailable(
            f"ROS 1 not found for Python {sys.version_info.major}.{sys.version_info.minor} "
            f"(looked in {ros_dist_packages()}): missing {', '.join(missing)}; {_install_hint()}"
        )


def ros_available() -> bool:
    """True when :func:`require_ros` succeeds."""
    try:
        require_ros()
    except RosUnavailable:
        return False
    return True
