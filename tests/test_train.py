"""Training recipes, the train/eval pipeline (tiny smoke runs) and the shipped default policy.

Budget: about 20 s on 2 shared cores (three smoke trainings of ~1-3 s, one 1,000-goal evaluation).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from dhlearn.config import ConfigError
from dhlearn.evaluate import EVAL_SEED
from dhlearn.train import load_train_config, parse_train_config, train

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "train" / "smoke.yaml"
SHIPPED_RUN = ROOT / "runs" / "reach_ppo"
RATE_TOL = 0.003  # a re-evaluation may flip a goal or two that sits on the 5 mm boundary (float32)


def _smoke_data(**over):
    data = yaml.safe_load(SMOKE.read_text())
    data.update(over)
    return data


def test_shipped_recipes_validate():
    for p in sorted((ROOT / "configs" / "train").glob("*.yaml")):
        cfg = load_train_config(p)
        assert cfg.name == p.stem and cfg.algo in ("ppo", "sac", "apg")


@pytest.mark.parametrize(
    "change, field",
    [
        ({"algo": "dqn"}, "algo"),
        ({"colour": 1}, "colour"),
        ({"total_timesteps": "many"}, "total_timesteps"),
        ({"total_timesteps": -5}, "total_timesteps"),
        ({"env": {"num_envs": 0}}, "env.num_envs"),
        ({"env": {"start": "sideways"}}, "env.start"),
        ({"env": {"ik_feature": "yes"}}, "env.ik_feature"),
        ({"pretrain": {"teacher": "oracle"}}, "pretrain.teacher"),
        ({"pretrain": {"teacher": "ik"}, "env": {"ik_feature": False}}, "pretrain.teacher"),
        ({"pretrain": {"steps": 0}}, "pretrain.steps"),
        ({"pretrain": {"epochs": 2, "colour": 1}}, "pretrain.colour"),
        ({"env": {"reward": {"distanse": 1.0}}}, "env.reward.distanse"),
        ({"policy": {"net_arch": [64, -1]}}, "policy.net_arch"),
        ({"algo_kwargs": {"buffer_size": 10}}, "algo_kwargs.buffer_size"),  # a SAC option in a PPO recipe
        ({"algo_kwargs": {"n_steps": 0.5}}, "algo_kwargs.n_steps"),
        ({"seed": EVAL_SEED - 3}, "seed"),  # env seeds seed..seed+15 would cover the held-out seed
        ({"name": "../x"}, "name"),
    ],
)
def test_bad_recipes_name_file_and_field(change, field):
    with pytest.raises(ConfigError) as err:
        parse_train_config(_smoke_data(**change), "recipe.yaml")
    assert err.value.source == "recipe.yaml" and err.value.field == field
    assert str(err.value).startswith(f"recipe.yaml: {field}: ")


def test_unknown_robot_and_bad_yaml_are_config_errors(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text(yaml.safe_dump(_smoke_data(env={"robot": "no_such_arm"})))
    with pytest.raises(ConfigError, match="env.robot"):
        load_train_config(p)
    p.write_text(yaml.safe_dump(_smoke_data(env={"robot": "ur5", "ik_feature": True})))
    with pytest.raises(ConfigError, match="env.ik_feature"):
        load_train_config(p)
    p.write_text("name: [unclosed")
    with pytest.raises(ConfigError, match="<yaml>"):
        load_train_config(p)


def test_recipe_duplicate_keys_and_binary_files_are_refused(tmp_path):
    p = tmp_path / "r.yaml"
    p.write_text(SMOKE.read_text() + "\nseed: 7\n")  # smoke.yaml already has a seed
    with pytest.raises(ConfigError, match=r"r.yaml: seed: key given twice"):
        load_train_config(p)
    p.write_bytes(b"\xff\xd8\xff\xe0 JFIF")
    with pytest.raises(ConfigError, match=r"r.yaml: <file>: not a UTF-8 text file"):
        load_train_config(p)


def test_recipe_defaults_are_the_tasks_and_reward_keys_its_fields():
    """EnvConfig states the task's defaults (it cannot import the torch task to read them):
    they must not drift from ReachTask's signature, nor env.reward's keys from RewardWeights."""
    import dataclasses
    import inspect

    from dhlearn.reach.task import ReachTask, RewardWeights
    from dhlearn.train import _REWARD_KEYS, EnvConfig

    sig = inspect.signature(ReachTask.__init__).parameters
    env = EnvConfig()
    for name in ("robot", "start", "action_scale", "success_threshold", "terminate_on_success", "ik_feature"):
        assert getattr(env, name) == sig[name].default, name
    assert _REWARD_KEYS == tuple(f.name for f in dataclasses.fields(RewardWeights))
    cfg = parse_train_config({"name": "x", "algo": "ppo", "total_timesteps": 10})  # every section omitted
    assert cfg.env == env and cfg.seed == 0 and cfg.algo_kwargs == {} and not cfg.pretrain.enabled


def test_algo_kwargs_are_typed_per_algorithm():
    base = {"name": "x", "total_timesteps": 10}
    cfg = parse_train_config(dict(base, algo="sac", algo_kwargs={"ent_coef": "auto", "buffer_size": 100, "tau": None}))
    assert cfg.algo_kwargs == {"ent_coef": "auto", "buffer_size": 100}
    for algo, kw, field in [("ppo", {"gamma": 1.5}, "algo_kwargs.gamma"), ("ppo", {"normalize_advantage": 1}, "algo_kwargs.normalize_advantage"),
                            ("sac", {"n_steps": 8}, "algo_kwargs.n_steps"), ("sac", {"ent_coef": [1]}, "algo_kwargs.ent_coef")]:
        with pytest.raises(ConfigError) as err:
            parse_train_config(dict(base, algo=algo, algo_kwargs=kw), "r.yaml")
        assert err.value.field == field


def test_smoke_training_writes_a_complete_run_and_eval_cli_reads_it(tmp_path, capsys):
    from dhlearn.cli import main

    assert main(["train", str(SMOKE), "--out", str(tmp_path), "--no-progress"]) == 0
    run = tmp_path / "smoke"
    for name in ("config.yaml", "model.zip", "eval.json", "curve.json", "learning_curve.png"):
        assert (run / name).is_file() and (run / name).stat().st_size > 0, name
    assert (run / "config.yaml").read_text() == SMOKE.read_text()
    assert list((run / "tb").rglob("events.out.tfevents.*"))
    rep = json.loads((run / "eval.json").read_text())
    assert rep["n_goals"] == 64 and rep["goal_seed"] == EVAL_SEED and 0.0 <= rep["success_rate"] <= 1.0
    assert rep["timesteps"] >= 1024
    assert rep["pretrain"]["teacher"] == "ik" and rep["pretrain"]["samples"] == 8 * 16
    curve = json.loads((run / "curve.json").read_text())
    assert curve[0]["timesteps"] == 0 and curve[-1]["timesteps"] == rep["timesteps"]
    # a second run of the same name refuses to overwrite without --force
    capsys.readouterr()
    assert main(["train", str(SMOKE), "--out", str(tmp_path), "--no-progress"]) == 1
    assert "force" in capsys.readouterr().err
    assert main(["eval", str(run), "--goals", "32", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n_goals"] == 32 and out["goal_seed"] == EVAL_SEED
    assert main(["eval", str(tmp_path / "nothing")]) == 1


def test_training_is_reproducible_from_the_seed(tmp_path):
    import torch
    from stable_baselines3 import PPO

    data = _smoke_data(total_timesteps=512, eval={"goals": 8, "curve_goals": 8, "curve_every_s": 100.0})
    params = []
    for k in range(2):
        cfg = parse_train_config(data, str(SMOKE))
        run = train(cfg, tmp_path / f"r{k}", progress=False, config_text="x")
        params.append(PPO.load(run / "model.zip", device="cpu").policy.state_dict())
    for key in params[0]:
        torch.testing.assert_close(params[0][key], params[1][key], rtol=0, atol=0)


def test_behaviour_cloning_copies_the_ik_teacher(tmp_path):
    """The warm start makes the untrained policy act like the IK-feature controller: its
    deterministic actions on fresh states are far closer to the teacher's than before."""
    import torch
    from stable_baselines3 import PPO

    from dhlearn.pretrain import PretrainConfig, ik_teacher, pretrain_policy
    from dhlearn.reach.vec_env import ReachVecEnv

    torch.manual_seed(0)
    venv = ReachVecEnv(64, seed=3)
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=64, seed=0, device="cpu",
                policy_kwargs={"net_arch": [64, 64], "log_std_init": -1.5})
    teacher = ik_teacher(venv.task)
    probe = ReachVecEnv(256, seed=100)  # fresh goals, from the home pose as in training
    obs = probe.reset()

    def gap() -> float:
        return float(np.mean((model.predict(obs, deterministic=True)[0] - teacher(obs).numpy()) ** 2))

    before = gap()
    rep = pretrain_policy(model, venv, PretrainConfig(teacher="ik", steps=60, epochs=30, batch_size=256),
                          gamma=0.98, seed=0)
    assert rep["samples"] == 60 * 64 and rep["teacher_episodes"] > 0
    assert gap() < 0.2 * before


