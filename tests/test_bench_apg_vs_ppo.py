"""benchmarks/bench_apg_vs_ppo.py: the comparison's arithmetic on hand-made curves, and one tiny
end-to-end run (a few seconds of PPO and APG on the benchmark's task) into a temporary folder.

Budget: about 15 s on 2 shared cores (the tiny run; its trainings are 1 s each).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("bench_apg_vs_ppo", ROOT / "benchmarks" / "bench_apg_vs_ppo.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def _curve(points):
    return [{"wall_s": t, "timesteps": 1000 * t, "eval_success_final": s5, "eval_within_1mm": s1, "eval_median_final_distance_m": 0.01}
            for t, s5, s1 in points]


def test_first_reach_and_the_ratio_against_ppos_final_success():
    ppo = {"train_wall_s": 600.0, "curve": _curve([(0, 0.0, 0.0), (100, 0.5, 0.1), (300, 0.9, 0.4), (600, 0.85, 0.45)])}
    apg = {"curve": _curve([(0, 0.2, 0.1), (20, 0.86, 0.3), (40, 0.95, 0.44), (80, 0.99, 0.46)])}
    c = bench.compare(ppo, apg)
    # PPO's final is its LAST point (0.85), not its best (0.9): PPO first reached it at 300 s
    assert c["5mm"] == {"ppo_final": 0.85, "ppo_first_reach_s": 300, "apg_first_reach_s": 20,
                        "apg_first_reach_timesteps": 20_000, "apg_last_below_s": 0, "ratio_lower_bound": 0.0,
                        "ratio": 20 / 600}
    assert c["1mm"]["apg_first_reach_s"] == 80 and c["1mm"]["ratio"] == pytest.approx(80 / 600)
    never = bench.compare(ppo, {"curve": _curve([(0, 0.0, 0.0), (90, 0.8, 0.44)])})
    assert never["5mm"]["apg_first_reach_s"] is None and never["5mm"]["ratio"] is None
    assert bench.compare(ppo, apg)["1mm"]["apg_last_below_s"] == 40  # the crossing lies in (40, 80] s


def test_report_says_plainly_when_the_ratio_misses():
    run = {"label": "X", "train_wall_s": 600.0, "process_wall_s": 650.0, "timesteps": 1e6, "load_before": [1, 2, 3],
           "load_after": [1, 2, 3], "final_eval": {"success_5mm": 0.9, "success_1mm": 0.5, "median_mm": 0.8},
           "curve": _curve([(0, 0.0, 0.0), (600, 0.9, 0.5)])}
    slow = dict(run, label="APG slow", curve=_curve([(0, 0.0, 0.0), (120, 0.9, 0.5)]))
    fast = dict(run, label="APG fast", curve=_curve([(0, 0.95, 0.6)]))
    for r in (slow, fast):
        r["vs_ppo"] = bench.compare(run, r)
    res = {"date": "d", "wall_s": 1.0, "torch_threads": 1, "command": "c", "nice": 0, "curve_every_s": 20,
           "curve_goals": 10, "variants": {"lmik": {"title": "T", "runs": [run, slow, fast], "png": "p.png"}}}
    text = bench.report(res)
    assert "**APG slow: the ratio is not <= 0.1**" in text and "APG fast: the ratio" not in text
    assert "APG fast: its curve is at PPO's final success at 0 s" in text  # an initialisation, not learning


def test_tiny_run_end_to_end(tmp_path):
    """Both trainers on the same task and the same curve goals; wall times exclude the evaluations;
    the .md/.json/.png are written and the saved PPO run reloads with the benchmark's task."""
    from dhlearn.policy.export import load_run

    out = tmp_path / "res" / "apg_vs_ppo.md"
    assert bench.main(["--ppo-wall", "1", "--apg-wall", "1", "--curve-every", "0.5", "--curve-goals", "8",
                       "--final-goals", "8", "--no-random-init", "--out", str(out), "--work", str(tmp_path / "w"),
                       "--save-ppo", str(tmp_path / "runs")]) == 0
    res = json.loads(out.with_suffix(".json").read_text())
    ppo, apg = res["variants"]["lmik"]["runs"]
    assert ppo["algo"] == "ppo" and apg["algo"] == "apg"
    for r in (ppo, apg):
        assert 1.0 <= r["train_wall_s"] < r["process_wall_s"] and r["curve_eval_wall_s"] > 0
        assert r["curve"][0]["wall_s"] < 0.5 and len(r["load_before"]) == 3
    assert set(apg["vs_ppo"]) == {"5mm", "1mm"}
    assert out.with_suffix(".png").stat().st_size > 0 and "## With the lm_ik feature" in out.read_text()
    loaded = load_run(tmp_path / "runs" / "reach_ppo_random")
    assert loaded["task"].lm_ik and loaded["task"].start == "random" and not loaded["task"].ik_feature
    assert loaded["task"].actuator.delay_steps == 1 and not (tmp_path / "runs" / "reach_ppo_random" / "tb").exists()
