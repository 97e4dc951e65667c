"""Typed, validated robot configuration: the one source of truth for an arm.

A robot YAML file (see ``configs/robots/paper6r.yaml``) holds the DH table, joint limits,
velocity limits, home pose, tool transform, control rate, gripper range and, for an arm that
:mod:`dhlearn.calibrate` measured, a free-form ``calibration:`` section (nominal file, date,
residuals). Everything else (FK, URDF, env limits, IK bounds, the microcontroller's clamps and
the handshake hash) is derived from the :class:`RobotConfig` loaded here. All values are SI:
metres, radians, seconds. The classes are walked by :func:`dhlearn.schema.parse`: a field's
type, default and bounds are written once, on the field.

Errors are one line that names the file and the field, e.g.
``configs/robots/x.yaml: joints[2].lower: lower (1.2) > upper (0.5)``; a key given twice, a
file that is not UTF-8 text and bad YAML are errors too (:func:`read_yaml`).
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import struct
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

from dhlearn.convention import DHConvention
from dhlearn.resources import shipped_dir
from dhlearn.schema import ConfigError, join_path, parse, spec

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
    "reach_bound",
    "UnknownRobotError",
    "ROBOTS_DIR",
    "MAX_JOINTS",
    "RATE_HZ_MIN",
    "RATE_HZ_MAX",
]

# configs/robots of the checkout, else the wheel's packaged copy (dhlearn.resources)
ROBOTS_DIR = shipped_dir("robots", must_exist=False)
# The most joints an arm may have. The protocol's JOINT_STATE carries up to
# dhlearn.protocol.messages.MAX_JOINTS (29 in version 1, one frame); 16 leaves room for the fields
# that later protocol versions add and bounds the firmware's fixed-size arrays (tested).
MAX_JOINTS = 16
# Bounds of control.rate_hz (see ControlConfig).
RATE_HZ_MIN = 1.0
RATE_HZ_MAX = 1000.0


@dataclass(frozen=True, kw_only=True)
class JointConfig:
    """One revolute joint: its DH row (convention given by the robot) and its limits.

    For modified DH, ``alpha`` and ``a`` are alpha_{i-1} and a_{i-1}; for standard DH they are
    alpha_i and a_i. ``theta = q + theta_offset``.
    """

    name: str = spec(nonempty=True)
    alpha: float = spec(doc="rad")
    a: float = spec(doc="m")
    d: float = spec(doc="m")
    theta_offset: float = spec(0.0, doc="rad")
    lower: float = spec(doc="rad")
    upper: float = spec(doc="rad")
    velocity: float = spec(gt=0, doc="rad/s")
    effort: float = spec(10.0, gt=0, doc="N m, peak torque (URDF limit)")

    @staticmethod
    def _validate(v: dict[str, Any], ctx: Any) -> None:
        if v["lower"] > v["upper"]:
            ctx.fail("lower", f"lower ({v['lower']}) > upper ({v['upper']})")


@dataclass(frozen=True, kw_only=True)
class ToolConfig:
    """Tool centre point relative to the last DH frame: translation (m) and roll-pitch-yaw (rad,
    URDF convention R = Rz(yaw) Ry(pitch) Rx(roll))."""

    xyz: tuple[float, float, float] = spec((0.0, 0.0, 0.0), doc="m")
    rpy: tuple[float, float, float] = spec((0.0, 0.0, 0.0), doc="rad")


@dataclass(frozen=True, kw_only=True)
class ControlConfig:
    """The joint servo loop of the controller; the reach env steps at the same rate.

    ``rate_hz`` lies in [:data:`RATE_HZ_MIN`, :data:`RATE_HZ_MAX`]: the MCU's watchdog is a
    whole number of control periods (5 by default) and travels in INFO as a u16 of
    milliseconds, so 1 Hz (5 s) leaves it representable and 1 kHz is the simulator's servo
    rate, which a control loop cannot outrun."""

    rate_hz: float = spec(20.0, ge=RATE_HZ_MIN, le=RATE_HZ_MAX, doc="Hz")

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True, kw_only=True)
class GripperConfig:
    max_opening: float = spec(0.08, gt=0, doc="m")
    speed: float = spec(0.1, gt=0, doc="m/s")


def _default_home(v: dict[str, Any]) -> tuple[float, ...]:
    """No ``home:`` in the file: 0 per joint, moved into the joint's limits."""
    return tuple(min(max(0.0, j.lower), j.upper) for j in v.get("joints", ()))


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """A serial revolute arm described by a DH table."""

    name: str = spec(nonempty=True)
    convention: DHConvention = spec()
    joints: tuple[JointConfig, ...] = spec(nonempty=True)
    home: tuple[float, ...] = spec(derive=_default_home, doc="rad")
    tool: ToolConfig = spec(default_factory=ToolConfig)
    control: ControlConfig = spec(default_factory=ControlConfig)
    gripper: GripperConfig = spec(default_factory=GripperConfig)
    # free-form; out of the hash (a dict has none), so a calibrated config stays hashable
    calibration: dict[str, Any] | None = spec(None, hash=False, doc="free-form: nominal file, date, residuals")
    source: str = spec("<memory>", in_file=False)

    @staticmethod
    def _validate(v: dict[str, Any], ctx: Any) -> None:
        joints = v["joints"]
        if len(joints) > MAX_JOINTS:
            ctx.fail("joints", f"{len(joints)} joints; at most {MAX_JOINTS} are supported (dhlearn.config.MAX_JOINTS)")
        names = [j.name for j in joints]
        for i, nm in enumerate(names):
            if names.index(nm) != i:
                ctx.fail(f"joints[{i}].name", f"duplicate joint name {nm!r}")
        if len(v["home"]) != len(joints):
            ctx.fail("home", f"expected a list of {len(joints)} numbers, got {list(v['home'])!r}")
        for i, (h, j) in enumerate(zip(v["home"], joints)):
            if not j.lower <= h <= j.upper:
                ctx.fail(f"home[{i}]", f"{h} is outside [{j.lower}, {j.upper}] of {j.name}")
        if v.get("calibration") is not None:
            v["calibration"] = _plain(v["calibration"], "calibration", ctx.fail)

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
        """Plain-data form (YAML/JSON ready) that :func:`RobotConfig.from_dict` reads back.
        ``calibration`` appears only when set (an uncalibrated arm keeps its hash)."""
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
        return parse(cls, data, source)


