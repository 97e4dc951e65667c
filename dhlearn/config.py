"""Typed, validated robot configuration: the one source of truth for an arm.

A robot YAML file (see ``configs/robots/paper6r.yaml``) holds the DH table, joint limits,
velocity limits, home pose, tool transform, control rate and gripper range. Everything else
(FK, URDF, env limits, IK bounds, the microcontroller's clamps and the handshake hash) is
derived from the :class:`RobotConfig` loaded here. All values are SI: metres, radians, seconds.

Errors name the file and the field, e.g.
``configs/robots/x.yaml: joints[2].lower: lower (1.2) > upper (0.5)``.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from dhlearn.convention import DHConvention

__all__ = [
    "ConfigError",
    "JointConfig",
    "ToolConfig",
    "ControlConfig",
    "GripperConfig",
    "RobotConfig",
    "load_robot_config",
    "robot_config_path",
    "read_yaml",
    "ROBOTS_DIR",
]

ROBOTS_DIR = Path(__file__).resolve().parent.parent / "configs" / "robots"


class ConfigError(ValueError):
    """A configuration file is wrong. The message names the file and the field."""

    def __init__(self, source: str, field_path: str, message: str) -> None:
        self.source = source
        self.field = field_path
        super().__init__(f"{source}: {field_path}: {message}")


@dataclass(frozen=True)
class JointConfig:
    """One revolute joint: its DH row (convention given by the robot) and its limits.

    For modified DH, ``alpha`` and ``a`` are alpha_{i-1} and a_{i-1}; for standard DH they are
    alpha_i and a_i. ``theta = q + theta_offset``.
    """

    name: str
    alpha: float  # rad
    a: float  # m
    d: float  # m
    theta_offset: float  # rad
    lower: float  # rad
    upper: float  # rad
    velocity: float  # rad/s, > 0
    effort: float = 10.0  # N m, peak torque (URDF limit); > 0


@dataclass(frozen=True)
class ToolConfig:
    """Tool centre point relative to the last DH frame: translation (m) and roll-pitch-yaw (rad,
    URDF convention R = Rz(yaw) Ry(pitch) Rx(roll))."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ControlConfig:
    """The joint servo loop of the controller; the reach env steps at the same rate."""

    rate_hz: float = 20.0

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class GripperConfig:
    max_opening: float = 0.08  # m
    speed: float = 0.1  # m/s


