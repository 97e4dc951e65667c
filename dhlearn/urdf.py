"""URDF generated from a :class:`~dhlearn.config.RobotConfig` (NumPy only, no torch).

Link frames follow the DH frames so that tf in ROS shows the same frames as dhlearn:

* modified DH: joint i's origin in link i-1 is ``RotX(alpha_{i-1}) TransX(a_{i-1})
  TransZ(d_i) RotZ(theta_offset_i)`` (TransZ commutes with the joint's RotZ), so link i *is*
  DH frame i;
* standard DH: joint i turns about z_{i-1}, so joint i's origin is the fixed tail
  ``RotZ(theta_offset) TransZ(d) TransX(a) RotX(alpha)`` of row i-1, and a fixed joint
  ``flange`` carries the last row's tail to DH frame n.

A fixed joint ``tool`` then carries the TCP transform to link ``tool0``. Each link gets a
cylinder from its origin to the next joint (visual and collision) and a motor cylinder on its
joint axis; mass and inertia are those of a solid aluminium-like cylinder of that segment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np

from dhlearn.config import RobotConfig
from dhlearn.convention import DHConvention
from dhlearn.rotations import matrix_to_rpy, rot_x, rot_z, rpy_to_matrix

__all__ = ["robot_to_urdf", "BASE_LINK", "TOOL_LINK", "link_names"]

BASE_LINK = "base_link"
TOOL_LINK = "tool0"

_LINK_RADIUS = 0.03  # m, drawn and used for inertia
_MOTOR_RADIUS = 0.04  # m
_MOTOR_LENGTH = 0.08  # m
_LINEAR_DENSITY = 3.0  # kg per m of segment, plus the motor
_MOTOR_MASS = 0.4  # kg


def link_names(config: RobotConfig) -> list[str]:
    """Names of the moving links, one per joint: ``link1 .. linkN``."""
    return [f"link{i + 1}" for i in range(config.n_joints)]


def _fmt(v: float) -> str:
    v = float(v)
    if abs(v) < 1e-15:
        v = 0.0
    return repr(v)


def _vec(v) -> str:
    return " ".join(_fmt(x) for x in v)


@dataclass(frozen=True)
class _Origin:
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]

    def xml(self) -> str:
        return f'<origin xyz="{_vec(self.xyz)}" rpy="{_vec(self.rpy)}"/>'


def _origin(R: np.ndarray, t: np.ndarray) -> _Origin:
    return _Origin(tuple(float(x) for x in t), matrix_to_rpy(R))  # type: ignore[arg-type]


def _joint_origins(config: RobotConfig) -> tuple[list[_Origin], _Origin | None]:
    """Origins of the n revolute joints, and of the fixed flange joint (standard DH only)."""
    out: list[_Origin] = []
    if config.convention is DHConvention.MODIFIED:
        for j in config.joints:
            R = rot_x(j.alpha) @ rot_z(j.theta_offset)
            t = np.array([j.a, -math.sin(j.alpha) * j.d, math.cos(j.alpha) * j.d])
            out.append(_origin(R, t))
        return out, None
    tail = _origin(np.eye(3), np.zeros(3))
    for j in config.joints:
        out.append(tail)
        R = rot_z(j.theta_offset) @ rot_x(j.alpha)
        t = rot_z(j.theta_offset) @ np.array([j.a, 0.0, j.d])
        tail = _origin(R, t)
    return out, tail


def _segment(xyz: tuple[float, float, float]) -> tuple[_Origin, float]:
    """Origin placing a URDF cylinder (along its z) from 0 to ``xyz``, and its length."""
    v = np.asarray(xyz, dtype=float)
    length = float(np.linalg.norm(v))
    if length < 1e-9:
        return _Origin((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), 0.0
    zdir = v / length
    # rotation taking z to zdir: pitch about y then yaw about z
    pitch = math.acos(max(-1.0, min(1.0, zdir[2])))
    yaw = math.atan2(zdir[1], zdir[0])
    return _Origin(tuple(float(x) for x in v / 2), (0.0, pitch, yaw)), length  # type: ignore[arg-type]


def _link_xml(name: str, next_xyz: tuple[float, float, float] | None, inertial: bool = True) -> str:
    lines = [f"  <link name={quoteattr(name)}>"]
    motor = f'<geometry><cylinder radius="{_fmt(_MOTOR_RADIUS)}" length="{_fmt(_MOTOR_LENGTH)}"/></geometry>'
    lines.append(f"    <visual>{_Origin((0, 0, 0), (0, 0, 0)).xml()}{motor}<material name=\"motor\"><color rgba=\"0.2 0.2 0.2 1\"/></material></visual>")
    lines.append(f"    <collision>{_Origin((0, 0, 0), (0, 0, 0)).xml()}{motor}</collision>")
    seg_origin, length = _segment(next_xyz) if next_xyz is not None else (_Origin((0, 0, 0), (0, 0, 0)), 0.0)
    if length > 0:
        geom = f'<geometry><cylinder radius="{_fmt(_LINK_RADIUS)}" length="{_fmt(length)}"/></geometry>'
        lines.append(f"    <visual>{seg_origin.xml()}{geom}<material name=\"link\"><color rgba=\"0.8 0.5 0.1 1\"/></material></visual>")
        lines.append(f"    <collision>{seg_origin.xml()}{geom}</collision>")
    if not inertial:
        lines.append("  </link>")
        return "\n".join(lines)
    m = _MOTOR_MASS + _LINEAR_DENSITY * length
    r = _LINK_RADIUS
    ixx = m * (3 * r * r + length * length) / 12.0
    izz = m * r * r / 2.0
    lines.append(
        f"    <inertial>{seg_origin.xml()}<mass value=\"{_fmt(m)}\"/>"
        f"<inertia ixx=\"{_fmt(ixx)}\" ixy=\"0.0\" ixz=\"0.0\" iyy=\"{_fmt(ixx)}\" iyz=\"0.0\" izz=\"{_fmt(izz)}\"/></inertial>"
    )
    lines.append("  </link>")
    return "\n".join(lines)


def robot_to_urdf(config: RobotConfig) -> str:
    """URDF text of the arm. Deterministic: the same config gives the same bytes."""
    origins, flange = _joint_origins(config)
    tool = _origin(rpy_to_matrix(config.tool.rpy), np.asarray(config.tool.xyz, dtype=float))
    names = [BASE_LINK] + link_names(config)
    # each link's segment runs to the origin of whatever hangs off it next
    next_xyz: list[tuple[float, float, float] | None] = [o.xyz for o in origins]
    last_child = flange if flange is not None else tool
    next_xyz.append(last_child.xyz)

    out = [
        '<?xml version="1.0"?>',
        f"<!-- Generated by dhlearn from {config.name} ({config.convention.value} DH). Do not edit: run `dhlearn urdf`. -->",
        f"<robot name={quoteattr(config.name)}>",
    ]
    for name, nxt in zip(names, next_xyz):
        # the base is bolted down: no inertia (KDL, under robot_state_publisher, rejects a root
        # link with one)
        out.append(_link_xml(name, nxt, inertial=name != BASE_LINK))
    for i, (j, o) in enumerate(zip(config.joints, origins)):
        out.append(f"  <joint name={quoteattr(j.name)} type=\"revolute\">")
        out.append(f"    <parent link={quoteattr(names[i])}/>")
        out.append(f"    <child link={quoteattr(names[i + 1])}/>")
        out.append(f"    {o.xml()}")
        out.append('    <axis xyz="0 0 1"/>')
        out.append(
            f"    <limit lower=\"{_fmt(j.lower)}\" upper=\"{_fmt(j.upper)}\" "
            f"velocity=\"{_fmt(j.velocity)}\" effort=\"{_fmt(j.effort)}\"/>"
        )
        out.append("  </joint>")
    parent = names[-1]
    if flange is not None:
        out.append('  <link name="flange"/>')
        out.append(f'  <joint name="flange_joint" type="fixed"><parent link={quoteattr(parent)}/><child link="flange"/>{flange.xml()}</joint>')
        parent = "flange"
    out.append(f"  <link name={quoteattr(TOOL_LINK)}/>")
    out.append(f'  <joint name="tool_joint" type="fixed"><parent link={quoteattr(parent)}/><child link={quoteattr(TOOL_LINK)}/>{tool.xml()}</joint>')
    out.append("</robot>")
    return "\n".join(out) + "\n"
