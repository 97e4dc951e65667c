"""``dhlearn deploy <policy.onnx> --port PATH --goal X Y Z``: the closed loop on the MCU."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path

from dhlearn.config import load_robot_config
from dhlearn.policy.metadata import PolicyError, load_metadata
from dhlearn.protocol.signing import KeyError_, load_key

NAME = "deploy"
HELP = "drive the arm to a goal with an exported policy over the MCU protocol (no torch unless it needs a goal IK)"
DESCRIPTION = """\
Run an exported policy (dhlearn export) in closed loop on the microcontroller: each control
period read JOINT_STATE, run the ONNX graph (observation with FK, policy, scaling and limit
clipping inside) and send SET_JOINT_TARGETS. The policy's limits hash is checked in the
handshake before the arm is enabled. Stops on success (tool within --tol-mm for --hold periods),
on --timeout, Ctrl-C or link loss (the MCU's watchdog then holds the arm), and prints the final
tool error in mm.

A policy trained with env.lm_ik (policy.json has goal_ik) also takes the goal's LM IK answer: it is
solved once, from the measured joints, before ENABLE (this loads torch, for such policies only),
and a goal with no in-limit answer is refused (exit 2). --on-mcu refuses such policies: the MCU
runs no LM.

exit codes: 0 reached, 1 timeout, 2 refused (mismatch, bad goal, latched fault), 3 link lost,
4 MCU fault or e-stop, 130 interrupted.

A pose-reach policy (trained with env.pose; policy.json has goal_pose) takes the goal orientation
too, --rpy R P Y (rad; --deg for degrees), and succeeds within --tol-mm and --tol-deg of the pose.

example:
  dhlearn mcu-sim &                      # prints /dev/pts/N
  dhlearn deploy runs/reach_ppo/policy.onnx --port /dev/pts/N --goal 0.30 0.10 -0.20
  dhlearn deploy runs/pose_apg/export/policy.onnx --port /dev/pts/N --goal 0.30 0.10 -0.20 --rpy 0 60 30 --deg
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("policy", help="policy.onnx (its policy.json must be beside it)")
    p.add_argument("--port", required=True, help="MCU port: device, pty path or pyserial URL (socket://host:port)")
    p.add_argument("--goal", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"),
                   help="goal of the tool point in the base frame (m)")
    p.add_argument("--rpy", type=float, nargs=3, default=None, metavar=("R", "P", "Y"),
                   help="goal orientation of the tool, roll pitch yaw in rad (R = Rz(yaw) Ry(pitch) Rx(roll), as "
                        "dhlearn ik; deg with --deg): for pose-reach policies (policy.json goal_pose), which need it")
    p.add_argument("--deg", action="store_true", help="--rpy in degrees")
    p.add_argument("--tol-deg", type=float, default=None,
                   help="pose-reach policies: success angle (deg, default: the one it was trained for, 2)")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S", help="give up after S seconds (default 10)")
    p.add_argument("--tol-mm", type=float, default=5.0, help="success radius (mm, default 5)")
    p.add_argument("--hold", type=int, default=1, metavar="N",
                   help="consecutive periods within the radius to stop (default 1: the env's success)")
    p.add_argument("--link-timeout", type=float, default=0.3, metavar="S",
                   help="no answer within S seconds = link lost (default 0.3)")
    p.add_argument("--json", default=None, metavar="PATH", help="write the result and trajectories to PATH (JSON)")
    p.add_argument("--realtime", action="store_true",
                   help="run the loop under SCHED_FIFO priority 20 (needs root or CAP_SYS_NICE): steadier periods on a busy host")
    p.add_argument("--key", metavar="FILE", help="signing key file, if the MCU requires signed frames")
    p.add_argument("--robot", default=None, metavar="YAML",
                   help="the arm's config as the MCU runs it (e.g. a calibrated YAML): its geometry (DH table, tool) is "
                        "compared with the policy's; a difference is a warning, or a refusal with --strict")
    p.add_argument("--strict", action="store_true", help="refuse (exit 2) when --robot's geometry differs from the policy's")
    p.add_argument("--on-mcu", action="store_true",
                   help="goals-only mode: the MCU runs the policy itself (firmware built with make POLICY=dir, or "
                        "dhlearn mcu-sim --policy); only the goal and heartbeats cross the link")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def run(args: argparse.Namespace) -> int:
    # lazy: numpy stays out of `dhlearn --help`
    from dhlearn.deploy import EXIT_CODES, DeployError, deploy

    def _term(signum, frame):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt  # SIGTERM stops like Ctrl-C: disable, then exit

    signal.signal(signal.SIGTERM, _term)
    # a shell starts background jobs with SIGINT ignored, and Python keeps that; Ctrl-C (or kill
    # -INT) must still reach the loop, which then disables the arm before exiting
    signal.signal(signal.SIGINT, signal.default_int_handler)
    if args.realtime:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        except (PermissionError, AttributeError, OSError) as e:
            print(f"dhlearn deploy: cannot switch to SCHED_FIFO ({e}); run as root or drop --realtime", file=sys.stderr)
            return EXIT_CODES["refused"]
    if args.robot is not None:
        # lazy: numpy stays out of `dhlearn --help`
        from dhlearn.deploy import check_geometry

        try:
            warning = check_geometry(load_metadata(args.policy), load_robot_config(args.robot), strict=args.strict)
        except (DeployError, PolicyError) as e:
            print(f"dhlearn deploy: refused: {e}", file=sys.stderr)
            return EXIT_CODES["refused"]
        if warning:
            print(f"dhlearn deploy: warning: {warning}", file=sys.stderr)
    elif args.strict:
        print("dhlearn deploy: refused: --strict needs --robot (the MCU's config) to compare geometry with", file=sys.stderr)
        return EXIT_CODES["refused"]
    rotation = None
    if args.rpy is not None:
        # lazy: numpy stays out of `dhlearn --help`
        import math

        from dhlearn.rotations import rpy_to_matrix

        rpy = [math.radians(v) for v in args.rpy] if args.deg else list(args.rpy)
        if not all(math.isfinite(v) for v in rpy):
            print(f"dhlearn deploy: refused: --rpy must be 3 finite numbers, got {args.rpy}", file=sys.stderr)
            return EXIT_CODES["refused"]
        rotation = rpy_to_matrix(rpy)
        if args.on_mcu:
            print("dhlearn deploy: refused: --rpy is for pose-reach policies, which deploy in host mode (no --on-mcu)",
                  file=sys.stderr)
            return EXIT_CODES["refused"]
    try:
        key = None
        if args.key is not None:
            try:
                key = load_key(args.key)
            except KeyError_ as e:
                raise DeployError(str(e)) from None
        if args.on_mcu:
            # lazy: numpy stays out of `dhlearn --help`
            from dhlearn.deploy_goal import deploy_on_mcu

            res = deploy_on_mcu(args.policy, args.port, args.goal, timeout_s=args.timeout, tol_m=args.tol_mm * 1e-3,
                                hold_periods=args.hold, link_timeout_s=args.link_timeout, key=key,
                                echo=None if args.quiet else print)
        else:
            res = deploy(args.policy, args.port, args.goal, timeout_s=args.timeout, tol_m=args.tol_mm * 1e-3,
                         hold_periods=args.hold, link_timeout_s=args.link_timeout, key=key,
                         echo=None if args.quiet else print, rotation=rotation, tol_deg=args.tol_deg)
    except DeployError as e:
        print(f"dhlearn deploy: refused: {e}", file=sys.stderr)
        return EXIT_CODES["refused"]
    if args.json:
        Path(args.json).write_text(json.dumps(res.to_dict()) + "\n")
    stream = sys.stdout if res.ok else sys.stderr
    print(res.summary(), file=stream)
    print(f"final tool error: {res.error_m * 1e3:.2f} mm", file=stream)
    return res.exit_code
