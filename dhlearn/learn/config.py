"""The APG recipe (``algo: apg`` in ``configs/train/*.yaml``), validated into frozen dataclasses.

Kept apart from :mod:`dhlearn.train`'s PPO/SAC recipe classes: :func:`dhlearn.train.load_train_config`
hands an ``algo: apg`` recipe to :func:`parse_apg_config`. Errors name the file and the field
(:class:`dhlearn.config.ConfigError`). Sections and fields (defaults in the dataclasses below)::

    name, algo: apg, seed, torch_threads
    env:        robot, num_envs, start, action_scale, success_threshold, ik_feature, reward{...}, obs_slices,
                lm_ik, pose, angle_threshold_deg                              # pose: pose reach (5 mm and 2 deg)
                actuator{delay_steps, lag_tau, accel_limit, noise_std_deg}   # evaluation/deploy actuator
    randomize:  delay_steps [lo, hi], lag_tau [lo, hi], noise_std_deg [lo, hi],  # per arm, each reset
                dh_length_m, dh_angle_deg                                    # uniform +- DH uncertainty
    policy:     net_arch, activation
    apg:        window, episode_steps, learning_rate, lr_schedule, grad_clip, max_wall_s,
                iterations, straight_through, gamma, init, warm_start_iterations
    loss:       distance, precision, precision_eps, action, saturation, ik_guidance, ik_guidance_delta,
                angle, angle_precision, angle_eps                             # orientation terms (pose tasks)
    eval:       goals, curve_goals, curve_every_s
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Mapping

from dhlearn.actuator import ActuatorModel  # light: no torch at import
from dhlearn.config import ConfigError

__all__ = ["ApgEnvConfig", "RandomizeConfig", "ApgPolicyConfig", "ApgConfig", "ApgLoss", "ApgOptions",
           "ApgEvalConfig", "parse_apg_config", "ALGO"]

ALGO = "apg"


@dataclass(frozen=True)
class ActuatorOptions:
    """:class:`dhlearn.actuator.ActuatorModel` in recipe units (noise in degrees)."""

    delay_steps: int = 0
    lag_tau: float = 0.0  # s
    accel_limit: float | None = None  # rad/s^2
    noise_std_deg: float = 0.0  # deg

    def model(self) -> Any:
        return ActuatorModel(self.delay_steps, self.lag_tau, self.accel_limit, math.radians(self.noise_std_deg))


@dataclass(frozen=True)
class ApgEnvConfig:
    robot: str = "paper6r"
    num_envs: int = 512
    start: str = "random"
    action_scale: float = 1.0
    success_threshold: float = 0.005  # m
    ik_feature: bool = False  # no closed form: the observation comes from the differentiable module
    reward: dict[str, float] = field(default_factory=dict)  # RewardWeights overrides (evaluation reward)
    actuator: ActuatorOptions = ActuatorOptions()
    obs_slices: tuple[str, ...] | None = None  # observe only these slices (None: all)
    lm_ik: bool = False  # LM IK answer of the goal, solved at reset, as observation slices (any DH arm; exported with a q_ik input, host-mode deploy)
    pose: bool = False  # pose reach (dhlearn.reach.pose): the goal is a tool pose, success within 5 mm and 2 deg
    angle_threshold_deg: float = 2.0  # pose success angle (deg)

    def task_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`dhlearn.reach.task.ReachTask` (evaluation and export)."""
        from dhlearn.reach.task import RewardWeights  # lazy: torch; recipes validate without it

        kw = {"robot": self.robot, "start": self.start, "action_scale": self.action_scale,
              "success_threshold": self.success_threshold, "terminate_on_success": False,
              "reward": RewardWeights(**self.reward), "ik_feature": self.ik_feature,
              "actuator": self.actuator.model(), "obs_slices": self.obs_slices, "lm_ik": self.lm_ik}
        if self.pose:  # only then: position recipes keep their task (and its record in eval.json) unchanged
            kw.update(pose=True, angle_threshold=math.radians(self.angle_threshold_deg))
        return kw


