"""``policy.json``: what an exported policy needs to be deployed safely (torch-free).

Written by :func:`dhlearn.policy.export.export_policy` next to ``policy.onnx``; read by
:class:`dhlearn.policy.runtime.PolicyRuntime` and :mod:`dhlearn.deploy`. The file carries
everything the host needs besides the graph: the arm it was trained for (config hash, limits
hash, joint names and limits), the control rate, and the graph's inputs and outputs, so a
deployment host needs neither torch nor the robot's YAML.

Format (``format = "dhlearn-policy"``, ``format_version = 1``): the typed sections below (walked by
:func:`dhlearn.schema.parse`: unknown keys are refused, each default is written once, on its
field) and the exporter's docstring.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dhlearn.schema import ConfigError, parse, spec

__all__ = ["PolicyError", "PolicyMetadata", "RobotSection", "ControlSection", "TaskSection", "TensorSpec",
           "OnnxSection", "load_metadata", "parse_metadata", "FORMAT", "FORMAT_VERSION", "REQUIRED",
           "metadata_path_for", "GoalIkSection", "GoalPoseSection", "STEP_INPUTS", "GOAL_IK_SOLVER",
           "GOAL_IK_POSE_SOLVER"]

FORMAT = "dhlearn-policy"
FORMAT_VERSION = 1
BATCH_DIM = "batch"  # name of the graph's symbolic batch axis
# the graph inputs the control loop feeds every period; any other input is fixed when a goal is
# set and named by the section that says how the host computes it (today: goal_ik)
STEP_INPUTS = ("q", "q_target", "goal")
GOAL_IK_SOLVER = "dhlearn.reach.goal_ik.solve_goal_ik"  # the goal-time IK a host runs for a position goal
GOAL_IK_POSE_SOLVER = "dhlearn.reach.goal_ik_pose.solve_goal_ik_pose"  # and for a goal pose (goal_ik target: pose)


class PolicyError(ValueError):
    """An exported policy that cannot be used: missing or inconsistent files, bad inputs, or an
    output that must not reach a motor (NaN)."""


def metadata_path_for(onnx_path: str | Path) -> Path:
    """``policy.onnx`` -> ``policy.json`` (same folder, same stem)."""
    p = Path(onnx_path)
    return p.with_suffix(".json")


@dataclass(frozen=True, kw_only=True)
class RobotSection:
    """``robot``: the arm the policy was trained for (from its :class:`dhlearn.config.RobotConfig`)."""

    name: str = spec(nonempty=True)
    source: str = spec("", doc="the robot YAML it was exported from")
    config_hash: str = spec(nonempty=True, doc="RobotConfig.config_hash()")
    geometry_hash: str | None = spec(None, doc="dhlearn.calibrate.geometry.geometry_hash(): DH table + tool")
    limits_hash: int = spec(ge=0, le=0xFFFFFFFF, doc="RobotConfig.limits_hash(), uint32")
    limits_hash_hex: str = spec("", doc="the same, for people")
    n_joints: int = spec(ge=1)
    joint_names: tuple[str, ...] = spec()
    lower: tuple[float, ...] = spec(doc="rad")
    upper: tuple[float, ...] = spec(doc="rad")
    velocity: tuple[float, ...] = spec(gt=0, doc="rad/s")
    home: tuple[float, ...] | None = spec(None, doc="rad")
    reach_m: float = spec(gt=0, doc="upper bound of the tool point's distance from the base (m)")

    @staticmethod
    def _validate(v: dict[str, Any], ctx: Any) -> None:
        n = v["n_joints"]
        for k in ("joint_names", "lower", "upper", "velocity", "home"):
            if v.get(k) is not None and len(v[k]) != n:
                ctx.fail(k, f"must be a list of {n} entries, got {len(v[k])}")
        for i, (lo, hi) in enumerate(zip(v["lower"], v["upper"])):
            if not lo < hi:
                ctx.fail(f"lower[{i}]", f"robot limits must have lower < upper, got {lo}, {hi}")


@dataclass(frozen=True, kw_only=True)
class ControlSection:
    rate_hz: float = spec(gt=0, doc="Hz")
    dt_s: float | None = spec(None, gt=0, doc="s, = 1 / rate_hz")


@dataclass(frozen=True, kw_only=True)
class TaskSection:
    success_threshold_m: float = spec(0.005, gt=0, doc="the training task's success radius (m)")
    start: str = spec("home")
    action_scale: float = spec(1.0, gt=0)
    dtype: str = spec("float32")


@dataclass(frozen=True, kw_only=True)
class TensorSpec:
    """One graph input or output."""

    name: str = spec(nonempty=True)
    shape: tuple[str | int, ...] = spec(nonempty=True, doc=f"'{BATCH_DIM}' for the symbolic batch axis")
    dtype: str = spec("float32")
    unit: str = spec("")
    meaning: str = spec("")


@dataclass(frozen=True, kw_only=True)
class GoalIkSection:
    """``goal_ik``: the policy observes the goal's IK answer (the run's ``env.lm_ik``), which the
    host solves once when a goal is set, from the measured joints, and feeds as the graph input
    ``input`` (B, n + 1) on every step: the answer (rad), then 1.0 if LM converged, else 0.0.

    The parameters are :mod:`dhlearn.reach.goal_ik`'s constants at export (the training task's),
    so the host solves exactly what training solved. ``robot_config`` is the nominal arm the
    answer is for (:meth:`dhlearn.config.RobotConfig.to_dict`; its hash is ``robot.config_hash``),
    so the host needs no robot YAML. Absent: the policy needs no goal-time IK (every export
    before this section existed)."""

    input: str = spec("q_ik", nonempty=True, doc="name of the graph input that takes the answer")
    solver: str = spec(GOAL_IK_SOLVER)
    seeds: int = spec(ge=1, doc="warm starts per goal (the measured joints first)")
    reseeds: int = spec(ge=1, doc="random re-seeds of the last warm start")
    tol_m: float = spec(gt=0, doc="m, position tolerance of the answer")
    rng_seed: int = spec(ge=0, doc="seed of the random warm starts (torch.Generator)")
    invalid_goal: str = spec("refuse", doc="deploy refuses a goal whose valid flag is 0, before ENABLE")
    robot_config: dict[str, Any] = spec(doc="RobotConfig.to_dict() of the arm the IK is solved on")
    target: str = spec("position", doc="position (the goal point) or pose (the goal pose: goal and goal_pose's input; "
                                        "dhlearn.reach.goal_ik_pose)")
    rot_tol_rad: float = spec(1e-7, gt=0, doc="rad, orientation tolerance of a pose answer")


@dataclass(frozen=True, kw_only=True)
class GoalPoseSection:
    """``goal_pose``: a pose-reach policy (the run's ``env.pose``): the goal has an orientation,
    given with the goal (``dhlearn deploy --rpy``) and fed as the graph input ``input`` (B, 9), the
    goal rotation matrix row-major in the base frame, on every step. Success is within the
    position tolerance and ``angle_tol_deg`` of the goal pose. Absent: a position goal."""

    input: str = spec("goal_rot", nonempty=True, doc="name of the graph input that takes the goal rotation")
    layout: str = spec("rotation matrix, row-major, base frame")
    rpy: str = spec("R = Rz(yaw) Ry(pitch) Rx(roll), rad (dhlearn.rotations.rpy_to_matrix)")
    angle_tol_deg: float = spec(2.0, gt=0, doc="deg, the success angle the policy was trained for")


@dataclass(frozen=True, kw_only=True)
class OnnxSection:
    file: str = spec(nonempty=True)
    opset: int = spec(gt=0)
    sha256: str | None = spec(None, doc="of the graph file; checked before loading it")
    exporter: str = spec("")


@dataclass(frozen=True, kw_only=True)
class PolicyMetadata:
    """Parsed ``policy.json`` (walked by :func:`dhlearn.schema.parse`). ``raw`` holds the document.

    The sections a host reads (robot, control, task, inputs, outputs, onnx) are typed; the records
    of how the policy was made (run, observation, action, check) are kept as mappings.
    Also usable as the ``config`` of :meth:`dhlearn.protocol.client.McuClient.handshake` (it has
    ``name``, ``source``, ``n_joints`` and ``limits_hash()``), so deployment needs no robot YAML.
    """

    format: str = spec()
    format_version: int = spec()
    created: str = spec("")
    dhlearn_version: str = spec("")
    run: dict[str, Any] = spec(default_factory=dict)
    robot: RobotSection = spec()
    control: ControlSection = spec()
    task: TaskSection = spec(default_factory=TaskSection)
    inputs: tuple[TensorSpec, ...] = spec()
    outputs: tuple[TensorSpec, ...] = spec()
    observation: dict[str, Any] = spec()
    action: dict[str, Any] = spec()
    onnx: OnnxSection = spec()
    goal_ik: GoalIkSection | None = spec(None, doc="present when the policy needs a goal-time IK (lm_ik)")
    goal_pose: GoalPoseSection | None = spec(None, doc="present for a pose-reach policy (goal orientation input)")
    check: dict[str, Any] = spec(default_factory=dict)
    raw: dict[str, Any] = spec(default_factory=dict, in_file=False)
    source: str = spec("<memory>", in_file=False)

    @staticmethod
    def _validate(v: dict[str, Any], ctx: Any) -> None:
        if v["format"] != FORMAT:
            ctx.fail("format", f"is {v['format']!r}, expected {FORMAT!r}")
        if v["format_version"] != FORMAT_VERSION:
            ctx.fail("format_version", f"{v['format_version']!r} is not supported (this dhlearn reads {FORMAT_VERSION})")
        names = [i.name for i in v["inputs"]]
        provided = {sec.input for sec in (v.get("goal_ik"), v.get("goal_pose")) if sec is not None}
        for i, name in enumerate(names):
            if name not in STEP_INPUTS and name not in provided:
                ctx.fail(f"inputs[{i}]", f"{name!r} is neither a per-step input {list(STEP_INPUTS)} nor one a "
                         "section says how to compute (goal_ik.input, goal_pose.input)")
        gp = v.get("goal_pose")
        if gp is not None:
            spec_rot = next((t for t in v["inputs"] if t.name == gp.input), None)
            if spec_rot is None:
                ctx.fail("goal_pose.input", f"{gp.input!r} is not one of the graph inputs {names}")
            elif list(spec_rot.shape)[1:] != [9]:
                ctx.fail("goal_pose.input", f"{gp.input!r} must have shape [{BATCH_DIM}, 9], got {list(spec_rot.shape)}")
        gi = v.get("goal_ik")
        if gi is not None:
            n = v["robot"].n_joints
            spec_in = next((t for t in v["inputs"] if t.name == gi.input), None)
            if spec_in is None:
                ctx.fail("goal_ik.input", f"{gi.input!r} is not one of the graph inputs {names}")
            elif list(spec_in.shape)[1:] != [n + 1]:
                ctx.fail("goal_ik.input", f"{gi.input!r} must have shape [{BATCH_DIM}, {n + 1}], got {list(spec_in.shape)}")
            if gi.target not in ("position", "pose"):
                ctx.fail("goal_ik.target", f"must be 'position' or 'pose', got {gi.target!r}")
            want = GOAL_IK_POSE_SOLVER if gi.target == "pose" else GOAL_IK_SOLVER
            if gi.solver != want:
                ctx.fail("goal_ik.solver", f"{gi.solver!r} is not a solver this dhlearn runs for target {gi.target!r} ({want})")
            if gi.invalid_goal != "refuse":
                ctx.fail("goal_ik.invalid_goal", f"only 'refuse' is supported, got {gi.invalid_goal!r}")
            if gi.target == "pose" and gp is None:
                ctx.fail("goal_ik.target", "a pose IK needs the goal orientation: the goal_pose section is missing")

    # ---------------------------------------------------------------- robot
    @property
    def name(self) -> str:
        return self.robot.name

    @property
    def n_joints(self) -> int:
        return self.robot.n_joints

    @property
    def joint_names(self) -> list[str]:
        return list(self.robot.joint_names)

    @property
    def lower(self) -> list[float]:
        """(n,) joint lower limits (rad)."""
        return list(self.robot.lower)

    @property
    def upper(self) -> list[float]:
        """(n,) joint upper limits (rad)."""
        return list(self.robot.upper)

    @property
    def config_hash(self) -> str:
        return self.robot.config_hash

    @property
    def geometry_hash(self) -> str | None:
        """SHA-256 of the DH table and tool the policy was trained on
        (:func:`dhlearn.calibrate.geometry.geometry_hash`); None for policies exported before it."""
        return self.robot.geometry_hash

    def limits_hash(self) -> int:
        """The robot's ``limits_hash()`` at export time (uint32), checked in the MCU handshake."""
        return self.robot.limits_hash

    @property
    def reach(self) -> float:
        """Upper bound of the tool point's distance from the base (m)."""
        return self.robot.reach_m

    # ---------------------------------------------------------------- control
    @property
    def rate_hz(self) -> float:
        return self.control.rate_hz

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.rate_hz

    @property
    def goal_input_names(self) -> list[str]:
        """Graph inputs beyond :data:`STEP_INPUTS`: fixed when a goal is set, computed on the host
        (:mod:`dhlearn.policy.goal_inputs`)."""
        return [x for x in self.input_names if x not in STEP_INPUTS]

    @property
    def input_names(self) -> list[str]:
        return [i.name for i in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [o.name for o in self.outputs]

    @property
    def success_threshold(self) -> float:
        """The training task's success radius (m)."""
        return self.task.success_threshold_m


# top-level keys every policy.json has: the fields of PolicyMetadata without a default
REQUIRED: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(PolicyMetadata)
                                  if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)


def parse_metadata(d: Any, source: str = "<memory>") -> PolicyMetadata:
    """Validate a loaded ``policy.json`` document. Raises :class:`PolicyError` naming the source
    and the field (``policy.json: robot.limits_hash: must be <= 4.29497e+09, got -1``)."""
    if isinstance(d, dict) and d.get("format") != FORMAT:  # say what the file is before its fields
        raise _fail(source, f"format is {d.get('format')!r}, expected {FORMAT!r}: not a dhlearn policy.json")
    try:
        meta = parse(PolicyMetadata, d, source)
    except ConfigError as e:
        raise PolicyError(str(e)) from None
    return dataclasses.replace(meta, raw=d)


def _fail(src: str, msg: str) -> PolicyError:
    return PolicyError(f"{src}: {msg}")


def load_metadata(path: str | Path) -> PolicyMetadata:
    """Read and validate a ``policy.json`` (or the one next to a ``policy.onnx``).

    Raises :class:`PolicyError` naming the file and the problem.
    """
    p = Path(path)
    if p.suffix == ".onnx":
        p = metadata_path_for(p)
    src = str(p)
    try:
        text = p.read_text()
    except OSError as e:
        raise _fail(src, f"cannot read the policy metadata ({e.strerror}); export writes it next to policy.onnx") from e
    except UnicodeDecodeError:
        raise _fail(src, "not a UTF-8 text file: not a dhlearn policy.json") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise _fail(src, f"not valid JSON: {e}") from e
    return parse_metadata(d, src)