def test_sac_smoke_training(tmp_path):
    data = _smoke_data(
        name="sac_smoke", algo="sac", total_timesteps=192,
        env={"num_envs": 4}, algo_kwargs={"learning_starts": 64, "batch_size": 32, "buffer_size": 1000},
        pretrain={"teacher": "none"},
        eval={"goals": 8, "curve_goals": 8, "curve_every_s": 100.0},
    )
    run = train(parse_train_config(data, "sac.yaml"), tmp_path, progress=False, config_text="x")
    assert (run / "model.zip").is_file() and json.loads((run / "eval.json").read_text())["algo"] == "sac"


def test_curve_evaluations_are_not_counted_as_training_time(tmp_path, monkeypatch):
    """Each learning-curve evaluation is timed and taken off the training clock (curve points,
    max_wall_s, the learning-rate schedule): with evaluations made slow on purpose, the run still
    trains for max_wall_s, and training + evaluation time add up to the call's wall time."""
    import time

    import dhlearn.train as train_mod

    slow_s = 0.25
    real = train_mod.evaluate_model

    def slow_eval(*a, **k):
        time.sleep(slow_s)
        return real(*a, **k)

    monkeypatch.setattr(train_mod, "evaluate_model", slow_eval)
    wall = 1.0
    data = _smoke_data(total_timesteps=10_000_000, max_wall_s=wall, pretrain={"teacher": "none"},
                       eval={"goals": 8, "curve_goals": 8, "curve_every_s": 0.2})
    t0 = time.perf_counter()
    run = train(parse_train_config(data, str(SMOKE)), tmp_path, progress=False, config_text="x")
    call_s = time.perf_counter() - t0
    rep = json.loads((run / "eval.json").read_text())
    curve = json.loads((run / "curve.json").read_text())
    assert rep["stopped_by_max_wall"] and wall <= rep["train_wall_s"] < wall + 1.0
    assert rep["curve_eval_wall_s"] >= slow_s * len(curve)  # every curve point's evaluation was timed
    assert len(curve) >= 5  # evaluations every 0.2 s of training: at 0, 0.2, ..., 1 s, and the final one
    assert call_s >= rep["train_wall_s"] + rep["curve_eval_wall_s"]  # counted once, not twice
    walls = [p["wall_s"] for p in curve]
    assert walls[0] < 0.05 and walls == sorted(walls) and walls[-1] == pytest.approx(rep["train_wall_s"], abs=0.05)
    assert all(b - a >= 0.2 - 0.05 for a, b in zip(walls[:-2], walls[1:-1]))  # spaced in training time
    assert all(0.0 <= p["eval_within_1mm"] <= p["eval_success_final"] for p in curve)


