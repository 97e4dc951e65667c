"""Pose reach (dhlearn.reach.pose, ReachTask(pose=True), ReachPose-v0, the pose APG run).

References: SciPy's ``Rotation`` (float64) for the orientation error, ``2 sin(theta / 2)`` for the
chordal angle, the arm's own FK for the full-pose ``lm_ik`` answer, the env's own step bit for bit
for the differentiable rollout, central differences (float64) for its orientation gradient, and
Gymnasium's ``check_env``. Budget: about 15 s.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from scipy.spatial.transform import Rotation

from dhlearn.actuator import ActuatorModel
from dhlearn.config import ConfigError
from dhlearn.evaluate import evaluate_policy
from dhlearn.learn.config import parse_apg_config
from dhlearn.learn.rollout import DiffReach
from dhlearn.reach.goal_ik_pose import GOAL_IK_ROT_TOL
from dhlearn.reach.goal_ik import GOAL_IK_TOL
from dhlearn.reach.observation import IK_FINE, obs_dim
from dhlearn.reach.pose import (ANGLE_THRESHOLD, POSE_REWARD_TERMS, ROT_ERROR_SCALE, chordal_angle, geodesic_angle,
                                goal_from_xyz_rpy, pack_goal, rotation_error)
from dhlearn.reach.task import REWARD_TERMS, ReachTask
from dhlearn.rotations import rpy_to_matrix
from test_apg import FD_RTOL, rollout_gradient_and_differences  # tests/ is on sys.path

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ROOT / "configs" / "train" / "pose_apg.yaml"
SHIPPED = ROOT / "runs" / "pose_apg"
ANGLE_TOL = 1e-9  # rad: float64 rotation error vs SciPy
POS_TOL = 10 * GOAL_IK_TOL  # m: FK of the pose answer vs the goal position
ROT_TOL = 10 * GOAL_IK_ROT_TOL  # rad: FK of the pose answer vs the goal orientation
LIMIT_TOL = 1e-12  # rad
REWARD_TOL = 1e-6  # float32 sums of the reward terms
SHIPPED_MIN = 0.99  # the figure: within 5 mm and 2 deg from random starts


def _rotations(k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of rotations: random, tiny offsets (1e-9..1e-3 rad) and near-pi offsets."""
    a = Rotation.random(3 * k, random_state=seed)
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(3 * k, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.concatenate((rng.uniform(0, np.pi, k), 10.0 ** rng.uniform(-9, -3, k), np.pi - 10.0 ** rng.uniform(-6, -2, k)))
    b = Rotation.from_rotvec(axis * ang[:, None]) * a  # b = offset * a: R_b R_a^T is the offset
    return b.as_matrix(), a.as_matrix()


def test_orientation_error_matches_scipy_at_random_tiny_and_near_pi_angles():
    Rg, R = _rotations(200, 0)
    w, theta = rotation_error(torch.from_numpy(Rg), torch.from_numpy(R))
    ref = Rotation.from_matrix(Rg @ np.transpose(R, (0, 2, 1)))
    assert np.max(np.abs(theta.numpy() - ref.magnitude())) < ANGLE_TOL
    # the vector: exact away from pi (its axis is ill conditioned within ~1e-6 rad of pi)
    far = ref.magnitude() < np.pi - 1e-3
    assert np.max(np.abs(w.numpy()[far] - ref.as_rotvec()[far])) < ANGLE_TOL
    assert torch.equal(geodesic_angle(torch.from_numpy(Rg), torch.from_numpy(R)), theta)
    chord = chordal_angle(torch.from_numpy(Rg), torch.from_numpy(R)).numpy()
    assert np.max(np.abs(chord - 2 * np.sin(ref.magnitude() / 2))) < ANGLE_TOL


@pytest.mark.parametrize("robot", ["paper6r", "ur5"])
def test_the_pose_lm_ik_answer_puts_the_tool_on_the_goal_pose_within_the_limits(robot):
    task = ReachTask(robot, dtype=torch.float64, lm_ik=True, ik_feature=False, pose=True, start="random")
    g = torch.Generator().manual_seed(3)
    q, _, goal = task.reset_from_uniform(torch.rand((64, task.n_draw), generator=g, dtype=torch.float64))
    ans = task.solve_ik(goal, q, torch.Generator().manual_seed(0))
    assert ans.shape == (64, task.n + 1)
    q_ik, ok = ans[:, :task.n], ans[:, task.n]
    assert bool((ok == 1.0).all()), f"LM found no pose answer for {int((ok == 0).sum())} reachable goal poses"
    T = task.robot.fk(q_ik)
    assert float((T[:, :3, 3] - goal[:, :3]).norm(dim=-1).max()) < POS_TOL
    ref = Rotation.from_matrix(goal[:, 3:].reshape(-1, 3, 3).numpy() @ np.transpose(T[:, :3, :3].numpy(), (0, 2, 1)))
    assert float(ref.magnitude().max()) < ROT_TOL
    assert bool(((q_ik >= task.lower - LIMIT_TOL) & (q_ik <= task.upper + LIMIT_TOL)).all())


def test_the_pose_observation_slices_are_their_definitions():
    task = ReachTask("ur5", dtype=torch.float64, lm_ik=True, ik_feature=False, pose=True, start="random")
    n = task.n
    assert task.obs_dim == obs_dim(n) + 13 + 2 * n + 1
    g = torch.Generator().manual_seed(4)
    q, qt, goal = task.reset_from_uniform(torch.rand((32, task.n_draw), generator=g, dtype=torch.float64))
    ans = task.solve_ik(goal, q)
    ans[:3, n] = 0.0  # as if LM had failed on these goals
    obs = task.observe(q, qt, goal, ans)
    lay = {p["name"]: p for p in task.observation.layout}

    def part(name):
        return obs[:, lay[name]["start"]:lay[name]["start"] + lay[name]["size"]].numpy()

    T = task.robot.fk(q).numpy()
    Rg = goal[:, 3:].reshape(-1, 3, 3).numpy()
    ref = Rotation.from_matrix(Rg @ np.transpose(T[:, :3, :3], (0, 2, 1)))
    far = ref.magnitude() < np.pi - 1e-3
    assert np.max(np.abs(part("rot_error")[far] * np.pi - ref.as_rotvec()[far])) < ANGLE_TOL
    assert np.max(np.abs(part("rot_error_fine") - np.clip(part("rot_error") * np.pi / ROT_ERROR_SCALE, -1, 1))) < ANGLE_TOL
    assert np.max(np.abs(part("log_angle")[:, 0] - np.log10(ref.magnitude() + 1e-4) / 4)) < ANGLE_TOL
    assert np.array_equal(part("goal_rot"), np.concatenate((Rg[:, :, 0], Rg[:, :, 1]), 1))
    assert np.max(np.abs(part("goal") * task.observation.reach - goal[:, :3].numpy())) < 1e-15
    assert np.max(np.abs(part("error") * task.observation.reach - (goal[:, :3].numpy() - T[:, :3, 3]))) < 1e-12
    delta = ((ans[:, :n] - qt) / task.action_map.step * ans[:, n:]).numpy()
    assert np.array_equal(part("lm_ik_step"), np.clip(delta, -1, 1))
    assert np.array_equal(part("lm_ik_fine"), np.clip(delta / IK_FINE, -1, 1))
    assert (part("lm_ik_step")[:3] == 0).all()


def test_pose_success_needs_both_and_the_terms_sum_to_the_reward():
    task = ReachTask(ik_feature=False, pose=True, start="random")
    k = 4
    q = task.home.expand(k, task.n).clone()
    T = task.robot.fk(q)
    # goals: the pose itself; 4 mm off; 3 deg off; 4 mm and 1.5 deg off
    off = torch.tensor([[0, 0, 0, 0], [0.004, 0, 0, 0], [0, 0, 0, 3], [0.004, 0, 0, 1.5]], dtype=torch.float64)
    Rz = torch.from_numpy(Rotation.from_rotvec(np.radians(off[:, 3:].numpy()) * [[0, 0, 1]]).as_matrix())
    goal = pack_goal(T[:, :3, 3] + off[:, :3].float(), (Rz.float() @ T[:, :3, :3]))
    res = task.step(q, q.clone(), goal, torch.zeros(k, task.n))
    assert res.success.tolist() == [True, True, False, True]
    assert np.allclose(np.degrees(res.angle.numpy()), [0, 0, 3, 1.5], atol=1e-3)
    assert set(res.terms) == set(REWARD_TERMS + POSE_REWARD_TERMS)
    total = sum(res.terms.values())
    assert float((total - res.reward).abs().max()) < REWARD_TOL
    assert res.terms["reward_success"].tolist() == [1.0, 1.0, 0.0, 1.0]


def _net(obs_dim: int, n: int, scale: float) -> torch.nn.Module:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(obs_dim, 32), torch.nn.Tanh(), torch.nn.Linear(32, n))
    with torch.no_grad():
        net[-1].weight.mul_(scale)
    return net


