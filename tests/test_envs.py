"""Reach envs: Gymnasium/SB3 API conformance, task semantics, batched == single, exportability.

Budget: about 15 s on 2 shared cores (the HER smoke run is the longest part).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import dhlearn
import envs
from dhlearn import load_robot
from dhlearn.actuator import ActuatorModel, track_targets
from dhlearn.config import reach_bound
from dhlearn.reach.observation import IK_FINE, ActionToTargets, ReachObservation, obs_dim
from dhlearn.reach.task import MAX_EPISODE_STEPS, SUCCESS_THRESHOLD, ReachTask
from dhlearn.reach.vec_env import ReachVecEnv
from envs.reach import ReachEnv
from envs.reach_goal import ReachGoalEnv

F32_TOL = 1e-5  # float32 state: agreement between two evaluations of the same kernels
REWARD_TOL = 1e-4  # float32 reward sums
DLS_TOL = 1e-9  # float64 feature vs an independent float64 linear solve
ONNX_TOL = 1e-4  # float32 ONNX Runtime vs torch


def _dls_slice(task: ReachTask) -> slice:
    part = next(p for p in task.observation.layout if p["name"] == "dls")
    return slice(part["start"], part["start"] + part["size"])


def test_registered_ids_make_envs_with_time_limit():
    env = gym.make(envs.REACH_ID)
    assert isinstance(env.unwrapped, ReachEnv)
    assert env.spec.max_episode_steps == MAX_EPISODE_STEPS == envs.MAX_EPISODE_STEPS
    goal_env = gym.make(envs.REACH_GOAL_ID, start="random")
    assert isinstance(goal_env.unwrapped, ReachGoalEnv)
    assert goal_env.unwrapped.task.start == "random"


def test_reach_versions_keep_their_observation():
    """v0 is the first 37-value observation; v1 adds the 7 IK values on the paper's arm (not on UR5)."""
    assert gym.make(envs.REACH_V0_ID).observation_space.shape == (37,)
    assert gym.make(envs.REACH_ID).observation_space.shape == (44,)
    assert gym.make(envs.REACH_ID, robot="ur5").observation_space.shape == (37,)


def test_dhlearn_never_imports_envs():
    """The dependency runs one way: envs (the Gymnasium adapter) imports dhlearn, never the reverse."""
    import ast

    offenders = []
    for path in sorted((Path(dhlearn.__file__).parent).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else [])
            offenders += [f"{path.name}:{node.lineno} {n}" for n in names if n == "envs" or n.startswith("envs.")]
    assert offenders == []


@pytest.mark.parametrize("cls", [ReachEnv, ReachGoalEnv])
def test_passes_gymnasium_and_sb3_checkers(cls):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(cls(render_mode="rgb_array"), skip_render_check=False)
        sb3_check_env(cls(), warn=False)


def test_spaces_and_dtypes():
    env = ReachEnv()
    n = env.task.n
    assert env.action_space.dtype == np.float32 and env.action_space.shape == (n,)
    assert env.task.ik_feature  # on by default for the paper's arm
    assert env.observation_space.dtype == np.float32 and env.observation_space.shape == (obs_dim(n, True),) == (4 * n + 20,)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert obs.dtype == np.float32 and isinstance(r, float) and isinstance(term, bool)


def test_docstring_observation_table_matches_the_layout():
    """The Gymnasium table in ReachEnv's docstring and the module docstring's table name the same
    slices as observation_layout() (the data the Box bounds and the export use): no drift."""
    import re

    import dhlearn.reach.observation as obs_mod

    n = 6
    layout = obs_mod.observation_layout(n, ik_feature=True)
    rows = re.findall(r"^\s*\| ([0-9n+]+(?::[0-9n+]+)?) \| ([0-9n]+) \|", ReachEnv.__doc__, re.M)
    rows = [r for r in rows if not r[0].startswith("0..")]  # the action table's row

    def ev(expr: str) -> int:
        return eval(re.sub(r"(\d)n", r"\1*n", expr), {"n": n})  # "2n+3" -> 2*n+3

    got = [(ev(a.split(":")[0]), ev(size)) for a, size in rows]
    assert got == [(p["start"], p["size"]) for p in layout]
    for p in layout:  # the module docstring's table lists every slice by name
        assert f"``{p['name']}``" in obs_mod.__doc__, p["name"]


