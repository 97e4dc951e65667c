"""Training time to PPO's final success for APG from a randomly initialised actor, against PPO's saved curve.

The APG run trains ``configs/train/reach_apg_lmik_scratch.yaml`` (``apg.init: random``: no fixed
controller in the initial actor, no teacher) on the task of ``benchmarks/bench_apg_vs_ppo.py``
(paper6r, random starts, the lm_ik slices, one period of delay + 0.1 deg noise), with that
script's machinery (:func:`run_training`, :func:`compare`, :func:`plot`, the final evaluation on
the 1,000 ``EVAL_SEED`` goals), its curve every ``--curve-every`` s on the same ``CURVE_SEED``
goals as PPO's curve.

PPO is NOT re-run here: its curve, training wall time and final evaluation are read from the
results of ``bench_apg_vs_ppo.py`` (``--ppo-json``, default ``benchmarks/results/apg_vs_ppo.json``,
the ``lmik`` variant): a 600 s PPO run in an earlier process on the same machine, at another
time and load. The results file says so; both loads are reported. With ``--run-ppo`` PPO is
trained first in this process instead (bench_apg_vs_ppo.py's PPO settings), then APG.

    python benchmarks/bench_apg_scratch.py --curve-every 1 --out benchmarks/results/apg_scratch.md
    python benchmarks/bench_apg_scratch.py --run-ppo --curve-every 1 --out benchmarks/results/apg_scratch.md
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ROOT / "configs" / "train" / "reach_apg_lmik_scratch.yaml"
PPO_JSON = ROOT / "benchmarks" / "results" / "apg_vs_ppo.json"
TASK_KEYS = ("robot", "start", "lm_ik", "ik_feature", "actuator", "action_scale", "success_threshold")  # must match PPO's

__all__ = ["load_ppo", "same_task", "report", "main"]


def _bench() -> Any:
    """benchmarks/bench_apg_vs_ppo.py as a module (the machinery this script reuses)."""
    spec = importlib.util.spec_from_file_location("bench_apg_vs_ppo", ROOT / "benchmarks" / "bench_apg_vs_ppo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


def load_ppo(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """PPO's run record (curve, train_wall_s, final_eval, loads) and the whole results file. Raises
    ValueError naming the file when it holds no lmik PPO run."""
    res = json.loads(path.read_text())
    try:
        ppo = res["variants"]["lmik"]["runs"][0]
    except (KeyError, IndexError, TypeError) as e:
        raise ValueError(f"{path}: no variants.lmik.runs[0] (a bench_apg_vs_ppo.py results file?)") from e
    if ppo.get("algo") != "ppo" or not ppo.get("curve"):
        raise ValueError(f"{path}: variants.lmik.runs[0] is not a PPO run with a curve")
    return ppo, res


def same_task(apg_cfg: Any, ppo_config_text: str) -> list[str]:
    """The task fields (TASK_KEYS) on which the APG recipe and PPO's recorded recipe differ (empty: the same task)."""
    import yaml  # lazy: only when comparing recipes

    ppo_env = (yaml.safe_load(ppo_config_text) or {}).get("env", {})
    apg_env = apg_cfg.env
    out = []
    for k in TASK_KEYS:
        a = getattr(apg_env, k)
        if k == "actuator":
            a = {f: v for f, v in vars(a).items() if v not in (0, 0.0, None)}
            p = {f: v for f, v in (ppo_env.get(k) or {}).items() if v not in (0, 0.0, None)}
        else:
            p = ppo_env.get(k, {"action_scale": 1.0, "success_threshold": 0.005, "ik_feature": False}.get(k))
        if a != p:
            out.append(f"{k}: APG {a!r}, PPO {p!r}")
    return out


