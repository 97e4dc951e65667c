"""`dhlearn urdf`: write the URDF generated from a robot config."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dhlearn.config import load_robot_config

NAME = "urdf"
HELP = "write the URDF generated from a robot config"
DESCRIPTION = """\
Write the URDF generated from a robot config (links with simple geometry, masses and inertia,
joint axes and limits, a tool0 frame at the TCP). The checked-in configs/robots/<name>.urdf is
this command's output and a test keeps the two equal.

  dhlearn urdf                              print to stdout
  dhlearn urdf -o configs/robots/paper6r.urdf
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="paper6r", help="robot name in configs/robots/ or a YAML path (default: paper6r)")
    p.add_argument("-o", "--output", type=Path, help="file to write (default: stdout)")


def run(args: argparse.Namespace) -> int:
    # lazy: numpy stays out of `dhlearn --help`
    from dhlearn.urdf import robot_to_urdf

    text = robot_to_urdf(load_robot_config(args.robot))
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text)
        print(f"wrote {args.output}", file=sys.stderr)
    return 0