@dataclass(frozen=True)
class RandomizeConfig:
    """Domain randomization per arm at each reset (uniform in the ranges; None: the env's value)."""

    delay_steps: tuple[int, int] | None = None
    lag_tau: tuple[float, float] | None = None  # s
    noise_std_deg: tuple[float, float] | None = None
    dh_length_m: float = 0.0  # a, d perturbed uniformly in +- this (m)
    dh_angle_deg: float = 0.0  # alpha, theta_offset perturbed uniformly in +- this (deg)


@dataclass(frozen=True)
class ApgPolicyConfig:
    net_arch: tuple[int, ...] = (64, 64)
    activation: str = "tanh"


@dataclass(frozen=True)
class ApgLoss:
    """Per-step loss (minimised): the env's reward terms, made smooth, plus an action-saturation penalty."""

    distance: float = 10.0  # 1/m
    precision: float = 0.2
    precision_eps: float = 0.001  # m
    action: float = 0.01
    saturation: float = 1.0  # weight of mean(relu(|a| - 1)^2): keeps the raw action inside the clip
    ik_guidance: float = 0.0  # weight of a joint-space pull toward an in-limit LM IK solution of the goal
    #                           (solved at reset, warm-started from the start): teaches the way around a limit
    ik_guidance_delta: float = 0.05  # rad: the pull is pseudo-Huber, quadratic (weak) within this of the solution
    angle: float = 0.0  # 1/rad, pose reach: weight of the orientation error (the chordal angle 2 sin(theta / 2))
    angle_precision: float = 0.0  # pose reach: weight of log(1 + angle / angle_eps)
    angle_eps: float = 1.0e-4  # rad


@dataclass(frozen=True)
class ApgOptions:
    window: int = 10  # control periods backpropagated per update (truncated window)
    episode_steps: int = 100  # an arm is reset after this many periods
    learning_rate: float = 1e-3
    lr_schedule: str = "linear"  # constant | linear (to 0 at the end: iterations or max_wall_s)
    grad_clip: float = 1.0  # global gradient-norm clip
    max_wall_s: float | None = 240.0
    iterations: int = 1_000_000
    straight_through: bool = True  # straight-through clamps (exact forward) in the rollout's clips
    gamma: float = 1.0  # per-step weight within a window
    init: str = "random"  # random | dls: the actor starts as exactly the DLS-step controller (ReLU pass-through
    #                       units carry the observation's dls slice to the action; needs relu, layers >= 2 n)
    #                       | lm_ik: the same with the lm_ik_step slice (follow the goal's LM IK answer; needs env.lm_ik)
    warm_start_iterations: int = 0  # first regress the actor on the observation's DLS step (a teacher from the
    #                                 differentiable Jacobian, no closed form), on the rollout's own states


@dataclass(frozen=True)
class ApgEvalConfig:
    goals: int = 1000
    curve_goals: int = 200
    curve_every_s: float = 20.0


@dataclass(frozen=True)
class ApgConfig:
    """A validated APG recipe; ``env.task_kwargs()``, ``name``, ``algo``, ``seed`` and
    ``torch_threads`` as the PPO/SAC recipe, so runs load, evaluate and export the same way."""

    name: str
    seed: int
    env: ApgEnvConfig
    randomize: RandomizeConfig
    policy: ApgPolicyConfig
    apg: ApgOptions
    loss: ApgLoss
    eval: ApgEvalConfig
    torch_threads: int = 1
    source: str = "<memory>"
    algo: str = ALGO

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("source")
        return d


def _check(v: Any, default: Any, src: str, path: str) -> Any:
    """Type-check ``v`` against the type of ``default`` (floats accept ints; None-able fields)."""
    if isinstance(default, bool):
        if not isinstance(v, bool):
            raise ConfigError(src, path, f"expected true/false, got {v!r}")
        return v
    if isinstance(default, int) and not isinstance(default, bool):
        if not isinstance(v, int) or isinstance(v, bool):
            raise ConfigError(src, path, f"expected an integer, got {v!r}")
        return v
    if isinstance(default, float) or default is None:
        if v is None and default is None:
            return None
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise ConfigError(src, path, f"expected a finite number, got {v!r}")
        return float(v)
    if isinstance(default, str):
        if not isinstance(v, str):
            raise ConfigError(src, path, f"expected a string, got {v!r}")
        return v
    return v