def report(r: dict[str, Any], ppo: dict[str, Any], ppo_res: dict[str, Any], meta: dict[str, Any], target: float) -> str:
    """The markdown results file."""
    from dhlearn.machine import machine_summary  # lazy: torch-free but only needed here

    def pct(x: float | None) -> str:
        return "-" if x is None else f"{100 * x:.1f} %"

    def la(x: list[float]) -> str:
        return " ".join(f"{v:.2f}" for v in x)

    f, pf = r["final_eval"], ppo["final_eval"]
    last = r["curve"][-1]
    lines = [
        "# APG from a randomly initialised actor vs PPO: training time to PPO's final success",
        "",
        f"- machine: {machine_summary()}; shared with other engineers' jobs (load averages below)",
        f"- date: {meta['date']}; torch {meta['torch']}, 1 thread; this script ran {meta['wall_s']:.0f} s",
        f"- command: `{meta['command']}` (nice {meta['nice']})",
        f"- APG recipe: `configs/train/reach_apg_lmik_scratch.yaml` (init: random; {meta['apg_summary']})",
        "- task: paper6r, uniform random in-limit starts, goals over the whole reachable workspace, 100 periods, "
        "the lm_ik slices, no closed-form feature; evaluation actuator one period of delay + 0.1 deg noise "
        "(APG trains under the recipe's per-arm randomization around it, PPO on exactly it)",
        f"- curve: every {meta['curve_every_s']:g} s of training on the same {meta['curve_goals']} CURVE_SEED goals as "
        "PPO's curve; wall time = training only (curve evaluations timed and subtracted, as in bench_apg_vs_ppo.py)",
        (f"- PPO re-run in this process, first, with bench_apg_vs_ppo.py's settings (reach_ppo_random.yaml, "
         f"{ppo['train_wall_s']:.0f} s budget, curve every {meta['ppo_curve_every_s']:g} s on the same goals), then APG"
         if meta.get("ppo_rerun") else
         f"- **PPO was not re-run in this process**: its curve, wall time and final evaluation are read from "
         f"`{meta['ppo_json']}` (bench_apg_vs_ppo.py, run {ppo_res.get('date')}, PPO load before/after "
         f"{la(ppo['load_before'])} / {la(ppo['load_after'])}): same machine and task, another process, time and load"),
        "",
        "| run | training wall (s) | env steps | final < 5 mm (curve goals) | final < 1 mm (curve goals) | "
        "EVAL_SEED 1,000 goals: < 5 mm / < 1 mm / median | load before | load after |",
        "|---|---|---|---|---|---|---|---|",
        f"| PPO (reach_ppo_random{'' if meta.get('ppo_rerun') else '; saved'}) | {ppo['train_wall_s']:.1f} | {ppo['timesteps'] / 1e6:.2f} M | "
        f"{pct(ppo['curve'][-1]['eval_success_final'])} | {pct(ppo['curve'][-1]['eval_within_1mm'])} | "
        f"{pct(pf['success_5mm'])} / {pct(pf['success_1mm'])} / {pf['median_mm']:.3g} mm | {la(ppo['load_before'])} | "
        f"{la(ppo['load_after'])} |",
        f"| APG ({r['name']}, init: random) | {r['train_wall_s']:.1f} | {r['timesteps'] / 1e6:.3f} M | "
        f"{pct(last['eval_success_final'])} | {pct(last['eval_within_1mm'])} | "
        f"{pct(f['success_5mm'])} / {pct(f['success_1mm'])} / {f['median_mm']:.3g} mm | {la(r['load_before'])} | "
        f"{la(r['load_after'])} |",
        "",
        "| level | PPO's final success | PPO first reached it at | APG first reached it at (previous curve point) | "
        f"APG time / PPO's wall time (from the previous point) | <= {target:g}? |",
        "|---|---|---|---|---|---|",
    ]
    verdicts = []
    for lvl, c in r["vs_ppo"].items():
        ok = c["ratio"] is not None and c["ratio"] <= target
        verdicts.append((lvl, ok, c))
        prev = "" if c["apg_last_below_s"] is None else f" ({c['apg_last_below_s']:.1f} s)"
        lo = "" if c["ratio_lower_bound"] is None else f" ({c['ratio_lower_bound']:.4f})"
        t_apg = "never" if c["apg_first_reach_s"] is None else f"{c['apg_first_reach_s']:.1f} s"
        t_ppo = "-" if c["ppo_first_reach_s"] is None else f"{c['ppo_first_reach_s']:.1f} s"
        ratio = "-" if c["ratio"] is None else f"{c['ratio']:.4f}"
        lines.append(f"| final < {lvl[:-2]} mm | {pct(c['ppo_final'])} | {t_ppo} | {t_apg}{prev} | {ratio}{lo} | "
                     f"{'yes' if ok else '**no**'} |")
    lines += ["", "APG crossed PPO's final success after the previous curve point (below it) and at or before the "
              "listed one; the ratio is judged at the listed point. At 0 s (before any update) the random actor is "
              f"at {pct(r['curve'][0]['eval_success_final'])} < 5 mm.", ""]
    if all(ok for _, ok, _ in verdicts):
        lines.append(f"**The figure is met by this run**: APG from a random actor reaches PPO's final success (both "
                     f"levels) in at most {target:g} of PPO's training wall time.")
    else:
        bad = ", ".join(f"final < {lvl[:-2]} mm" for lvl, ok, _ in verdicts if not ok)
        lines.append(f"**The figure is not met by this run** at {bad}.")
    lines += ["", f"![curves]({meta['png']})", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recipe", type=Path, default=RECIPE, help="APG recipe (default: reach_apg_lmik_scratch.yaml)")
    ap.add_argument("--ppo-json", type=Path, default=PPO_JSON, help="bench_apg_vs_ppo.py results holding PPO's run")
    ap.add_argument("--wall", type=float, default=None, help="APG training wall budget, s (default: the recipe's)")
    ap.add_argument("--curve-every", type=float, default=None, help="s between curve points (default: the recipe's)")
    ap.add_argument("--final-goals", type=int, default=1000, help="EVAL_SEED goals of the final evaluation")
    ap.add_argument("--run-ppo", action="store_true",
                    help="train PPO in this process first (bench_apg_vs_ppo.py's PPO; --ppo-json then only names "
                         "the curve goals) instead of reading its saved run")
    ap.add_argument("--ppo-wall", type=float, default=600.0, help="with --run-ppo: PPO's training budget, s")
    ap.add_argument("--ppo-curve-every", type=float, default=20.0, help="with --run-ppo: s between PPO's curve points")
    ap.add_argument("--out", type=Path, default=None, help="results .md (a .json and a .png beside it)")
    ap.add_argument("--work", type=Path, default=None, help="where the run is written (default: a temporary folder)")
    args = ap.parse_args(argv)
    if args.wall is not None and not args.wall > 0:
        ap.error("--wall must be > 0")
    for name in ("curve_every", "ppo_wall", "ppo_curve_every"):
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            ap.error(f"--{name.replace('_', '-')} must be > 0")
    try:
        ppo, ppo_res = load_ppo(args.ppo_json)
    except (OSError, ValueError) as e:
        print(f"bench_apg_scratch: {e}", file=sys.stderr)
        return 1
    b = _bench()
    curve_goals = int(ppo_res["curve_goals"])  # PPO's curve goals: the crossing is judged on the same goals
    ev = {"curve_goals": curve_goals, "goals": args.final_goals}
    if args.curve_every is not None:
        ev["curve_every_s"] = args.curve_every
    apg = {} if args.wall is None else {"max_wall_s": args.wall}
    recipe = args.recipe.resolve()
    cfg = b._load(recipe, eval=ev, apg=apg)
    # PPO's recipe as trained: its run's config.yaml, or the copy bench_apg_vs_ppo.py --save-ppo runs keeps in runs/
    ppo_text = next((p for p in (Path(ppo["run"]) / "config.yaml", ROOT / "runs" / ppo["name"] / "config.yaml")
                     if p.exists()), None)
    if ppo_text is None:
        print(f"bench_apg_scratch: {args.ppo_json}: PPO's run {ppo['run']} (and runs/{ppo['name']}) has no config.yaml",
              file=sys.stderr)
        return 1
    ppo_cfg_text = ppo_text.read_text()
    diff = same_task(cfg, ppo_cfg_text)
    if diff:
        print(f"bench_apg_scratch: {args.recipe}: not PPO's task ({'; '.join(diff)})", file=sys.stderr)
        return 1
    if cfg.apg.init != "random":
        print(f"bench_apg_scratch: {args.recipe}: apg.init is {cfg.apg.init!r}, this benchmark is for init: random",
              file=sys.stderr)
        return 1
    import torch  # lazy: torch (heavy), for its version

    tmp = None
    work = args.work
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_apg_scratch_")
        work = Path(tmp.name)
    t0 = time.perf_counter()
    try:
        if args.run_ppo:
            pcfg = b.ppo_config("lmik", args.ppo_wall, args.ppo_curve_every, curve_goals, args.final_goals)
            ppo = b.run_training(pcfg, work)
            ppo["final_eval"] = b._final_eval(ppo, args.final_goals)
            ppo_res = {"curve_goals": curve_goals, "date": "this process"}
        r = b.run_training(cfg, work)
        r["label"] = f"APG ({cfg.name}, init: random)"
        r["final_eval"] = b._final_eval(r, args.final_goals)
        r["vs_ppo"] = b.compare(ppo, r)
        out = args.out if args.out is not None else work / "apg_scratch.md"
        out.parent.mkdir(parents=True, exist_ok=True)
        png = out.with_suffix(".png")
        ppo_plot = dict(ppo, label="PPO (reach_ppo_random)" if args.run_ppo else "PPO (reach_ppo_random; saved curve)")
        b.plot([ppo_plot, r], png, "APG from a random actor vs PPO's saved curve\nheld-out success vs training wall "
               "time (paper6r, random starts, lm_ik, delay 1 + 0.1 deg noise)")
        a = cfg.apg
        meta = {"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                "torch": torch.__version__, "wall_s": time.perf_counter() - t0, "nice": os.nice(0),
                "command": "python benchmarks/bench_apg_scratch.py " + " ".join(argv if argv is not None else sys.argv[1:]),
                "apg_summary": f"{cfg.env.num_envs} arms, window {a.window}, Adam lr {a.learning_rate:g} {a.lr_schedule}, "
                               f"grad clip {a.grad_clip:g}, budget {a.max_wall_s:g} s",
                "curve_every_s": cfg.eval.curve_every_s, "curve_goals": curve_goals,
                "ppo_rerun": args.run_ppo, "ppo_curve_every_s": args.ppo_curve_every,
                "ppo_json": os.path.relpath(args.ppo_json.resolve(), ROOT), "png": png.name}
        text = report(r, ppo, ppo_res, meta, b.TARGET_RATIO)
        print(text)
        if args.out is not None:
            out.write_text(text + "\n")
            out.with_suffix(".json").write_text(json.dumps({"apg": r, "ppo_from": meta["ppo_json"], "ppo": ppo,
                                                            "meta": meta}, indent=1) + "\n")
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