def test_reset_seed_is_reproducible_and_goals_are_reachable():
    env = ReachEnv()
    o1, _ = env.reset(seed=123)
    g1 = env.goal
    o2, _ = env.reset(seed=123)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(g1, env.goal)
    o3, _ = env.reset(seed=124)
    assert not np.array_equal(g1, env.goal)
    # goals are FK images of in-limit configurations: within the reach bound, and IK-free check:
    # the goal equals FK of lower + u (upper - lower) for the u drawn from np_random
    rng = np.random.default_rng(0)
    robot = load_robot()
    task = ReachTask()
    u = torch.from_numpy(rng.random((64, 6)))
    q = robot.lower + u * (robot.upper - robot.lower)
    expected = robot.fk(q)[:, :3, 3]
    np.testing.assert_allclose(task.goals_from_uniform(u).double().numpy(), expected.numpy(), atol=F32_TOL)
    assert float(expected.norm(dim=-1).max()) <= reach_bound(robot.config)


def test_reward_terms_sum_to_reward_and_distance_is_true():
    env = ReachEnv()
    robot = load_robot()
    env.reset(seed=3)
    for _ in range(20):
        _, r, term, _, info = env.step(env.action_space.sample())
        total = sum(info[k] for k in env.reward_terms)
        assert total == pytest.approx(r, abs=REWARD_TOL)
        p = robot.fk(torch.as_tensor(info["q"]).reshape(1, -1))[0, :3, 3].numpy()
        assert info["distance"] == pytest.approx(float(np.linalg.norm(env.goal - p)), abs=F32_TOL)
        assert info["is_success"] == (info["distance"] < SUCCESS_THRESHOLD)
        if term:
            break


def test_actions_move_targets_within_limits_and_joints_follow_the_actuator_model():
    env = ReachEnv()
    task = env.task
    env.reset(seed=0, options={"q": list(task.config.upper)})  # start on the upper limits
    q0 = torch.tensor(task.config.upper, dtype=torch.float32)
    _, _, _, _, info = env.step(np.ones(6, np.float32))  # push further: targets stay clipped
    np.testing.assert_allclose(info["q"], q0.numpy(), atol=F32_TOL)
    _, _, _, _, info = env.step(-np.ones(6, np.float32))
    expected, _ = track_targets(q0.double(), q0.double() - torch.tensor(task.config.velocity) * task.dt,
                                torch.tensor(task.config.velocity), task.dt)
    np.testing.assert_allclose(info["q"], expected.numpy(), atol=F32_TOL)
    # NaN and out-of-range actions: NaN holds the target, +-inf saturates
    amap = task.action_map
    qt = torch.zeros(1, 6, dtype=torch.float64)
    a = torch.tensor([[float("nan"), float("inf"), -float("inf"), 0.5, 2.0, -0.25]], dtype=torch.float64)
    out = amap(qt, a)
    step = torch.tensor(task.config.velocity, dtype=torch.float64) * task.dt
    np.testing.assert_allclose(out[0].numpy(), (torch.tensor([0, 1, -1, 0.5, 1, -0.25]) * step).numpy(), atol=1e-12)
    assert torch.isfinite(out).all()


