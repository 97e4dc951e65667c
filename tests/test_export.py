"""Policy export (ONNX + metadata) and the torch-free runtime.

References are independent of the exporter's own module: the env's observation
(:meth:`dhlearn.reach.task.ReachTask.observe`), SB3's ``model.predict(..., deterministic=True)`` and the
env's action map, and dhlearn's float64 FK. Budget: about 20 s (two tiny training runs).
"""

from __future__ import annotations

import hashlib
import json
import pickle
import subprocess
import sys

import numpy as np
import onnx
import pytest
import torch

from dhlearn.config import load_robot_config
from dhlearn.policy.export import OPSET, export_policy, random_states
from dhlearn.policy.metadata import PolicyError, load_metadata
from dhlearn.policy.runtime import PolicyRuntime
from policy_helpers import make_trained_run

N_STATES = 1000
TOL_TARGET = 1e-5  # rad: ONNX Runtime vs the torch policy (the export check's bound)
TOL_ACTION = 1e-5  # dimensionless
TOL_TOOL = 1e-6  # m: float32 FK in the graph vs float64 FK


@pytest.fixture(scope="module", params=["ppo", "sac"])
def exported(request, tmp_path_factory):
    run = make_trained_run(tmp_path_factory.mktemp(request.param) / f"tiny_{request.param}", request.param,
                           steps=256 if request.param == "ppo" else 96)
    onnx_path, meta_path = export_policy(run, run / "export")
    return run, onnx_path, meta_path


def _load_model(run, algo):
    from stable_baselines3 import PPO, SAC

    return (PPO if algo == "ppo" else SAC).load(run / "model.zip", device="cpu")


def _reference(run, algo, q, qt, goal):
    """Env observation -> SB3 predict -> env action map: the torch path the env runs."""
    from dhlearn.reach.task import ReachTask

    task = ReachTask()
    model = _load_model(run, algo)
    with torch.no_grad():
        obs = task.observe(q, qt, goal).numpy()
        action = model.predict(obs, deterministic=True)[0]
        q_next = task.action_map(qt, torch.as_tensor(action)).numpy()
    return obs, action, q_next


def test_onnx_runtime_equals_torch_policy(exported):
    run, onnx_path, meta_path = exported
    algo = json.loads(meta_path.read_text())["run"]["algo"]
    from dhlearn.reach.task import ReachTask

    q, qt, goal = random_states(ReachTask(), N_STATES, seed=123)
    _, action, q_next = _reference(run, algo, q, qt, goal)
    rt = PolicyRuntime(onnx_path)
    out = rt.step(q.numpy(), qt.numpy(), goal.numpy())
    assert out.q_target_next.shape == (N_STATES, 6)
    assert np.max(np.abs(out.q_target_next - q_next)) < TOL_TARGET
    assert np.max(np.abs(out.action - np.clip(action, -1, 1))) < TOL_ACTION
    # the targets really move (the policy is not a no-op) and stay inside the limits
    assert np.max(np.abs(out.q_target_next - qt.numpy())) > 1e-3
    cfg = load_robot_config()
    assert np.all(out.q_target_next >= np.asarray(cfg.lower) - 1e-6)
    assert np.all(out.q_target_next <= np.asarray(cfg.upper) + 1e-6)
    # tool point of the input q, against float64 FK
    from dhlearn.robot import load_robot

    p = load_robot().fk(q.double())[:, :3, 3].numpy()
    assert np.max(np.abs(out.tool_position - p)) < TOL_TOOL
    # single-state calls give the same as the batch
    one = rt.step(q[7].numpy(), qt[7].numpy(), goal[7].numpy())
    assert one.q_target_next.shape == (6,)
    np.testing.assert_allclose(one.q_target_next, out.q_target_next[7], atol=1e-7)


