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
import math
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping

from dhlearn.config import ConfigError
from dhlearn.pretrain import TEACHERS, PretrainConfig

__all__ = ["TrainConfig", "EnvConfig", "PolicyConfig", "EvalConfig", "load_train_config", "parse_train_config",
           "train", "ALGOS", "CURVE_SEED"]

ALGOS = ("ppo", "sac", "apg")  # apg: dhlearn.learn (its own recipe classes, dhlearn.learn.config)
CURVE_SEED = 2_000_000_029  # held-out goals for the learning curve (distinct from EVAL_SEED)
_ALGO_KWARGS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "ppo": {
        "n_steps": int, "batch_size": int, "n_epochs": int, "gamma": float, "gae_lambda": float,
        "clip_range": float, "ent_coef": float, "vf_coef": float, "max_grad_norm": float,
        "target_kl": float, "normalize_advantage": bool,
    },
    "sac": {
        "buffer_size": int, "learning_starts": int, "batch_size": int, "tau": float, "gamma": float,
        "train_freq": int, "gradient_steps": int, "ent_coef": (float, str), "target_entropy": (float, str),
    },
}
_REWARD_KEYS = ("distance", "precision", "precision_eps", "success", "action")


@dataclass(frozen=True)
class EnvConfig:
    """The training env: :class:`dhlearn.reach.vec_env.ReachVecEnv` arguments."""

    robot: str = "paper6r"
    num_envs: int = 256
    start: str = "home"
    action_scale: float = 1.0
    success_threshold: float = 0.005  # m
    terminate_on_success: bool = True
    reward: dict[str, float] = field(default_factory=dict)  # RewardWeights overrides
    hard_goal_fraction: float = 0.0  # curriculum: share of resets replaying failed goals (training only)
    ik_feature: bool | None = None  # closed-form IK slices in the observation; None: where the arm has them

    def task_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`dhlearn.reach.task.ReachTask` (reward as a RewardWeights)."""
        from dhlearn.reach.task import RewardWeights

        return {
            "robot": self.robot, "start": self.start, "action_scale": self.action_scale,
            "success_threshold": self.success_threshold, "terminate_on_success": self.terminate_on_success,
            "reward": RewardWeights(**self.reward), "ik_feature": self.ik_feature,
        }


@dataclass(frozen=True)
class PolicyConfig:
    net_arch: tuple[int, ...] = (64, 64)
    log_std_init: float = -1.5  # initial action noise std = exp(-1.5) = 0.22 (PPO, SAC's gSDE off)
    activation: str = "tanh"


@dataclass(frozen=True)
class EvalConfig:
    goals: int = 1000  # held-out goals of the final evaluation
    curve_goals: int = 200  # held-out goals of each learning-curve point
    curve_every_s: float = 15.0


@dataclass(frozen=True)
class TrainConfig:
    """A validated training recipe."""

    name: str
    algo: str
    seed: int
    total_timesteps: int
    env: EnvConfig
    policy: PolicyConfig
    eval: EvalConfig
    learning_rate: float = 3e-4
    lr_schedule: str = "linear"  # constant | linear (to 0 at total_timesteps, or at max_wall_s if sooner)
    max_wall_s: float | None = None  # stop early at this training wall time (s)
    torch_threads: int = 1
    algo_kwargs: dict[str, Any] = field(default_factory=dict)
    pretrain: PretrainConfig = PretrainConfig()
    source: str = "<memory>"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("source")
        return d


# ----------------------------------------------------------------------------- validation


def _get(m: Mapping[str, Any], key: str, kind: type | tuple[type, ...], default: Any, src: str, where: str) -> Any:
    path = f"{where}.{key}" if where else key
    if key not in m:
        if default is _REQUIRED:
            raise ConfigError(src, path, "missing required field")
        return default
    v = m[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if float in kinds and isinstance(v, int) and not isinstance(v, bool):
        v = float(v)
    if isinstance(v, bool) and bool not in kinds:
        raise ConfigError(src, path, f"expected {'/'.join(k.__name__ for k in kinds)}, got {v!r}")
    if not isinstance(v, kinds):
        raise ConfigError(src, path, f"expected {'/'.join(k.__name__ for k in kinds)}, got {v!r}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(src, path, f"must be finite, got {v!r}")
    return v


_REQUIRED = object()


def _section(m: Mapping[str, Any], key: str, allowed: set[str], src: str) -> Mapping[str, Any]:
    v = m.get(key, {})
    if v is None:
        v = {}
    if not isinstance(v, Mapping):
        raise ConfigError(src, key, f"expected a mapping, got {type(v).__name__}")
    extra = sorted(set(v) - allowed)
    if extra:
        raise ConfigError(src, f"{key}.{extra[0]}", f"unknown field (allowed: {', '.join(sorted(allowed))})")
    return v


def _positive(v: float, src: str, path: str, strict: bool = True) -> None:
    if (v <= 0) if strict else (v < 0):
        raise ConfigError(src, path, f"must be {'>' if strict else '>='} 0, got {v}")


def _check_ik_feature(robot: Any, src: str, field_path: str) -> None:
    """ConfigError at ``field_path`` when the arm (a RobotConfig) has no closed-form IK feature
    (``env.ik_feature: true``, or the ik teacher, which reads it)."""
    from dhlearn.robot import Robot
    from dhlearn.reach.observation import ik_feature_available

    why = ik_feature_available(Robot(robot))
    if why is not None:
        raise ConfigError(src, field_path, f"needs the IK feature, which robot {robot.name!r} does not have: {why}")


def parse_train_config(data: Any, source: str = "<memory>") -> TrainConfig:
    """Validate plain data (as loaded from YAML) into a :class:`TrainConfig`."""
    from dhlearn.evaluate import EVAL_SEED

    src = source
    if isinstance(data, Mapping) and data.get("algo") == "apg":  # analytic policy gradients: its own recipe
        from dhlearn.learn.config import parse_apg_config

        return parse_apg_config(data, source)  # type: ignore[return-value]
    if not isinstance(data, Mapping):
        raise ConfigError(src, "<root>", f"expected a mapping, got {type(data).__name__}")
    top = {"name", "algo", "seed", "total_timesteps", "env", "policy", "eval", "learning_rate", "lr_schedule",
           "max_wall_s", "torch_threads", "algo_kwargs", "pretrain"}
    extra = sorted(set(data) - top)
    if extra:
        raise ConfigError(src, extra[0], f"unknown field (allowed: {', '.join(sorted(top))})")
    name = _get(data, "name", str, _REQUIRED, src, "")
    if not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ConfigError(src, "name", f"must be a plain directory name, got {name!r}")
    algo = _get(data, "algo", str, _REQUIRED, src, "")
    if algo not in ALGOS:
        raise ConfigError(src, "algo", f"unknown algorithm {algo!r} (allowed: {', '.join(ALGOS)})")
    seed = _get(data, "seed", int, 0, src, "")
    total = _get(data, "total_timesteps", int, _REQUIRED, src, "")
    _positive(total, src, "total_timesteps")
    lr = _get(data, "learning_rate", float, 3e-4, src, "")
    _positive(lr, src, "learning_rate")
    sched = _get(data, "lr_schedule", str, "linear", src, "")
    if sched not in ("constant", "linear"):
        raise ConfigError(src, "lr_schedule", f"must be 'constant' or 'linear', got {sched!r}")
    max_wall = _get(data, "max_wall_s", (float, type(None)), None, src, "")
    if max_wall is not None:
        _positive(max_wall, src, "max_wall_s")
    threads = _get(data, "torch_threads", int, 1, src, "")
    _positive(threads, src, "torch_threads")

    e = _section(data, "env", {f.name for f in EnvConfig.__dataclass_fields__.values()}, src)
    reward = e.get("reward", {}) or {}
    if not isinstance(reward, Mapping):
        raise ConfigError(src, "env.reward", f"expected a mapping, got {type(reward).__name__}")
    for k, v in reward.items():
        if k not in _REWARD_KEYS:
            raise ConfigError(src, f"env.reward.{k}", f"unknown field (allowed: {', '.join(_REWARD_KEYS)})")
        _get(reward, k, float, _REQUIRED, src, "env.reward")
        _positive(float(v), src, f"env.reward.{k}", strict=(k == "precision_eps"))
    env = EnvConfig(
        robot=_get(e, "robot", str, "paper6r", src, "env"),
        num_envs=_get(e, "num_envs", int, 256, src, "env"),
        start=_get(e, "start", str, "home", src, "env"),
        action_scale=_get(e, "action_scale", float, 1.0, src, "env"),
        success_threshold=_get(e, "success_threshold", float, 0.005, src, "env"),
        terminate_on_success=_get(e, "terminate_on_success", bool, True, src, "env"),
        reward={k: float(v) for k, v in reward.items()},
        hard_goal_fraction=_get(e, "hard_goal_fraction", float, 0.0, src, "env"),
        ik_feature=_get(e, "ik_feature", (bool, type(None)), None, src, "env"),
    )
    if not 0.0 <= env.hard_goal_fraction < 1.0:
        raise ConfigError(src, "env.hard_goal_fraction", f"must be in [0, 1), got {env.hard_goal_fraction}")
    _positive(env.num_envs, src, "env.num_envs")
    _positive(env.action_scale, src, "env.action_scale")
    _positive(env.success_threshold, src, "env.success_threshold")
    if env.start not in ("home", "random"):
        raise ConfigError(src, "env.start", f"must be 'home' or 'random', got {env.start!r}")

    p = _section(data, "policy", {"net_arch", "log_std_init", "activation"}, src)
    arch = p.get("net_arch", [64, 64])
    if not isinstance(arch, list) or not arch or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in arch):
        raise ConfigError(src, "policy.net_arch", f"expected a non-empty list of positive ints, got {arch!r}")
    act = _get(p, "activation", str, "tanh", src, "policy")
    if act not in ("tanh", "relu"):
        raise ConfigError(src, "policy.activation", f"must be 'tanh' or 'relu', got {act!r}")
    policy = PolicyConfig(net_arch=tuple(arch), log_std_init=_get(p, "log_std_init", float, -1.5, src, "policy"),
                          activation=act)

    ev = _section(data, "eval", {"goals", "curve_goals", "curve_every_s"}, src)
    evc = EvalConfig(
        goals=_get(ev, "goals", int, 1000, src, "eval"),
        curve_goals=_get(ev, "curve_goals", int, 200, src, "eval"),
        curve_every_s=_get(ev, "curve_every_s", float, 15.0, src, "eval"),
    )
    _positive(evc.goals, src, "eval.goals")
    _positive(evc.curve_goals, src, "eval.curve_goals")
    _positive(evc.curve_every_s, src, "eval.curve_every_s")

    pt = _section(data, "pretrain", set(PretrainConfig.__dataclass_fields__), src)
    dflt = PretrainConfig()
    pre = PretrainConfig(**{
        k: _get(pt, k, type(getattr(dflt, k)), getattr(dflt, k), src, "pretrain")
        for k in PretrainConfig.__dataclass_fields__
    })
    if pre.teacher not in TEACHERS:
        raise ConfigError(src, "pretrain.teacher", f"must be one of {', '.join(TEACHERS)}, got {pre.teacher!r}")
    if pre.enabled and algo != "ppo":
        raise ConfigError(src, "pretrain.teacher", f"behaviour cloning warm-starts PPO's actor-critic, not {algo}")
    if pre.enabled and env.ik_feature is False:
        raise ConfigError(src, "pretrain.teacher", "the ik teacher reads the observation's IK feature: env.ik_feature is false")
    for k in ("steps", "epochs", "batch_size", "learning_rate"):
        _positive(getattr(pre, k), src, f"pretrain.{k}")
    _positive(pre.noise, src, "pretrain.noise", strict=False)
    if seed < 0:
        raise ConfigError(src, "seed", f"must be >= 0, got {seed}")
    n_seeds = env.num_envs * (2 if pre.enabled else 1)  # the warm start's env takes the next block
    if seed <= EVAL_SEED < seed + n_seeds or seed <= CURVE_SEED < seed + n_seeds:
        raise ConfigError(src, "seed", f"env seeds {seed}..{seed + n_seeds - 1} would reuse the held-out goal seeds")

    ak = data.get("algo_kwargs", {}) or {}
    if not isinstance(ak, Mapping):
        raise ConfigError(src, "algo_kwargs", f"expected a mapping, got {type(ak).__name__}")
    allowed = _ALGO_KWARGS[algo]
    kwargs: dict[str, Any] = {}
    for k in ak:
        if k not in allowed:
            raise ConfigError(src, f"algo_kwargs.{k}", f"not a {algo} option here (allowed: {', '.join(sorted(allowed))})")
        kwargs[k] = _get(ak, k, allowed[k], _REQUIRED, src, "algo_kwargs")
        if isinstance(kwargs[k], (int, float)) and not isinstance(kwargs[k], bool):
            _positive(kwargs[k], src, f"algo_kwargs.{k}", strict=k not in ("ent_coef", "learning_starts", "target_kl"))
    return TrainConfig(
        name=name, algo=algo, seed=seed, total_timesteps=total, env=env, policy=policy, eval=evc,
        learning_rate=lr, lr_schedule=sched, max_wall_s=max_wall, torch_threads=threads, algo_kwargs=kwargs,
        pretrain=pre, source=src,
    )


def load_train_config(path: str | Path) -> TrainConfig:
    """Read and validate a training recipe YAML. Raises :class:`ConfigError`."""
    from dhlearn.config import read_yaml

    src = str(path)
    cfg = parse_train_config(read_yaml(path), src)
    # fail now, not after training, if the robot is unknown
    from dhlearn.config import load_robot_config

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
    import random

    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _make_model(cfg: TrainConfig, venv: Any, tb_dir: Path) -> Any:
    import torch
    from stable_baselines3 import PPO, SAC

    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[cfg.policy.activation]
    lr: Any = cfg.learning_rate
    if cfg.lr_schedule == "linear":
        lr0 = cfg.learning_rate
        t0 = time.perf_counter()
        wall = cfg.max_wall_s

        def lr(progress_remaining: float) -> float:  # noqa: F811 - SB3 schedule: 1 -> 0
            # linear to 0 at total_timesteps, or at max_wall_s if that comes first (a slow, shared
            # machine then still ends training with a decayed rate rather than cut off mid-way)
            left = progress_remaining
            if wall is not None:
                left = min(left, 1.0 - (time.perf_counter() - t0) / wall)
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
        from dhlearn.learn.apg import train_apg

        return train_apg(cfg, out_dir, progress=progress, force=force, config_text=config_text)
    import numpy as np
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor

    from dhlearn.evaluate import evaluate_model
    from dhlearn.reach.vec_env import ReachVecEnv

    run = Path(out_dir) / cfg.name
    if (run / "model.zip").exists() and not force:
        raise FileExistsError(f"{run} already holds a trained model; pass force=True (--force) to overwrite")
    run.mkdir(parents=True, exist_ok=True)
    if force and (run / "tb").exists():  # SB3 numbers event dirs train_1, train_2, ...: start clean
        import shutil

        shutil.rmtree(run / "tb")
    text = config_text if config_text is not None else Path(cfg.source).read_text()
    (run / "config.yaml").write_text(text)

    torch.set_num_threads(cfg.torch_threads)
    _seed_everything(cfg.seed)
    task_kwargs = cfg.env.task_kwargs()
    venv = ReachVecEnv(cfg.env.num_envs, **task_kwargs, seed=cfg.seed, hard_goal_fraction=cfg.env.hard_goal_fraction)
    venv.action_space.seed(cfg.seed)
    model = _make_model(cfg, VecMonitor(venv), run / "tb")

    points: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    eval_time = [0.0]

    def curve_point(model: Any, timesteps: int, log: bool = True) -> None:
        t0 = time.perf_counter()
        ev = evaluate_model(model, task_kwargs, n_goals=cfg.eval.curve_goals, seed=CURVE_SEED)
        eval_time[0] += time.perf_counter() - t0
        buf = model.ep_success_buffer or []  # None before learn() starts
        points.append({
            "timesteps": int(timesteps),
            "wall_s": time.perf_counter() - t_start,
            "train_success_rate": float(np.mean(buf)) if len(buf) else 0.0,
            "eval_success_rate": ev["success_rate"],
            "eval_success_final": ev["success_final_rate"],
            "eval_within_1cm": ev["within_1cm_final_rate"],
            "eval_median_final_distance_m": ev["final_distance_m"]["median"],
        })
        if log:  # the logger exists only inside learn()
            model.logger.record("eval/success_rate", ev["success_rate"])
            model.logger.record("eval/median_final_distance_m", ev["final_distance_m"]["median"])

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.last = time.perf_counter()
            self.stopped_by_wall = False

        def _on_step(self) -> bool:
            now = time.perf_counter()
            if now - self.last >= cfg.eval.curve_every_s:
                self.last = now
                curve_point(self.model, self.num_timesteps)
            if cfg.max_wall_s is not None and now - t_start >= cfg.max_wall_s:
                self.stopped_by_wall = True
                return False
            return True

    cb = Curve()
    curve_point(model, 0, log=False)
    pretrain_report = None
    if cfg.pretrain.enabled:
        from dhlearn.pretrain import pretrain_policy

        if not venv.task.ik_feature:
            raise ConfigError(cfg.source, "pretrain.teacher", "the ik teacher needs the observation's IK feature, "
                              f"which robot {cfg.env.robot!r} does not have")
        # its own env: the training env's task, no curriculum, the env seeds after the training env's
        teach_env = ReachVecEnv(cfg.env.num_envs, **task_kwargs, seed=cfg.seed + cfg.env.num_envs)
        pretrain_report = pretrain_policy(model, teach_env, cfg.pretrain, gamma=float(model.gamma), seed=cfg.seed)
        teach_env.close()
        curve_point(model, 0, log=False)
    model.learn(cfg.total_timesteps, callback=cb, progress_bar=progress, tb_log_name="train")
    train_wall = time.perf_counter() - t_start
    curve_point(model, model.num_timesteps, log=False)
    model.save(run / "model.zip")

    report = evaluate_model(model, task_kwargs, n_goals=cfg.eval.goals)
    report.update(
        run=cfg.name, algo=cfg.algo, seed=cfg.seed, timesteps=int(model.num_timesteps),
        train_wall_s=train_wall, curve_eval_wall_s=eval_time[0], stopped_by_max_wall=cb.stopped_by_wall,
        torch_threads=cfg.torch_threads, machine=_machine(), date=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        pretrain=pretrain_report,
    )
    (run / "eval.json").write_text(json.dumps(report, indent=2) + "\n")
    (run / "curve.json").write_text(json.dumps(points, indent=1) + "\n")
    _plot_curve(points, run / "learning_curve.png", curve_title(cfg, report))
    venv.close()
    return run


def _machine() -> dict[str, Any]:
    import os

    from dhlearn.machine import cpu_model

    return {"cpu": cpu_model(), "nproc": os.cpu_count(), "python": platform.python_version()}
