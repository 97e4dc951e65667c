"""SB3 training of reach policies into ``runs/<name>/``.

A training recipe is a YAML file (``configs/train/*.yaml``) validated into a frozen
:class:`TrainConfig`; errors name the file and the field (:class:`dhlearn.config.ConfigError`).
:func:`train` seeds every random source (Python, NumPy, torch, the env streams, the action
space), trains PPO or SAC on the batched :class:`dhlearn.reach.vec_env.ReachVecEnv`, and writes:

=========================  ==============================================================
``config.yaml``            the recipe, verbatim
``model.zip``              the SB3 model (``PPO.load`` / ``SAC.load``)
``tb/``                    TensorBoard events (SB3's logger, plus ``eval/success_rate``)
``curve.json``             learning curve: timesteps, wall s, training and held-out success
``learning_curve.png``     the same, plotted
``eval.json``              final evaluation on 1,000 held-out goals (:mod:`dhlearn.evaluate`)
=========================  ==============================================================

Heavy imports (torch, SB3, matplotlib) happen inside the functions that need them.
"""

from __future__ import annotations

import json
import os
import platform
import random
import shutil
import time
import typing
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, Mapping

import numpy as np

from dhlearn.config import ConfigError, load_robot_config, read_yaml
from dhlearn.evaluate import EVAL_SEED, evaluate_model
from dhlearn.learn.config import ActuatorOptions  # light: dataclasses and dhlearn.actuator's options, no torch
from dhlearn.machine import cpu_model
from dhlearn.pretrain import PretrainConfig, pretrain_policy
from dhlearn.resources import shipped_dir
from dhlearn.schema import parse, spec

__all__ = ["TrainConfig", "EnvConfig", "PolicyConfig", "EvalConfig", "PPOOptions", "SACOptions",
           "load_train_config", "parse_train_config", "recipe_path", "train", "ALGOS", "CURVE_SEED"]

Algo = Literal["ppo", "sac"]
ALGOS: tuple[str, ...] = typing.get_args(Algo)  # SB3 recipes; algo: apg recipes go to dhlearn.learn.config
CURVE_SEED = 2_000_000_029  # held-out goals for the learning curve (distinct from EVAL_SEED)
# the keys of env.reward: the fields of dhlearn.reach.task.RewardWeights (which imports torch; tested equal)
_REWARD_KEYS = ("distance", "precision", "precision_eps", "success", "action")


@dataclass(frozen=True, kw_only=True)
class PPOOptions:
    """``algo_kwargs`` of a PPO recipe: SB3's ``PPO`` keywords; an omitted one keeps SB3's default."""

    n_steps: int | None = spec(None, gt=0)
    batch_size: int | None = spec(None, gt=0)
    n_epochs: int | None = spec(None, gt=0)
    gamma: float | None = spec(None, gt=0, le=1)
    gae_lambda: float | None = spec(None, gt=0, le=1)
    clip_range: float | None = spec(None, gt=0)
    ent_coef: float | None = spec(None, ge=0)
    vf_coef: float | None = spec(None, gt=0)
    max_grad_norm: float | None = spec(None, gt=0)
    target_kl: float | None = spec(None, ge=0)
    normalize_advantage: bool | None = None


@dataclass(frozen=True, kw_only=True)
class SACOptions:
    """``algo_kwargs`` of a SAC recipe: SB3's ``SAC`` keywords; an omitted one keeps SB3's default."""

    buffer_size: int | None = spec(None, gt=0)
    learning_starts: int | None = spec(None, ge=0)
    batch_size: int | None = spec(None, gt=0)
    tau: float | None = spec(None, gt=0, le=1)
    gamma: float | None = spec(None, gt=0, le=1)
    train_freq: int | None = spec(None, gt=0)
    gradient_steps: int | None = spec(None, gt=0)
    ent_coef: float | str | None = spec(None, gt=0, doc="a number or 'auto' / 'auto_<init>'")
    target_entropy: float | str | None = spec(None, doc="a number or 'auto'")


_ALGO_OPTIONS: dict[str, type] = {"ppo": PPOOptions, "sac": SACOptions}


