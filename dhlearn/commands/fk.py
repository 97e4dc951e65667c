"""`dhlearn fk`: tool pose for given joint angles."""

from __future__ import annotations

import argparse
import json
import math

from dhlearn.commands._args import finite_float

NAME = "fk"
HELP = "tool pose for joint angles (matrix, xyz+rpy or JSON)"
DESCRIPTION = """\
Forward kinematics: the tool pose T_base_tool for one set of joint angles.

  dhlearn fk 0 -30 -20 0 45 0 --deg
  dhlearn fk 0 -0.5 -0.3 0 -0.9 0 --format xyzrpy
  dhlearn fk 0 0 0 0 0 0 --format json --frames

Units: angles in rad (or deg with --deg); positions in m; rpy in rad (URDF convention
R = Rz(yaw) Ry(pitch) Rx(roll)), or deg with --deg.
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("q", nargs="+", type=finite_float, help="joint angles, one per joint (finite)")
    p.add_argument("--robot", default="paper6r", help="robot name or YAML path (default: paper6r)")
    p.add_argument("--deg", action="store_true", help="angles in and rpy out in degrees")
    p.add_argument("--format", choices=("matrix", "xyzrpy", "json"), default="matrix", help="output (default: matrix)")
    p.add_argument("--frames", action="store_true", help="also print every DH frame (json only)")


def run(args: argparse.Namespace) -> int:
    # lazy: torch stays out of `dhlearn --help`
    import torch

    from dhlearn.kinematics import matrix_to_rpy
    from dhlearn.robot import load_robot

    robot = load_robot(args.robot)
    if len(args.q) != robot.n_joints:
        raise SystemExit(f"dhlearn fk: {robot.name} has {robot.n_joints} joints, got {len(args.q)} angles")
    q = torch.tensor(args.q, dtype=torch.float64)
    if args.deg:
        q = torch.deg2rad(q)
    outside = [j.name for j, v, lo, hi in zip(robot.config.joints, q.tolist(), robot.lower.tolist(), robot.upper.tolist()) if not lo <= v <= hi]
    T, frames = robot.fk(q, all_frames=True)
    xyz = T[:3, 3].tolist()
    rpy = matrix_to_rpy(T[:3, :3]).tolist()
    ang = (lambda v: math.degrees(v)) if args.deg else (lambda v: v)
    if args.format == "json":
        out = {
            "robot": robot.name,
            "q_rad": q.tolist(),
            "T_base_tool": T.tolist(),
            "xyz_m": xyz,
            ("rpy_deg" if args.deg else "rpy_rad"): [ang(v) for v in rpy],
            "outside_limits": outside,
        }
        if args.frames:
            out["T_base_frames"] = frames.tolist()
        print(json.dumps(out, indent=2))
        return 0
    if outside:
        print(f"warning: outside joint limits: {', '.join(outside)}")
    if args.format == "xyzrpy":
        unit = "deg" if args.deg else "rad"
        print("xyz [m]   " + "  ".join(f"{v: .6f}" for v in xyz))
        print(f"rpy [{unit}] " + "  ".join(f"{ang(v): .6f}" for v in rpy))
        return 0
    print(f"T_base_tool ({robot.name}; columns n s a p; p in m):")
    for row in T.tolist():
        print("  " + "  ".join(f"{v: .9f}" for v in row))
    return 0