def _section(cls: type, data: Any, src: str, where: str, special: Mapping[str, Any] = {}) -> Any:
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(src, where, f"expected a mapping, got {type(data).__name__}")
    names = {f.name for f in fields(cls)}
    extra = sorted(set(data) - names)
    if extra:
        raise ConfigError(src, f"{where}.{extra[0]}", f"unknown field (allowed: {', '.join(sorted(names))})")
    dflt = cls()
    out = {}
    for k, v in data.items():
        path = f"{where}.{k}"
        out[k] = special[k](v, path) if k in special else _check(v, getattr(dflt, k), src, path)
    return cls(**out)


def _positive(v: float, src: str, path: str, strict: bool = True) -> None:
    if (v <= 0) if strict else (v < 0):
        raise ConfigError(src, path, f"must be {'>' if strict else '>='} 0, got {v}")


def parse_apg_config(data: Any, source: str = "<memory>") -> ApgConfig:
    """Validate plain data (as loaded from YAML) into an :class:`ApgConfig`."""
    from dhlearn.evaluate import EVAL_SEED  # lazy: numpy; parsing a recipe's header stays light

    src = source
    if not isinstance(data, Mapping):
        raise ConfigError(src, "<root>", f"expected a mapping, got {type(data).__name__}")
    top = {"name", "algo", "seed", "torch_threads", "env", "randomize", "policy", "apg", "loss", "eval"}
    extra = sorted(set(data) - top)
    if extra:
        raise ConfigError(src, extra[0], f"unknown field (allowed: {', '.join(sorted(top))})")
    if data.get("algo") != ALGO:
        raise ConfigError(src, "algo", f"expected {ALGO!r}, got {data.get('algo')!r}")
    name = data.get("name")
    if not isinstance(name, str) or not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ConfigError(src, "name", f"must be a plain directory name, got {name!r}")
    seed = _check(data.get("seed", 0), 0, src, "seed")
    threads = _check(data.get("torch_threads", 1), 1, src, "torch_threads")
    _positive(threads, src, "torch_threads")
    if seed < 0:
        raise ConfigError(src, "seed", f"must be >= 0, got {seed}")

    def reward(v: Any, path: str) -> dict[str, float]:
        from dhlearn.reach.task import RewardWeights  # lazy: torch, only when a recipe has a reward section

        if not isinstance(v, Mapping):
            raise ConfigError(src, path, "expected a mapping")
        allowed = {f.name for f in fields(RewardWeights)}
        for k, x in v.items():
            if k not in allowed:
                raise ConfigError(src, f"{path}.{k}", f"unknown field (allowed: {', '.join(sorted(allowed))})")
            _check(x, 1.0, src, f"{path}.{k}")
        return {k: float(x) for k, x in v.items()}

    def actuator(v: Any, path: str) -> ActuatorOptions:
        opts = _section(ActuatorOptions, v, src, path)
        try:
            opts.model()
        except ValueError as e:
            raise ConfigError(src, path, str(e)) from e
        return opts

    def slices(v: Any, path: str) -> tuple[str, ...] | None:
        from dhlearn.reach.observation import check_slices  # lazy: torch, only when a recipe lists slices

        if v is not None and not isinstance(v, list):
            raise ConfigError(src, path, f"expected a list of slice names, got {v!r}")
        try:
            return check_slices(v)
        except ValueError as e:
            raise ConfigError(src, path, str(e)) from e

    env = _section(ApgEnvConfig, data.get("env"), src, "env", {"reward": reward, "actuator": actuator,
                                                                "obs_slices": slices})
    _positive(env.num_envs, src, "env.num_envs")
    _positive(env.action_scale, src, "env.action_scale")
    _positive(env.success_threshold, src, "env.success_threshold")
    _positive(env.angle_threshold_deg, src, "env.angle_threshold_deg")
    if env.start not in ("home", "random"):
        raise ConfigError(src, "env.start", f"must be 'home' or 'random', got {env.start!r}")

    def pair(kind: type) -> Any:
        def f(v: Any, path: str) -> Any:
            if v is None:
                return None
            if (not isinstance(v, (list, tuple)) or len(v) != 2
                    or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
                    or (kind is int and not all(isinstance(x, int) for x in v)) or not v[0] <= v[1] or v[0] < 0):
                raise ConfigError(src, path, f"expected [low, high] with 0 <= low <= high ({kind.__name__}), got {v!r}")
            return (kind(v[0]), kind(v[1]))
        return f

    rnd = _section(RandomizeConfig, data.get("randomize"), src, "randomize",
                   {"delay_steps": pair(int), "lag_tau": pair(float), "noise_std_deg": pair(float)})
    _positive(rnd.dh_length_m, src, "randomize.dh_length_m", strict=False)
    _positive(rnd.dh_angle_deg, src, "randomize.dh_angle_deg", strict=False)

    def arch(v: Any, path: str) -> tuple[int, ...]:
        if not isinstance(v, list) or not v or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in v):
            raise ConfigError(src, path, f"expected a non-empty list of positive ints, got {v!r}")
        return tuple(v)

    pol = _section(ApgPolicyConfig, data.get("policy"), src, "policy", {"net_arch": arch})
    if pol.activation not in ("tanh", "relu"):
        raise ConfigError(src, "policy.activation", f"must be 'tanh' or 'relu', got {pol.activation!r}")
    apg = _section(ApgOptions, data.get("apg"), src, "apg")
    for k in ("window", "episode_steps", "learning_rate", "grad_clip", "iterations", "gamma"):
        _positive(getattr(apg, k), src, f"apg.{k}")
    if apg.max_wall_s is not None:
        _positive(apg.max_wall_s, src, "apg.max_wall_s")
    if apg.lr_schedule not in ("constant", "linear"):
        raise ConfigError(src, "apg.lr_schedule", f"must be 'constant' or 'linear', got {apg.lr_schedule!r}")
    if apg.init not in ("random", "dls", "lm_ik"):
        raise ConfigError(src, "apg.init", f"must be 'random', 'dls' or 'lm_ik', got {apg.init!r}")
    if apg.init == "lm_ik":
        if pol.activation != "relu":
            raise ConfigError(src, "apg.init", "init: lm_ik passes the IK slice through ReLU units: set policy.activation: relu")
        if not env.lm_ik:
            raise ConfigError(src, "apg.init", "init: lm_ik needs env.lm_ik: true")
    if apg.init == "dls":
        if pol.activation != "relu":
            raise ConfigError(src, "apg.init", "init: dls passes the DLS step through ReLU units: set policy.activation: relu")
        if "dls" not in (env.obs_slices or ("dls",)):
            raise ConfigError(src, "apg.init", "init: dls needs the dls slice in env.obs_slices")
    loss = _section(ApgLoss, data.get("loss"), src, "loss")
    for k in ("distance", "precision", "action", "saturation"):
        _positive(getattr(loss, k), src, f"loss.{k}", strict=False)
    _positive(loss.precision_eps, src, "loss.precision_eps")
    _positive(loss.angle_eps, src, "loss.angle_eps")
    for k in ("angle", "angle_precision"):
        _positive(getattr(loss, k), src, f"loss.{k}", strict=False)
        if getattr(loss, k) > 0 and not env.pose:
            raise ConfigError(src, f"loss.{k}", "an orientation loss needs a pose task: set env.pose: true")
    _positive(loss.ik_guidance, src, "loss.ik_guidance", strict=False)
    _positive(loss.ik_guidance_delta, src, "loss.ik_guidance_delta")
    ev = _section(ApgEvalConfig, data.get("eval"), src, "eval")
    for k in ("goals", "curve_goals", "curve_every_s"):
        _positive(getattr(ev, k), src, f"eval.{k}")
    from dhlearn.train import CURVE_SEED  # lazy: dhlearn.train imports this module's parser (cycle)

    if seed <= EVAL_SEED < seed + 4 or seed <= CURVE_SEED < seed + 4:  # the trainer uses torch seeds seed..seed+3
        raise ConfigError(src, "seed", "would reuse the held-out goal seeds")
    return ApgConfig(name=name, seed=seed, env=env, randomize=rnd, policy=pol, apg=apg, loss=loss, eval=ev,
                     torch_threads=threads, source=src)