def test_success_within_5mm_terminates_and_100_steps_truncate():
    robot = load_robot()
    p_home = robot.fk(robot.home.reshape(1, -1))[0, :3, 3].numpy()
    env = gym.make(envs.REACH_ID)
    env.reset(seed=0, options={"goal": p_home + np.array([0.0, 0.0, 0.004])})
    _, r, term, trunc, info = env.step(np.zeros(6, np.float32))
    assert term and not trunc and info["is_success"] and info["reward_success"] == pytest.approx(1.0)
    env.reset(seed=0, options={"goal": p_home + np.array([0.0, 0.0, 0.006])})
    _, _, term, _, info = env.step(np.zeros(6, np.float32))
    assert not term and not info["is_success"]
    # a goal the held arm never reaches never terminates: the time limit truncates at 100 steps
    env.reset(seed=0, options={"goal": p_home + np.array([0.0, 0.0, 0.05])})
    steps = 0
    while True:
        steps += 1
        _, _, term, trunc, _ = env.step(np.zeros(6, np.float32))
        if term or trunc:
            break
    assert steps == MAX_EPISODE_STEPS and trunc and not term


def test_bad_inputs_raise_clear_errors():
    env = ReachEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(6, np.float32))
    with pytest.raises(ValueError, match="goal"):
        env.reset(options={"goal": [0.1, 0.2]})
    for bad in ([np.nan, 0.0, 0.0], [1e30, 0.0, 0.0], [0.0, np.inf, 0.0]):
        with pytest.raises(ValueError, match="goal must be finite" if not np.isfinite(bad).all() else "outside the workspace"):
            env.reset(options={"goal": bad})
    reach = reach_bound(env.task.config)
    with pytest.raises(ValueError, match=r"outside the workspace of paper6r \(reach <= 0.557 m\)"):
        env.reset(options={"goal": [0.0, 0.0, reach * 1.001]})
    env.reset(seed=0, options={"goal": [0.0, 0.0, reach * 0.999]})  # at the boundary: accepted
    with pytest.raises(ValueError, match="start"):
        ReachEnv(start="sideways")
    with pytest.raises(ValueError, match="render_mode"):
        ReachEnv(render_mode="human")
    env.reset(seed=0)
    for shape in ((5,), (7,), (2, 3), (1, 6, 1), ()):  # (2, 3) has 6 values: refused all the same
        with pytest.raises(ValueError, match=r"action must have shape \(6,\)"):
            env.step(np.zeros(shape, np.float32))
    env.step(np.full(6, np.nan, np.float32))  # the right shape: a NaN holds its joint (not refused)
    venv = ReachVecEnv(4, seed=0)
    venv.reset()
    with pytest.raises(ValueError, match=r"action must have shape \(4, 6\)"):
        venv.step(np.zeros(24, np.float32))
    venv.close()