def test_ppo_recipe_takes_the_lm_ik_feature_and_a_stateful_actuator(tmp_path):
    """A PPO recipe on the APG task (lm_ik slices, delay + noise actuator): it validates, trains,
    and reloads with the same task (whose exported graph then takes the q_ik input)."""
    from dhlearn.policy.export import GOAL_IK_INPUT, graph_inputs, load_run

    cfg = load_train_config(ROOT / "configs" / "train" / "reach_ppo_random.yaml")
    assert cfg.env.lm_ik and cfg.env.actuator.delay_steps == 1 and not cfg.pretrain.enabled
    kw = cfg.env.task_kwargs()
    assert kw["lm_ik"] and kw["actuator"].describe() == "delay 1 period, noise 0.1 deg"
    for bad, field in [({"actuator": {"delay_steps": -1}}, "env.actuator"),
                       ({"actuator": {"noise_std_deg": -0.1}}, "env.actuator"),
                       ({"actuator": {"jerk": 1}}, "env.actuator.jerk"), ({"lm_ik": 1}, "env.lm_ik")]:
        with pytest.raises(ConfigError) as err:
            parse_train_config(_smoke_data(env=dict({"num_envs": 4}, **bad)), "r.yaml")
        assert err.value.field == field
    text = yaml.safe_dump(_smoke_data(
        total_timesteps=256, pretrain={"teacher": "none"}, eval={"goals": 8, "curve_goals": 8, "curve_every_s": 100.0},
        env={"num_envs": 8, "start": "random", "ik_feature": False, "lm_ik": True,
             "actuator": {"delay_steps": 1, "noise_std_deg": 0.1}}))
    run = train(parse_train_config(yaml.safe_load(text), "lm.yaml"), tmp_path, progress=False, config_text=text)
    rep = json.loads((run / "eval.json").read_text())
    assert rep["actuator"] == "delay 1 period, noise 0.1 deg" and rep["task"]["lm_ik"] is True
    loaded = load_run(run)
    assert loaded["task"].lm_ik and loaded["model"].observation_space.shape == (loaded["task"].obs_dim,)
    assert graph_inputs(loaded["task"])[-1] == GOAL_IK_INPUT


def test_shipped_policy_reproduces_its_evaluation_report():
    """The shipped default policy: small, and its eval.json is what evaluating it gives."""
    from stable_baselines3 import PPO

    from dhlearn.evaluate import evaluate_model

    assert SHIPPED_RUN.is_dir(), "the default policy runs/reach_ppo is missing"
    model_path = SHIPPED_RUN / "model.zip"
    assert model_path.stat().st_size < 400_000
    cfg = load_train_config(SHIPPED_RUN / "config.yaml")
    rep = json.loads((SHIPPED_RUN / "eval.json").read_text())
    assert rep["n_goals"] == 1000 and rep["goal_seed"] == EVAL_SEED
    assert rep["success_rate"] >= 0.99  # the shipped policy's target (README), within 5 mm
    model = PPO.load(model_path, device="cpu")
    again = evaluate_model(model, cfg.env.task_kwargs(), n_goals=1000)
    assert again["success_rate"] == pytest.approx(rep["success_rate"], abs=RATE_TOL)
    assert again["final_distance_m"]["median"] == pytest.approx(rep["final_distance_m"]["median"], rel=0.05)