@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    """The training env: :class:`dhlearn.reach.vec_env.ReachVecEnv` arguments (the defaults are
    :class:`dhlearn.reach.task.ReachTask`'s; tested equal)."""

    robot: str = spec("paper6r", nonempty=True, doc="a robot name or a YAML path")
    num_envs: int = spec(256, gt=0)
    start: Literal["home", "random"] = spec("home")
    action_scale: float = spec(1.0, gt=0)
    success_threshold: float = spec(0.005, gt=0, doc="m")
    terminate_on_success: bool = spec(True)
    reward: dict[str, float] = spec(default_factory=dict, doc="RewardWeights overrides")
    hard_goal_fraction: float = spec(0.0, ge=0, lt=1,
                                     doc="curriculum: share of resets replaying failed goals (training only)")
    ik_feature: bool | None = spec(None, doc="closed-form IK slices in the observation; None: where the arm has them")
    lm_ik: bool = spec(False, doc="the goal's LM IK answer (solved at reset, any DH arm) as observation slices; exported with a q_ik input")
    actuator: ActuatorOptions = spec(default_factory=ActuatorOptions,
                                     doc="the motor model (delay_steps, lag_tau s, accel_limit rad/s^2, noise_std_deg)")

    @staticmethod
    def _validate(v: dict[str, Any], ctx: Any) -> None:
        try:
            v.get("actuator", ActuatorOptions()).model()
        except ValueError as e:
            ctx.fail("actuator", str(e))
        for k, w in v.get("reward", {}).items():
            if k not in _REWARD_KEYS:
                ctx.fail(f"reward.{k}", f"unknown field (allowed: {', '.join(_REWARD_KEYS)})")
            if (w <= 0) if k == "precision_eps" else (w < 0):
                ctx.fail(f"reward.{k}", f"must be {'>' if k == 'precision_eps' else '>='} 0, got {w}")

    def task_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`dhlearn.reach.task.ReachTask` (reward as a RewardWeights)."""
        # lazy: torch (heavy): a recipe validates without it
        from dhlearn.reach.task import RewardWeights

        return {
            "robot": self.robot, "start": self.start, "action_scale": self.action_scale,
            "success_threshold": self.success_threshold, "terminate_on_success": self.terminate_on_success,
            "reward": RewardWeights(**self.reward), "ik_feature": self.ik_feature,
            "actuator": self.actuator.model(), "lm_ik": self.lm_ik,
        }


@dataclass(frozen=True, kw_only=True)
class PolicyConfig:
    net_arch: tuple[int, ...] = spec((64, 64), nonempty=True, gt=0, doc="hidden layer widths")
    log_std_init: float = spec(-1.5, doc="initial action noise std = exp(-1.5) = 0.22 (PPO, SAC's gSDE off)")
    activation: Literal["tanh", "relu"] = spec("tanh")


@dataclass(frozen=True, kw_only=True)
class EvalConfig:
    goals: int = spec(1000, gt=0, doc="held-out goals of the final evaluation")
    curve_goals: int = spec(200, gt=0, doc="held-out goals of each learning-curve point")
    curve_every_s: float = spec(15.0, gt=0, doc="s")


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """A validated training recipe (walked by :func:`dhlearn.schema.parse`)."""

    name: str = spec(doc="the run's directory name under the output folder")
    algo: Algo = spec()
    seed: int = spec(0, ge=0)
    total_timesteps: int = spec(gt=0)
    env: EnvConfig = spec(default_factory=EnvConfig)
    policy: PolicyConfig = spec(default_factory=PolicyConfig)
    eval: EvalConfig = spec(default_factory=EvalConfig)
    learning_rate: float = spec(3e-4, gt=0)
    lr_schedule: Literal["constant", "linear"] = spec(
        "linear", doc="constant | linear (to 0 at total_timesteps, or at max_wall_s if sooner)")
    max_wall_s: float | None = spec(None, gt=0, doc="stop early at this training wall time (s)")
    torch_threads: int = spec(1, gt=0)
    algo_kwargs: dict[str, Any] = spec(default_factory=dict, doc="PPOOptions / SACOptions, by algo")
    pretrain: PretrainConfig = spec(default_factory=PretrainConfig)
    source: str = spec("<memory>", in_file=False)

    @staticmethod
    def _validate(v: dict[str, Any], ctx: Any) -> None:
        name = v["name"]
        if not name or any(c in name for c in "/\\") or name.startswith("."):
            ctx.fail("name", f"must be a plain directory name, got {name!r}")
        options = ctx.parse(_ALGO_OPTIONS[v["algo"]], v.get("algo_kwargs"), "algo_kwargs")
        v["algo_kwargs"] = {k: x for k, x in asdict(options).items() if x is not None}
        env: EnvConfig = v.get("env", EnvConfig())
        pre: PretrainConfig = v.get("pretrain", PretrainConfig())
        if pre.enabled and v["algo"] != "ppo":
            ctx.fail("pretrain.teacher", f"behaviour cloning warm-starts PPO's actor-critic, not {v['algo']}")
        if pre.enabled and env.ik_feature is False:
            ctx.fail("pretrain.teacher", "the ik teacher reads the observation's IK feature: env.ik_feature is false")
        seed = v.get("seed", 0)
        n_seeds = env.num_envs * (2 if pre.enabled else 1)  # the warm start's env takes the next block
        if seed <= EVAL_SEED < seed + n_seeds or seed <= CURVE_SEED < seed + n_seeds:
            ctx.fail("seed", f"env seeds {seed}..{seed + n_seeds - 1} would reuse the held-out goal seeds")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("source")
        return d


def _check_ik_feature(robot: Any, src: str, field_path: str) -> None:
    """ConfigError at ``field_path`` when the arm (a RobotConfig) has no closed-form IK feature
    (``env.ik_feature: true``, or the ik teacher, which reads it)."""
    # lazy: torch (heavy): a recipe validates without it
    from dhlearn.robot import Robot
    from dhlearn.reach.observation import ik_feature_available

    why = ik_feature_available(Robot(robot))
    if why is not None:
        raise ConfigError(src, field_path, f"needs the IK feature, which robot {robot.name!r} does not have: {why}")


def parse_train_config(data: Any, source: str = "<memory>") -> TrainConfig:
    """Validate plain data (as loaded from YAML) into a :class:`TrainConfig` (an ``algo: apg`` recipe into
    a :class:`dhlearn.learn.config.ApgConfig`). Raises :class:`ConfigError`."""
    if isinstance(data, Mapping) and data.get("algo") == "apg":  # analytic policy gradients: its own recipe
        from dhlearn.learn.config import parse_apg_config  # lazy: apg recipes only; dhlearn.learn.config reads CURVE_SEED from here

        return parse_apg_config(data, source)  # type: ignore[return-value]
    return parse(TrainConfig, data, source)


def recipe_path(name_or_path: str | Path) -> Path:
    """A recipe file, or the name of a shipped recipe (``reach_ppo`` -> ``configs/train/reach_ppo.yaml``
    of the checkout, or the wheel's packaged copy)."""
    p = Path(name_or_path)
    if p.exists() or p.suffix in (".yaml", ".yml") or len(p.parts) != 1:
        return p
    candidate = shipped_dir("train") / f"{p}.yaml"
    return candidate if candidate.is_file() else p


def load_train_config(path: str | Path) -> TrainConfig:
    """Read and validate a training recipe YAML (a path, or a shipped recipe's name). Raises :class:`ConfigError`."""
    path = recipe_path(path)
    src = str(path)
    cfg = parse_train_config(read_yaml(path), src)
    # fail now, not after training, if the robot is unknown

    try:
        robot = load_robot_config(cfg.env.robot)
    except FileNotFoundError as e:
        raise ConfigError(src, "env.robot", str(e)) from e
    if cfg.env.ik_feature:
        _check_ik_feature(robot, src, "env.ik_feature")
    elif cfg.algo != "apg" and cfg.pretrain.enabled and cfg.env.ik_feature is None:
        _check_ik_feature(robot, src, "pretrain.teacher")
    return cfg


# ----------------------------------------------------------------------------- training


def _seed_everything(seed: int) -> None:
    # lazy: torch (heavy): a recipe validates without it
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _make_model(cfg: TrainConfig, venv: Any, tb_dir: Path, clock: Any = None) -> Any:
    """The SB3 model; ``clock()``: training seconds so far (default: wall time since this call),
    which the linear schedule reads against ``max_wall_s``."""
    # lazy: torch, SB3 (heavy): a recipe validates without it
    import torch
    from stable_baselines3 import PPO, SAC

    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[cfg.policy.activation]
    lr: Any = cfg.learning_rate
    if cfg.lr_schedule == "linear":
        lr0 = cfg.learning_rate
        t0 = time.perf_counter()
        elapsed = clock if clock is not None else (lambda: time.perf_counter() - t0)
        wall = cfg.max_wall_s

        def lr(progress_remaining: float) -> float:  # noqa: F811 - SB3 schedule: 1 -> 0
            # linear to 0 at total_timesteps, or at max_wall_s if that comes first (a slow, shared
            # machine then still ends training with a decayed rate rather than cut off mid-way)
            left = progress_remaining
            if wall is not None:
                left = min(left, 1.0 - elapsed() / wall)
            return lr0 * max(left, 0.0)

    common = dict(learning_rate=lr, seed=cfg.seed, device="cpu", verbose=0, tensorboard_log=str(tb_dir))
    if cfg.algo == "ppo":
        pk = dict(net_arch=list(cfg.policy.net_arch), activation_fn=act, log_std_init=cfg.policy.log_std_init)
        return PPO("MlpPolicy", venv, policy_kwargs=pk, **common, **cfg.algo_kwargs)
    pk = dict(net_arch=list(cfg.policy.net_arch), activation_fn=act, log_std_init=cfg.policy.log_std_init)
    return SAC("MlpPolicy", venv, policy_kwargs=pk, **common, **cfg.algo_kwargs)


def curve_title(cfg: TrainConfig, report: Mapping[str, Any]) -> str:
    """The learning-curve PNG's title: recipe, algorithm, warm start, final held-out success."""
    warm = f"{cfg.pretrain.teacher} warm start + " if cfg.pretrain.enabled else ""
    return (f"{cfg.name}: {warm}{cfg.algo.upper()}, {cfg.env.num_envs} envs, final {report['success_rate']:.1%} "
            f"within {cfg.env.success_threshold * 1e3:.0f} mm on {cfg.eval.goals} held-out goals")


def _plot_curve(points: list[dict[str, Any]], path: Path, title: str) -> None:
    """Learning curve PNG: success rates (left axis) and the held-out median final distance (right)."""
    # lazy: matplotlib (heavy): a recipe validates without it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    t = [p["wall_s"] / 60 for p in points]
    ax.plot(t, [p["eval_success_rate"] for p in points], "-o", ms=3, label="held-out goals, deterministic (5 mm)")
    ax.plot(t, [p["train_success_rate"] for p in points], "-", alpha=0.7,
            label="training episodes, stochastic (incl. replayed hard goals)")
    ax.plot(t, [p["eval_within_1cm"] for p in points], ":", label="held-out, final distance < 1 cm")
    ax.set_xlabel("training wall time (min)")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax3 = ax.twinx()
    ax3.semilogy(t, [max(p["eval_median_final_distance_m"], 1e-6) * 1e3 for p in points], "--", color="0.4",
                 lw=1, label="held-out median final distance (mm, right)")
    ax3.set_ylabel("median final distance (mm)", fontsize=8)
    h1, l1 = ax.get_legend_handles_labels()
    h3, l3 = ax3.get_legend_handles_labels()
    ax.legend(h1 + h3, l1 + l3, loc="center right", fontsize=7)
    ax2 = ax.twiny()
    ax2.set_xlim(ax.get_xlim())
    ax2.set_xticks(ax.get_xticks()[1:-1])
    ax2.set_xticklabels([f"{points[min(range(len(t)), key=lambda i: abs(t[i] - x))]['timesteps'] / 1e6:.1f}M"
                         for x in ax.get_xticks()[1:-1]], fontsize=7)
    ax2.set_xlabel("env steps", fontsize=8)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)


