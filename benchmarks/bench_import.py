"""Import time of ``dhlearn``, ``envs`` and the robot-config path: this tree vs another, side by side.

Each figure is the cumulative time Python's ``-X importtime`` reports for the top module, in a
fresh interpreter, median of ``--runs`` runs; the two trees alternate run after run so machine
noise hits both alike. ``load_robot_config`` is the wall time of ``import dhlearn.config`` plus
loading ``paper6r`` (what every command pays before its first FK), timed inside the interpreter;
``load_robot_config again`` the median of 20 more loads in the same interpreter (the validator alone).

    python benchmarks/bench_import.py --base /tmp/base     # a tree exported with git archive
    python benchmarks/bench_import.py --base /tmp/base --results benchmarks/results/import_time.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import subprocess
import sys
from pathlib import Path

from dhlearn.machine import machine_summary

HERE = Path(__file__).resolve().parent.parent
MODULES = ("dhlearn", "envs")
_LOAD = ("import statistics, time; t = time.perf_counter(); from dhlearn.config import load_robot_config; "
         "load_robot_config('paper6r'); first = time.perf_counter() - t; again = []\n"
         "for _ in range(20):\n    t = time.perf_counter(); load_robot_config('paper6r'); again.append(time.perf_counter() - t)\n"
         "print(first, statistics.median(again))")


def import_us(tree: Path, module: str) -> int:
    """Cumulative -X importtime of ``module`` (us) in a fresh interpreter run in ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, "-X", "importtime", "-c", f"import {module}"], cwd=tree, env=env,
                       capture_output=True, text=True, check=True)
    for line in r.stderr.splitlines():
        parts = line.split("|")
        if len(parts) == 3 and parts[2].strip() == module:
            return int(parts[1])
    raise RuntimeError(f"{module} not in the importtime output")


def load_s(tree: Path) -> tuple[float, float]:
    """(import dhlearn.config + first load_robot_config, median of 20 more loads) in s."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    r = subprocess.run([sys.executable, "-c", _LOAD], cwd=tree, env=env, capture_output=True, text=True, check=True)
    first, again = (float(v) for v in r.stdout.split())
    return first, again


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", type=Path, required=True, help="the tree to compare with (e.g. git archive of main)")
    ap.add_argument("--base-label", default="before")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--results", help="write a Markdown results file here")
    args = ap.parse_args()
    trees = {args.base_label: args.base.resolve(), "after (this tree)": HERE}
    samples: dict[tuple[str, str], list[float]] = {}
    for _ in range(args.runs):
        for label, tree in trees.items():
            for m in MODULES:
                samples.setdefault((label, m), []).append(import_us(tree, m) / 1e3)
            first, again = load_s(tree)
            samples.setdefault((label, "load_robot_config"), []).append(first * 1e3)
            samples.setdefault((label, "load_robot_config again"), []).append(again * 1e3)
    cases = (*MODULES, "load_robot_config", "load_robot_config again")
    head = "| case | " + " | ".join(f"{lb} ms" for lb in trees) + " |"
    lines = [head, "|---|" + "---:|" * len(trees)]
    for c in cases:
        lines.append(f"| `{c}` | " + " | ".join(f"{statistics.median(samples[(lb, c)]):.1f}" for lb in trees) + " |")
    table = "\n".join(lines)
    print(table)
    if args.results:
        load = os.getloadavg()
        text = (f"# Import time: `import dhlearn`, `import envs`, loading a robot config\n\n"
                f"- date: {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC\n"
                f"- machine: {machine_summary()}\n"
                f"- load average at the end: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}\n"
                f"- method: `python -X importtime -c 'import M'` in a fresh interpreter, cumulative time of the "
                f"top module; `load_robot_config`: wall time of importing dhlearn.config and loading paper6r, "
                f"`again`: median of 20 more loads in that interpreter; "
                f"median of {args.runs} runs, the trees alternating\n"
                f"- trees: {args.base_label} = `{args.base}`, after = this checkout\n"
                f"- command: `python benchmarks/bench_import.py --base {args.base} --results {args.results}`\n\n"
                f"{table}\n")
        Path(args.results).write_text(text)


if __name__ == "__main__":
    main()