def test_metadata_contents(exported):
    run, onnx_path, meta_path = exported
    meta = json.loads(meta_path.read_text())
    cfg = load_robot_config("paper6r")
    r = meta["robot"]
    assert r["config_hash"] == cfg.config_hash()
    assert r["limits_hash"] == cfg.limits_hash()
    assert r["joint_names"] == list(cfg.joint_names)
    assert r["lower"] == list(cfg.lower) and r["upper"] == list(cfg.upper)
    assert meta["control"]["rate_hz"] == cfg.control.rate_hz == 20.0
    # action scaling: step = action_scale * v_max * dt (action_scale 1 in these runs; the env's
    # float32 robot rounds v_max to float32, and the metadata records what the graph uses)
    np.testing.assert_allclose(meta["action"]["step_rad"], np.asarray(cfg.velocity) * cfg.control.dt, rtol=1e-7)
    assert meta["action"]["clip"] == [-1.0, 1.0] and meta["action"]["targets_clipped_to_limits"]
    # observation layout: contiguous slices covering obs_dim
    lay = meta["observation"]["layout"]
    assert lay[0]["start"] == 0
    assert all(a["start"] + a["size"] == b["start"] for a, b in zip(lay, lay[1:]))
    assert lay[-1]["start"] + lay[-1]["size"] == meta["observation"]["dim"] == 4 * 6 + 20  # with the IK slices
    # inputs/outputs as in the graph, opset 17, hash of the file
    model = onnx.load(str(onnx_path))
    assert [i.name for i in model.graph.input] == [i["name"] for i in meta["inputs"]] == ["q", "q_target", "goal"]
    assert [o.name for o in model.graph.output] == [o["name"] for o in meta["outputs"]]
    for spec, vi in zip(meta["inputs"], model.graph.input):
        dims = [d.dim_param or d.dim_value for d in vi.type.tensor_type.shape.dim]
        assert dims == spec["shape"]
    assert {o.domain: o.version for o in model.opset_import}[""] == OPSET == 17
    assert meta["onnx"]["sha256"] == hashlib.sha256(onnx_path.read_bytes()).hexdigest()
    assert meta["check"]["max_abs_diff"]["q_target_next"] < TOL_TARGET
    m = load_metadata(onnx_path)  # finds policy.json next to policy.onnx
    assert m.limits_hash() == cfg.limits_hash() and m.n_joints == 6 and m.dt == pytest.approx(0.05)


def test_vecnormalize_statistics_inside_graph(tmp_path):
    from stable_baselines3.common.vec_env import VecNormalize

    from dhlearn.reach.task import ReachTask
    from dhlearn.reach.vec_env import ReachVecEnv

    run = make_trained_run(tmp_path / "tiny_vn", "ppo", steps=64)
    vn = VecNormalize(ReachVecEnv(4, seed=1), norm_reward=False, clip_obs=5.0)
    vn.reset()
    for _ in range(30):
        vn.step(np.random.default_rng(0).uniform(-1, 1, (4, 6)).astype(np.float32))
    assert np.max(np.abs(vn.obs_rms.mean)) > 1e-3  # statistics that do something
    vn.save(str(run / "vecnormalize.pkl"))
    onnx_path, meta_path = export_policy(run, tmp_path / "out", check_states=200)
    assert json.loads(meta_path.read_text())["observation"]["normalization"]["kind"] == "vecnormalize"
    q, qt, goal = random_states(ReachTask(), 500, seed=5)
    task = ReachTask()
    model = _load_model(run, "ppo")
    with open(run / "vecnormalize.pkl", "rb") as f:
        stats = pickle.load(f)
    with torch.no_grad():
        obs = stats.normalize_obs(task.observe(q, qt, goal).numpy())
        q_next = task.action_map(qt, torch.as_tensor(model.predict(obs, deterministic=True)[0])).numpy()
    out = PolicyRuntime(onnx_path).step(q.numpy(), qt.numpy(), goal.numpy())
    assert np.max(np.abs(out.q_target_next - q_next)) < TOL_TARGET


def test_runtime_rejects_bad_inputs(exported):
    _, onnx_path, _ = exported
    rt = PolicyRuntime(onnx_path)
    q = np.zeros(6)
    with pytest.raises(PolicyError, match="shape"):
        rt.step(np.zeros(5), q, np.zeros(3))
    with pytest.raises(PolicyError, match="non-finite"):
        rt.step(np.array([0, 0, np.nan, 0, 0, 0]), q, np.zeros(3))
    with pytest.raises(PolicyError, match="non-finite"):
        rt.step(q, q, [0.1, np.inf, 0])
    with pytest.raises(PolicyError, match="batch"):
        rt.step(np.zeros((2, 6)), np.zeros((3, 6)), np.zeros((2, 3)))


def test_nan_weights_hold_targets_in_graph(tmp_path):
    """A policy that outputs NaN actions: the graph holds the current targets (NaN -> 0)."""
    run = make_trained_run(tmp_path / "tiny_nan", "ppo", steps=64)
    from stable_baselines3 import PPO

    model = PPO.load(run / "model.zip", device="cpu")
    with torch.no_grad():
        model.policy.action_net.bias.fill_(float("nan"))
    model.save(run / "model.zip")
    onnx_path, _ = export_policy(run, tmp_path / "out", check_states=10)
    qt = np.array([0.1, -0.4, -0.2, 0.3, -0.8, 0.2])
    out = PolicyRuntime(onnx_path).step(qt + 0.01, qt, [0.3, 0.1, -0.2])
    np.testing.assert_allclose(out.q_target_next, qt, atol=1e-7)


