"""`dhlearn demo`: the main job on the embedded defaults."""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "demo"
HELP = "run the main job: the whole chain on the paper's arm"
DESCRIPTION = """\
The main job, on the embedded defaults (the paper's arm, the simulated microcontroller):
checks FK against pytorch-kinematics on the generated URDF, prints a summary table and writes
PNGs of the arm to --out.

  dhlearn demo
  dhlearn demo --out /tmp/demo --steps fk-check
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="paper6r", help="robot name or YAML path (default: paper6r)")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="folder for PNGs and reports (default: out/demo)")
    p.add_argument("--n-check", type=int, default=10_000, help="random configurations for the FK check (default: 10000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", nargs="+", default=[], help="run only these steps")


def run(args: argparse.Namespace) -> int:
    from dhlearn.demo import DemoConfig, run_demo

    ok = run_demo(DemoConfig(robot=args.robot, out=args.out, n_check=args.n_check, seed=args.seed, steps=args.steps))
    return 0 if ok else 1
