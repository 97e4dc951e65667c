"""The ``dhlearn`` command. Thin: each verb is a module in :mod:`dhlearn.commands`.

A verb module defines ``NAME``, ``HELP`` (one line), ``add_arguments(parser)`` and
``run(args) -> int``, and keeps heavy imports (torch, SB3, ...) inside ``run`` so that
``dhlearn --help`` stays fast. Modules are discovered, so adding a verb touches no other file.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys
from types import ModuleType
from typing import Sequence

import dhlearn
import dhlearn.commands
from dhlearn.config import ConfigError

__all__ = ["main", "build_parser"]

_EPILOG = """\
examples:
  dhlearn demo                          run the main job on the paper's arm
  dhlearn fk 0 -30 -20 0 45 0 --deg     tool pose for joint angles in degrees
  dhlearn ik --xyz 0.3 0.1 -0.2 --rpy 0 90 0 --deg --all
                                        every IK solution of a pose within the limits
  dhlearn mcu-sim                       simulated microcontroller on a pty
  dhlearn urdf -o paper6r.urdf          write the URDF generated from the config
  dhlearn calibrate m.csv -o cal.yaml   identify the DH table from measured tool points
  dhlearn <command> --help              options of one command
"""


def _commands() -> list[ModuleType]:
    mods = []
    for info in pkgutil.iter_modules(dhlearn.commands.__path__):
        if info.name.startswith("_"):
            continue
        mods.append(importlib.import_module(f"dhlearn.commands.{info.name}"))
    order = getattr(dhlearn.commands, "ORDER", [])
    return sorted(mods, key=lambda m: (order.index(m.NAME) if m.NAME in order else len(order), m.NAME))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dhlearn",
        description="Differentiable DH kinematics for learning: FK, IK, URDF, reach policies and the "
        "microcontroller link of a 6R arm.",
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"dhlearn {dhlearn.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="<command>", title="commands")
    for mod in _commands():
        p = sub.add_parser(
            mod.NAME, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2

    try:
        return int(args._run(args) or 0)
    except ConfigError as e:
        print(f"dhlearn {args.command}: config error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dhlearn {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
