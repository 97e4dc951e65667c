"""`dhlearn demo`: the main job on the embedded defaults."""

from __future__ import annotations

import argparse
from pathlib import Path

from dhlearn.demo import DemoConfig, run_demo

NAME = "demo"
HELP = "run the main job: the whole chain on the paper's arm"
DESCRIPTION = """\
The main job, on the embedded defaults (the paper's arm, the simulated microcontroller), the
whole chain in steps:

  fk-check    FK vs pytorch-kinematics on the generated URDF (float64 and float32)
  poses-png   the arm drawn in a few poses
  ik-query    one pose solved by the analytic and the gradient (LM) IK
  export      the shipped reach policy exported to ONNX (+ metadata)
  deploy      simulated microcontroller on a pty; torch-free closed-loop reach to a goal
  reach-png   the tool's path to the goal
  calibrate   DH calibration of a simulated built arm: before/after and residual PNGs

It prints a summary table and writes PNGs and reports to --out.

  dhlearn demo
  dhlearn demo --out /tmp/demo --steps fk-check ik-query
  dhlearn demo --run runs/my_run         deploy your own trained run instead
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="paper6r", help="robot name or YAML path (default: paper6r)")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="folder for PNGs and reports (default: out/demo)")
    p.add_argument("--n-check", type=int, default=10_000, help="random configurations for the FK check (default: 10000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", nargs="+", default=[], help="run only these steps (default: all, in order)")
    p.add_argument("--run", type=Path, default=None, help="training run to export and deploy (default: the shipped runs/reach_ppo)")
    p.add_argument("--firmware", choices=("auto", "python", "qemu"), default="auto",
                   help="the deploy step's microcontroller: the C firmware under QEMU (qemu), the Python "
                        "simulator (python), or qemu where its toolchain is installed (auto, the default)")


def run(args: argparse.Namespace) -> int:
    cfg = DemoConfig(robot=args.robot, out=args.out, n_check=args.n_check, seed=args.seed, steps=args.steps,
                     firmware=args.firmware)
    if args.run is not None:
        cfg.run = args.run
    ok = run_demo(cfg)
    return 0 if ok else 1
