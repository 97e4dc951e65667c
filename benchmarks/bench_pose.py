"""Pose reach: the APG pose policies vs the fixed full-pose LM-IK-feature controller, side by side.

All in one process, on the same 1,000 held-out goal poses (``dhlearn.evaluate.EVAL_SEED``: the
tool poses of uniform in-limit configurations) from the same uniformly random in-limit starts,
under the ideal actuator and under one control period of transport delay plus 0.1 deg joint-angle
noise. Reported: within 5 mm and 2 deg, within 1 mm and 0.5 deg (after 100 control periods),
the median final distance and angle, and for the learned policies the training wall time, env
steps and load average recorded in their run's eval.json.

    .venv/bin/python benchmarks/bench_pose.py [--goals 1000] [--out benchmarks/results/pose.md]

Runs read: runs/pose_apg (paper6r), runs/pose_apg_ur5 (UR5; optional). A missing run is reported as missing.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dhlearn.actuator import ActuatorModel
from dhlearn.evaluate import EVAL_SEED, evaluate_model, evaluate_policy
from dhlearn.machine import machine_summary

ROOT = Path(__file__).resolve().parent.parent
CONDITIONS = {"ideal actuator": ActuatorModel(),
              "1 period delay + 0.1 deg noise": ActuatorModel(delay_steps=1, noise_std=math.radians(0.1))}
RUNS = {"paper6r": "pose_apg", "ur5": "pose_apg_ur5"}


def _row(name: str, rep: dict[str, Any], train: dict[str, Any] | None) -> dict[str, Any]:
    return {"controller": name, "pose_5mm_2deg": rep["success_final_rate"],
            "pose_1mm_0.5deg": rep["within_1mm_0.5deg_final_rate"],
            "median_mm": rep["final_distance_m"]["median"] * 1e3, "median_deg": rep["final_angle_deg"]["median"],
            "max_deg": rep["final_angle_deg"]["max"],
            "train_wall_s": None if train is None else train.get("train_wall_s"),
            "env_steps": None if train is None else train.get("timesteps"),
            "train_load": None if train is None else train.get("load_average")}


def bench(goals: int) -> dict[str, dict[str, list[dict[str, Any]]]]:
    from stable_baselines3 import PPO

    from dhlearn.reach.task import ReachTask
    from dhlearn.train import load_train_config

    out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for arm, run_name in RUNS.items():
        run = ROOT / "runs" / run_name
        out[arm] = {}
        for cname, act in CONDITIONS.items():
            rows = []
            if (run / "model.zip").exists():
                cfg = load_train_config(run / "config.yaml")
                model = PPO.load(run / "model.zip", device="cpu")
                kw = dict(cfg.env.task_kwargs(), start="random", actuator=act)
                rep = evaluate_model(model, kw, n_goals=goals, seed=EVAL_SEED)
                rows.append(_row(f"APG ({run_name})", rep, json.loads((run / "eval.json").read_text())))
            else:
                rows.append({"controller": f"{run_name} (missing: not trained)"})
            lm = {"robot": arm, "start": "random", "actuator": act, "ik_feature": False, "lm_ik": True, "pose": True}
            task = ReachTask(**lm)
            part = next(p for p in task.observation.layout if p["name"] == "lm_ik_step")
            follow = lambda o, s=part["start"], k=part["size"]: o[:, s:s + k]  # noqa: E731
            rows.append(_row("fixed full-pose LM-IK-feature controller (action = lm_ik_step slice)",
                             evaluate_policy(follow, lm, goals, EVAL_SEED), None))
            idle = lambda o: np.zeros((o.shape[0], task.n), np.float32)  # noqa: E731
            rows.append(_row("no motion (the start pose; a floor)", evaluate_policy(idle, lm, goals, EVAL_SEED), None))
            out[arm][cname] = rows
            for r in rows:
                print(arm, cname, r, flush=True)
    return out


def _pct(v: Any) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def _num(v: Any, digits: int = 3) -> str:
    """Significant digits: the medians span 1e-6 to 1e2."""
    return "-" if v is None else (f"{v:.{digits}g}" if v < 100 else f"{v:.0f}")


def _wall(v: Any) -> str:
    return "-" if v is None else f"{v:.0f}"


def _steps(v: Any) -> str:
    return "-" if v is None else f"{v / 1e6:.1f} M"


def report(res: dict[str, Any], goals: int, wall: float) -> str:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    lines = [
        "# Pose reach: APG vs the fixed full-pose LM-IK-feature controller",
        "",
        f"- machine: {machine_summary()}; shared by 6 engineers (load average at the end {load}; the training "
        "runs' own load averages are below)",
        f"- date: {datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}; torch {torch.__version__}, 1 thread; "
        f"this benchmark ran {wall:.0f} s",
        "- command: `.venv/bin/python benchmarks/bench_pose.py --out benchmarks/results/pose.md`",
        f"- {goals} held-out goal poses (seed {EVAL_SEED}: tool poses of uniform in-limit configurations), each from "
        "a uniformly random in-limit start, 100 control periods, deterministic policies; success is judged on the "
        "final pose: position within 5 mm and orientation (angle of R_goal R^T) within 2 deg, fine: 1 mm and 0.5 deg",
        "- fixed controller: action = the observation's lm_ik_step slice, i.e. move the joint targets straight to the "
        "goal pose's full-pose LM IK answer (solved once at reset, the in-limit answer nearest in travel time); no "
        "learning, no closed form; it is what `apg.init: lm_ik` starts the learned actor as",
        "",
    ]
    for arm, conds in res.items():
        for cname, rows in conds.items():
            lines += [f"## {arm}, {cname}", "",
                      "| controller | 5 mm & 2 deg | 1 mm & 0.5 deg | median distance (mm) | median angle (deg) "
                      "| max angle (deg) | training wall (s) | env steps | load avg while training |",
                      "|---|---|---|---|---|---|---|---|---|"]
            for r in rows:
                if "pose_5mm_2deg" not in r:
                    lines.append(f"| {r['controller']} | - | - | - | - | - | - | - | - |")
                    continue
                la = r.get("train_load")
                lines.append(f"| {r['controller']} | {_pct(r['pose_5mm_2deg'])} | {_pct(r['pose_1mm_0.5deg'])} | "
                             f"{_num(r['median_mm'])} | {_num(r['median_deg'])} | {_num(r['max_deg'])} | "
                             f"{_wall(r['train_wall_s'])} | {_steps(r['env_steps'])} | "
                             f"{'-' if not la else ' '.join(f'{x:.1f}' for x in la)} |")
            learned = [r for r in rows if "pose_5mm_2deg" in r and r["train_wall_s"] is not None]
            fixed = [r for r in rows if "pose_5mm_2deg" in r and r["train_wall_s"] is None]
            if learned:
                best = learned[0]
                beat = [f["controller"] for f in fixed if f["pose_1mm_0.5deg"] > best["pose_1mm_0.5deg"]]
                more_precise = [f for f in fixed if f["pose_1mm_0.5deg"] == best["pose_1mm_0.5deg"]
                                and (f["median_mm"], f["median_deg"]) < (best["median_mm"], best["median_deg"])]
                lines.append("")
                if beat:
                    lines.append(f"**A fixed controller beats the learned policy here** (1 mm & 0.5 deg): {', '.join(beat)}.")
                elif more_precise:
                    lines.append("**At equal success, the fixed controller is more precise** (median distance / angle): "
                                 + ", ".join(f"{f['controller']} {_num(f['median_mm'])} mm / {_num(f['median_deg'])} deg"
                                             for f in more_precise)
                                 + f" vs {best['controller']} {_num(best['median_mm'])} mm / {_num(best['median_deg'])} deg.")
                else:
                    lines.append("No fixed controller beats or out-precises the learned policy here.")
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