@pytest.mark.parametrize("actuator", [None, ActuatorModel(delay_steps=1, lag_tau=0.03, noise_std=0.002)])
def test_pose_surrogate_rollout_is_the_env_bit_for_bit(actuator):
    task = ReachTask(start="random", ik_feature=False, lm_ik=True, pose=True, actuator=actuator)
    net = _net(task.obs_dim, task.n, 8.0)  # large outputs: the clips bind
    B = 32
    env = DiffReach(task, B, None, torch.Generator().manual_seed(1), straight_through=True)
    q, qt, goal, q_ik = env.state.q.clone(), env.q_target.clone(), env.goal.clone(), env.lm_q_ik.clone()
    assert goal.shape == (B, 12)
    act_state = task.actuator_state(q, qt)
    g = torch.Generator().manual_seed(2)
    q_obs = q
    for _ in range(10):
        noise = torch.randn((B, 6), generator=g) if task.actuator.noise_std > 0 else None
        obs_ref = task.observe(q_obs, qt, goal, q_ik)
        out = env.step(net, noise=noise)
        with torch.no_grad():
            res = task.step(q, qt, goal, net(out.obs), act_state=act_state, noise=noise, q_ik=q_ik)
        assert torch.equal(out.obs.detach(), obs_ref)
        assert torch.equal(env.q_target.detach(), res.q_target)
        assert torch.equal(env.state.q.detach(), res.q)
        assert float((out.distance.detach() - res.distance).abs().max()) < 1e-6
        # the rollout's angle is the chordal 2 sin(theta / 2) of the env's geodesic theta
        assert float((out.angle.detach() - 2 * torch.sin(res.angle / 2)).abs().max()) < 1e-5
        q, qt, act_state, q_obs = res.q, res.q_target, res.act_state, res.q_measured
    grads = torch.autograd.grad(out.angle.sum(), list(net.parameters()), allow_unused=True)
    assert sum(float(x.abs().sum()) for x in grads if x is not None) > 0  # straight-through: a gradient