@dataclass(frozen=True)
class RobotConfig:
    """A serial revolute arm described by a DH table."""

    name: str
    convention: DHConvention
    joints: tuple[JointConfig, ...]
    home: tuple[float, ...]
    tool: ToolConfig = field(default_factory=ToolConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    source: str = "<memory>"
    # free-form record of a calibration (dhlearn calibrate: nominal file, date, residuals);
    # not geometry, so not compared; the house engineer's typed config takes this over
    calibration: Mapping[str, Any] | None = field(default=None, compare=False)

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def lower(self) -> tuple[float, ...]:
        return tuple(j.lower for j in self.joints)

    @property
    def upper(self) -> tuple[float, ...]:
        return tuple(j.upper for j in self.joints)

    @property
    def velocity(self) -> tuple[float, ...]:
        return tuple(j.velocity for j in self.joints)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (YAML/JSON ready) that :func:`RobotConfig.from_dict` reads back."""
        d = asdict(self)
        d["convention"] = self.convention.value
        d.pop("source")
        if d["calibration"] is None:
            d.pop("calibration")
        return d

    def config_hash(self) -> str:
        """SHA-256 (hex) of the whole config's canonical JSON: identifies the arm exactly."""
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(blob.encode()).hexdigest()

    def limits_hash(self) -> int:
        """32-bit hash of what the controller must agree on: joint count, position and
        velocity limits. Sent in the microcontroller handshake (see docs/protocol.md):
        the first 4 bytes, little-endian, of SHA-256 over the little-endian float64 sequence
        ``n, lower_1, upper_1, velocity_1, ..., lower_n, upper_n, velocity_n``."""
        values = [float(self.n_joints)]
        for j in self.joints:
            values += [j.lower, j.upper, j.velocity]
        digest = hashlib.sha256(struct.pack(f"<{len(values)}d", *values)).digest()
        return int.from_bytes(digest[:4], "little")

    @classmethod
    def from_dict(cls, data: Any, source: str = "<memory>") -> "RobotConfig":
        """Validate plain data (as loaded from YAML). Raises :class:`ConfigError`."""
        return _parse_robot(data, source)


# ----------------------------------------------------------------------------- parsing


def _mapping(value: Any, source: str, path: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ConfigError(source, path, f"expected a mapping, got {type(value).__name__}")
    return value


def _unknown(m: Mapping[str, Any], allowed: set[str], source: str, path: str) -> None:
    extra = sorted(set(m) - allowed)
    if extra:
        where = f"{path}.{extra[0]}" if path else str(extra[0])
        raise ConfigError(source, where, f"unknown field (allowed: {', '.join(sorted(allowed))})")


def _number(m: Mapping[str, Any], key: str, source: str, path: str, default: float | None = None) -> float:
    where = f"{path}.{key}" if path else key
    if key not in m:
        if default is None:
            raise ConfigError(source, where, "missing required field")
        return default
    v = m[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(source, where, f"expected a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(source, where, f"must be finite, got {v!r}")
    return v


def _vector(value: Any, length: int, source: str, where: str) -> tuple[float, ...]:
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != length:
        raise ConfigError(source, where, f"expected a list of {length} numbers, got {value!r}")
    out = []
    for k, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ConfigError(source, f"{where}[{k}]", f"expected a finite number, got {v!r}")
        out.append(float(v))
    return tuple(out)


def _parse_joint(m: Any, i: int, source: str) -> JointConfig:
    path = f"joints[{i}]"
    m = _mapping(m, source, path)
    keys = {"name", "alpha", "a", "d", "theta_offset", "lower", "upper", "velocity", "effort"}
    _unknown(m, keys, source, path)
    name = m.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(source, f"{path}.name", f"expected a non-empty string, got {name!r}")
    j = JointConfig(
        name=name,
        alpha=_number(m, "alpha", source, path),
        a=_number(m, "a", source, path),
        d=_number(m, "d", source, path),
        theta_offset=_number(m, "theta_offset", source, path, default=0.0),
        lower=_number(m, "lower", source, path),
        upper=_number(m, "upper", source, path),
        velocity=_number(m, "velocity", source, path),
        effort=_number(m, "effort", source, path, default=JointConfig.effort),
    )
    if j.lower > j.upper:
        raise ConfigError(source, f"{path}.lower", f"lower ({j.lower}) > upper ({j.upper})")
    if j.velocity <= 0:
        raise ConfigError(source, f"{path}.velocity", f"must be > 0 rad/s, got {j.velocity}")
    if j.effort <= 0:
        raise ConfigError(source, f"{path}.effort", f"must be > 0 N m, got {j.effort}")
    return j


def _parse_robot(data: Any, source: str) -> RobotConfig:
    m = _mapping(data, source, "<root>")
    _unknown(m, {"name", "convention", "joints", "home", "tool", "control", "gripper", "calibration"}, source, "")
    name = m.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(source, "name", f"expected a non-empty string, got {name!r}")
    conv = m.get("convention")
    try:
        convention = DHConvention(conv)
    except ValueError:
        allowed = ", ".join(c.value for c in DHConvention)
        raise ConfigError(source, "convention", f"unknown convention {conv!r} (allowed: {allowed})") from None
    raw_joints = m.get("joints")
    if not isinstance(raw_joints, Sequence) or isinstance(raw_joints, str) or not raw_joints:
        raise ConfigError(source, "joints", "expected a non-empty list of joints")
    joints = tuple(_parse_joint(j, i, source) for i, j in enumerate(raw_joints))
    names = [j.name for j in joints]
    for i, nm in enumerate(names):
        if names.index(nm) != i:
            raise ConfigError(source, f"joints[{i}].name", f"duplicate joint name {nm!r}")
    n = len(joints)
    if "home" in m:
        home = _vector(m["home"], n, source, "home")
    else:
        home = tuple(min(max(0.0, j.lower), j.upper) for j in joints)
    for i, (h, j) in enumerate(zip(home, joints)):
        if not j.lower <= h <= j.upper:
            raise ConfigError(source, f"home[{i}]", f"{h} is outside [{j.lower}, {j.upper}] of {j.name}")

    tool = ToolConfig()
    if "tool" in m:
        t = _mapping(m["tool"], source, "tool")
        _unknown(t, {"xyz", "rpy"}, source, "tool")
        tool = ToolConfig(
            xyz=_vector(t.get("xyz", [0, 0, 0]), 3, source, "tool.xyz"),  # type: ignore[arg-type]
            rpy=_vector(t.get("rpy", [0, 0, 0]), 3, source, "tool.rpy"),  # type: ignore[arg-type]
        )
    control = ControlConfig()
    if "control" in m:
        c = _mapping(m["control"], source, "control")
        _unknown(c, {"rate_hz"}, source, "control")
        control = ControlConfig(rate_hz=_number(c, "rate_hz", source, "control"))
        if control.rate_hz <= 0:
            raise ConfigError(source, "control.rate_hz", f"must be > 0, got {control.rate_hz}")
    gripper = GripperConfig()
    if "gripper" in m:
        g = _mapping(m["gripper"], source, "gripper")
        _unknown(g, {"max_opening", "speed"}, source, "gripper")
        gripper = GripperConfig(
            max_opening=_number(g, "max_opening", source, "gripper", default=GripperConfig.max_opening),
            speed=_number(g, "speed", source, "gripper", default=GripperConfig.speed),
        )
        if gripper.max_opening <= 0 or gripper.speed <= 0:
            raise ConfigError(source, "gripper", "max_opening and speed must be > 0")
    calibration = dict(_mapping(m["calibration"], source, "calibration")) if "calibration" in m else None
    return RobotConfig(
        name=name, convention=convention, joints=joints, home=home,
        tool=tool, control=control, gripper=gripper, source=source, calibration=calibration,
    )


def robot_config_path(name_or_path: str | Path) -> Path:
    """Resolve a robot name (``paper6r``) to ``configs/robots/<name>.yaml``, or return a path."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    candidate = ROBOTS_DIR / f"{name_or_path}.yaml"
    if not candidate.exists():
        known = ", ".join(sorted(q.stem for q in ROBOTS_DIR.glob("*.yaml")))
        raise FileNotFoundError(f"no robot {name_or_path!r}: not a file, and not one of: {known}")
    return candidate


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file; an unreadable file or bad YAML raises :class:`ConfigError` naming it."""
    import yaml  # local: keeps `import dhlearn` light

    source = str(path)
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ConfigError(source, "<file>", f"cannot read: {e.strerror}") from e
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(source, "<yaml>", f"not valid YAML: {e}") from e


def load_robot_config(name_or_path: str | Path = "paper6r") -> RobotConfig:
    """Load and validate a robot YAML by name (``paper6r``) or path."""
    path = robot_config_path(name_or_path)
    return _parse_robot(read_yaml(path), str(path))
