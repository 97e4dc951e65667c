"""Learned vs fixed reach controllers side by side: the APG trainer, the shipped PPO recipe, the
fixed damped-least-squares (DLS) and closed-form IK-feature controllers.

All in one process, on the same 1,000 held-out goals (``dhlearn.evaluate.EVAL_SEED``) from the
same random in-limit starts, for the paper's arm and UR5, under the ideal actuator and under one
control period of transport delay plus 0.1 deg joint-angle noise. Reported: success (final
distance < 5 mm and < 1 mm after 100 steps), median final distance, and for the learned
policies the training wall time and env steps recorded in their run's eval.json.

    nice -n 5 .venv/bin/python benchmarks/bench_learning.py [--goals 1000] [--out benchmarks/results/learning.md]

Runs read: runs/reach_apg, runs/reach_apg_lmik (paper6r), runs/reach_apg_ur5, runs/reach_apg_lmik_ur5, runs/reach_ppo (paper6r; trained from
home starts with the closed-form feature, as shipped), runs/reach_ppo_random and
runs/reach_ppo_random_nofeature (paper6r; PPO on the APG lm_ik recipe's task, and on the same task without
the lm_ik slices, trained by benchmarks/bench_apg_vs_ppo.py, not re-trained here). A missing run is
reported as missing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from dhlearn.actuator import ActuatorModel
from dhlearn.evaluate import EVAL_SEED, evaluate_model, evaluate_policy
from dhlearn.machine import machine_summary

ROOT = Path(__file__).resolve().parent.parent
CONDITIONS = {"ideal actuator": ActuatorModel(),
              "1 period delay + 0.1 deg noise": ActuatorModel(delay_steps=1, noise_std=math.radians(0.1))}
APG_RUNS = {"paper6r": ["reach_apg", "reach_apg_lmik"], "ur5": ["reach_apg_ur5", "reach_apg_lmik_ur5"]}
PPO_RUNS = {"paper6r": ["reach_ppo", "reach_ppo_random", "reach_ppo_random_nofeature"]}


def _dls_controller(task: Any, name: str = "dls") -> Callable[[np.ndarray], np.ndarray]:
    """The fixed controller 'action = this n-wide slice of the observation' (dls or lm_ik_step)."""
    part = next(p for p in task.observation.layout if p["name"] == name)
    lo, k = part["start"], part["size"]
    return lambda obs: obs[:, lo:lo + k]


def _row(name: str, rep: dict[str, Any], train: dict[str, Any] | None) -> dict[str, Any]:
    return {"controller": name, "success_5mm": rep["success_final_rate"], "success_1mm": rep["within_1mm_final_rate"],
            "median_mm": rep["final_distance_m"]["median"] * 1e3,
            "train_wall_s": None if train is None else train.get("train_wall_s"),
            "env_steps": None if train is None else train.get("timesteps"),
            "train_load": None if train is None else train.get("load_average")}


def _learned(run_name: str, arm: str, actuator: ActuatorModel, goals: int) -> dict[str, Any] | None:
    from dhlearn.policy.export import load_run

    run = ROOT / "runs" / run_name
    if not (run / "model.zip").exists():
        return None
    loaded = load_run(run)
    kw = dict(loaded["task_kwargs"], start="random", actuator=actuator)
    rep = evaluate_model(loaded["model"], kw, n_goals=goals, seed=EVAL_SEED)
    return _row(f"{loaded['cfg'].algo.upper()} ({run_name})", rep, loaded["eval"])


def bench(goals: int) -> dict[str, dict[str, list[dict[str, Any]]]]:
    from dhlearn.pretrain import ik_teacher
    from dhlearn.reach.observation import ik_feature_available
    from dhlearn.reach.task import ReachTask
    from dhlearn.robot import load_robot

    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for arm in ("paper6r", "ur5"):
        out[arm] = {}
        for cname, act in CONDITIONS.items():
            rows = []
            for runs in (APG_RUNS, PPO_RUNS):
                for name in runs.get(arm, []):
                    r = _learned(name, arm, act, goals)
                    rows.append(r if r is not None else {"controller": f"{name} (missing: not trained)"})
            base = {"robot": arm, "start": "random", "actuator": act, "ik_feature": False}
            rows.append(_row("fixed DLS step (observation's dls slice)",
                             evaluate_policy(_dls_controller(ReachTask(**base)), base, goals, EVAL_SEED), None))
            lm = dict(base, lm_ik=True)
            rows.append(_row("fixed LM-IK-feature controller (action = lm_ik_step slice)",
                             evaluate_policy(_dls_controller(ReachTask(**lm), "lm_ik_step"), lm, goals, EVAL_SEED), None))
            if ik_feature_available(load_robot(arm)) is None:
                kw = dict(base, ik_feature=True)
                rows.append(_row("fixed closed-form IK-feature controller",
                                 evaluate_policy(lambda o, t=ik_teacher(ReachTask(**kw)): t(o).numpy(), kw, goals, EVAL_SEED),
                                 None))
            out[arm][cname] = rows
            for r in rows:
                print(arm, cname, r, flush=True)
    return out


def _fmt(v: Any, kind: str) -> str:
    if v is None:
        return "-"
    if kind == "pct":
        return f"{100 * v:.1f} %"
    if kind == "mm":
        return f"{v:.4f}" if v < 0.1 else f"{v:.2f}"
    if kind == "s":
        return f"{v:.0f}"
    return f"{v / 1e6:.1f} M"


def report(res: dict[str, Any], goals: int, wall: float) -> str:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    lines = [
        "# Learning: the APG trainer vs the shipped PPO recipe vs fixed controllers",
        "",
        f"- machine: {machine_summary()}; shared (load average at the end {load}; the training runs' own load",
        "  averages are in their eval.json and below)",
        f"- date: {datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}; torch {torch.__version__}, 1 thread; "
        f"this benchmark ran {wall:.0f} s",
        "- command: `nice -n 5 .venv/bin/python benchmarks/bench_learning.py --out benchmarks/results/learning.md`",
        f"- {goals} held-out goals (seed {EVAL_SEED}), each from a uniformly random in-limit start, 100 control "
        "periods, deterministic policies; success = final distance after 100 periods",
        "- learned policies: runs/reach_apg (paper6r), runs/reach_apg_ur5 (both `algo: apg`, random starts, trained "
        "under delay/lag/noise randomization), runs/reach_apg_lmik, runs/reach_apg_lmik_ur5 (the same with the "
        "`lm_ik` observation feature: the goal's batched LM IK answer solved at reset, any DH arm; init: follow it), "
        "runs/reach_ppo (the shipped PPO recipe: home starts, closed-form feature + warm start), "
        "runs/reach_ppo_random (PPO on reach_apg_lmik's task: random starts, the lm_ik feature, trained under one "
        "period of delay + 0.1 deg noise, no warm start; trained by benchmarks/bench_apg_vs_ppo.py, whose "
        "results file apg_vs_ppo.md has its curve next to APG's), runs/reach_ppo_random_nofeature (the same without "
        "the lm_ik slices: reach_apg's task, apg_vs_ppo_nofeature.md)",
        "- fixed LM-IK-feature controller: action = the observation's lm_ik_step slice, i.e. move the joint targets "
        "straight to the goal's LM IK answer (solved once at reset from 6 warm starts, the in-limit answer nearest in "
        "travel time); no learning, no closed form",
        "- the delay is a transport delay of the joint *targets* (`ActuatorModel(delay_steps=1)`): controllers that "
        "integrate the measured error (DLS) oscillate under it; the closed-form controller sets targets from the "
        "commanded ones and the IK answer and is immune to it (the issue's 1.5 % for that controller came from "
        "another latency model)",
        "- reach_ppo was trained on a different task (home starts, closed-form feature): its row is not a same-task "
        "comparison of training time; reach_ppo_random's is (same task as reach_apg_lmik; see apg_vs_ppo.md)",
        "",
    ]
    for arm, conds in res.items():
        for cname, rows in conds.items():
            lines += [f"## {arm}, {cname}", "",
                      "| controller | final < 5 mm | final < 1 mm | median final distance (mm) | training wall (s) "
                      "| env steps | load avg while training |",
                      "|---|---|---|---|---|---|---|"]
            for r in rows:
                if "success_5mm" not in r:
                    lines.append(f"| {r['controller']} | - | - | - | - | - | - |")
                    continue
                la = r.get("train_load")
                lines.append(f"| {r['controller']} | {_fmt(r['success_5mm'], 'pct')} | {_fmt(r['success_1mm'], 'pct')} | "
                             f"{_fmt(r['median_mm'], 'mm')} | {_fmt(r['train_wall_s'], 's')} | {_fmt(r['env_steps'], 'M')} | "
                             f"{'-' if not la else ' '.join(f'{x:.1f}' for x in la)} |")
            learned = [r for r in rows if "success_5mm" in r and r["train_wall_s"] is not None]
            fixed = [r for r in rows if "success_5mm" in r and r["train_wall_s"] is None]
            if learned and fixed:
                best_l = max(learned, key=lambda r: r["success_1mm"])
                beat = [f["controller"] for f in fixed if f["success_1mm"] > best_l["success_1mm"]]
                lines += ["", (f"**A fixed controller beats every learned policy here** (within 1 mm): {', '.join(beat)}."
                               if beat else "No fixed controller beats the best learned policy here (within 1 mm).")]
                tie = [f for f in fixed if f["success_1mm"] == best_l["success_1mm"] and f["median_mm"] < best_l["median_mm"]]
                if not beat and tie:
                    lines.append("**At equal success, a fixed controller is more precise** (median final distance): "
                                 + ", ".join(f"{f['controller']} {_fmt(f['median_mm'], 'mm')} mm" for f in tie)
                                 + f" vs {best_l['controller']} {_fmt(best_l['median_mm'], 'mm')} mm.")
            lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--goals", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    res = bench(args.goals)
    text = report(res, args.goals, time.perf_counter() - t0)
    print(text)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
        (args.out.with_suffix(".json")).write_text(json.dumps(res, indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