def test_pose_rollout_orientation_gradient_matches_finite_differences():
    task = ReachTask(start="random", ik_feature=False, dtype=torch.float64, pose=True,
                     actuator=ActuatorModel(delay_steps=1, lag_tau=0.04))
    g, fd = rollout_gradient_and_differences(task, lambda out: out.angle)
    assert torch.allclose(g, fd, rtol=FD_RTOL, atol=1e-9)


def _lm_follower(task: ReachTask):
    """The fixed controller 'follow the lm_ik_step slice' (what init: lm_ik starts the actor as)."""
    part = next(p for p in task.observation.layout if p["name"] == "lm_ik_step")
    return lambda obs: obs[:, part["start"]:part["start"] + part["size"]]


def test_evaluation_reports_the_pose_figures():
    kw = {"start": "random", "ik_feature": False, "lm_ik": True, "pose": True}
    task = ReachTask(**kw)
    follow = evaluate_policy(_lm_follower(task), kw, n_goals=32)
    idle = evaluate_policy(lambda obs: np.zeros((obs.shape[0], 6), np.float32), kw, n_goals=32)
    for rep in (follow, idle):
        assert rep["angle_threshold_deg"] == pytest.approx(2.0)
        assert rep["within_1mm_0.5deg_final_rate"] <= rep["success_final_rate"] <= rep["angle_success_final_rate"]
        assert rep["success_final_rate"] <= rep["within_1cm_final_rate"]
    assert follow["success_final_rate"] == 1.0 and follow["final_angle_deg"]["max"] < 0.5
    assert idle["success_final_rate"] < 0.1 and idle["final_angle_deg"]["median"] > 10
    # a position task's report is unchanged: no pose keys
    assert "final_angle_deg" not in evaluate_policy(lambda o: np.zeros((o.shape[0], 6), np.float32),
                                                    {"start": "random", "ik_feature": False}, n_goals=4)