def train(cfg: TrainConfig, out_dir: str | Path = "runs", progress: bool = True, force: bool = False,
          config_text: str | None = None) -> Path:
    """Train ``cfg`` and write ``<out_dir>/<cfg.name>/``. Returns the run directory.

    Args:
        cfg: the validated recipe.
        out_dir: parent of the run directory.
        progress: show SB3's tqdm/rich progress bar.
        force: overwrite an existing run of the same name.
        config_text: the recipe text to copy (default: read ``cfg.source``).
    """
    if cfg.algo == "apg":
        from dhlearn.learn.apg import train_apg  # lazy: the APG trainer's torch/SB3 stack, only for apg recipes

        return train_apg(cfg, out_dir, progress=progress, force=force, config_text=config_text)
    # lazy: torch, SB3 (heavy): a recipe validates without it
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor

    from dhlearn.reach.vec_env import ReachVecEnv

    run = Path(out_dir) / cfg.name
    if (run / "model.zip").exists() and not force:
        raise FileExistsError(f"{run} already holds a trained model; pass force=True (--force) to overwrite")
    run.mkdir(parents=True, exist_ok=True)
    if force and (run / "tb").exists():  # SB3 numbers event dirs train_1, train_2, ...: start clean

        shutil.rmtree(run / "tb")
    text = config_text if config_text is not None else Path(cfg.source).read_text()
    (run / "config.yaml").write_text(text)

    torch.set_num_threads(cfg.torch_threads)
    _seed_everything(cfg.seed)
    task_kwargs = cfg.env.task_kwargs()
    venv = ReachVecEnv(cfg.env.num_envs, **task_kwargs, seed=cfg.seed, hard_goal_fraction=cfg.env.hard_goal_fraction)
    venv.action_space.seed(cfg.seed)
    points: list[dict[str, Any]] = []
    eval_time = [0.0]
    t_start = time.perf_counter()  # SB3 reads the schedule while it builds the model

    def train_s() -> float:
        """Training wall time so far: the learning-curve evaluations are not training (nor counted
        against max_wall_s or the learning-rate schedule)."""
        return time.perf_counter() - t_start - eval_time[0]

    model = _make_model(cfg, VecMonitor(venv), run / "tb", clock=train_s)
    t_start = time.perf_counter()  # the training clock starts with the model built, as before

    def curve_point(model: Any, timesteps: int, log: bool = True) -> None:
        wall_s = train_s()
        t0 = time.perf_counter()
        ev = evaluate_model(model, task_kwargs, n_goals=cfg.eval.curve_goals, seed=CURVE_SEED)
        eval_time[0] += time.perf_counter() - t0
        buf = model.ep_success_buffer or []  # None before learn() starts
        points.append({
            "timesteps": int(timesteps),
            "wall_s": wall_s,
            "train_success_rate": float(np.mean(buf)) if len(buf) else 0.0,
            "eval_success_rate": ev["success_rate"],
            "eval_success_final": ev["success_final_rate"],
            "eval_within_1mm": ev["within_1mm_final_rate"],
            "eval_within_1cm": ev["within_1cm_final_rate"],
            "eval_median_final_distance_m": ev["final_distance_m"]["median"],
        })
        if log:  # the logger exists only inside learn()
            model.logger.record("eval/success_rate", ev["success_rate"])
            model.logger.record("eval/median_final_distance_m", ev["final_distance_m"]["median"])

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.last = 0.0
            self.stopped_by_wall = False

        def _on_step(self) -> bool:
            # every curve_every_s of training time (an evaluation slower than the interval does not
            # make the next one due at once)
            if train_s() - self.last >= cfg.eval.curve_every_s:
                self.last = train_s()
                curve_point(self.model, self.num_timesteps)
            if cfg.max_wall_s is not None and train_s() >= cfg.max_wall_s:
                self.stopped_by_wall = True
                return False
            return True

    cb = Curve()
    curve_point(model, 0, log=False)
    pretrain_report = None
    if cfg.pretrain.enabled:
        if not venv.task.ik_feature:
            raise ConfigError(cfg.source, "pretrain.teacher", "the ik teacher needs the observation's IK feature, "
                              f"which robot {cfg.env.robot!r} does not have")
        # its own env: the training env's task, no curriculum, the env seeds after the training env's
        teach_env = ReachVecEnv(cfg.env.num_envs, **task_kwargs, seed=cfg.seed + cfg.env.num_envs)
        pretrain_report = pretrain_policy(model, teach_env, cfg.pretrain, gamma=float(model.gamma), seed=cfg.seed)
        teach_env.close()
        curve_point(model, 0, log=False)
    model.learn(cfg.total_timesteps, callback=cb, progress_bar=progress, tb_log_name="train")
    train_wall = train_s()
    curve_point(model, model.num_timesteps, log=False)
    model.save(run / "model.zip")

    report = evaluate_model(model, task_kwargs, n_goals=cfg.eval.goals)
    report.update(
        run=cfg.name, algo=cfg.algo, seed=cfg.seed, timesteps=int(model.num_timesteps),
        train_wall_s=train_wall, curve_eval_wall_s=eval_time[0], stopped_by_max_wall=cb.stopped_by_wall,
        torch_threads=cfg.torch_threads, load_average=list(os.getloadavg()), machine=_machine(),
        date=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        pretrain=pretrain_report,
    )
    (run / "eval.json").write_text(json.dumps(report, indent=2) + "\n")
    (run / "curve.json").write_text(json.dumps(points, indent=1) + "\n")
    _plot_curve(points, run / "learning_curve.png", curve_title(cfg, report))
    venv.close()
    return run


def _machine() -> dict[str, Any]:
    return {"cpu": cpu_model(), "nproc": os.cpu_count(), "python": platform.python_version()}
