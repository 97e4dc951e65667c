"""`dhlearn ik`: joint angles for a tool pose (or position)."""

from __future__ import annotations

import argparse
import json
import math

NAME = "ik"
HELP = "joint angles for a tool position / pose (Levenberg-Marquardt, or every closed-form branch)"
DESCRIPTION = """\
Inverse kinematics: joint angles that put the tool at a position (and orientation).

  dhlearn ik --xyz 0.3 0.1 -0.2                      position only
  dhlearn ik --xyz 0.3 0.1 -0.2 --rpy 0 90 0 --deg   full pose, rpy in degrees
  dhlearn ik --xyz 0.3 0.1 -0.2 --rpy 0 1.57 0 --all every solution within the joint limits
  dhlearn ik --xyz 0.4 0.0 0.3 --robot ur5 --json

Units: xyz in m; rpy in rad (URDF convention R = Rz(yaw) Ry(pitch) Rx(roll)), or deg with
--deg, which also prints the joint angles in degrees. Solutions are always within the joint
limits; errors are |p_goal - p| (m) and the rotation angle between goal and solution (rad).
--all lists every closed-form branch (paper's arm, full pose) or, otherwise, the distinct
solutions of 64 random seeds (16 for a position, which has infinitely many solutions). The exit status is 1 when no solution is found: the closest
in-limit configuration and its error are printed instead.
"""

_DISTINCT = 1e-3  # rad: solutions closer than this (max over joints) are the same


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--xyz", nargs=3, type=float, required=True, metavar=("X", "Y", "Z"), help="tool position (m)")
    p.add_argument("--rpy", nargs=3, type=float, metavar=("R", "P", "Y"), help="tool roll pitch yaw (omit: position only)")
    p.add_argument("--robot", default="paper6r", help="robot name or YAML path (default: paper6r)")
    p.add_argument("--deg", action="store_true", help="rpy in and joint angles out in degrees")
    p.add_argument("--all", action="store_true", help="every solution, not just one")
    p.add_argument("--json", action="store_true", help="JSON output")
    p.add_argument("--pos-tol", type=float, default=1e-5, help="position tolerance, m (default 1e-5)")
    p.add_argument("--rot-tol", type=float, default=1e-5, help="rotation tolerance, rad (default 1e-5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random initial configurations (default 0)")


def _solutions(robot, target, is_pose: bool, args) -> list[dict]:
    """Every distinct solution (analytic branches where they exist, else many LM seeds)."""
    # lazy: torch stays out of `dhlearn --help`
    from dhlearn.ik import analytic_ik
    from dhlearn.ik.analytic import paper6r_geometry

    closed_form = is_pose
    if closed_form:
        try:
            paper6r_geometry(robot)
        except ValueError:
            closed_form = False
    if closed_form:
        sol = analytic_ik(robot, target)
        qs = sol.q[sol.within_limits]
        branch = sol.within_limits.nonzero().squeeze(-1).tolist()
        source = "analytic"
    else:
        k = 64 if is_pose else 16  # position only: infinitely many solutions, show a sample
        res = robot.ik(target.expand((k,) + target.shape), pos_tol=args.pos_tol, rot_tol=args.rot_tol,
                       seed=args.seed, max_seeds=16)
        qs = res.q[res.converged]
        branch = [None] * len(qs)
        source = "lm"
    out: list[dict] = []
    kept: list = []
    for qb, b in zip(qs, branch):
        if any(float((qb - other).abs().max()) < _DISTINCT for other in kept):
            continue
        kept.append(qb)
        out.append(_describe(robot, qb, target, is_pose, source, b))
    out.sort(key=lambda d: d["distance_from_home_rad"])
    return out


def _describe(robot, q, target, is_pose: bool, source: str, branch=None) -> dict:
    # lazy: torch stays out of `dhlearn --help`
    from dhlearn.ik.lm import _errors

    T = robot.fk(q)
    dp, dw = _errors(T.unsqueeze(0), target.unsqueeze(0), is_pose)
    d = {
        "q_rad": q.tolist(),
        "pos_err_m": float(dp.norm()),
        "rot_err_rad": float(dw.norm()) if dw is not None else None,
        "source": source,
        "distance_from_home_rad": float((q - robot.home).abs().max()),
    }
    if branch is not None:
        d["branch"] = int(branch)
    return d


def run(args: argparse.Namespace) -> int:
    # lazy: torch stays out of `dhlearn --help`
    import torch

    from dhlearn.kinematics import make_pose
    from dhlearn.robot import load_robot

    robot = load_robot(args.robot)
    vals = list(args.xyz) + (list(args.rpy) if args.rpy else [])
    if not all(math.isfinite(v) for v in vals):
        raise SystemExit("dhlearn ik: --xyz and --rpy must be finite numbers")
    xyz = torch.tensor(args.xyz, dtype=torch.float64)
    is_pose = args.rpy is not None
    if is_pose:
        rpy = torch.tensor(args.rpy, dtype=torch.float64)
        if args.deg:
            rpy = torch.deg2rad(rpy)
        target = make_pose(xyz, rpy)
    else:
        target = xyz

    if args.all:
        sols = _solutions(robot, target, is_pose, args)
        found = bool(sols)
        if not found:
            sols = [_best(robot, target, is_pose, args)]
    else:
        sols = [_best(robot, target, is_pose, args)]
        found = sols[0]["converged"]

    ang = (lambda v: math.degrees(v)) if args.deg else (lambda v: v)
    unit = "deg" if args.deg else "rad"
    if args.json:
        for s in sols:
            s[f"q_{unit}"] = [ang(v) for v in s["q_rad"]]
        print(json.dumps({
            "robot": robot.name,
            "target": {"xyz_m": args.xyz, **({"rpy_" + unit: args.rpy} if is_pose else {})},
            "mode": "pose" if is_pose else "position",
            "found": found,
            "solutions": sols,
        }, indent=2))
        return 0 if found else 1
    names = robot.config.joint_names
    mode = "pose" if is_pose else "position only"
    print(f"{robot.name}: IK for {mode}, {len(sols) if found else 0} solution(s) within the joint limits")
    if not found:
        print("no solution: closest configuration found (within limits):")
    for i, s in enumerate(sols):
        qtxt = "  ".join(f"{n}={ang(v): .6f}" for n, v in zip(names, s["q_rad"]))
        err = f"pos_err={s['pos_err_m']:.3e} m"
        if s["rot_err_rad"] is not None:
            err += f"  rot_err={s['rot_err_rad']:.3e} rad"
        tag = f" [{s['source']}" + (f", branch {s['branch']}" if "branch" in s else "") + "]"
        print(f"  #{i} q [{unit}]: {qtxt}")
        print(f"     {err}{tag}")
    return 0 if found else 1


def _best(robot, target, is_pose: bool, args) -> dict:
    # robot.ik: one goal goes to the C core (dhlearn.kinematics.fast) where it is built
    res = robot.ik(target, pos_tol=args.pos_tol, rot_tol=args.rot_tol, seed=args.seed)
    d = _describe(robot, res.q, target, is_pose, "lm")
    d["converged"] = bool(res.converged)
    d["iterations"] = int(res.iterations)
    return d