def test_reach_pose_v0_is_registered_and_passes_check_env():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    import envs
    from envs.reach_pose import ReachPoseEnv

    env = gym.make(envs.REACH_POSE_ID)
    assert isinstance(env.unwrapped, ReachPoseEnv) and env.spec.max_episode_steps == envs.MAX_EPISODE_STEPS
    assert env.observation_space.shape == (63,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (6,) and env.action_space.dtype == np.float32
    assert gym.make(envs.REACH_POSE_ID, lm_ik=False).observation_space.shape == (50,)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(ReachPoseEnv(render_mode="rgb_array"), skip_render_check=False)
    o1, i1 = env.reset(seed=7)
    o2, _ = env.reset(seed=7)
    assert np.array_equal(o1, o2) and o1.dtype == np.float32 and {"distance", "angle", "is_success"} <= set(i1)
    _, r, _, _, info = env.step(env.action_space.sample())
    assert set(env.unwrapped.reward_terms) <= set(info) and abs(sum(info[k] for k in env.unwrapped.reward_terms) - r) < REWARD_TOL


def test_reach_pose_takes_a_goal_xyz_rpy_and_refuses_bad_ones():
    from envs.reach_pose import ReachPoseEnv

    env = ReachPoseEnv()
    xyz, rpy = [0.3, 0.1, -0.2], [0.1, 1.2, -0.4]
    env.reset(seed=0, options={"goal": xyz, "rpy": rpy})
    T = env.goal_pose
    assert np.allclose(T[:3, 3], xyz, atol=1e-7) and np.allclose(T[:3, :3], rpy_to_matrix(rpy), atol=1e-7)
    assert torch.equal(goal_from_xyz_rpy(xyz, rpy, torch.float32), env.unwrapped._goal)
    # the lm_ik answer was solved for that goal, not the sampled one
    q_ik = env._q_ik[0, :6].double()
    if float(env._q_ik[0, 6]) == 1.0:
        Tq = env.task.robot.fk(q_ik.float().unsqueeze(0))[0].double().numpy()
        assert np.allclose(Tq[:3, 3], xyz, atol=1e-5)
    with pytest.raises(ValueError, match="rpy"):
        env.reset(options={"goal": xyz})
    with pytest.raises(ValueError, match="finite"):
        env.reset(options={"goal": xyz, "rpy": [0, float("nan"), 0]})
    with pytest.raises(ValueError, match="outside the workspace"):
        env.reset(options={"goal": [2.0, 0, 0], "rpy": [0, 0, 0]})
    with pytest.raises(ValueError, match="pose=False"):
        ReachPoseEnv(pose=False)


def test_pose_recipe_fields_are_checked():
    data = yaml.safe_load(RECIPE.read_text())
    cfg = parse_apg_config(data, str(RECIPE))
    assert cfg.env.pose and cfg.env.task_kwargs()["angle_threshold"] == pytest.approx(ANGLE_THRESHOLD)
    bad = dict(data, env={**data["env"], "pose": False})
    with pytest.raises(ConfigError) as err:
        parse_apg_config(bad, "r.yaml")
    assert err.value.field == "loss.angle"
    bad = dict(data, env={**data["env"], "angle_threshold_deg": 0})
    with pytest.raises(ConfigError) as err:
        parse_apg_config(bad, "r.yaml")
    assert err.value.field == "env.angle_threshold_deg"


def test_the_shipped_pose_policy_reaches_the_figure_and_eval_reports_it(capsys):
    from dhlearn.cli import main

    assert (SHIPPED / "model.zip").exists(), f"no shipped pose policy at {SHIPPED}: dhlearn train {RECIPE}"
    rep = json.loads((SHIPPED / "eval.json").read_text())
    assert rep["task"]["pose"] is True and rep["n_goals"] == 1000 and rep["task"]["start"] == "random"
    assert rep["success_final_rate"] >= SHIPPED_MIN and rep["train_wall_s"] <= 600
    for name in ("config.yaml", "curve.json", "learning_curve.png"):
        assert (SHIPPED / name).is_file()
    # re-evaluated here on 100 of the held-out goals, home and random starts, under the run's actuator
    assert main(["eval", str(SHIPPED), "--goals", "100", "--start", "both", "--json"]) == 0
    both = json.loads(capsys.readouterr().out)["by_start"]
    for start in ("home", "random"):
        assert both[start]["success_final_rate"] >= SHIPPED_MIN, start
        assert "within_1mm_0.5deg_final_rate" in both[start] and "final_angle_deg" in both[start]
    assert main(["eval", str(SHIPPED), "--goals", "20"]) == 0
    out = capsys.readouterr().out
    assert "2 deg" in out and "0.5 deg" in out


def test_the_batched_vec_env_runs_the_pose_task():
    from dhlearn.reach.vec_env import ReachVecEnv

    venv = ReachVecEnv(4, start="random", ik_feature=False, lm_ik=True, pose=True, seed=3, hard_goal_fraction=0.5)
    obs = venv.reset()
    assert obs.shape == (4, 63) and venv.goal.shape == (4, 12) and venv.q_ik.shape == (4, 7)
    task = venv.task
    assert np.array_equal(obs, task.observe(venv.q, venv.q_target, venv.goal, venv.q_ik).numpy().astype(np.float32))
    venv.max_episode_steps = 2  # every env ends (unsolved) and is reset; the failed goal poses go to the buffer
    for _ in range(2):
        obs, rew, dones, infos = venv.step(np.zeros((4, 6), np.float32))
    assert dones.all() and all("angle" in i and i["angle"] > 0 for i in infos)
    assert venv._hard_count == 4 and venv._hard.shape[1] == 12
