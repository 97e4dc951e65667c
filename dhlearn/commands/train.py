"""``dhlearn train configs/train/<name>.yaml [--out runs/]``: train a reach policy with SB3."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

NAME = "train"
HELP = "train a reach policy (PPO/SAC) from a recipe into runs/<name>/"
DESCRIPTION = """\
Train a reach policy from a YAML recipe (see configs/train/). Every random source is seeded from
the recipe's seed. Writes <out>/<name>/: config.yaml (copy), model.zip, tb/ (TensorBoard),
curve.json + learning_curve.png, eval.json (1,000 held-out goals).

example:
  nice dhlearn train configs/train/reach_ppo.yaml --out runs/
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("config", help="training recipe YAML (configs/train/<name>.yaml), or a shipped recipe's name")
    parser.add_argument("--out", default="runs", help="parent directory of the run (default: runs/)")
    parser.add_argument("--force", action="store_true", help="overwrite an existing run of the same name")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    # lazy: numpy stays out of `dhlearn --help`
    from dhlearn.train import load_train_config, train

    cfg = load_train_config(args.config)
    try:
        run_dir = train(cfg, args.out, progress=not args.no_progress, force=args.force,
                        config_text=Path(cfg.source).read_text())
    except FileExistsError as e:
        print(f"dhlearn train: {e}", file=sys.stderr)
        return 1
    rep = json.loads((run_dir / "eval.json").read_text())
    fd = rep["final_distance_m"]
    print(f"run: {run_dir}")
    print(f"trained {rep['timesteps']:,} steps in {rep['train_wall_s']:.0f} s")
    print(f"held-out goals: {rep['n_goals']}  success (< {rep['success_threshold_m'] * 1e3:.0f} mm): "
          f"{rep['success_rate']:.1%}  final distance median {fd['median'] * 1e3:.2f} mm, p99 {fd['p99'] * 1e3:.2f} mm")
    if "final_angle_deg" in rep:  # pose reach: success is within the radius and the angle
        print(f"pose: within {rep['success_threshold_m'] * 1e3:.0f} mm and {rep['angle_threshold_deg']:g} deg at the last "
              f"step {rep['success_final_rate']:.1%}, within 1 mm and 0.5 deg {rep['within_1mm_0.5deg_final_rate']:.1%}, "
              f"final angle median {rep['final_angle_deg']['median']:.3f} deg")
    return 0
