"""``dhlearn eval runs/<name>``: success rate and final distance on 1,000 held-out goals."""

from __future__ import annotations

import argparse

NAME = "eval"
HELP = "evaluate a trained run on held-out goals (success rate, final-distance statistics)"
DESCRIPTION = """\
Evaluate the policy of a training run (runs/<name>/model.zip with its config.yaml) on held-out
goals drawn with a fixed seed that training never uses, one deterministic episode per goal.

example:
  dhlearn eval runs/reach_ppo
  dhlearn eval runs/reach_ppo --goals 5000 --json
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="run directory (runs/<name>)")
    parser.add_argument("--goals", type=int, default=1000, help="number of held-out goals (default 1000)")
    parser.add_argument("--seed", type=int, default=None, help="goal seed (default: the fixed held-out seed)")
    parser.add_argument("--json", action="store_true", help="print the full report as JSON")
    parser.add_argument("--write", action="store_true", help="also write <run>/eval.json")


def run(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    run_dir = Path(args.run)
    cfg_path, model_path = run_dir / "config.yaml", run_dir / "model.zip"
    for p in (cfg_path, model_path):
        if not p.is_file():
            print(f"dhlearn eval: {p} not found (is {run_dir} a training run?)", file=sys.stderr)
            return 1
    if args.goals < 1:
        print("dhlearn eval: --goals must be >= 1", file=sys.stderr)
        return 2

    import torch

    from dhlearn.evaluate import EVAL_SEED, evaluate_model
    from dhlearn.train import load_train_config

    cfg = load_train_config(cfg_path)
    torch.set_num_threads(cfg.torch_threads)
    from stable_baselines3 import PPO, SAC

    model = {"ppo": PPO, "sac": SAC, "apg": PPO}[cfg.algo].load(model_path, device="cpu")  # apg: a PPO zip
    seed = EVAL_SEED if args.seed is None else args.seed
    rep = evaluate_model(model, cfg.env.task_kwargs(), n_goals=args.goals, seed=seed)
    rep.update(run=cfg.name, algo=cfg.algo)
    if args.write:
        old = json.loads((run_dir / "eval.json").read_text()) if (run_dir / "eval.json").exists() else {}
        old.update(rep)
        (run_dir / "eval.json").write_text(json.dumps(old, indent=2) + "\n")
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    fd, md = rep["final_distance_m"], rep["min_distance_m"]
    mm = 1e3
    print(f"run {cfg.name} ({cfg.algo}), {rep['n_goals']} held-out goals (seed {seed}), {rep['max_steps']} steps each")
    print(f"  success (within {rep['success_threshold_m'] * mm:.0f} mm at some step): {rep['success_rate']:.1%}")
    print(f"  still within {rep['success_threshold_m'] * mm:.0f} mm at the last step:   {rep['success_final_rate']:.1%}"
          f"   (< 1 cm {rep['within_1cm_final_rate']:.1%}, < 5 cm {rep['within_5cm_final_rate']:.1%})")
    print(f"  final distance (mm): mean {fd['mean'] * mm:.2f}  median {fd['median'] * mm:.2f}  p90 {fd['p90'] * mm:.2f}"
          f"  p99 {fd['p99'] * mm:.2f}  max {fd['max'] * mm:.2f}")
    print(f"  closest approach (mm): median {md['median'] * mm:.2f}  p99 {md['p99'] * mm:.2f}  max {md['max'] * mm:.2f}")
    if rep["steps_to_success"]:
        print(f"  steps to success: median {rep['steps_to_success']['median']:.0f}  p90 {rep['steps_to_success']['p90']:.0f}")
    return 0
