"""Env steps per second: single Gymnasium env, SB3 DummyVecEnv of it, and the batched ReachVecEnv.

All peers run in one process, on the same machine, with the same pre-drawn random actions
(auto-reset included: episodes end by the 100-step limit or on success). Each timing is the
median of ``--repeats`` runs. Also summarises the shipped training run (runs/reach_ppo) from
its curve.json / eval.json.

    nice .venv/bin/python benchmarks/bench_envs.py [--threads 1] [--out benchmarks/results/envs.md]
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import DummyVecEnv

import envs
from dhlearn.machine import machine_summary
from dhlearn.reach.vec_env import ReachVecEnv

ROOT = Path(__file__).resolve().parent.parent


def _time_steps(step, actions: np.ndarray, min_s: float) -> float:
    """Seconds per step call: run until min_s has passed (at least len(actions) calls)."""
    k = 0
    t0 = time.perf_counter()
    while True:
        step(actions[k % len(actions)])
        k += 1
        dt = time.perf_counter() - t0
        if k >= len(actions) and dt >= min_s:
            return dt / k


def bench_single(actions: np.ndarray, min_s: float) -> float:
    env = gym.make(envs.REACH_ID)
    env.reset(seed=0)

    def step(a):
        _, _, term, trunc, _ = env.step(a[0])
        if term or trunc:
            env.reset()

    for a in actions[:20]:
        step(a)
    return _time_steps(step, actions, min_s)


def bench_dummy(n: int, actions: np.ndarray, min_s: float) -> float:
    venv = DummyVecEnv([lambda: gym.make(envs.REACH_ID) for _ in range(n)])
    venv.seed(0)
    venv.reset()
    venv.step(actions[0])
    return _time_steps(venv.step, actions, min_s)


def bench_batched(n: int, actions: np.ndarray, min_s: float) -> float:
    venv = ReachVecEnv(n, seed=0)
    venv.reset()
    for a in actions[:5]:
        venv.step(a)
    return _time_steps(venv.step, actions, min_s)


def _training_section() -> list[str]:
    run = ROOT / "runs" / "reach_ppo"
    if not (run / "eval.json").exists():
        return ["", "(no runs/reach_ppo/eval.json: train the shipped recipe first)"]
    rep = json.loads((run / "eval.json").read_text())
    curve = json.loads((run / "curve.json").read_text())
    fd = rep["final_distance_m"]
    pre = rep.get("pretrain")
    warm = (f"A behaviour-cloning warm start from the `{pre['teacher']}` teacher ({pre['samples']:,} samples, "
            f"{pre['wall_s']:.1f} s), then " if pre else "")
    lines = [
        "",
        "## Training: the shipped recipe `configs/train/reach_ppo.yaml`",
        "",
        f"{warm}PPO, {rep['timesteps']:,} env steps in **{rep['train_wall_s']:.0f} s** of training wall time in all "
        f"(of which {rep.get('curve_eval_wall_s', 0):.0f} s learning-curve evaluations), "
        f"{rep['torch_threads']} torch thread, run under `nice` on the shared machine ({rep['date']}).",
        "",
        f"Final evaluation on {rep['n_goals']} held-out goals (seed {rep['goal_seed']}, never used in training), "
        f"deterministic policy, {rep['max_steps']} steps:",
        "",
        "| metric | value |",
        "|---|---|",
        f"| success: within 5 mm at some step (env's episode end) | **{rep['success_rate']:.1%}** |",
        f"| still within 5 mm after all {rep['max_steps']} steps | {rep['success_final_rate']:.1%} |",
        f"| final distance < 1 cm / < 5 cm | {rep['within_1cm_final_rate']:.1%} / {rep['within_5cm_final_rate']:.1%} |",
        f"| final distance median / p90 / p99 / max (mm) | {fd['median'] * 1e3:.2f} / {fd['p90'] * 1e3:.2f} / "
        f"{fd['p99'] * 1e3:.2f} / {fd['max'] * 1e3:.1f} |",
        "",
        "Success curve (held-out curve goals, 200, deterministic; the second 0-step row is after the warm start; "
        "training episodes: stochastic policy, 30% of them replay recently failed goals):",
        "",
        "| wall (s) | env steps | held-out success | training-episode success |",
        "|---|---|---|---|",
    ]
    for p in curve:
        lines.append(f"| {p['wall_s']:.0f} | {p['timesteps']:,} | {p['eval_success_rate']:.1%} | {p['train_success_rate']:.1%} |")
    # what the learning adds: the same goals, with two fixed controllers read off the observation
    from dhlearn.evaluate import evaluate_policy
    from dhlearn.pretrain import ik_teacher
    from dhlearn.train import load_train_config
    from dhlearn.reach.task import ReachTask

    cfg = load_train_config(run / "config.yaml")
    task = ReachTask(**cfg.env.task_kwargs())
    dls = next(p for p in task.observation.layout if p["name"] == "dls")
    refs = [("the observation's damped least-squares step (a resolved-rate controller)",
             lambda obs: obs[:, dls["start"] : dls["start"] + dls["size"]])]
    if task.ik_feature:
        teacher = ik_teacher(task)
        refs.append(("the IK-feature controller (the warm start's teacher: targets of joints 1-3 toward the "
                     "nearest in-limit closed-form branch, wrist held)", lambda obs: teacher(obs).numpy()))
    lines += ["", "References without learning, same goals:", "",
              "| controller | success | final < 5 mm | final distance median / p99 (mm) |", "|---|---|---|---|"]
    for name, act in refs:
        ref = evaluate_policy(act, cfg.env.task_kwargs(), rep["n_goals"])
        rfd = ref["final_distance_m"]
        lines.append(f"| {name} | {ref['success_rate']:.1%} | {ref['success_final_rate']:.1%} | "
                     f"{rfd['median'] * 1e3:.3f} / {rfd['p99'] * 1e3:.1f} |")
    lines += ["", "Recipe experiments and what limited earlier recipes: `reach_training.md`."]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--min-s", type=float, default=0.3, help="minimum seconds per timing")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    ap.add_argument("--out", type=Path, default=None, help="write a markdown report here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    rows = []
    single = statistics.median(
        bench_single(rng.uniform(-1, 1, (200, 1, 6)).astype(np.float32), args.min_s) for _ in range(args.repeats)
    )
    print(f"single env (gym.make, TimeLimit): {1 / single:,.0f} steps/s")
    for n in args.sizes:
        acts = rng.uniform(-1, 1, (40, n, 6)).astype(np.float32)
        # DummyVecEnv at large N is slow: fewer repeats, still the median
        reps_dummy = args.repeats if n <= 64 else max(1, args.repeats // 2)
        dummy = statistics.median(bench_dummy(n, acts[:4], args.min_s) for _ in range(reps_dummy))
        batched = statistics.median(bench_batched(n, acts, args.min_s) for _ in range(args.repeats))
        rows.append((n, n / dummy, n / batched))
        print(f"N={n:5d}: DummyVecEnv {n / dummy:12,.0f} steps/s   ReachVecEnv {n / batched:12,.0f} steps/s   "
              f"ratio {dummy / batched:8.1f}x", flush=True)
    load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else ["?"]
    probe = ReachVecEnv(1).task
    lines = [
        "# Env throughput: single env, SB3 DummyVecEnv, batched ReachVecEnv",
        "",
        f"- machine: {machine_summary()}; a shared VM "
        f"(load average at the end {' '.join(load)}; above 1, other jobs held a core)",
        f"- date: {datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}; torch {torch.__version__}, "
        f"{args.threads} torch thread(s); float32 state",
        f"- command: `nice .venv/bin/python benchmarks/bench_envs.py --threads {args.threads} --out benchmarks/results/envs.md`",
        f"- median of {args.repeats} timings of >= {args.min_s} s each, random actions, auto-reset included",
        f"- env as registered: paper6r, observation of {probe.obs_dim} values "
        f"(IK feature {'on' if probe.ik_feature else 'off'})",
        "",
        f"Single Gymnasium env (`gym.make('dhlearn/Reach-v0')`, TimeLimit wrapper): **{1 / single:,.0f} steps/s**",
        "",
        "| N | DummyVecEnv of the single env (steps/s) | ReachVecEnv (steps/s) | ReachVecEnv / DummyVecEnv |",
        "|---|---|---|---|",
    ]
    for n, d, b in rows:
        lines.append(f"| {n} | {d:,.0f} | {b:,.0f} | {b / d:,.1f}x |")
    lines += _training_section()
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)


if __name__ == "__main__":
    main()
