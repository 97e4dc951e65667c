"""``dhlearn eval --onnx DIR``: an exported policy evaluated through ONNX Runtime on the held-out goals.

The reference is the torch evaluation of the same run (``dhlearn.evaluate.evaluate_model``: SB3's
``predict`` on the env's observation) on the same goals and task. The two differ only by the
float32 graph and, for an lm_ik policy, by the goal-time solve (the host's ``goal_inputs`` seeds
LM with policy.json's ``rng_seed``, the evaluation with the goal seed), so the success rates agree
within the tolerances below, not bit for bit. Exports are the session's (tests/conftest.py).
"""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from dhlearn.actuator import ActuatorModel
from dhlearn.evaluate import evaluate_model, evaluate_onnx
from dhlearn.policy.export import load_run
from policy_helpers import EXPORT_CHECK_STATES, LM_IK_EXPORT_CHECK_STATES, SHIPPED_RUNS

# fraction of goals: success within 5 mm (at some step, and at the last step), ONNX vs torch
TOL_SUCCESS_RATE = 0.02
# fraction of goals within 1 mm at the last step: the PPO policy dithers around 1 mm from many
# goals, where float32 rounding in the graph tips some either way (measured: 2.5 points of 200)
TOL_1MM_RATE = 0.05
N_GOALS = {"reach_apg_lmik": 50, "reach_ppo": 200}  # the lm_ik run's goals each cost an LM solve
CHECK_STATES = {"reach_apg_lmik": LM_IK_EXPORT_CHECK_STATES, "reach_ppo": EXPORT_CHECK_STATES}  # as the other users ask


@pytest.mark.parametrize("run_name", sorted(N_GOALS))
def test_onnx_evaluation_matches_the_torch_evaluation(run_name, shipped_exports):
    onnx_path = shipped_exports(run_name, CHECK_STATES[run_name])
    loaded = load_run(SHIPPED_RUNS / run_name)
    kw = dict(loaded["task_kwargs"], start="random")
    ref = evaluate_model(loaded["model"], kw, n_goals=N_GOALS[run_name])
    got = evaluate_onnx(onnx_path, kw, n_goals=N_GOALS[run_name])
    assert got["n_goals"] == ref["n_goals"] and got["goal_seed"] == ref["goal_seed"] and got["task"] == ref["task"]
    for key, tol in (("success_rate", TOL_SUCCESS_RATE), ("success_final_rate", TOL_SUCCESS_RATE),
                     ("within_1mm_final_rate", TOL_1MM_RATE)):
        assert abs(got[key] - ref[key]) <= tol, f"{key}: ONNX {got[key]} vs torch {ref[key]}"
    assert ref["success_rate"] >= 0.95  # a policy that reaches: agreement on a failing one would say little


def test_eval_cli_onnx(shipped_exports, capsys, tmp_path):
    from dhlearn.cli import main

    onnx_path = shipped_exports("reach_apg_lmik", LM_IK_EXPORT_CHECK_STATES)
    assert main(["eval", "--onnx", str(onnx_path.parent), "--goals", "20", "--start", "random",
                 "--delay", "1", "--noise-deg", "0.1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["runtime"] == "onnxruntime" and rep["policy"] == str(onnx_path) and rep["run"] == "reach_apg_lmik"
    assert "delay" in rep["actuator"]
    # the same numbers as the library call on the same task: the CLI adds nothing of its own
    loaded = load_run(SHIPPED_RUNS / "reach_apg_lmik")
    base = loaded["task_kwargs"].get("actuator") or ActuatorModel()
    kw = dict(loaded["task_kwargs"], start="random",
              actuator=dataclasses.replace(base, delay_steps=1, noise_std=math.radians(0.1)))
    lib = evaluate_onnx(onnx_path, kw, n_goals=20)
    for key in ("success_rate", "within_1mm_final_rate", "final_distance_m"):
        assert rep[key] == lib[key]
    # a run whose config is not the exported one: refused by name, nothing evaluated
    assert main(["eval", str(SHIPPED_RUNS / "reach_ppo"), "--onnx", str(onnx_path.parent)]) == 1
    err = capsys.readouterr().err.strip()
    assert "reach_ppo/config.yaml is not the config" in err and "run.config_sha256" in err and "\n" not in err
    assert main(["eval", "--onnx", str(tmp_path)]) == 1
    assert "policy.onnx not found" in capsys.readouterr().err
