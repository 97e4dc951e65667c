"""``dhlearn export runs/<name> [--out DIR]``: a trained policy to ONNX + metadata."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

NAME = "export"
HELP = "export a trained reach policy to policy.onnx + policy.json (observation, scaling, clipping inside)"
DESCRIPTION = """\
Export runs/<name>/model.zip to one ONNX graph (opset 17) that maps the raw joint state and the
goal to the next joint targets: the observation (forward kinematics inside), any observation
normalisation, the deterministic policy, action clipping and scaling and the clip to the joint
limits are all in the graph. policy.json beside it records the robot (config hash, limits hash,
joint names and limits), the control rate, the observation layout, the action scaling and the
graph's inputs and outputs. The export is checked against torch on 1,000 random states.
A run trained with env.lm_ik gets a fourth input, q_ik (the goal's LM IK answer and its valid
flag), which the deploy host solves when a goal is set (policy.json: goal_ik); --target c refuses
such runs (the MCU cannot run LM).

examples:
  dhlearn export runs/reach_ppo                 # writes runs/reach_ppo/policy.onnx, policy.json
  dhlearn export runs/reach_ppo --out /tmp/pol
  dhlearn export runs/reach_ppo --target c      # also c/dhl_policy.{h,c}: the step in C (firmware/)
  dhlearn deploy /tmp/pol/policy.onnx --port /dev/pts/7 --goal 0.3 0.1 -0.2
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", help="training run folder (runs/<name>/ with model.zip and config.yaml)")
    p.add_argument("--out", default=None, help="output folder (default: the run folder)")
    p.add_argument("--check-states", type=int, default=1000, metavar="N",
                   help="random states for the ONNX Runtime vs torch check (default 1000)")
    p.add_argument("--target", choices=("onnx", "c"), default="onnx",
                   help="c: also write the whole step as C source with its weights (<out>/c/dhl_policy.h, "
                        ".c) for the firmware (make -C firmware POLICY=<out>/c), checked against ONNX Runtime "
                        "with the host C compiler on the same states")


def run(args: argparse.Namespace) -> int:
    # lazy: torch stays out of `dhlearn --help`
    from dhlearn.policy.export import export_policy

    if args.check_states < 1:
        print("dhlearn export: --check-states must be >= 1", file=sys.stderr)
        return 2
    if args.target == "c":  # refuse before anything is written
        # lazy: with the export above
        from dhlearn.policy.goal_inputs import NOT_ON_MCU
        from dhlearn.train import load_train_config

        try:
            lm_ik = bool(getattr(load_train_config(Path(args.run) / "config.yaml").env, "lm_ik", False))
        except (FileNotFoundError, ValueError):
            lm_ik = False  # export_policy below says what is wrong with the run
        if lm_ik:
            print(f"dhlearn export: --target c: {args.run}: {NOT_ON_MCU}", file=sys.stderr)
            return 1
    try:
        onnx_path, meta_path = export_policy(args.run, args.out, check_states=args.check_states)
    except (FileNotFoundError, ValueError) as e:  # ValueError: a run the graph cannot take (obs shape)
        print(f"dhlearn export: {e}", file=sys.stderr)
        return 1
    meta = json.loads(meta_path.read_text())
    d = meta["check"]["max_abs_diff"]
    print(f"wrote {onnx_path} ({onnx_path.stat().st_size / 1024:.0f} KiB, opset {meta['onnx']['opset']})")
    print(f"wrote {meta_path}")
    print(f"robot {meta['robot']['name']}, limits hash {meta['robot']['limits_hash_hex']}, "
          f"control {meta['control']['rate_hz']:g} Hz, {meta['run']['algo']} {meta['run']['timesteps']:,} steps")
    print(f"ONNX Runtime vs torch on {meta['check']['states']} states: max |dq_target| {d['q_target_next']:.1e} rad, "
          f"|dp| {d['tool_position']:.1e} m")
    if args.target == "c":
        # lazy: torch and onnx (the export) stay out of `dhlearn --help`
        from dhlearn.policy.export import load_run, random_states
        from dhlearn.policy.export_c import CExportError, check_c_parity, export_c

        try:
            h, c = export_c(onnx_path, meta_path, onnx_path.parent / "c")
        except CExportError as e:
            print(f"dhlearn export: {e}", file=sys.stderr)
            return 1
        print(f"wrote {h}\nwrote {c} ({c.stat().st_size / 1024:.0f} KiB)")
        if shutil.which("gcc") is None:
            print("C step not checked: no host C compiler (gcc)")
            return 0
        states = random_states(load_run(args.run)["task"], args.check_states, seed=1)
        try:
            p = check_c_parity(onnx_path, c.parent, tuple(s.numpy() for s in states))
        except CExportError as e:
            print(f"dhlearn export: {e}", file=sys.stderr)
            return 1
        print(f"C (gcc, float32) vs ONNX Runtime on {args.check_states} states: max |dq_target| "
              f"{p['q_target_next']:.1e} rad, |dp| {p['tool_position']:.1e} m")
    return 0