def test_runtime_refuses_nan_output_and_mismatched_files(exported, tmp_path):
    _, onnx_path, meta_path = exported
    meta = json.loads(meta_path.read_text())
    # a graph with the same interface whose q_target_next is NaN
    from onnx import TensorProto, helper

    n = 6
    inputs = [helper.make_tensor_value_info(i["name"], TensorProto.FLOAT, i["shape"]) for i in meta["inputs"]]
    outputs = [helper.make_tensor_value_info(o["name"], TensorProto.FLOAT, o["shape"]) for o in meta["outputs"]]
    nan = helper.make_tensor("nan", TensorProto.FLOAT, [1], [float("nan")])
    nodes = [
        helper.make_node("Mul", ["q_target", "nan"], ["q_target_next"]),
        helper.make_node("Identity", ["goal"], ["tool_position"]),
        helper.make_node("Sub", ["q", "q"], ["action"]),
    ]
    g = helper.make_graph(nodes, "nan_policy", inputs, outputs, initializer=[nan])
    bad = tmp_path / "policy.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)]), str(bad))
    # metadata copied unchanged: the SHA-256 check catches the swap
    (tmp_path / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(PolicyError, match="SHA-256"):
        PolicyRuntime(bad)
    meta["onnx"]["sha256"] = hashlib.sha256(bad.read_bytes()).hexdigest()
    (tmp_path / "policy.json").write_text(json.dumps(meta))
    rt = PolicyRuntime(bad)
    with pytest.raises(PolicyError, match="not finite"):
        rt.step(np.zeros(n), np.zeros(n), np.zeros(3))
    # metadata missing
    (tmp_path / "policy.json").unlink()
    with pytest.raises(PolicyError, match="cannot read the policy metadata"):
        PolicyRuntime(bad)


TORCH_FREE = r"""
import sys
sys.modules["torch"] = None  # any 'import torch' now raises ImportError
import dhlearn.deploy, dhlearn.policy.runtime, dhlearn.commands.deploy, dhlearn.commands.export
from dhlearn.policy.runtime import PolicyRuntime
rt = PolicyRuntime(sys.argv[1])
out = rt.step([0.0, -0.5, -0.3, 0.0, -0.9, 0.0], [0.0, -0.5, -0.3, 0.0, -0.9, 0.0], [0.3, 0.1, -0.2])
assert sys.modules["torch"] is None
print("OK", out.q_target_next.tolist())
"""


def test_deploy_and_runtime_import_without_torch(exported):
    _, onnx_path, _ = exported
    r = subprocess.run([sys.executable, "-c", TORCH_FREE, str(onnx_path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("OK")


def test_export_cli(exported, tmp_path, capsys):
    from dhlearn.cli import main

    run, _, _ = exported
    assert main(["export", str(run), "--out", str(tmp_path / "cli"), "--check-states", "50"]) == 0
    out = capsys.readouterr().out
    assert "policy.onnx" in out and "limits hash 0x" in out
    assert (tmp_path / "cli" / "policy.json").exists()
    assert main(["export", str(tmp_path / "no_such_run")]) == 1
    assert "no training run" in capsys.readouterr().err


def test_metadata_is_typed_and_refuses_unknown_or_wrong_fields(exported, tmp_path):
    """policy.json is walked into typed sections: unknown keys, wrong types and limits that are
    not ordered are errors naming the file and the field."""
    from dhlearn.policy.metadata import parse_metadata

    _, _, meta_path = exported
    doc = json.loads(meta_path.read_text())
    m = parse_metadata(doc, "p.json")
    assert m.robot.lower == tuple(doc["robot"]["lower"]) and m.onnx.sha256 == doc["onnx"]["sha256"]
    assert m.input_names == ["q", "q_target", "goal"] and m.raw == doc
    cases = [
        (lambda d: d.__setitem__("colour", 1), "colour: unknown field"),
        (lambda d: d["robot"].__setitem__("lenght", 1), "robot.lenght: unknown field"),
        (lambda d: d["robot"].__setitem__("limits_hash", -1), "robot.limits_hash: must be >= 0"),
        (lambda d: d["robot"].__setitem__("limits_hash", 2**32), "robot.limits_hash: must be <= 4.29497e+09"),
        (lambda d: d["robot"]["upper"].__setitem__(2, -10.0), "robot.lower[2]: robot limits must have lower < upper"),
        (lambda d: d["robot"]["lower"].pop(), "robot.lower: must be a list of 6 entries, got 5"),
        (lambda d: d["control"].__setitem__("rate_hz", "fast"), "control.rate_hz: expected a number"),
        (lambda d: d["inputs"][0].pop("shape"), "inputs[0].shape: missing required field"),
        (lambda d: d.__setitem__("format_version", 2), "format_version: 2 is not supported"),
        (lambda d: d.__setitem__("format", "other"), "format is 'other'"),
    ]
    for mutate, fragment in cases:
        d = json.loads(meta_path.read_text())
        mutate(d)
        p = tmp_path / "policy.json"
        p.write_text(json.dumps(d))
        with pytest.raises(PolicyError) as e:
            load_metadata(p)
        assert str(e.value).startswith(f"{p}: ") and fragment in str(e.value), str(e.value)
