"""Analytic-policy-gradient training of reach policies into ``runs/<name>/``.

The policy is an SB3 ``MlpPolicy`` actor (the exact network PPO trains), so the run's
``model.zip`` is an SB3 PPO model: ``dhlearn eval``, ``dhlearn export`` (ONNX) and
``dhlearn deploy`` take it unchanged. Its parameters are trained by backpropagating the task's
loss through truncated windows of the batched rollout (:class:`dhlearn.learn.rollout.DiffReach`):

    for each update: W control periods of B arms with gradients (policy -> observation with FK and
    Jacobian inside -> action map -> actuator -> FK -> loss), loss averaged over the window and the
    arms, one Adam step with the global gradient norm clipped; the state is detached and carried
    over; arms that have run ``episode_steps`` periods are reset (staggered, so every window holds
    every phase of an episode).

The loss per step is the env's reward, negated and made smooth: ``w_d d + w_p log(1 + d / eps)
+ w_a mean(a_clipped^2) + w_s mean(relu(|a| - 1)^2)``; the last term keeps the raw action inside
the clip, which the straight-through surrogate would otherwise let drift. No critic: the windows
are the whole of the horizon the gradient sees.

The run directory has the PPO/SAC layout: ``config.yaml`` (copy), ``model.zip``, ``tb/``,
``curve.json`` + ``learning_curve.png``, ``eval.json`` (the recipe's task on 1,000 held-out goals,
plus home and random starts over the same goals and the ideal and delay + noise actuators).
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from dhlearn.machine import cpu_model

__all__ = ["train_apg", "make_model", "actor_forward", "ROBUSTNESS_ACTUATORS"]

# the evaluation actuators besides the recipe's own (issue: one period of latency + 0.1 deg noise)
ROBUSTNESS_ACTUATORS = {"ideal": {}, "delay1_noise0.1deg": {"delay_steps": 1, "noise_std_deg": 0.1}}


def make_model(cfg: Any) -> Any:
    """An SB3 PPO model whose actor is the policy to train (spaces from a 1-arm ReachVecEnv of the recipe's task)."""
    # lazy: torch and SB3 (heavy); this module's names are read by recipe tooling that trains nothing
    import torch
    from stable_baselines3 import PPO

    from dhlearn.reach.vec_env import ReachVecEnv

    kw = cfg.env.task_kwargs()
    kw.pop("actuator")  # the VecEnv only supplies the spaces
    venv = ReachVecEnv(1, **kw, seed=cfg.seed)
    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[cfg.policy.activation]
    pk = dict(net_arch=list(cfg.policy.net_arch), activation_fn=act, log_std_init=-3.0)
    model = PPO("MlpPolicy", venv, policy_kwargs=pk, seed=cfg.seed, device="cpu", verbose=0, n_steps=8, batch_size=8)
    venv.close()
    return model


def actor_forward(policy: Any, obs: Any) -> Any:
    """The deterministic actor of an SB3 ActorCriticPolicy before ``predict``'s clip: (B, obs_dim) -> (B, n)."""
    latent = policy.mlp_extractor.forward_actor(policy.pi_features_extractor(obs))
    return policy.action_net(latent)


def init_as_dls(policy: Any, task: Any, slice_name: str = "dls") -> None:
    """Set an SB3 ReLU actor so that its deterministic action is exactly the observation's ``dls``
    slice (the damped least-squares step controller), whatever its other units do.

    Units 2j and 2j+1 of every hidden layer carry ``relu(x_j)`` and ``relu(-x_j)`` of that slice
    (a ReLU of a ReLU is itself), the action layer takes their difference; every other weight into
    the action is zero, so the policy starts as the fixed controller and training adds to it.
    ``slice_name``: another n-wide slice to pass through instead (``lm_ik_step``: follow the goal's
    LM IK answer). Raises ValueError when a hidden layer has fewer than 2 n units or the activation is not ReLU.
    """
    import torch  # lazy: torch (heavy), as above

    layers = [m for m in policy.mlp_extractor.policy_net if isinstance(m, torch.nn.Linear)]
    acts = [m for m in policy.mlp_extractor.policy_net if not isinstance(m, torch.nn.Linear)]
    n = task.n
    if not layers or any(not isinstance(a, torch.nn.ReLU) for a in acts):
        raise ValueError("init_as_dls needs a ReLU MLP actor")
    if any(m.out_features < 2 * n for m in layers):
        raise ValueError(f"init_as_dls needs hidden layers of at least {2 * n} units")
    part = next(p for p in task.observation.layout if p["name"] == slice_name)
    with torch.no_grad():
        for k, lin in enumerate(layers):
            w, b = lin.weight, lin.bias
            w[: 2 * n] = 0.0
            b[: 2 * n] = 0.0
            for j in range(n):
                src = part["start"] + j if k == 0 else 2 * j
                w[2 * j, src] = 1.0
                w[2 * j + 1, src if k == 0 else 2 * j + 1] = -1.0 if k == 0 else 1.0
        a = policy.action_net
        a.weight.zero_()
        a.bias.zero_()
        for j in range(n):
            a.weight[j, 2 * j] = 1.0
            a.weight[j, 2 * j + 1] = -1.0


def _actor_params(policy: Any) -> list[Any]:
    mods = (policy.pi_features_extractor, policy.mlp_extractor.policy_net, policy.action_net)
    return [p for m in mods for p in m.parameters()]


def _plot(points: list[dict[str, Any]], path: Path, title: str, pose: bool = False) -> None:
    # lazy: matplotlib (heavy), only to draw the curve at the end
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    t = [p["wall_s"] / 60 for p in points]
    if pose:
        ax.plot(t, [p["eval_success_final"] for p in points], "-o", ms=3, label="held-out, final < 5 mm & 2 deg")
        ax.plot(t, [p["eval_within_1mm_0_5deg"] for p in points], "-s", ms=3, label="held-out, final < 1 mm & 0.5 deg")
    else:
        ax.plot(t, [p["eval_success_final"] for p in points], "-o", ms=3, label="held-out, final < 5 mm")
        ax.plot(t, [p["eval_within_1mm"] for p in points], "-s", ms=3, label="held-out, final < 1 mm")
    ax.set_xlabel("training wall time (min)")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax3 = ax.twinx()
    ax3.semilogy(t, [max(p["eval_median_final_distance_m"], 1e-7) * 1e3 for p in points], "--", color="0.4",
                 lw=1, label="median final distance (mm, right)")
    ax3.set_ylabel("median final distance (mm)", fontsize=8)
    h1, l1 = ax.get_legend_handles_labels()
    h3, l3 = ax3.get_legend_handles_labels()
    ax.legend(h1 + h3, l1 + l3, loc="center right", fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)


def _evaluate(model: Any, task_kwargs: dict[str, Any], n_goals: int, seed: int | None = None) -> dict[str, Any]:
    from dhlearn.evaluate import EVAL_SEED, evaluate_model  # lazy: numpy/torch, as above

    return evaluate_model(model, task_kwargs, n_goals=n_goals, seed=EVAL_SEED if seed is None else seed)


def _warm_start(env: Any, act: Any, params: list[Any], cfg: Any, task: Any) -> dict[str, Any]:
    """Regress the actor onto the observation's ``dls`` slice (the damped least-squares step from
    the differentiable Jacobian, in action units) on the states of its own rollout (DAgger-style:
    the states come from the policy being fitted). No gradient through the rollout here."""
    import torch  # lazy: torch (heavy), as above

    sl = next(p for p in task.observation.layout if p["name"] == "dls")
    dls = slice(sl["start"], sl["start"] + sl["size"])
    opt = torch.optim.Adam(params, lr=cfg.apg.learning_rate)
    t0 = time.perf_counter()
    total = 0.0
    for _ in range(cfg.apg.warm_start_iterations):
        with torch.no_grad():
            obs = env.observe()
        loss = (act(obs) - obs[:, dls]).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            env.step(act)
        env.detach()
        env.reset(env.elapsed >= cfg.apg.episode_steps)
        total = float(loss.detach())
    return {"iterations": cfg.apg.warm_start_iterations, "env_steps": cfg.apg.warm_start_iterations * env.B,
            "final_mse": total, "wall_s": time.perf_counter() - t0}


def train_apg(cfg: Any, out_dir: str | Path = "runs", progress: bool = True, force: bool = False,
              config_text: str | None = None) -> Path:
    """Train an :class:`dhlearn.learn.config.ApgConfig` and write ``<out_dir>/<cfg.name>/``. Returns the run directory."""
    # lazy: numpy, torch, TensorBoard and the torch rollout (heavy), only when training
    import numpy as np
    import torch
    from torch.utils.tensorboard import SummaryWriter

    from dhlearn.learn.rollout import DiffReach
    from dhlearn.learn.surrogate import st_clamp
    from dhlearn.reach.task import ReachTask
    from dhlearn.train import CURVE_SEED

    run = Path(out_dir) / cfg.name
    if (run / "model.zip").exists() and not force:
        raise FileExistsError(f"{run} already holds a trained model; pass force=True (--force) to overwrite")
    run.mkdir(parents=True, exist_ok=True)
    if force and (run / "tb").exists():
        shutil.rmtree(run / "tb")
    text = config_text if config_text is not None else Path(cfg.source).read_text()
    (run / "config.yaml").write_text(text)

    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = make_model(cfg)
    policy = model.policy
    if cfg.apg.init in ("dls", "lm_ik"):
        init_as_dls(policy, ReachTask(**cfg.env.task_kwargs()), "dls" if cfg.apg.init == "dls" else "lm_ik_step")
    params = _actor_params(policy)
    opt = torch.optim.Adam(params, lr=cfg.apg.learning_rate)
    task_kwargs = cfg.env.task_kwargs()
    task = ReachTask(**task_kwargs)
    gen = torch.Generator().manual_seed(cfg.seed + 1)
    env = DiffReach(task, cfg.env.num_envs, cfg.randomize, gen, straight_through=cfg.apg.straight_through,
                    ik_guidance=cfg.loss.ik_guidance > 0)
    W, T = cfg.apg.window, cfg.apg.episode_steps
    # staggered episodes: arm i starts at a random phase (a multiple of the window)
    env.elapsed[:] = torch.randint(0, max(T // W, 1), (env.B,), generator=gen) * W
    L = cfg.loss
    gamma_w = torch.tensor([cfg.apg.gamma ** k for k in range(W)], dtype=task.dtype)
    gamma_w = gamma_w / gamma_w.sum()

    def act(obs: Any) -> Any:
        return actor_forward(policy, obs.to(torch.float32)).to(task.dtype)

    writer = SummaryWriter(str(run / "tb"))
    points: list[dict[str, Any]] = []
    t_start = time.perf_counter()
    eval_time = 0.0
    steps = 0
    wall = cfg.apg.max_wall_s

    def curve_point(it: int) -> None:
        nonlocal eval_time
        t0 = time.perf_counter()
        with torch.no_grad():
            ev = _evaluate(model, task_kwargs, cfg.eval.curve_goals, CURVE_SEED)
        eval_time += time.perf_counter() - t0
        pt = {"iteration": it, "timesteps": steps, "wall_s": time.perf_counter() - t_start - eval_time,
              "eval_success_rate": ev["success_rate"], "eval_success_final": ev["success_final_rate"],
              "eval_within_1mm": ev["within_1mm_final_rate"],
              "eval_median_final_distance_m": ev["final_distance_m"]["median"]}
        if "final_angle_deg" in ev:  # pose tasks: eval_success_final is within 5 mm and 2 deg
            pt.update(eval_within_1mm_0_5deg=ev["within_1mm_0.5deg_final_rate"],
                      eval_median_final_angle_deg=ev["final_angle_deg"]["median"])
        points.append(pt)
        writer.add_scalar("eval/success_final_rate", pt["eval_success_final"], steps)
        writer.add_scalar("eval/within_1mm_final_rate", pt["eval_within_1mm"], steps)
        writer.add_scalar("eval/median_final_distance_m", pt["eval_median_final_distance_m"], steps)

    bar = None
    if progress:
        from tqdm.auto import tqdm  # lazy: only with a progress bar

        bar = tqdm(total=int(wall) if wall is not None else cfg.apg.iterations,
                   unit="s" if wall is not None else "it", desc=f"apg {cfg.name}")
    warm = None
    if cfg.apg.warm_start_iterations > 0:
        warm = _warm_start(env, act, params, cfg, task)
        steps += warm["env_steps"]
        curve_point(0)
    else:
        curve_point(0)
    last_curve = time.perf_counter()
    it = 0
    stopped_by_wall = False
    while it < cfg.apg.iterations:
        train_s = time.perf_counter() - t_start - eval_time
        if wall is not None and train_s >= wall:
            stopped_by_wall = True
            break
        frac = max(it / cfg.apg.iterations, train_s / wall if wall is not None else 0.0)
        lr = cfg.apg.learning_rate * (1.0 - frac if cfg.apg.lr_schedule == "linear" else 1.0)
        for g in opt.param_groups:
            g["lr"] = lr
        loss = torch.zeros((), dtype=task.dtype)
        dist_sum = torch.zeros((), dtype=task.dtype)
        for k in range(W):
            out = env.step(act)
            d = out.distance
            a = out.action
            clean = st_clamp(a, -1.0, 1.0)
            per = (L.distance * d + L.precision * torch.log1p(d / L.precision_eps)
                   + L.action * clean.square().mean(-1) + L.saturation * (a.abs() - 1.0).relu().square().mean(-1))
            if out.angle is not None:  # pose reach: the orientation terms (chordal angle, smooth at 0)
                ang = out.angle
                per = per + L.angle * ang + L.angle_precision * torch.log1p(ang / L.angle_eps)
            if env.ik_guidance:  # pseudo-Huber pull of the joints toward the reset's IK solution
                dq = env.state.q - env.q_ik
                dl = L.ik_guidance_delta
                per = per + L.ik_guidance * ((dq.square() + dl * dl).sqrt() - dl).mean(-1)
            loss = loss + gamma_w[k] * per.mean()
            dist_sum = dist_sum + d.detach().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(params, cfg.apg.grad_clip)
        opt.step()
        env.detach()
        env.reset(env.elapsed >= T)
        steps += W * env.B
        it += 1
        if it % 10 == 0:
            writer.add_scalar("train/loss", float(loss.detach()), steps)
            writer.add_scalar("train/mean_distance_m", float(dist_sum) / W, steps)
            writer.add_scalar("train/grad_norm", float(gnorm), steps)
            writer.add_scalar("train/learning_rate", lr, steps)
        if bar is not None:
            if wall is not None:
                bar.n = min(int(time.perf_counter() - t_start - eval_time), int(wall))
                bar.refresh()
            else:
                bar.update(1)
        if time.perf_counter() - last_curve >= cfg.eval.curve_every_s:
            curve_point(it)
            last_curve = time.perf_counter()
    train_wall = time.perf_counter() - t_start - eval_time
    if bar is not None:
        bar.close()
    curve_point(it)
    model.num_timesteps = steps
    model.save(run / "model.zip")

    report = _evaluate(model, task_kwargs, cfg.eval.goals)
    variants: dict[str, Any] = {}
    for start in ("home", "random"):
        for name, opts in ROBUSTNESS_ACTUATORS.items():
            kw = dict(task_kwargs, start=start, actuator=replace(cfg.env.actuator, **{
                "delay_steps": 0, "lag_tau": 0.0, "accel_limit": None, "noise_std_deg": 0.0, **opts}).model())
            ev = _evaluate(model, kw, cfg.eval.goals)
            variants[f"{start}/{name}"] = {k: ev[k] for k in ("success_rate", "success_final_rate", "within_1mm_final_rate")}
            variants[f"{start}/{name}"]["median_final_distance_m"] = ev["final_distance_m"]["median"]
            if "final_angle_deg" in ev:
                variants[f"{start}/{name}"].update({"within_1mm_0.5deg_final_rate": ev["within_1mm_0.5deg_final_rate"],
                                                    "median_final_angle_deg": ev["final_angle_deg"]["median"]})
    report.update(
        run=cfg.name, algo=cfg.algo, seed=cfg.seed, timesteps=steps, iterations=it, train_wall_s=train_wall,
        curve_eval_wall_s=eval_time, stopped_by_max_wall=stopped_by_wall, torch_threads=cfg.torch_threads,
        load_average=list(os.getloadavg()), variants=variants, warm_start=warm,
        machine={"cpu": cpu_model(), "nproc": os.cpu_count(), "python": platform.python_version()},
        date=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    )
    (run / "eval.json").write_text(json.dumps(report, indent=2) + "\n")
    (run / "curve.json").write_text(json.dumps(points, indent=1) + "\n")
    title = (f"{cfg.name}: APG, {cfg.env.num_envs} arms, window {W}, {cfg.env.start} starts, "
             f"{task.actuator.describe()}\nfinal {report['within_1mm_final_rate']:.1%} < 1 mm, "
             f"{report['success_final_rate']:.1%} < 5 mm on {cfg.eval.goals} held-out goals")
    if task.pose:
        title = (f"{cfg.name}: APG pose reach, {cfg.env.num_envs} arms, window {W}, {cfg.env.start} starts, "
                 f"{task.actuator.describe()}\nfinal {report['success_final_rate']:.1%} within 5 mm & 2 deg, "
                 f"{report['within_1mm_0.5deg_final_rate']:.1%} within 1 mm & 0.5 deg, {cfg.eval.goals} held-out goals")
    _plot(points, run / "learning_curve.png", title, pose=task.pose)
    writer.close()
    return run
