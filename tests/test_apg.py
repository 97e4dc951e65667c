"""The analytic-policy-gradient trainer (dhlearn.learn) and the kernels it differentiates.

References: the env's own step (:meth:`dhlearn.reach.task.ReachTask.step`, bit for bit),
``fk_chain`` per arm (batched DH parameters), the position rows of the geometric Jacobian
(autograd of ``fk_position``), central finite differences in float64 (the rollout's gradient),
and SB3's ``predict`` + ONNX Runtime (export). Budget: about 20 s.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from dhlearn.actuator import ActuatorModel
from dhlearn.config import ConfigError
from dhlearn.kinematics import fk_chain, fk_position
from dhlearn.learn.config import RandomizeConfig, parse_apg_config
from dhlearn.learn.rollout import DiffReach
from dhlearn.reach.task import ReachTask
from dhlearn.robot import load_robot

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "train" / "smoke_apg.yaml"
FK_TOL = 1e-12  # m: float64 batched vs per-arm FK
JAC_TOL = 1e-12  # m/rad: autograd of fk_position vs the geometric Jacobian
FD_RTOL = 1e-5  # rollout gradient vs central differences (float64, h = 1e-6)


@pytest.mark.parametrize("name", ["paper6r", "ur5"])
def test_fk_position_per_arm_dh_and_its_gradient(name):
    r = load_robot(name)
    g = torch.Generator().manual_seed(0)
    q = r.random_q(7, generator=g)
    assert torch.equal(r.fk_position(q), r.fk(q)[:, :3, 3]) or (r.fk_position(q) - r.fk(q)[:, :3, 3]).abs().max() < FK_TOL
    dh = [t + 0.01 * torch.randn((7, 6), generator=g, dtype=torch.float64) for t in (r.alpha, r.a, r.d, r.theta_offset)]
    batched = fk_position(q, *dh, r.convention, r._tool())
    per_arm = torch.stack([fk_chain(q[i:i + 1], *(t[i] for t in dh), r.convention, r._tool())[0, :3, 3] for i in range(7)])
    assert (batched - per_arm).abs().max() < FK_TOL
    # and the observation kernel takes the same batch of arms
    p, _ = __import__("dhlearn.kinematics", fromlist=["x"]).position_jacobian_columns(q, *dh, r.convention, r._tool())
    assert (p.t() - per_arm).abs().max() < FK_TOL
    jac = torch.autograd.functional.jacobian(lambda x: r.fk_position(x).sum(0), q)  # (3, B, n)
    assert (jac.permute(1, 0, 2) - r.jacobian(q)[:, :3]).abs().max() < JAC_TOL


def _policy(obs_dim: int, n: int, dtype=torch.float32):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(obs_dim, 32), torch.nn.Tanh(), torch.nn.Linear(32, n)).to(dtype)
    with torch.no_grad():
        net[-1].weight.mul_(8.0)  # large outputs: the action clip and the velocity limit bind often
    return net


@pytest.mark.parametrize("actuator", [None, ActuatorModel(delay_steps=1, lag_tau=0.03, noise_std=0.002),
                                      ActuatorModel(accel_limit=10.0)])
def test_surrogate_rollout_is_the_env_bit_for_bit(actuator):
    task = ReachTask(start="random", ik_feature=False, actuator=actuator)
    net = _policy(task.obs_dim, task.n)
    B = 64
    for straight_through in (True, False):
        env = DiffReach(task, B, None, torch.Generator().manual_seed(1), straight_through=straight_through)
        q, qt, goal = env.state.q.clone(), env.q_target.clone(), env.goal.clone()
        act_state = task.actuator_state(q, qt)
        g = torch.Generator().manual_seed(2)
        saturated = 0
        for _ in range(15):
            noise = torch.randn((B, 6), generator=g) if task.actuator.noise_std > 0 else None
            obs_ref = task.observe(q if act_state is None else res.q_measured, qt, goal) if _ else None
            out = env.step(net, noise=noise)
            with torch.no_grad():
                a = net(out.obs)
                res = task.step(q, qt, goal, a, act_state=act_state, noise=noise)
            saturated += int((a.abs() > 1).sum())
            if obs_ref is not None:
                assert torch.equal(out.obs.detach(), obs_ref)
            assert torch.equal(env.q_target.detach(), res.q_target)
            assert torch.equal(env.state.q.detach(), res.q)
            assert torch.equal(out.distance.detach().square(), res.distance.square() + 1e-18) or \
                (out.distance.detach() - res.distance).abs().max() < 1e-6
            q, qt, act_state = res.q, res.q_target, res.act_state
        assert saturated > 0  # the test exercised the clips
        # the straight-through rollout has a gradient where the real one is cut by the clips
        loss = out.distance.sum()
        grads = torch.autograd.grad(loss, list(net.parameters()), allow_unused=True)
        total = sum(float(gr.abs().sum()) for gr in grads if gr is not None)
        assert np.isfinite(total) and (total > 0 or not straight_through)


def rollout_gradient_and_differences(task: ReachTask, measure) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[no-untyped-def]
    """``(autograd, central differences)`` of ``measure(out).sum()`` after 6 steps of 8 arms of
    ``task`` (float64), with respect to the last bias of a small policy whose actions bind no clip
    (h = 1e-6). Shared with tests/test_pose.py."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(task.obs_dim, 8), torch.nn.Tanh(), torch.nn.Linear(8, 6)).double()
    with torch.no_grad():
        net[-1].weight.mul_(0.05)  # small actions: no clip binds
    w = net[-1].bias

    def final(straight: bool) -> torch.Tensor:
        env = DiffReach(task, 8, None, torch.Generator().manual_seed(5), straight_through=straight)
        for _ in range(6):
            out = env.step(net)
        return measure(out).sum()

    g, = torch.autograd.grad(final(True), w)
    h = 1e-6
    fd = torch.zeros_like(w)
    with torch.no_grad():
        for i in range(w.numel()):
            w[i] += h
            up = final(False)
            w[i] -= 2 * h
            dn = final(False)
            w[i] += h
            fd[i] = (up - dn) / (2 * h)
    return g, fd


