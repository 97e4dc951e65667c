"""``dhlearn sweep SWEEP.yaml [--address ADDR]``: a grid / random search of training runs on Ray Tune."""

from __future__ import annotations

import argparse

NAME = "sweep"
HELP = "run a sweep (seeds x arms x algorithms x hyperparameters) of training runs as Ray Tune trials"
DESCRIPTION = """\
Run every trial of a sweep file (see configs/sweeps/) as a Ray Tune trial. Each trial is a normal
run directory <out>/<name>/<name>_<k>/ written by the same code as `dhlearn train`; the sweep's
<out>/<name>/sweep.json lists the trials, their overrides and final metrics.

Ray is local by default (starts one on this machine); --address joins a running cluster
(`ray start --head` on one node, `ray start --address HEAD:6379` on the others, dhlearn
installed on every node). Needs the optional extra: pip install -e ".[sweep]".

example:
  nice dhlearn sweep configs/sweeps/apg_arms_seeds.yaml --num-cpus 2
  dhlearn sweep configs/sweeps/apg_arms_seeds.yaml --address auto
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sweep", help="sweep YAML (configs/sweeps/<name>.yaml)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster to join (auto, HOST:6379 or ray://HOST:10001); default: start a local Ray")
    parser.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray (default: all)")
    parser.add_argument("--dry-run", action="store_true", help="list the trials and exit (no Ray needed)")


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from dhlearn.sweep import load_sweep, run_sweep, trial_configs

    cfg = load_sweep(args.sweep)
    from pathlib import Path

    trials = trial_configs(cfg, Path(cfg.out) / cfg.name)
    if args.dry_run:
        for t in trials:
            print(t["_name"], Path(t["base"]).name, json.dumps({k: v for k, v in t.items() if k != "base" and not k.startswith("_")}))
        return 0
    try:
        import ray  # noqa: F401
    except ImportError:
        print('dhlearn sweep: Ray is not installed: pip install -e ".[sweep]"', file=sys.stderr)
        return 1
    root = run_sweep(cfg, address=args.address, num_cpus=args.num_cpus)
    res = json.loads((root / "sweep.json").read_text())
    print(f"sweep {cfg.name}: {len(res['trials'])} trials in {root}")
    for t in res["trials"]:
        sf, mm = t.get("success_final_rate"), t.get("within_1mm_final_rate")
        print(f"  {t['trial']}: {json.dumps(t['overrides'])}  final < 5 mm {sf:.1%}  < 1 mm {mm:.1%}  -> {t['run_dir']}")
    return 0