def reach_bound(config: RobotConfig) -> float:
    """The workspace's radius: an upper bound (m) of the tool point's distance from the base
    origin, the sum of every link length and offset and the tool offset (the triangle inequality
    along the chain). The one reach function: env observations, goal checks, ROS goals, plots."""
    links = sum(abs(j.a) + abs(j.d) for j in config.joints)
    return float(links + math.sqrt(sum(x * x for x in config.tool.xyz)))


def _plain(value: Any, path: str, fail: Callable[[str, str], Any]) -> Any:
    """A free-form section as JSON-ready data: str keys; str, number, bool, null, list and mapping
    values; YAML dates become ISO strings (so the config hash can be computed)."""
    if isinstance(value, Mapping):
        out = {}
        for k, x in value.items():
            if not isinstance(k, str):
                fail(path, f"keys must be strings, got {k!r}")
            out[k] = _plain(x, f"{path}.{k}", fail)
        return out
    if isinstance(value, (list, tuple)):
        return [_plain(x, f"{path}[{i}]", fail) for i, x in enumerate(value)]
    if isinstance(value, (datetime.date, datetime.datetime)):
        return value.isoformat()
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    fail(path, f"unsupported value {value!r}")


class UnknownRobotError(ConfigError, FileNotFoundError):
    """A robot name that is neither a file nor a shipped config (a :class:`ConfigError`, so the
    CLI reports it in one line, and a ``FileNotFoundError`` as before)."""


def robot_config_path(name_or_path: str | Path) -> Path:
    """Resolve a robot name (``paper6r``) to ``<ROBOTS_DIR>/<name>.yaml`` (``configs/robots`` of a
    checkout, the packaged copy in a wheel), or return a path."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    candidate = ROBOTS_DIR / f"{name_or_path}.yaml"
    if not candidate.exists():
        known = ", ".join(sorted(q.stem for q in ROBOTS_DIR.glob("*.yaml")))
        raise UnknownRobotError(str(name_or_path), "<file>",
                                f"no robot {str(name_or_path)!r}: not a file, and not one of: {known} (in {ROBOTS_DIR})")
    return candidate


def _yaml_problem(e: Exception) -> str:
    """One line for a PyYAML error: 'line L, column C: problem' (its str() spans several lines)."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or getattr(e, "context", None) or str(e).splitlines()[0]
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return f"{where}{problem}".replace("\n", " ")


def _duplicate_keys(node: Any, path: str, source: str) -> None:
    """ConfigError at the first mapping key given twice (YAML would silently keep the last)."""
    import yaml  # local: keeps `import dhlearn` light

    if isinstance(node, yaml.MappingNode):
        seen: dict[Any, int] = {}
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else id(key_node)
            where = join_path(path, str(key))
            if key in seen:
                raise ConfigError(source, where, f"key given twice (lines {seen[key]} and {key_node.start_mark.line + 1})")
            seen[key] = key_node.start_mark.line + 1
            _duplicate_keys(value_node, where, source)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _duplicate_keys(item, join_path(path, i), source)


def read_yaml(path: str | Path) -> Any:
    """Parse a YAML file. Raises :class:`ConfigError` naming the file, in one line, when it cannot
    be read, is not UTF-8 text, is not valid YAML or gives a mapping key twice."""
    import yaml  # local: keeps `import dhlearn` light

    source = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(source, "<file>", f"cannot read: {e.strerror}") from e
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(source, "<file>", f"not a UTF-8 text file (byte 0x{raw[e.start]:02x} at offset {e.start})") from None
    if "\x00" in text:
        raise ConfigError(source, "<file>", f"not a text file (NUL byte at offset {text.index(chr(0))})")
    # libyaml's parser where PyYAML has it (several times faster), the same safe constructors
    loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)(text)
    try:  # parse once: the node tree for the duplicate check, then the data from the same nodes
        node = loader.get_single_node()
        if node is None:
            return None
        _duplicate_keys(node, "", source)
        return loader.construct_document(node)
    except yaml.YAMLError as e:
        raise ConfigError(source, "<yaml>", f"not valid YAML: {_yaml_problem(e)}") from None
    finally:
        loader.dispose()


def load_robot_config(name_or_path: str | Path = "paper6r") -> RobotConfig:
    """Load and validate a robot YAML by name (``paper6r``) or path. Raises :class:`ConfigError`
    (:class:`UnknownRobotError` for a name that is neither a file nor a shipped robot)."""
    path = robot_config_path(name_or_path)
    return parse(RobotConfig, read_yaml(path), str(path))
