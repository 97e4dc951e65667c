"""The ``lm_ik`` observation feature: batched LM IK of the goal at reset, for any DH arm.

References: the arm's own FK (the answer must place the tool point on the goal), its joint
limits, and the definition of the slices (``clip((q_ik - q_target) / step)``)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
import yaml

from dhlearn.actuator import ActuatorModel
from dhlearn.config import ConfigError
from dhlearn.evaluate import evaluate_policy
from dhlearn.learn.config import RandomizeConfig, parse_apg_config
from dhlearn.learn.rollout import DiffReach
from dhlearn.reach.goal_ik import GOAL_IK_TOL, solve_goal_ik
from dhlearn.reach.observation import IK_FINE, obs_dim
from dhlearn.reach.task import ReachTask

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "train" / "smoke_apg.yaml"
POS_TOL = 10 * GOAL_IK_TOL  # m: FK of the answer vs the goal (the polish step lands far below the solver's tolerance)
LIMIT_TOL = 1e-12  # rad
TRAVEL_TOL = 1e-9  # s: a start that already solves the goal is its own nearest answer


def _draw(task: ReachTask, k: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    lo, hi = task.lower.double(), task.upper.double()
    q_goal = lo + torch.rand((k, task.n), generator=g, dtype=torch.float64) * (hi - lo)
    q_start = lo + torch.rand((k, task.n), generator=g, dtype=torch.float64) * (hi - lo)
    return q_goal, q_start


@pytest.mark.parametrize("robot", ["paper6r", "ur5"])
def test_the_answer_is_an_in_limit_solution_of_the_goal(robot):
    task = ReachTask(robot, dtype=torch.float64, lm_ik=True, ik_feature=False)
    q_goal, q_start = _draw(task, 200, 5)
    goal = task.robot.fk_position(q_goal)
    ans = task.solve_ik(goal, q_start, torch.Generator().manual_seed(0))
    assert ans.shape == (200, task.n + 1)
    q_ik, ok = ans[:, :task.n], ans[:, task.n]
    assert bool((ok == 1.0).all()), f"LM found no answer for {int((ok == 0).sum())} reachable goals"
    err = (task.robot.fk_position(q_ik) - goal).norm(dim=-1)
    assert float(err.max()) < POS_TOL
    assert bool(((q_ik >= task.lower - LIMIT_TOL) & (q_ik <= task.upper + LIMIT_TOL)).all())


def test_a_start_on_a_solution_is_its_own_nearest_answer():
    task = ReachTask("ur5", dtype=torch.float64, lm_ik=True, ik_feature=False)
    q_goal, _ = _draw(task, 64, 6)
    ans = solve_goal_ik(task.robot, task.robot.fk_position(q_goal), q_goal)
    travel = ((ans[:, :task.n] - q_goal).abs() / task.v_max).amax(-1)
    assert float(travel.max()) < TRAVEL_TOL


def test_the_slices_are_the_clipped_target_change_and_zero_without_an_answer():
    task = ReachTask("ur5", dtype=torch.float64, lm_ik=True, ik_feature=False)
    n = task.n
    assert task.obs_dim == obs_dim(n) + 2 * n + 1
    q_goal, q = _draw(task, 32, 7)
    goal = task.robot.fk_position(q_goal)
    ans = task.solve_ik(goal, q)
    ans[:4, n] = 0.0  # as if LM had failed on these goals
    obs = task.observe(q, q.clone(), goal, ans)
    lay = {p["name"]: p for p in task.observation.layout}

    def part(name):
        return obs[:, lay[name]["start"]:lay[name]["start"] + lay[name]["size"]]

    step = task.action_map.step
    delta = (ans[:, :n] - q) / step * ans[:, n:]
    assert torch.equal(part("lm_ik_step"), delta.clamp(-1, 1))
    assert torch.equal(part("lm_ik_fine"), (delta / IK_FINE).clamp(-1, 1))
    assert torch.equal(part("lm_ik_valid")[:, 0], ans[:, n])
    assert bool((part("lm_ik_step")[:4] == 0).all())
    with pytest.raises(ValueError, match="q_ik"):
        task.observe(q, q, goal)


def test_following_the_slices_reaches_every_goal_under_delay_and_noise():
    """The fixed controller 'action = lm_ik_step' on UR5 (no closed form) from random starts."""
    kw = dict(robot="ur5", start="random", terminate_on_success=False, ik_feature=False, lm_ik=True,
              actuator=ActuatorModel(1, 0.0, None, math.radians(0.1)))
    lay = {p["name"]: p for p in ReachTask(**kw).observation.layout}["lm_ik_step"]
    sl = slice(lay["start"], lay["start"] + lay["size"])
    ev = evaluate_policy(lambda o: o[:, sl], kw, 48, seed=11)
    assert ev["within_1mm_final_rate"] == 1.0


def test_rollout_carries_the_answer():
    task = ReachTask("ur5", start="random", lm_ik=True, ik_feature=False)
    env = DiffReach(task, 8, RandomizeConfig(dh_length_m=0.0005, dh_angle_deg=0.05), torch.Generator().manual_seed(2))
    obs = env.observe()  # per-arm DH with the LM feature (the closed-form one refuses it)
    assert obs.shape == (8, task.obs_dim)
    assert bool((env.lm_q_ik[:, -1] == 1).all())


def test_lm_ik_init_makes_the_actor_follow_the_slice_and_needs_the_feature():
    from dhlearn.learn.apg import actor_forward, init_as_dls, make_model

    data = yaml.safe_load(SMOKE.read_text())
    data["env"] = {**data["env"], "lm_ik": True}
    data["policy"] = {"net_arch": [16, 16], "activation": "relu"}
    data["apg"] = {**data["apg"], "init": "lm_ik"}
    cfg = parse_apg_config(data, "r.yaml")
    task = ReachTask(**cfg.env.task_kwargs())
    model = make_model(cfg)
    init_as_dls(model.policy, task, "lm_ik_step")
    q_goal, q = _draw(task, 64, 8)
    q, goal = q.float(), task.robot.fk_position(q_goal.float())
    obs = task.observe(q, q.clone(), goal, task.solve_ik(goal, q))
    lay = next(p for p in task.observation.layout if p["name"] == "lm_ik_step")
    with torch.no_grad():
        a = actor_forward(model.policy, obs)
    assert torch.equal(a, obs[:, lay["start"]:lay["start"] + lay["size"]])
    data["env"]["lm_ik"] = False
    with pytest.raises(ConfigError, match="apg.init"):
        parse_apg_config(data, "r.yaml")


def test_c_export_of_a_shipped_lm_ik_run_is_a_one_line_error(tmp_path, capsys):
    """The MCU cannot solve the goal's IK: --target c refuses before writing anything
    (the ONNX export itself: tests/test_lm_ik_deploy.py)."""
    from dhlearn.cli import main

    assert main(["export", str(ROOT / "runs" / "reach_apg_lmik"), "--out", str(tmp_path / "out"), "--target", "c"]) == 1
    err = capsys.readouterr().err.strip()
    assert "LM IK" in err and "host mode" in err and "\n" not in err
    assert not any(tmp_path.iterdir())  # nothing written