def test_render_rgb_array_draws_something():
    env = ReachEnv(render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 10  # not a blank canvas


def test_dls_feature_matches_an_independent_solve():
    robot = load_robot()
    task = ReachTask(dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    q = robot.random_q(32, generator=g)
    goal = robot.fk(robot.random_q(32, generator=g))[:, :3, 3]
    obs = task.observe(q, q, goal)
    J = robot.jacobian(q)[:, :3, :]
    e = goal - robot.fk(q)[:, :3, 3]
    A = J @ J.transpose(1, 2) + 0.01**2 * torch.eye(3, dtype=torch.float64)
    dq = (J.transpose(1, 2) @ torch.linalg.solve(A, e.unsqueeze(-1))).squeeze(-1)
    r = dq / task.observation.step
    expected = r / r.abs().amax(-1, keepdim=True).clamp(min=1.0)
    torch.testing.assert_close(obs[:, _dls_slice(task)], expected, atol=DLS_TOL, rtol=0)


def test_greedy_use_of_the_dls_feature_reaches_most_goals():
    """The kinematic feature is informative: following it (the policy a = dls) reaches the goal
    from home for most goals (the rest need to go round a joint limit)."""
    from dhlearn.evaluate import evaluate_policy

    s = _dls_slice(ReachTask())
    rep = evaluate_policy(lambda obs: obs[:, s], {"terminate_on_success": False}, n_goals=1000)
    assert 0.9 < rep["success_rate"]


def _ik_slices(task: ReachTask) -> tuple[slice, slice, slice]:
    lay = {part["name"]: part for part in task.observation.layout}
    return tuple(slice(lay[k]["start"], lay[k]["start"] + lay[k]["size"]) for k in ("ik_step", "ik_fine", "ik_valid"))


def test_ik_feature_points_at_the_soonest_in_limit_solution():
    """Checked with FK (not the IK code): q_ik puts the tool point on the goal inside the limits,
    it is no farther in travel time than the configuration the goal was made from (an in-limit
    solution the feature must not lose to), and the slices are its clipped target changes."""
    robot = load_robot()
    task = ReachTask(dtype=torch.float64)
    g = torch.Generator().manual_seed(4)
    q = robot.random_q(500, generator=g)
    q_goal = robot.random_q(500, generator=g)
    goal = robot.fk(q_goal)[:, :3, 3]
    q_ik, ok = task.observation.ik_target(q, goal)
    assert bool((ok == 1).all())
    full = torch.cat([q_ik, q[:, 3:]], -1)
    assert bool(robot.within_limits(full).all())
    torch.testing.assert_close(robot.fk(full)[:, :3, 3], goal, atol=1e-10, rtol=0)
    v = robot.velocity_limit[:3]
    t_ik = ((q_ik - q[:, :3]).abs() / v).amax(-1)
    t_goal = ((q_goal[:, :3] - q[:, :3]).abs() / v).amax(-1)
    assert bool((t_ik <= t_goal + 1e-12).all())
    qt = (q + 0.05 * torch.randn(q.shape, generator=g, dtype=torch.float64)).clamp(robot.lower, robot.upper)
    obs = task.observe(q, qt, goal)
    s_step, s_fine, s_ok = _ik_slices(task)
    delta = (q_ik - qt[:, :3]) / task.observation.step[:3]
    torch.testing.assert_close(obs[:, s_step], delta.clamp(-1, 1), atol=1e-12, rtol=0)
    torch.testing.assert_close(obs[:, s_fine], (delta / IK_FINE).clamp(-1, 1), atol=1e-12, rtol=0)
    assert bool((obs[:, s_ok] == 1).all())
    # unreachable goal: the flag is 0 and the IK slices hold the target (0), nothing non-finite
    far = task.observe(q[:2], q[:2], torch.tensor([[3.0, 0.0, 0.0], [0.0, 0.0, -2.0]], dtype=torch.float64))
    assert bool(torch.isfinite(far).all()) and bool((far[:, s_ok] == 0).all())
    assert bool((far[:, s_step] == 0).all() and (far[:, s_fine] == 0).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ik_branch_choice_equals_a_brute_force_argmin(dtype):
    """The comparison network in ik_target picks what argmin over all 4 branches of
    wrist_centre_ik picks (travel time of the slowest joint; invalid branches never; ties to the
    lower index), in the env's float32 as in float64."""
    from dhlearn.ik import wrist_centre_ik

    task = ReachTask(dtype=dtype)
    robot = task.robot
    g = torch.Generator().manual_seed(8)
    q = robot.random_q(4000, generator=g, dtype=dtype)
    goal = robot.fk(robot.random_q(4000, generator=g, dtype=dtype))[:, :3, 3]
    q_b, valid = wrist_centre_ik(robot, goal)
    t = ((q_b - q[:, None, :3]).abs() / robot.velocity_limit[:3].to(dtype)).amax(-1)
    best = torch.where(valid, t, torch.inf).argmin(-1)
    expected = q_b[torch.arange(4000), best]
    q_ik, ok = task.observation.ik_target(q, goal)
    assert bool((ok[:, 0] == valid.any(-1).to(dtype)).all())
    assert torch.equal(q_ik, expected)


def test_following_the_ik_feature_reaches_every_goal():
    """What the IK feature is for: on the same 1,000 held-out goals, the fixed controller
    a = (ik_step, 0, 0, 0) reaches the goals behind the arm that following the DLS feature misses
    (one episode per goal, all 100 steps; benchmark: 1,000 of 1,000 against 986)."""
    from dhlearn.evaluate import evaluate_policy

    task = ReachTask()
    s_step, s_dls = _ik_slices(task)[0], _dls_slice(task)

    def ik(obs):
        a = np.zeros((obs.shape[0], 6), np.float32)
        a[:, :3] = obs[:, s_step]
        return a

    kw = {"terminate_on_success": False}
    rep_ik = evaluate_policy(ik, kw, n_goals=1000)
    rep_dls = evaluate_policy(lambda obs: obs[:, s_dls], kw, n_goals=1000)
    assert rep_ik["success_final_rate"] >= 0.999
    assert rep_dls["success_rate"] < rep_ik["success_rate"]


def test_ik_feature_only_where_the_arm_has_it():
    from dataclasses import replace

    assert not ReachTask("ur5").ik_feature and ReachTask("ur5").obs_dim == obs_dim(6) == 37
    with pytest.raises(ValueError, match="ik_feature"):
        ReachTask("ur5", ik_feature=True)
    cfg = load_robot().config
    offset = replace(cfg, tool=replace(cfg.tool, xyz=(0.0, 0.0, 0.1)))
    assert not ReachTask(offset).ik_feature  # the wrist-centre IK would place the wrist, not the tool
    assert not ReachTask(load_robot(learnable=True)).ik_feature  # its geometry would go stale
    with pytest.raises(ValueError, match="tool offset"):
        ReachTask(offset, ik_feature=True)
    env = ReachEnv(ik_feature=False)
    assert env.observation_space.shape == (37,) and env.reset(seed=0)[0].shape == (37,)


def _run_single(seed: int, actions_fn, steps: int, **task_options):
    env = gym.make(envs.REACH_ID, **task_options)
    obs, _ = env.reset(seed=seed)
    rec = []
    for t in range(steps):
        a = actions_fn(t, obs)
        nobs, r, term, trunc, info = env.step(a)
        done = term or trunc
        term_obs = nobs if done else None
        if done:
            nobs, _ = env.reset()
        rec.append((a, nobs, r, done, term_obs, trunc and not term))
        obs = nobs
    return rec


@pytest.mark.parametrize("actuator", [None, ActuatorModel(delay_steps=1, lag_tau=0.02)], ids=["ideal", "delay_lag"])
def test_vec_env_equals_single_envs_for_same_seeds_and_actions(actuator):
    """Also with a stateful (noiseless) actuator: its per-env state resets with the episode."""
    N, steps, seed = 4, 130, 7
    opts = {} if actuator is None else {"actuator": actuator}
    rng = np.random.default_rng(5)
    random_actions = rng.uniform(-1, 1, (steps, N, 6)).astype(np.float32)
    greedy = [False, True, False, True]  # greedy envs succeed (terminate); random ones truncate
    dls = _dls_slice(ReachTask())

    def policy(i):
        return lambda t, obs: obs[dls].copy() if greedy[i] else random_actions[t, i]

    singles = [_run_single(seed + i, policy(i), steps, **opts) for i in range(N)]
    venv = ReachVecEnv(N, seed=seed, **opts)
    assert (venv.act_state is None) == (actuator is None)
    obs = venv.reset()
    n_term = n_trunc = 0
    for t in range(steps):
        a = np.stack([singles[i][t][0] for i in range(N)])
        # the single env's action at t was computed from its own obs: so must the vec env's be
        for i in range(N):
            if greedy[i]:
                np.testing.assert_allclose(obs[i, dls], a[i], atol=F32_TOL)
        obs, rewards, dones, infos = venv.step(a)
        for i in range(N):
            _, s_obs, s_r, s_done, s_term_obs, s_trunc = singles[i][t]
            np.testing.assert_allclose(obs[i], s_obs, atol=F32_TOL)
            assert rewards[i] == pytest.approx(s_r, abs=REWARD_TOL)
            assert bool(dones[i]) == s_done
            if s_done:
                np.testing.assert_allclose(infos[i]["terminal_observation"], s_term_obs, atol=F32_TOL)
                assert infos[i]["TimeLimit.truncated"] == s_trunc
                n_trunc += s_trunc
                n_term += not s_trunc
    assert n_term >= 2 and n_trunc >= 2  # both kinds of episode end were exercised


def test_vec_env_sensor_noise_is_seeded_and_reaches_the_observation_only():
    """Noise on: the observed joints move off the true ones by about noise_std, reproducibly per seed."""
    sigma = math.radians(0.1)
    act = ActuatorModel(delay_steps=1, noise_std=sigma)
    a = np.full((64, 6), 0.3, np.float32)
    runs = []
    for seed in (3, 3, 4):
        venv = ReachVecEnv(64, seed=seed, actuator=act, ik_feature=False)
        venv.reset()
        obs = [venv.step(a)[0] for _ in range(3)]
        runs.append((np.stack(obs), venv.q.clone(), venv.act_state.q.clone()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert not np.allclose(runs[0][0], runs[2][0])
    q, q_act = runs[0][1], runs[0][2]
    assert torch.equal(q, q_act)  # the env's q is the actuator's true joint state
    clean = ReachVecEnv(64, seed=3, actuator=ActuatorModel(delay_steps=1), ik_feature=False)
    clean.reset()
    for _ in range(3):
        clean.step(a)
    torch.testing.assert_close(clean.q, q, atol=F32_TOL, rtol=0)  # noise does not move the true joints


def test_vec_env_is_an_sb3_vec_env_and_reseeds():
    from stable_baselines3.common.vec_env import VecEnv, VecMonitor

    venv = VecMonitor(ReachVecEnv(8))
    assert isinstance(venv.unwrapped, VecEnv)
    venv.seed(3)
    o1 = venv.reset()
    venv.seed(3)
    o2 = venv.reset()
    np.testing.assert_array_equal(o1, o2)
    with pytest.raises(ValueError):
        ReachVecEnv(0)


def test_goal_env_compute_reward_is_vectorised_and_equals_step_reward():
    env = ReachGoalEnv()
    obs, _ = env.reset(seed=1)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    for _ in range(5):
        obs, r, _, _, info = env.step(env.action_space.sample())
        assert env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info) == pytest.approx(r, abs=REWARD_TOL)
    ag = np.random.default_rng(0).uniform(-0.3, 0.3, (7, 3))
    dg = ag.copy()
    dg[:3] += 0.002  # within 5 mm: success bonus
    rs = env.compute_reward(ag, dg, [{}] * 7)
    assert rs.shape == (7,)
    assert (rs[:3] > 0.5).all() and (rs[3:] == pytest.approx(1.0, abs=1e-6))  # d = 0 -> bonus only


def test_goal_env_trains_with_sb3_her_replay_buffer():
    from stable_baselines3 import SAC, HerReplayBuffer

    env = gym.make(envs.REACH_GOAL_ID)
    model = SAC(
        "MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        learning_starts=120, batch_size=32, policy_kwargs={"net_arch": [16, 16]}, seed=0, verbose=0,
    )
    model.learn(160)
    rb = model.replay_buffer
    assert rb.size() == 160 == model.num_timesteps  # one transition per step
    batch = rb.sample(256)
    # the stored rewards of relabelled samples are the env's compute_reward of their goals
    want = env.unwrapped.compute_reward(batch.next_observations["achieved_goal"].numpy(),
                                        batch.observations["desired_goal"].numpy(), {})
    np.testing.assert_allclose(batch.rewards.numpy().ravel(), want, rtol=0, atol=1e-6)
    stored = rb.observations["desired_goal"][:160, 0]
    achieved = rb.next_observations["achieved_goal"][:160, 0]
    dg = batch.observations["desired_goal"].numpy()
    relabelled = ~(dg[:, None, :] == stored[None]).all(-1).any(-1)
    assert relabelled.mean() > 0.5  # n_sampled_goal=4: 80% of the samples are virtual
    assert (dg[relabelled][:, None, :] == achieved[None]).all(-1).any(-1).all()  # each a goal the arm reached


def test_observation_and_action_map_export_to_onnx(tmp_path):
    import onnx
    import onnxruntime as ort
    robot = load_robot().float()
    task = ReachTask()

    class Graph(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.obs = ReachObservation(robot, task.observation.step)
            self.amap = ActionToTargets(robot.lower, robot.upper, task.observation.step)

        def forward(self, q, q_target, goal, action):
            return self.obs(q, q_target, goal), self.amap(q_target, action)

    g = torch.Generator().manual_seed(0)
    q = robot.random_q(5, generator=g, dtype=torch.float32)
    goal = robot.fk(robot.random_q(5, generator=g, dtype=torch.float32))[:, :3, 3]
    a = torch.rand(5, 6, generator=g) * 2 - 1
    path = tmp_path / "obs.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            Graph(), (q, q, goal, a), str(path), opset_version=17, dynamo=False,
            input_names=["q", "q_target", "goal", "action"], output_names=["obs", "q_target_next"],
            dynamic_axes={k: {0: "batch"} for k in ("q", "q_target", "goal", "action", "obs", "q_target_next")},
        )
    onnx.checker.check_model(onnx.load(str(path)))
    sess = ort.InferenceSession(str(path))
    q2 = robot.random_q(9, generator=g, dtype=torch.float32)
    goal2 = robot.fk(robot.random_q(9, generator=g, dtype=torch.float32))[:, :3, 3]
    a2 = torch.rand(9, 6, generator=g) * 2 - 1
    out_obs, out_qt = sess.run(None, {"q": q2.numpy(), "q_target": q2.numpy(), "goal": goal2.numpy(), "action": a2.numpy()})
    ref_obs, ref_qt = Graph()(q2, q2, goal2, a2)
    np.testing.assert_allclose(out_obs, ref_obs.numpy(), atol=ONNX_TOL)
    np.testing.assert_allclose(out_qt, ref_qt.numpy(), atol=ONNX_TOL)


def test_hard_goal_curriculum_replays_failed_goals_and_leaves_env_streams_alone():
    zeros = np.zeros((32, 6), np.float32)  # holding still at home fails nearly every goal
    plain = ReachVecEnv(32, seed=2, max_episode_steps=3)
    hard = ReachVecEnv(32, seed=2, max_episode_steps=3, hard_goal_fraction=0.5)
    plain.reset()
    hard.reset()
    failed: set[tuple[float, ...]] = set()
    replayed = 0
    for t in range(12):
        goals_before = hard.goal.clone()
        _, _, dones_p, _ = plain.step(zeros)
        _, _, dones_h, infos = hard.step(zeros)
        assert (dones_p == dones_h).all()
        for i in np.flatnonzero(dones_h):
            if not infos[i]["is_success"]:
                failed.add(tuple(goals_before[i].tolist()))
        if dones_h.any():
            new = hard.goal[torch.from_numpy(np.flatnonzero(dones_h))]
            fresh = plain.goal[torch.from_numpy(np.flatnonzero(dones_p))]
            same = (new == fresh).all(-1)
            for g in new[~same]:  # every goal that differs from the fresh draw is a failed one
                assert tuple(g.tolist()) in failed
            replayed += int((~same).sum())
    assert replayed > 0
    with pytest.raises(ValueError, match="hard_goal_fraction"):
        ReachVecEnv(4, hard_goal_fraction=1.0)