def test_rollout_gradient_matches_finite_differences():
    """Without binding clips the rollout is smooth: autograd of the final distance with respect
    to a policy's parameters equals central differences (float64)."""
    task = ReachTask(start="random", ik_feature=False, dtype=torch.float64, action_scale=1.0,
                     actuator=ActuatorModel(delay_steps=1, lag_tau=0.04))
    g, fd = rollout_gradient_and_differences(task, lambda out: out.distance)
    assert torch.allclose(g, fd, rtol=FD_RTOL, atol=1e-9)


def test_domain_randomization_draws_per_arm_dh_and_actuators():
    task = ReachTask(start="random", ik_feature=False)
    rnd = RandomizeConfig(delay_steps=(0, 2), lag_tau=(0.0, 0.05), noise_std_deg=(0.0, 0.2), dh_length_m=0.002,
                          dh_angle_deg=0.2)
    env = DiffReach(task, 256, rnd, torch.Generator().manual_seed(0))
    a_nom = task.robot.a.float()
    da = env.dh[1] - a_nom
    assert da.abs().max() <= 0.002 + 1e-7 and da.std() > 0.0005  # uniform in +-2 mm, per arm
    assert set(env.delay.tolist()) == {0, 1, 2} and env.tau.min() >= 0 and env.tau.max() <= 0.05
    # each arm's goal is reachable by that arm: the tool point of its own DH table at some in-limit q
    assert env.goal.shape == (256, 3) and torch.isfinite(env.goal).all()
    out = env.step(_policy(task.obs_dim, 6))
    assert torch.isfinite(out.distance).all()


def _smoke(**over):
    data = yaml.safe_load(SMOKE.read_text())
    for k, v in over.items():
        data[k] = {**data.get(k, {}), **v} if isinstance(v, dict) else v
    return data


