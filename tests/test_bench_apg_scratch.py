"""benchmarks/bench_apg_scratch.py and its recipe (configs/train/reach_apg_lmik_scratch.yaml): the recipe
is PPO's task from a random actor; the PPO record is read and checked; one tiny end-to-end run against a
hand-made PPO record writes the .md/.json/.png and judges the ratio from the curves.

Budget: about 10 s on 2 shared cores (the tiny run trains 1 s).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("bench_apg_scratch", ROOT / "benchmarks" / "bench_apg_scratch.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_recipe_is_ppos_task_from_a_random_actor():
    from dhlearn.train import load_train_config

    cfg = load_train_config(bench.RECIPE)
    assert cfg.algo == "apg" and cfg.apg.init == "random" and cfg.apg.warm_start_iterations == 0
    assert cfg.loss.ik_guidance == 0.0  # no teacher
    ppo_text = (ROOT / "configs" / "train" / "reach_ppo_random.yaml").read_text()
    assert bench.same_task(cfg, ppo_text) == []
    # a different actuator is a different task, and is named
    other = ppo_text.replace("actuator: {delay_steps: 1, noise_std_deg: 0.1}", "actuator: {delay_steps: 0}")
    assert other != ppo_text
    diff = bench.same_task(cfg, other)
    assert len(diff) == 1 and diff[0].startswith("actuator:")


def test_load_ppo_names_the_file_when_it_holds_no_ppo_run(tmp_path):
    bad = tmp_path / "x.json"
    bad.write_text(json.dumps({"variants": {}}))
    with pytest.raises(ValueError, match="x.json"):
        bench.load_ppo(bad)
    assert bench.main(["--ppo-json", str(bad)]) == 1


def _ppo_record(final5: float, final1: float, wall: float = 600.0) -> dict:
    curve = [{"wall_s": 0.0, "timesteps": 0, "eval_success_final": 0.0, "eval_within_1mm": 0.0,
              "eval_median_final_distance_m": 0.5},
             {"wall_s": wall, "timesteps": 10**6, "eval_success_final": final5, "eval_within_1mm": final1,
              "eval_median_final_distance_m": 0.015}]
    run = {"name": "reach_ppo_random", "algo": "ppo", "run": "/nonexistent/reach_ppo_random", "curve": curve,
           "train_wall_s": wall, "timesteps": 10**6, "load_before": [1.0, 1.0, 1.0], "load_after": [1.0, 1.0, 1.0],
           "final_eval": {"success_5mm": final5, "success_1mm": final1, "median_mm": 15.0}}
    return {"variants": {"lmik": {"runs": [run]}}, "curve_goals": 8, "date": "hand-made"}


@pytest.mark.parametrize("final5, final1, wall, met", [(0.0, 0.0, 600.0, True), (1.01, 1.01, 600.0, False)])
def test_tiny_run_end_to_end(tmp_path, final5, final1, wall, met):
    """A PPO final of 0 is reached at the first point, before any update (met); one above 100 % never (not met, said plainly)."""
    src = tmp_path / "ppo.json"
    src.write_text(json.dumps(_ppo_record(final5, final1, wall)))
    out = tmp_path / "res" / "apg_scratch.md"
    assert bench.main(["--ppo-json", str(src), "--wall", "1", "--curve-every", "0.5", "--final-goals", "8",
                       "--out", str(out), "--work", str(tmp_path / "w")]) == 0
    text = out.read_text()
    res = json.loads(out.with_suffix(".json").read_text())
    apg = res["apg"]
    assert 1.0 <= apg["train_wall_s"] < apg["process_wall_s"] and len(apg["curve"]) >= 2
    assert set(apg["vs_ppo"]) == {"5mm", "1mm"} and out.with_suffix(".png").stat().st_size > 0
    assert "PPO was not re-run in this process" in text
    if met:
        assert apg["vs_ppo"]["5mm"]["ratio"] < 1e-3 and "The figure is met by this run" in text
    else:
        assert apg["vs_ppo"]["5mm"]["ratio"] is None and "The figure is not met by this run" in text


def test_run_ppo_trains_ppo_in_the_same_process(tmp_path):
    """--run-ppo: PPO (bench_apg_vs_ppo.py's settings) trains first in this process and is the reference."""
    src = tmp_path / "ppo.json"
    src.write_text(json.dumps(_ppo_record(1.01, 1.01)))  # unreachable: it must NOT be the reference
    out = tmp_path / "apg_scratch.md"
    assert bench.main(["--ppo-json", str(src), "--run-ppo", "--ppo-wall", "1", "--ppo-curve-every", "0.5",
                       "--wall", "1", "--curve-every", "0.5", "--final-goals", "8", "--out", str(out),
                       "--work", str(tmp_path / "w")]) == 0
    res = json.loads(out.with_suffix(".json").read_text())
    assert res["ppo"]["algo"] == "ppo" and 1.0 <= res["ppo"]["train_wall_s"] < 5.0
    assert res["apg"]["vs_ppo"]["5mm"]["ppo_final"] == res["ppo"]["curve"][-1]["eval_success_final"] <= 1.0
    assert "PPO re-run in this process" in out.read_text()
