"""``dhlearn eval runs/<name>``: success rate and final distance on 1,000 held-out goals."""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import sys
from pathlib import Path

from dhlearn.actuator import ActuatorModel  # light: math and dataclasses only, no torch at import

NAME = "eval"
HELP = "evaluate a trained run on held-out goals (success rate, final-distance and, for pose runs, angle statistics)"
DESCRIPTION = """\
Evaluate the policy of a training run (runs/<name>/model.zip with its config.yaml) on held-out
goals drawn with a fixed seed that training never uses, one deterministic episode per goal.

For a pose run (env.pose, dhlearn.reach.pose) success is within 5 mm and 2 deg of the goal pose;
the report adds within 1 mm and 0.5 deg and the final-angle statistics.

--start and the actuator options override the run's task: `--start both` evaluates home and
random starts over the same goals; `--delay 1 --noise-deg 0.1` adds one control period of
transport delay and 0.1 deg of joint-angle noise (dhlearn.actuator.ActuatorModel).

--onnx DIR evaluates an exported policy (DIR/policy.onnx and its policy.json) through ONNX
Runtime instead of the run's model.zip, on the same goals and task, fed as a deploy host feeds it
(measured joints, targets, goal, and an lm_ik policy's q_ik solved once per goal by the host).
The run defaults to the one policy.json records; its config.yaml must be the one exported.

example:
  dhlearn eval runs/reach_ppo
  dhlearn eval runs/reach_ppo --goals 5000 --json
  dhlearn eval runs/reach_apg --start both --delay 1 --noise-deg 0.1
  dhlearn eval --onnx out/reach_apg_lmik
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", nargs="?", default=None,
                        help="run directory (runs/<name>); with --onnx, default: the run its policy.json records")
    parser.add_argument("--onnx", default=None, metavar="DIR",
                        help="evaluate the exported policy DIR/policy.onnx (with its policy.json) through ONNX Runtime")
    parser.add_argument("--goals", type=int, default=1000, help="number of held-out goals (default 1000)")
    parser.add_argument("--seed", type=int, default=None, help="goal seed (default: the fixed held-out seed)")
    parser.add_argument("--json", action="store_true", help="print the full report as JSON")
    parser.add_argument("--write", action="store_true", help="also write <run>/eval.json")
    parser.add_argument("--start", choices=("run", "home", "random", "both"), default="run",
                        help="start configurations (default: the run's; both: home and random over the same goals)")
    act = parser.add_argument_group("actuator (default: the run's)")
    act.add_argument("--delay", type=int, default=None, metavar="K", help="transport delay (control periods)")
    act.add_argument("--lag-tau", type=float, default=None, metavar="S", help="first-order velocity lag (s)")
    act.add_argument("--accel-limit", type=float, default=None, metavar="A", help="acceleration limit (rad/s^2)")
    act.add_argument("--noise-deg", type=float, default=None, metavar="DEG", help="joint-angle noise std (deg)")


def _onnx_run_dir(args: argparse.Namespace) -> tuple[Path | None, Path | None, str]:
    """(policy.onnx, run dir, error) for --onnx: the graph, and the run whose config it was exported from."""
    # lazy: the metadata reader (JSON, no torch) only for --onnx
    from dhlearn.policy.metadata import PolicyError, load_metadata

    d = Path(args.onnx)
    onnx_path = d if d.suffix == ".onnx" else d / "policy.onnx"
    if not onnx_path.is_file():
        return None, None, f"{onnx_path} not found (is {d} an exported policy folder?)"
    try:
        meta = load_metadata(onnx_path.with_name("policy.json"))
    except (PolicyError, OSError) as e:
        return None, None, str(e)
    recorded = meta.run.get("dir")
    run_dir = Path(args.run) if args.run is not None else (Path(recorded) if recorded else None)
    if run_dir is None:
        return None, None, f"{onnx_path.with_name('policy.json')}: run.dir is missing; give the run directory"
    cfg_path = run_dir / "config.yaml"
    if not cfg_path.is_file():
        return None, None, f"{cfg_path} not found (the run {onnx_path.with_name('policy.json')} was exported from; give it)"
    sha = hashlib.sha256(cfg_path.read_bytes()).hexdigest()
    if sha != meta.run.get("config_sha256"):
        return None, None, (f"{cfg_path} is not the config {onnx_path.with_name('policy.json')} was exported from "
                            f"(run.config_sha256 {str(meta.run.get('config_sha256'))[:12]}, file {sha[:12]})")
    return onnx_path, run_dir, ""


def run(args: argparse.Namespace) -> int:
    onnx_path = None
    if args.onnx is not None:
        if args.write:
            print("dhlearn eval: --write records the run's own model in <run>/eval.json; not with --onnx", file=sys.stderr)
            return 2
        onnx_path, run_dir, err = _onnx_run_dir(args)  # type: ignore[assignment]
        if err:
            print(f"dhlearn eval: {err}", file=sys.stderr)
            return 1
        assert run_dir is not None
        cfg_path = run_dir / "config.yaml"
    else:
        if args.run is None:
            print("dhlearn eval: give a run directory (or --onnx DIR)", file=sys.stderr)
            return 2
        run_dir = Path(args.run)
        cfg_path, model_path = run_dir / "config.yaml", run_dir / "model.zip"
        for p in (cfg_path, model_path):
            if not p.is_file():
                print(f"dhlearn eval: {p} not found (is {run_dir} a training run?)", file=sys.stderr)
                return 1
    if args.goals < 1:
        print("dhlearn eval: --goals must be >= 1", file=sys.stderr)
        return 2

    # lazy: torch, numpy stays out of `dhlearn --help`
    import torch

    from dhlearn.evaluate import EVAL_SEED, evaluate_model, evaluate_onnx
    from dhlearn.train import load_train_config

    cfg = load_train_config(cfg_path)
    torch.set_num_threads(cfg.torch_threads)
    if onnx_path is not None:
        # lazy: ONNX Runtime only for --onnx
        from dhlearn.policy.runtime import PolicyError, PolicyRuntime

        try:
            policy = PolicyRuntime(onnx_path)
        except PolicyError as e:
            print(f"dhlearn eval: {e}", file=sys.stderr)
            return 1

        def evaluate(kw):  # type: ignore[no-untyped-def]
            return evaluate_onnx(policy, kw, n_goals=args.goals, seed=seed)
    else:
        # lazy: SB3 stays out of `dhlearn --help`
        from stable_baselines3 import PPO, SAC

        model = {"ppo": PPO, "sac": SAC, "apg": PPO}[cfg.algo].load(model_path, device="cpu")  # apg: a PPO zip

        def evaluate(kw):  # type: ignore[no-untyped-def]
            return evaluate_model(model, kw, n_goals=args.goals, seed=seed)
    seed = EVAL_SEED if args.seed is None else args.seed
    kwargs = cfg.env.task_kwargs()
    base = kwargs.get("actuator") or ActuatorModel()
    over = {k: v for k, v in (("delay_steps", args.delay), ("lag_tau", args.lag_tau), ("accel_limit", args.accel_limit),
                              ("noise_std", None if args.noise_deg is None else math.radians(args.noise_deg)))
            if v is not None}
    try:
        kwargs["actuator"] = dataclasses.replace(base, **over)
    except ValueError as e:
        print(f"dhlearn eval: {e}", file=sys.stderr)
        return 2
    starts = {"run": [kwargs["start"]], "both": ["home", "random"]}.get(args.start, [args.start])
    reps = {s: evaluate(dict(kwargs, start=s)) for s in starts}
    rep = reps[starts[0]] if len(starts) == 1 else dict(reps[starts[0]], by_start=reps)
    rep.update(run=cfg.name, algo=cfg.algo)
    if onnx_path is not None:
        rep.update(policy=str(onnx_path), runtime="onnxruntime")
    if args.write:
        old = json.loads((run_dir / "eval.json").read_text()) if (run_dir / "eval.json").exists() else {}
        old.update(rep)
        (run_dir / "eval.json").write_text(json.dumps(old, indent=2) + "\n")
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    for start, r in reps.items():
        _print(cfg, r, seed, start, onnx_path)
    return 0


def _print(cfg, rep, seed, start, onnx_path=None) -> None:  # type: ignore[no-untyped-def]
    fd, md = rep["final_distance_m"], rep["min_distance_m"]
    mm = 1e3
    via = "" if onnx_path is None else f", exported {onnx_path} through ONNX Runtime"
    print(f"run {cfg.name} ({cfg.algo}{via}), {rep['n_goals']} held-out goals (seed {seed}), {rep['max_steps']} steps each, "
          f"{start} starts, actuator: {rep['actuator']}")
    if "final_angle_deg" in rep:  # a pose run: success is within the radius and the angle
        fa, deg = rep["final_angle_deg"], rep["angle_threshold_deg"]
        thr = f"{rep['success_threshold_m'] * mm:.0f} mm and {deg:g} deg"
        print(f"  pose success (within {thr} at some step): {rep['success_rate']:.1%}")
        print(f"  still within {thr} at the last step:   {rep['success_final_rate']:.1%}"
              f"   (within 1 mm and 0.5 deg {rep['within_1mm_0.5deg_final_rate']:.1%}, within {deg:g} deg "
              f"{rep['angle_success_final_rate']:.1%}, position within {rep['success_threshold_m'] * mm:.0f} mm {rep['position_success_final_rate']:.1%}, "
              f"< 1 mm {rep['within_1mm_final_rate']:.1%})")
        print(f"  final angle (deg): mean {fa['mean']:.3f}  median {fa['median']:.3f}  p90 {fa['p90']:.3f}"
              f"  p99 {fa['p99']:.3f}  max {fa['max']:.3f}")
    else:
        print(f"  success (within {rep['success_threshold_m'] * mm:.0f} mm at some step): {rep['success_rate']:.1%}")
        print(f"  still within {rep['success_threshold_m'] * mm:.0f} mm at the last step:   {rep['success_final_rate']:.1%}"
              f"   (< 1 mm {rep['within_1mm_final_rate']:.1%}, < 1 cm {rep['within_1cm_final_rate']:.1%}, < 5 cm {rep['within_5cm_final_rate']:.1%})")
    print(f"  final distance (mm): mean {fd['mean'] * mm:.2f}  median {fd['median'] * mm:.2f}  p90 {fd['p90'] * mm:.2f}"
          f"  p99 {fd['p99'] * mm:.2f}  max {fd['max'] * mm:.2f}")
    print(f"  closest approach (mm): median {md['median'] * mm:.2f}  p99 {md['p99'] * mm:.2f}  max {md['max'] * mm:.2f}")
    if rep["steps_to_success"]:
        print(f"  steps to success: median {rep['steps_to_success']['median']:.0f}  p90 {rep['steps_to_success']['p90']:.0f}")