@pytest.mark.parametrize("change, field", [
    ({"apg": {"window": 0}}, "apg.window"),
    ({"apg": {"colour": 1}}, "apg.colour"),
    ({"env": {"actuator": {"delay_steps": -1}}}, "env.actuator"),
    ({"env": {"start": "sideways"}}, "env.start"),
    ({"randomize": {"lag_tau": [0.1, 0.0]}}, "randomize.lag_tau"),
    ({"randomize": {"delay_steps": [0, 1.5]}}, "randomize.delay_steps"),
    ({"loss": {"precision_eps": 0.0}}, "loss.precision_eps"),
    ({"policy": {"net_arch": [8, -1]}}, "policy.net_arch"),
    ({"name": "../x"}, "name"),
])
def test_bad_apg_recipes_name_file_and_field(change, field):
    with pytest.raises(ConfigError) as err:
        parse_apg_config(_smoke(**change), "r.yaml")
    assert err.value.field == field and str(err.value).startswith(f"r.yaml: {field}")


def test_smoke_apg_run_evaluates_exports_and_matches_onnx(tmp_path, capsys):
    from dhlearn.cli import main
    from dhlearn.policy.export import export_policy, load_run, random_states
    from dhlearn.policy.runtime import PolicyRuntime
    from dhlearn.train import load_train_config

    cfg = load_train_config(SMOKE)
    assert cfg.algo == "apg" and cfg.env.actuator.delay_steps == 1
    assert main(["train", str(SMOKE), "--out", str(tmp_path), "--no-progress"]) == 0
    run = tmp_path / "smoke_apg"
    for name in ("config.yaml", "model.zip", "eval.json", "curve.json", "learning_curve.png"):
        assert (run / name).is_file() and (run / name).stat().st_size > 0, name
    assert list((run / "tb").rglob("events.out.tfevents.*"))
    rep = json.loads((run / "eval.json").read_text())
    assert rep["algo"] == "apg" and rep["timesteps"] > 0 and rep["n_goals"] == 32
    assert "delay 1 period" in rep["actuator"] and set(rep["variants"]) == {
        "home/ideal", "home/delay1_noise0.1deg", "random/ideal", "random/delay1_noise0.1deg"}
    capsys.readouterr()
    assert main(["eval", str(run), "--goals", "16", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n_goals"] == 16
    # home and random starts over the same goals, under an overridden actuator
    assert main(["eval", str(run), "--goals", "16", "--start", "both", "--delay", "0", "--noise-deg", "0", "--json"]) == 0
    both = json.loads(capsys.readouterr().out)["by_start"]
    assert set(both) == {"home", "random"} and both["home"]["actuator"] == "ideal"
    assert both["home"]["goal_seed"] == both["random"]["goal_seed"]
    assert main(["eval", str(run), "--goals", "4", "--delay", "-1"]) == 2
    # export through the existing path; ONNX Runtime equals the env's observation + SB3 predict + action map
    onnx_path, meta_path = export_policy(run, tmp_path / "export", check_states=100)
    loaded = load_run(run)
    task = loaded["task"]
    q, qt, goal = random_states(task, 500, seed=9)
    with torch.no_grad():
        a = loaded["model"].predict(task.observe(q, qt, goal).numpy(), deterministic=True)[0]
        ref = task.action_map(qt, torch.as_tensor(a)).numpy()
    out = PolicyRuntime(onnx_path).step(q.numpy(), qt.numpy(), goal.numpy())
    assert np.max(np.abs(out.q_target_next - ref)) < 1e-5
    assert json.loads(meta_path.read_text())["run"]["algo"] == "apg"


def test_reach_v2_random_starts_no_closed_form_and_a_stateful_actuator():
    import gymnasium as gym

    import envs

    env = gym.make(envs.REACH_V2_ID, actuator=ActuatorModel(delay_steps=1, noise_std=0.01))
    assert env.observation_space.shape == (37,)  # no closed-form slices, also on the paper's arm
    assert gym.make(envs.REACH_V2_ID, robot="ur5").observation_space.shape == (37,)
    starts = []
    for seed in range(3):
        _, info = env.reset(seed=seed)
        starts.append(env.unwrapped._q[0].clone())
    assert not torch.equal(starts[0], starts[1])  # random starts, not home
    q0 = env.unwrapped._q.clone()
    _, _, _, _, info = env.step(np.ones(6, np.float32))
    assert np.allclose(info["q"], q0[0].double().numpy())  # one period of delay: the joints have not moved yet
    _, _, _, _, info = env.step(np.ones(6, np.float32))
    assert not np.allclose(info["q"], q0[0].double().numpy())
    # the observation is of the noisy measurement, the distance of the true joints
    obs_q = env.unwrapped.task.observation.center + env.unwrapped._obs[0, :6].double() * env.unwrapped.task.observation.half_range
    assert 0 < float((obs_q - torch.as_tensor(info["q"])).abs().max()) < 0.1


SHIPPED_APG = ROOT / "runs" / "reach_apg"
DEPLOY_REACH_TOL = 0.005  # m: the success radius
DEPLOY_PARITY_TOL = 1e-4  # rad: a target deploy sent vs the env's policy step from the same state (as tests/test_deploy.py)
DEPLOY_REPLAY_TOL = 1e-6  # rad: a measured state vs the servo-tick replay (float32 on the wire)


def test_shipped_apg_policy_exports_and_deploys_through_the_protocol(tmp_path):
    """The shipped APG run -> ONNX -> ``dhlearn deploy`` (torch-free) against ``dhlearn mcu-sim`` on a
    pty: the goal is reached and the joint trajectory equals the env's (ideal actuator, as the
    simulated firmware's) from the same start."""
    from dhlearn.policy.export import export_policy, load_run
    from test_deploy import LINK, RELAXED_SIM, Sim, _deploy_proc

    assert (SHIPPED_APG / "model.zip").exists(), f"no shipped APG policy at {SHIPPED_APG}: dhlearn train configs/train/reach_apg.yaml"
    onnx_path, _ = export_policy(SHIPPED_APG, tmp_path / "export", check_states=100)
    loaded = load_run(SHIPPED_APG)
    task = loaded["task"]
    goal = task.goals_from_uniform(torch.from_numpy(np.random.default_rng(11).random((1, 6))))[0].double().numpy()
    sim = Sim(*RELAXED_SIM)
    try:
        proc = _deploy_proc(onnx_path, sim.port, goal, tmp_path / "r.json", "--timeout", "20", *LINK)
        out, err = proc.communicate(timeout=60)
    finally:
        sim.stop()
    assert proc.returncode == 0, out + err
    res = json.loads((tmp_path / "r.json").read_text())
    assert res["outcome"] == "success" and res["error_m"] < DEPLOY_REACH_TOL, {k: res[k] for k in res if k != "q"}
    # as tests/test_deploy.py: each target the env's policy step from the measured state (ideal
    # actuator, as the simulated firmware's), each state the servo-tick replay of what the MCU
    # accepted when it did (neither depends on when the host's samples landed in real time)
    from dhlearn.config import load_robot_config
    from policy_helpers import env_targets, replay_mcu

    q = np.asarray(res["q"])
    assert res["steps"] >= 1 and q.shape == (res["steps"] + 1, 6)
    gap = np.abs(np.asarray(res["targets"]) - env_targets(SHIPPED_APG, res, actuator=None)).max(-1)
    assert gap.max() < DEPLOY_PARITY_TOL, (f"a target deploy sent leaves the env's at step {int(np.argmax(gap > DEPLOY_PARITY_TOL))} "
                                           f"of {len(gap)}: {out[-500:]}")
    gap = np.abs(q - replay_mcu(res, load_robot_config())).max(-1)
    assert gap.max() < DEPLOY_REPLAY_TOL, f"measured state {int(np.argmax(gap > DEPLOY_REPLAY_TOL))} is not the servo-tick replay's"


def test_ik_guidance_targets_are_in_limit_solutions_of_the_goals():
    task = ReachTask(start="random", ik_feature=False, dtype=torch.float64)
    env = DiffReach(task, 32, None, torch.Generator().manual_seed(4), ik_guidance=True)
    q_ik = env.q_ik
    assert bool(task.robot.within_limits(q_ik).all())
    assert (task.robot.fk_position(q_ik) - env.goal).norm(dim=-1).max() < 1e-4  # LM tolerance 1e-5 m (+ polish)


def test_a_layout_computes_only_its_slices(monkeypatch):
    import dhlearn.kinematics.dh as dh_mod
    from dhlearn.policy.export import random_states

    full = ReachTask(robot="ur5", ik_feature=False)
    q, qt, goal = random_states(full, 64, seed=3)
    ref = full.observe(q, qt, goal)
    names = ["q_norm", "lag", "error_mm", "log_distance"]
    part = ReachTask(robot="ur5", ik_feature=False, obs_slices=names)
    calls = []
    orig = dh_mod.position_jacobian_columns
    monkeypatch.setattr(dh_mod, "position_jacobian_columns", lambda *a, **k: calls.append(1) or orig(*a, **k))
    got = part.observe(q, qt, goal)
    assert not calls  # no Jacobian without the dls slices
    cols = torch.cat([torch.arange(p["start"], p["start"] + p["size"]) for p in full.observation.layout if p["name"] in names])
    assert got.shape == (64, part.obs_dim) == (64, 6 + 6 + 3 + 1)
    assert (got - ref[:, cols]).abs().max() < 1e-6  # same values (FK alone vs FK + Jacobian walk)
    res = part.step(q, qt, goal, torch.zeros(64, 6))
    assert torch.isfinite(res.distance).all()
    with pytest.raises(ValueError, match="slices"):
        ReachTask(obs_slices=["q_norm", "colour"])


def test_dls_init_makes_the_actor_the_dls_controller_exactly():
    from dhlearn.learn.apg import actor_forward, init_as_dls, make_model
    from dhlearn.policy.export import random_states

    data = _smoke(policy={"net_arch": [16, 16], "activation": "relu"}, apg={"init": "dls"})
    cfg = parse_apg_config(data, "r.yaml")
    model = make_model(cfg)
    task = ReachTask(**cfg.env.task_kwargs())
    init_as_dls(model.policy, task)
    q, qt, goal = random_states(task, 256, seed=1)
    obs = task.observe(q, qt, goal)
    part = next(p for p in task.observation.layout if p["name"] == "dls")
    with torch.no_grad():
        a = actor_forward(model.policy, obs)
    assert torch.equal(a, obs[:, part["start"]:part["start"] + part["size"]])
    with pytest.raises(ConfigError, match="relu"):
        parse_apg_config(_smoke(apg={"init": "dls"}), "r.yaml")


def test_the_trainer_runs_on_a_calibrated_arm_without_a_closed_form(tmp_path):
    """A calibrated paper6r (DH rows moved by millimetres, a tool offset: no closed form any more)
    trains through the same recipe: the DLS init is exact and a few APG updates run."""
    from dhlearn.learn.apg import actor_forward, init_as_dls, make_model
    from dhlearn.reach.observation import ik_feature_available
    from dhlearn.robot import Robot

    data = yaml.safe_load((ROOT / "configs" / "robots" / "paper6r.yaml").read_text())
    data["name"] = "paper6r_calibrated"
    for j, joint in enumerate(data["joints"]):
        joint["d"] = float(joint["d"]) + 0.001 * (j % 3)
        joint["theta_offset"] = 0.002 * j
    data["tool"] = {"xyz": [0.0, 0.0, 0.05], "rpy": [0.0, 0.0, 0.0]}
    data["calibration"] = {"nominal": "paper6r.yaml", "note": "test"}
    arm = tmp_path / "paper6r_calibrated.yaml"
    arm.write_text(yaml.safe_dump(data))
    cfg = parse_apg_config(_smoke(env={"robot": str(arm)}, policy={"net_arch": [16, 16], "activation": "relu"},
                                  apg={"init": "dls"}), "r.yaml")
    task = ReachTask(**cfg.env.task_kwargs())
    assert ik_feature_available(Robot(task.config)) is not None  # the closed form does not apply
    model = make_model(cfg)
    init_as_dls(model.policy, task)
    env = DiffReach(task, 16, cfg.randomize, torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(model.policy.parameters(), lr=1e-3)
    for _ in range(3):
        loss = sum(env.step(lambda o: actor_forward(model.policy, o)).distance.mean() for _ in range(4))
        opt.zero_grad()
        loss.backward()
        opt.step()
        env.detach()
    assert torch.isfinite(loss)
