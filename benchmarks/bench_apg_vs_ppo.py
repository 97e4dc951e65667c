"""Training time to a success level, side by side: the APG trainer vs PPO on the same reach task.

In one process, one after the other, at the priority it was started with: PPO (SB3, the shipped
recipe's settings, ``configs/train/reach_ppo_random.yaml``: no warm start, whose teacher is the
closed form) and APG (``configs/train/reach_apg_lmik.yaml``, and the same recipe with a randomly
initialised actor, ``apg.init: random``, budget ``--random-init-wall``: the recipe's init is a fixed
controller already), on the paper's arm, on the same task:

- uniform random in-limit starts, goals over the whole reachable workspace;
- the same observation layout (no closed-form feature; the ``lm_ik`` slices: the goal's batched
  LM IK answer, solved at reset), the same actuator (one period of transport delay + 0.1 deg
  joint noise; APG trains under its recipe's per-arm randomization around it, PPO on exactly it);
- both evaluated at intervals (every ``--curve-every`` s of training) on the SAME held-out goals
  (``dhlearn.train.CURVE_SEED``, ``--curve-goals`` of them, random starts, the actuator above,
  deterministic policies; final distance after 100 periods < 5 mm / < 1 mm).

Wall time is training time only: each trainer times every learning-curve evaluation
(``time.perf_counter`` around it) and subtracts it from its clock, so the evaluations count
neither in a curve point's ``wall_s`` nor against the budget nor in the learning-rate schedule.
Reported: PPO's final success (its last curve point), its training wall time, the APG wall time
at which its curve first reaches that success, and the ratio; each final model also on the 1,000
goals of ``dhlearn.evaluate.EVAL_SEED`` (those of ``benchmarks/results/learning.md``).

``--variant nofeature`` runs the same comparison without the lm_ik slices: PPO on the recipe with
``env.lm_ik: false`` and APG with ``configs/train/reach_apg.yaml`` (init: the DLS controller).

    python benchmarks/bench_apg_vs_ppo.py --variant lmik --random-init-wall 600 --out benchmarks/results/apg_vs_ppo.md --save-ppo runs
    python benchmarks/bench_apg_vs_ppo.py --variant nofeature --out benchmarks/results/apg_vs_ppo_nofeature.md --save-ppo runs
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
RECIPES = ROOT / "configs" / "train"
PPO_RECIPE = RECIPES / "reach_ppo_random.yaml"
APG_RECIPES = {"lmik": RECIPES / "reach_apg_lmik.yaml", "nofeature": RECIPES / "reach_apg.yaml"}
TARGET_RATIO = 0.1  # the issue's figure: APG reaches PPO's final success in <= a tenth of PPO's wall time
LEVELS = {"5mm": "eval_success_final", "1mm": "eval_within_1mm"}  # curve-point keys of the two success levels

__all__ = ["ppo_config", "apg_configs", "run_training", "first_reach", "compare", "report", "plot", "main"]


def _load(path: Path, **over: Any) -> Any:
    """A recipe with nested overrides ``{"env": {"lm_ik": False}, ...}``, validated as a file would be;
    its effective text (what the run's config.yaml must hold, so the run reloads as trained) is
    ``_TEXT[cfg.name]``."""
    # lazy: dhlearn.train pulls numpy and the recipe parser; --help stays instant
    import yaml

    from dhlearn.config import read_yaml
    from dhlearn.train import parse_train_config

    data = read_yaml(path)
    for k, v in over.items():
        data[k] = dict(data.get(k) or {}, **v) if isinstance(v, dict) else v
    cfg = parse_train_config(data, str(path))
    _TEXT[cfg.name] = (f"# {path.relative_to(ROOT)} with the overrides of benchmarks/bench_apg_vs_ppo.py: "
                       f"{json.dumps(over)}\n" + yaml.safe_dump(data, sort_keys=False))
    return cfg


_TEXT: dict[str, str] = {}  # run name -> the effective recipe text


def ppo_config(variant: str, wall_s: float, curve_every_s: float, curve_goals: int, final_goals: int) -> Any:
    """PPO on the benchmark's task: reach_ppo_random.yaml, with the budget and the curve settings."""
    ev = {"curve_every_s": curve_every_s, "curve_goals": curve_goals, "goals": final_goals}
    env = {} if variant == "lmik" else {"lm_ik": False}
    name = "reach_ppo_random" if variant == "lmik" else "reach_ppo_random_nofeature"
    return _load(PPO_RECIPE, name=name, max_wall_s=wall_s, eval=ev, env=env)


def apg_configs(variant: str, wall_s: float | None, curve_every_s: float, curve_goals: int, final_goals: int,
                random_init: bool = True, random_init_wall_s: float | None = None) -> list[Any]:
    """The APG recipe of the variant (its own budget unless ``wall_s``), and with ``random_init`` the same
    recipe from a randomly initialised actor (its budget ``random_init_wall_s``, default as the first): the
    recipe's init *is* a fixed controller (lm_ik: follow the IK slice; dls: the DLS step)."""
    ev = {"curve_every_s": curve_every_s, "curve_goals": curve_goals, "goals": final_goals}
    path = APG_RECIPES[variant]
    apg = {} if wall_s is None else {"max_wall_s": wall_s}
    out = [_load(path, eval=ev, apg=apg)]
    if random_init:
        wall_r = {} if random_init_wall_s is None else {"max_wall_s": random_init_wall_s}
        out.append(_load(path, name=f"{out[0].name}_random_init", eval=ev, apg=dict(apg, init="random", **wall_r)))
    return out


def run_training(cfg: Any, work: Path) -> dict[str, Any]:
    """Train ``cfg`` into ``work/<name>/`` at this process's priority; its curve, final report and the load
    averages (1, 5, 15 min) just before and just after."""
    # lazy: torch, SB3 (heavy)
    import torch

    from dhlearn.train import train

    torch.set_num_threads(cfg.torch_threads)
    load_before = list(os.getloadavg())
    t0 = time.perf_counter()
    run = train(cfg, work, progress=False, force=True, config_text=_TEXT[cfg.name])
    process_s = time.perf_counter() - t0
    load_after = list(os.getloadavg())
    ev = json.loads((run / "eval.json").read_text())
    curve = json.loads((run / "curve.json").read_text())
    return {"name": cfg.name, "algo": cfg.algo, "run": str(run), "curve": curve,
            "train_wall_s": ev["train_wall_s"], "curve_eval_wall_s": ev["curve_eval_wall_s"],
            "process_wall_s": process_s, "timesteps": ev["timesteps"], "load_before": load_before,
            "load_after": load_after, "nice": os.nice(0)}


def first_reach(curve: list[dict[str, Any]], key: str, level: float) -> float | None:
    """Training wall seconds of the first curve point with ``key >= level`` (None: never)."""
    return next((p["wall_s"] for p in curve if p[key] >= level), None)


def compare(ppo: dict[str, Any], apg: dict[str, Any]) -> dict[str, Any]:
    """For each success level: PPO's final value (its last curve point), the time PPO and APG first
    reach it, and APG's time over PPO's training wall time."""
    out = {}
    for lvl, key in LEVELS.items():
        final = ppo["curve"][-1][key]
        t_apg = first_reach(apg["curve"], key, final)
        i = next((k for k, p in enumerate(apg["curve"]) if p[key] >= final), None)
        at = None if i is None else apg["curve"][i]
        before = None if not i else apg["curve"][i - 1]["wall_s"]  # the crossing lies in (before, at]
        out[lvl] = {"ppo_final": final, "ppo_first_reach_s": first_reach(ppo["curve"], key, final),
                    "apg_first_reach_s": t_apg, "apg_first_reach_timesteps": None if at is None else at["timesteps"],
                    "apg_last_below_s": before,
                    "ratio_lower_bound": None if before is None else before / ppo["train_wall_s"],
                    "ratio": None if t_apg is None else t_apg / ppo["train_wall_s"]}
    return out


def _final_eval(result: dict[str, Any], goals: int) -> dict[str, Any]:
    """A trained run on the ``EVAL_SEED`` held-out goals, its own task (random starts, its actuator)."""
    # lazy: torch, SB3 (heavy)
    from dhlearn.evaluate import EVAL_SEED, evaluate_model
    from dhlearn.policy.export import load_run

    loaded = load_run(Path(result["run"]))
    rep = evaluate_model(loaded["model"], loaded["task_kwargs"], n_goals=goals, seed=EVAL_SEED)
    return {"success_5mm": rep["success_final_rate"], "success_1mm": rep["within_1mm_final_rate"],
            "median_mm": rep["final_distance_m"]["median"] * 1e3, "actuator": rep["actuator"]}


def plot(results: list[dict[str, Any]], path: Path, title: str) -> None:
    """Success (final < 5 mm solid, < 1 mm dashed) vs training wall seconds, one colour per run."""
    # lazy: matplotlib (heavy)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 4.2), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for i, r in enumerate(results):
        c = f"C{i}"
        t = [p["wall_s"] for p in r["curve"]]
        ax.plot(t, [p[LEVELS["5mm"]] for p in r["curve"]], "-o", ms=3, color=c, label=f"{r['label']}, < 5 mm")
        ax.plot(t, [p[LEVELS["1mm"]] for p in r["curve"]], "--s", ms=3, color=c, label=f"{r['label']}, < 1 mm")
    ax.set_xlabel("training wall time (s; curve evaluations not counted)")
    ax.set_ylabel("held-out success (final distance)")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center right")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


def _s(x: float | None) -> str:
    return "never (within its budget)" if x is None else f"{x:.1f} s"


def _load_str(la: list[float]) -> str:
    return " ".join(f"{x:.2f}" for x in la)


def report(res: dict[str, Any]) -> str:
    """The markdown results file for one or more variants of :func:`bench`."""
    # lazy: torch (heavy), for its version only
    import torch

    from dhlearn.machine import machine_summary

    lines = [
        "# Training time to PPO's final success: the APG trainer vs PPO, same task, one process",
        "",
        f"- machine: {machine_summary()}; shared with other engineers' jobs (load averages per training below)",
        f"- date: {res['date']}; torch {torch.__version__}, {res['torch_threads']} thread; the whole benchmark ran "
        f"{res['wall_s']:.0f} s",
        f"- command: `{res['command']}` (normal priority: nice {res['nice']})",
        "- task (paper6r): uniform random in-limit starts, goals over the whole reachable workspace, 100 control "
        "periods, no closed-form feature; actuator: one period of transport delay + 0.1 deg joint noise (APG trains "
        "under its recipe's per-arm randomization, `randomize:` (delay 0-1, lag 0-20 ms, noise 0-0.15 deg; reach_apg "
        "also the DH table); PPO on exactly the evaluation actuator, as ReachVecEnv has no per-arm randomization)",
        f"- curves: every {res['curve_every_s']:g} s of training, each policy on the same {res['curve_goals']} held-out "
        "goals (CURVE_SEED) from random starts, deterministic; success = final distance < 5 mm / < 1 mm",
        "- wall time = training time only: each trainer times its curve evaluations (perf_counter around each) and "
        "subtracts them from its clock (curve points, budget, learning-rate schedule); the final evaluations run "
        "after the clock stops. 'process' = the whole train() call including those evaluations",
        "- PPO: SB3 PPO with the shipped recipe's settings (configs/train/reach_ppo_random.yaml: 256 envs, n_steps 32, "
        "batch 2048, 5 epochs, lr 3e-4 linear to 0 at the budget, tanh 64x64, log_std -1.5, 30 % replayed failed "
        "goals), no warm start (its teacher is the closed form the task does not have)",
        f"- the figure: APG reaches PPO's final success in at most {TARGET_RATIO:g} of PPO's training wall time",
        "",
    ]
    for var, v in res["variants"].items():
        lines += [f"## {v['title']}", ""]
        lines += ["| run | training wall (s) | process wall (s) | env steps | final < 5 mm (curve goals) | "
                  "final < 1 mm (curve goals) | EVAL_SEED 1,000 goals: < 5 mm / < 1 mm / median | load before | load after |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in v["runs"]:
            last = r["curve"][-1]
            f = r["final_eval"]
            lines.append(f"| {r['label']} | {r['train_wall_s']:.1f} | {r['process_wall_s']:.1f} | "
                         f"{r['timesteps'] / 1e6:.2f} M | {_pct(last[LEVELS['5mm']])} | {_pct(last[LEVELS['1mm']])} | "
                         f"{_pct(f['success_5mm'])} / {_pct(f['success_1mm'])} / {f['median_mm']:.3g} mm | "
                         f"{_load_str(r['load_before'])} | {_load_str(r['load_after'])} |")
        ppo = v["runs"][0]
        best = max(ppo["curve"], key=lambda p: p[LEVELS["5mm"]])
        lines += ["", f"PPO's training wall time: **{ppo['train_wall_s']:.1f} s** "
                  f"({ppo['timesteps'] / 1e6:.2f} M env steps); its best curve point {_pct(best[LEVELS['5mm']])} "
                  f"< 5 mm at {best['wall_s']:.0f} s, its final median distance "
                  f"{ppo['curve'][-1]['eval_median_final_distance_m'] * 1e3:.3g} mm.", "",
                  "| APG run | level | PPO's final success | PPO first reached it at | APG first reached it at "
                  "(previous curve point) | APG time / PPO's wall time (from the previous point) | "
                  f"<= {TARGET_RATIO:g}? |",
                  "|---|---|---|---|---|---|---|"]
        for r in v["runs"][1:]:
            for lvl, c in r["vs_ppo"].items():
                ok = c["ratio"] is not None and c["ratio"] <= TARGET_RATIO
                prev = "" if c.get("apg_last_below_s") is None else f" ({c['apg_last_below_s']:.1f} s)"
                lo = "" if c.get("ratio_lower_bound") is None else f" ({c['ratio_lower_bound']:.4f})"
                lines.append(f"| {r['label']} | final < {lvl[:-2]} mm | {_pct(c['ppo_final'])} | {_s(c['ppo_first_reach_s'])} | "
                             f"{_s(c['apg_first_reach_s'])}{prev} | "
                             f"{'-' if c['ratio'] is None else format(c['ratio'], '.4f')}{lo} | {'yes' if ok else '**no**'} |")
        lines += ["", "The curves are sampled every curve interval: APG crossed PPO's final success after its previous "
                  "curve point (below it) and at or before the one listed; the ratio is judged at the listed point.", ""]
        for r in v["runs"][1:]:
            bad = [lvl for lvl, c in r["vs_ppo"].items() if c["ratio"] is None or c["ratio"] > TARGET_RATIO]
            if bad:
                lines.append(f"**{r['label']}: the ratio is not <= {TARGET_RATIO:g}** at "
                             f"{', '.join('final < ' + b[:-2] + ' mm' for b in bad)}: the figure is not met by this run.")
            at0 = [lvl for lvl, c in r["vs_ppo"].items() if c.get("apg_first_reach_timesteps") == 0]
            if at0:
                lines.append(f"{r['label']}: its curve is at PPO's final success at 0 s (before any update) at "
                             f"{', '.join('final < ' + b[:-2] + ' mm' for b in at0)}: its initial actor is the fixed "
                             "controller it was built from, so that ratio measures the initialisation, not learning.")
        lines += ["", f"![curves]({v['png']})", ""]
    return "\n".join(lines)


def _render(res: dict[str, Any], out: Path, write: bool = True) -> None:
    """Compare (from the curves), plot and print; with ``write``, ``out`` (.md) and its .json."""
    out.parent.mkdir(parents=True, exist_ok=True)
    for var, v in res["variants"].items():
        for r in v["runs"][1:]:
            r["vs_ppo"] = compare(v["runs"][0], r)
        png = out.with_suffix(".png") if len(res["variants"]) == 1 else out.with_name(f"{out.stem}_{var}.png")
        v["png"] = png.name
        plot(v["runs"], png, f"{v['title']}\nheld-out success vs training wall time (paper6r, delay 1 + 0.1 deg noise)")
    text = report(res)
    print(text)
    if write:
        out.write_text(text + "\n")
        out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")


def bench(variants: list[str], ppo_wall: float, apg_wall: float | None, curve_every_s: float, curve_goals: int,
          final_goals: int, work: Path, random_init: bool = True, random_init_wall: float | None = None) -> dict[str, Any]:
    """Train and compare; returns the JSON-ready results (``report`` renders them)."""
    titles = {"lmik": "With the lm_ik feature (reach_apg_lmik recipe)",
              "nofeature": "Without the lm_ik feature (reach_apg recipe; the harder variant)"}
    out: dict[str, Any] = {"variants": {}}
    for var in variants:
        cfgs = [ppo_config(var, ppo_wall, curve_every_s, curve_goals, final_goals)]
        cfgs += apg_configs(var, apg_wall, curve_every_s, curve_goals, final_goals, random_init, random_init_wall)
        runs = []
        for cfg in cfgs:
            r = run_training(cfg, work / var)
            init = f", init: {cfg.apg.init}" if cfg.algo == "apg" else ""
            r["label"] = f"{cfg.algo.upper()} ({cfg.name}{init})"
            r["final_eval"] = _final_eval(r, final_goals)
            runs.append(r)
        out["variants"][var] = {"title": titles[var], "runs": runs}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variant", choices=["lmik", "nofeature", "both"], default="lmik")
    ap.add_argument("--ppo-wall", type=float, default=600.0, help="PPO training wall budget, s (default 600)")
    ap.add_argument("--apg-wall", type=float, default=None, help="APG training wall budget, s (default: the recipe's)")
    ap.add_argument("--curve-every", type=float, default=20.0, help="s of training between curve points (default 20)")
    ap.add_argument("--curve-goals", type=int, default=1000, help="held-out goals per curve point (default 1000)")
    ap.add_argument("--final-goals", type=int, default=1000, help="EVAL_SEED goals of the final evaluation (default 1000)")
    ap.add_argument("--no-random-init", action="store_true", help="skip the APG run from a random actor")
    ap.add_argument("--random-init-wall", type=float, default=None,
                    help="training wall budget of the APG run from a random actor, s (default: as --apg-wall)")
    ap.add_argument("--out", type=Path, default=None, help="results .md (a .json and a .png beside it)")
    ap.add_argument("--work", type=Path, default=None, help="where the runs are written (default: a temporary folder)")
    ap.add_argument("--save-ppo", type=Path, default=None, help="copy the PPO run directories (less tb/) into this folder")
    ap.add_argument("--from-json", type=Path, default=None,
                    help="re-render --out (.md, .png) from a results .json of an earlier run; trains nothing")
    args = ap.parse_args(argv)
    if args.from_json is not None:
        if args.out is None:
            ap.error("--from-json needs --out")
        try:
            res = json.loads(args.from_json.read_text())
            _render(res, args.out)
        except (OSError, ValueError, KeyError) as e:
            print(f"bench_apg_vs_ppo: {args.from_json}: not a results file of this benchmark ({e})", file=sys.stderr)
            return 1
        return 0
    for name in ("ppo_wall", "curve_every"):
        if not getattr(args, name) > 0:
            ap.error(f"--{name.replace('_', '-')} must be > 0")
    for name in ("apg_wall", "random_init_wall"):
        if getattr(args, name) is not None and not getattr(args, name) > 0:
            ap.error(f"--{name.replace('_', '-')} must be > 0")
    if args.curve_goals < 1 or args.final_goals < 1:
        ap.error("--curve-goals and --final-goals must be >= 1")
    variants = ["lmik", "nofeature"] if args.variant == "both" else [args.variant]
    tmp = None
    work = args.work
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_apg_vs_ppo_")
        work = Path(tmp.name)
    t0 = time.perf_counter()
    try:
        res = bench(variants, args.ppo_wall, args.apg_wall, args.curve_every, args.curve_goals, args.final_goals,
                    work, random_init=not args.no_random_init, random_init_wall=args.random_init_wall)
        res.update(date=datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
                   wall_s=time.perf_counter() - t0, torch_threads=1, nice=os.nice(0),
                   curve_every_s=args.curve_every, curve_goals=args.curve_goals,
                   command="python benchmarks/bench_apg_vs_ppo.py " + " ".join(argv if argv is not None else sys.argv[1:]))
        if args.save_ppo is not None:
            for v in res["variants"].values():
                src = Path(v["runs"][0]["run"])
                dst = args.save_ppo / src.name
                if dst.exists():
                    shutil.rmtree(dst)
                shutil.copytree(src, dst, ignore=shutil.ignore_patterns("tb"))
        _render(res, args.out if args.out is not None else work / "apg_vs_ppo.md", write=args.out is not None)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
