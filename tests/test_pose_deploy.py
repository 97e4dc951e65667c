"""The pose-reach policy exported and deployed: graph inputs ``goal_rot`` and ``q_ik`` (full pose).

``runs/pose_apg`` (paper6r, ``env.pose`` + ``env.lm_ik``) -> ONNX with the goal orientation as an
input and the tool orientation as an output; the host solves the goal pose's full-pose LM IK at
goal time. References: SB3's ``predict`` on the env's own observation and the env's action map
(not the traced module), the arm's FK, SciPy's ``Rotation`` for the final angle, and the
simulator's own joints after ``dhlearn deploy --goal X Y Z --rpy R P Y --deg`` over a pty.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dhlearn.deploy import DeployError, deploy
from dhlearn.policy.export import export_policy, load_run, random_states
from dhlearn.policy.runtime import PolicyRuntime
from dhlearn.protocol.messages import McuState
from dhlearn.reach import goal_ik
from dhlearn.rotations import matrix_to_rpy, rpy_to_matrix
from policy_helpers import SHIPPED_RUNS
from test_deploy import RELAXED_SIM, Sim

RUN = SHIPPED_RUNS / "pose_apg"
TOL_ONNX = 1e-5  # rad (targets) / 1 (actions): ONNX Runtime vs SB3 predict, both float32
TOL_FK = 1e-6  # m and 1: the graph's tool position and rotation vs float64 FK (float32 graph)
TOL_REACH_M = 0.005  # m: the pose success, position
TOL_REACH_DEG = 2.0  # deg: and orientation
START_S = 30.0  # s: a subprocess's start-up on a loaded 2-core host
# s: the deploy's link timeout. tests/test_deploy.py's 2 s once saw no INFO within 2 s in a whole-suite run at
# load 8 (nice 10; this test alone passed at that load); a slower answer still fails here, a lost one too
LINK = ("--link-timeout", "5")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    assert (RUN / "model.zip").exists(), f"no shipped pose run at {RUN}"  # shipped: its absence is a failure
    onnx_path, meta_path = export_policy(RUN, tmp_path_factory.mktemp("pose"), check_states=32)
    return onnx_path, meta_path, load_run(RUN)


def test_the_graph_takes_the_goal_orientation_and_matches_sb3(exported):
    onnx_path, meta_path, loaded = exported
    rt = PolicyRuntime(onnx_path)
    meta = json.loads(meta_path.read_text())
    assert rt.meta.input_names == ["q", "q_target", "goal", "goal_rot", "q_ik"]
    assert rt.meta.output_names[-1] == "tool_rotation"
    assert meta["goal_pose"]["angle_tol_deg"] == pytest.approx(TOL_REACH_DEG)
    assert meta["goal_ik"]["target"] == "pose"
    from dhlearn.reach.goal_ik_pose import solve_goal_ik_pose

    assert meta["goal_ik"]["solver"] == f"{solve_goal_ik_pose.__module__}.{solve_goal_ik_pose.__name__}"
    task, model = loaded["task"], loaded["model"]
    q, qt, goal, goal_rot, q_ik = random_states(task, 64, seed=5)
    assert bool((q_ik[:, -1] == 0).any() and (q_ik[:, -1] == 1).any())  # both cases checked
    with torch.no_grad():
        obs = task.observe(q, qt, torch.cat((goal, goal_rot), -1), q_ik)
    action = np.clip(model.predict(obs.numpy(), deterministic=True)[0], -1, 1)
    with torch.no_grad():
        q_next = task.action_map(qt, torch.as_tensor(action, dtype=qt.dtype)).numpy()
    r = rt.run(q=q.numpy(), q_target=qt.numpy(), goal=goal.numpy(), goal_rot=goal_rot.numpy(), q_ik=q_ik.numpy())
    assert np.abs(r["q_target_next"] - q_next).max() < TOL_ONNX
    assert np.abs(r["action"] - action).max() < TOL_ONNX
    T = task.robot.double().fk(q.double()).numpy()
    assert np.abs(r["tool_position"] - T[:, :3, 3]).max() < TOL_FK
    assert np.abs(r["tool_rotation"] - T[:, :3, :3].reshape(-1, 9)).max() < TOL_FK


def test_goal_time_inputs_are_the_rotation_and_the_full_pose_ik(exported):
    onnx_path, _, loaded = exported
    rt = PolicyRuntime(onnx_path)
    task = loaded["task"]
    rng = np.random.default_rng(3)
    lo, hi = task.lower.double().numpy(), task.upper.double().numpy()
    q_goal, q0 = lo + rng.random(6) * (hi - lo), lo + rng.random(6) * (hi - lo)
    # the goal as the training task holds it (float32), so the solves can be compared bit for bit
    T = task.robot.double().fk(torch.as_tensor(q_goal)).numpy().astype(np.float32).astype(np.float64)
    q0 = q0.astype(np.float32).astype(np.float64)
    fixed = rt.goal_inputs(T[:3, 3], q0, T[:3, :3])
    assert np.array_equal(fixed["goal_rot"], T[:3, :3].reshape(9))
    q_ik = fixed["q_ik"]
    assert q_ik[-1] == 1.0
    Tq = task.robot.double().fk(torch.as_tensor(q_ik[:6])).numpy()
    assert np.linalg.norm(Tq[:3, 3] - T[:3, 3]) < 1e-5
    assert Rotation.from_matrix(T[:3, :3] @ Tq[:3, :3].T).magnitude() < 1e-5
    # the training task's solve, bit for bit (same seeds, same dtype)
    want = task.solve_ik(torch.as_tensor(np.concatenate((T[:3, 3], T[:3, :3].reshape(9)))[None], dtype=task.dtype),
                         torch.as_tensor(q0[None], dtype=task.dtype), torch.Generator().manual_seed(goal_ik.GOAL_IK_RNG_SEED))
    np.testing.assert_array_equal(np.asarray(q_ik, dtype=np.float32), want[0].numpy())
    with pytest.raises(ValueError, match="orientation"):
        rt.goal_inputs(T[:3, 3], q0)  # a pose policy needs the orientation
    with pytest.raises(ValueError, match="not a rotation"):
        rt.goal_inputs(T[:3, 3], q0, 2 * T[:3, :3])


def test_deploy_rpy_reaches_the_pose_on_mcu_sim(exported, tmp_path):
    onnx_path, _, loaded = exported
    robot = loaded["task"].robot.double()
    lo, hi = robot.lower.numpy(), robot.upper.numpy()
    q_goal = lo + np.random.default_rng(8).random(6) * (hi - lo)
    T = robot.fk(torch.as_tensor(q_goal)).numpy()
    rpy_deg = [math.degrees(a) for a in matrix_to_rpy(T[:3, :3])]
    assert np.allclose(rpy_to_matrix(np.radians(rpy_deg)), T[:3, :3], atol=1e-9)
    sim = Sim(*RELAXED_SIM)
    try:
        T0 = robot.fk(robot.home).numpy()  # mcu-sim starts at the config's home pose
        assert Rotation.from_matrix(T[:3, :3] @ T0[:3, :3].T).magnitude() > math.radians(10)  # a real turn
        out_json = tmp_path / "r.json"
        proc = subprocess.Popen([sys.executable, "-m", "dhlearn.cli", "deploy", str(onnx_path), "--port", sim.port,
                                 "--goal", *[repr(float(v)) for v in T[:3, 3]], "--rpy", *[repr(v) for v in rpy_deg],
                                 "--deg", "--timeout", "20", "--json", str(out_json), "--quiet", *LINK],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = proc.communicate(timeout=START_S + 30)
        assert proc.returncode == 0, out + err
        res = json.loads(out_json.read_text())
        assert res["outcome"] == "success" and res["error_m"] < TOL_REACH_M and res["error_deg"] < TOL_REACH_DEG
        # the simulator's own joints after the run: disabled, holding, on the goal pose
        st = sim.state()
        assert st.state == McuState.DISABLED
        Tf = robot.fk(torch.as_tensor(st.q, dtype=torch.float64)).numpy()
        d = float(np.linalg.norm(Tf[:3, 3] - T[:3, 3]))
        ang = math.degrees(Rotation.from_matrix(T[:3, :3] @ Tf[:3, :3].T).magnitude())
        assert d < TOL_REACH_M and ang < TOL_REACH_DEG, f"mcu-sim's final tool is {d * 1e3:.3f} mm, {ang:.3f} deg off"
    finally:
        sim.stop()


def test_deploy_refuses_a_missing_or_a_stray_orientation_before_connecting(exported, capsys):
    from dhlearn.cli import main

    onnx_path, _, _ = exported
    assert main(["deploy", str(onnx_path), "--port", "/dev/null/none", "--goal", "0.3", "0.1", "-0.2"]) == 2
    assert "needs the goal orientation" in capsys.readouterr().err
    assert main(["deploy", str(onnx_path), "--port", "/dev/null/none", "--goal", "0.3", "0.1", "-0.2",
                 "--rpy", "0", "0", "0", "--on-mcu"]) == 2
    assert "host mode" in capsys.readouterr().err
    with pytest.raises(DeployError, match="needs the goal orientation"):
        deploy(onnx_path, "/dev/null/none", [0.3, 0.1, -0.2])
    with pytest.raises(DeployError, match="tol_deg"):
        deploy(onnx_path, "/dev/null/none", [0.3, 0.1, -0.2], rotation=np.eye(3), tol_deg=0.0)


@pytest.mark.parametrize("edit, field", [
    (lambda m: m.pop("goal_pose"), "goal_ik.target"),  # a pose IK with no orientation to solve for
    (lambda m: m["goal_ik"].update(target="sideways"), "goal_ik.target"),
    (lambda m: m["inputs"][3].update(shape=["batch", 3]), "goal_pose.input"),
    (lambda m: m["goal_pose"].update(angle_tol_deg=0), "goal_pose.angle_tol_deg"),
    (lambda m: m["goal_ik"].update(solver="dhlearn.reach.goal_ik.solve_goal_ik"), "goal_ik.solver"),  # wrong for a pose
])
def test_bad_pose_metadata_is_refused_by_field(exported, edit, field):
    from dhlearn.policy.metadata import PolicyError, parse_metadata

    _, meta_path, _ = exported
    meta = json.loads(meta_path.read_text())
    edit(meta)
    if field == "goal_ik.target" and "goal_pose" not in meta:  # its input then has no section either
        meta["inputs"] = [i for i in meta["inputs"] if i["name"] != "goal_rot"]
    with pytest.raises(PolicyError, match=field.replace(".", r"\.")):
        parse_metadata(meta, "policy.json")


def test_the_mcu_side_refuses_a_pose_policy(exported, tmp_path):
    """SET_GOAL carries a position only: export --target c refuses a graph with a goal orientation,
    with or without the goal IK (a policy.json without goal_ik reaches the goal_pose check)."""
    from dhlearn.policy.export_c import CExportError, export_c

    onnx_path, meta_path, _ = exported
    meta = json.loads(meta_path.read_text())
    meta.pop("goal_ik")
    edited = tmp_path / "policy.json"
    edited.write_text(json.dumps(meta))
    with pytest.raises(CExportError, match="goal orientation"):
        export_c(onnx_path, edited, tmp_path / "c")
    assert not (tmp_path / "c").exists()  # nothing written


def test_the_ros_bridge_refuses_a_pose_policy_at_load(exported):
    """The bridge's policy goal mode takes position goals (PointStamped): a pose policy is refused when
    it is loaded, by name, not at its first goal."""
    from dhlearn.ros.goals import load_policy

    onnx_path, _, _ = exported
    with pytest.raises(ValueError, match="pose-reach policy.*goal_rot"):
        load_policy(str(onnx_path))
