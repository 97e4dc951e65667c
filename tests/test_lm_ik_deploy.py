"""``lm_ik`` policies exported and deployed: the graph's extra input ``q_ik``, solved on the host.

The shipped runs ``runs/reach_apg_lmik`` (paper6r) and ``runs/reach_apg_lmik_ur5`` observe the
goal's batched LM IK answer (dhlearn.reach.goal_ik), solved once when the goal is set. Checked here:

- ONNX Runtime on the exported graph against SB3's own ``predict`` on the env's observation and
  the env's action map (not the exporter's traced module), on states with and without a
  converged answer; ``policy.json``'s ``goal_ik`` section is goal_ik.py's constants;
- the runtime's goal-time solve is the training task's solve, bit for bit;
- a 100-step rollout through ONNX Runtime ends where the torch policy's does, goal by goal;
- ``dhlearn deploy`` (the CLI's ``main``, in this process) over a pty to ``dhlearn mcu-sim`` from
  a random start: within 1 mm as the simulator's own joints say (FK of its state after the run);
- an unreachable goal is refused before ENABLE, naming it; ``--on-mcu``, ``mcu-sim --policy`` and
  ``export_c`` refuse such a policy with the reason (the ROS bridge runs it: tests/test_ros_lm_ik.py).

Cost. Each run is exported once for the whole session (``shipped_exports``, tests/conftest.py,
shared with tests/test_ros_lm_ik.py). Both arms go through the graph-vs-SB3 check and the
goal-time solve (the graph's constants and the goal_ik arm differ per arm); the rollout, the
deploy and the refusals run on paper6r only: they exercise the same graph code and loop, and the
per-step check already pins the UR5 graph to SB3 within TOL_ONNX.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from dhlearn.deploy import DeployError, deploy
from dhlearn.policy.export import CHECK_INVALID_EVERY, load_run, random_states
from dhlearn.policy.goal_inputs import NOT_ON_MCU
from dhlearn.policy.runtime import PolicyRuntime
from dhlearn.protocol.client import McuClient
from dhlearn.protocol.messages import McuState
from dhlearn.reach import goal_ik
from policy_helpers import LM_IK_EXPORT_CHECK_STATES, SHIPPED_RUNS

RUNS = {"paper6r": SHIPPED_RUNS / "reach_apg_lmik", "ur5": SHIPPED_RUNS / "reach_apg_lmik_ur5"}
TOL_ONNX = 1e-5  # rad (targets) / 1 (actions): ONNX Runtime vs SB3 predict, both float32
# m: final distance of the ONNX rollout vs the torch rollout, per goal. Both end 1-50 um from the goal,
# where float32 rounding (1e-7 rad on an action) makes them dither differently by up to ~30 um (measured)
TOL_ROLLOUT = 1e-4
TOL_REACH = 0.001  # m: the deploy run's success radius and the figure asked of these policies
TOL_HOLD = 1e-6  # rad: the simulator's joints at the start we drove it to (float32 on the wire)
UNREACHABLE_GOAL = (0.0, 0.0, -0.05)  # m: inside paper6r's reach bound, 9 cm from any configuration (checked below)
UNREACHABLE_MARGIN = 0.05  # m: no sampled configuration comes nearer to it than this
RELAXED_SIM = ("--watchdog-periods", "40")  # a loaded host must not trip the watchdog (tests/test_deploy.py)
LINK = ("--link-timeout", "2")


@pytest.fixture(scope="module")
def _exports(shipped_exports):
    """Each shipped run's session export (tests/conftest.py) with its loaded run: get(arm) -> (run, onnx_path, loaded)."""
    cache: dict[str, tuple] = {}

    def get(arm: str) -> tuple:
        if arm not in cache:
            run = RUNS[arm]
            cache[arm] = (run, shipped_exports(run.name, LM_IK_EXPORT_CHECK_STATES), load_run(run))
        return cache[arm]
    return get


@pytest.fixture(params=sorted(RUNS))
def exported(request, _exports):
    return _exports(request.param)


@pytest.fixture
def paper6r(_exports):
    return _exports("paper6r")


class Sim:
    """``dhlearn mcu-sim`` as a subprocess on a new pty."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet", *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.port = self.proc.stdout.readline().strip()  # type: ignore[union-attr]
        assert self.port.startswith("/dev/"), self.proc.stderr.read()  # type: ignore[union-attr]

    def state(self):
        with McuClient(self.port, timeout=2.0) as c:
            return c.get_state()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
        self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def sim():
    """One simulator for the module's two protocol tests (each leaves it DISABLED; neither needs a fresh one)."""
    s = Sim(*RELAXED_SIM)
    yield s
    s.stop()


def _sb3_reference(loaded: dict, states: tuple[torch.Tensor, ...]) -> tuple[np.ndarray, np.ndarray]:
    """SB3's deterministic ``predict`` on the env's observation, then the env's action map."""
    task, model = loaded["task"], loaded["model"]
    assert loaded["obs_norm"] is None  # APG runs observe the raw (dimensionless) observation
    q, qt, goal, q_ik = states
    with torch.no_grad():
        obs = task.observe(q, qt, goal, q_ik)
    action = model.predict(obs.numpy(), deterministic=True)[0]
    with torch.no_grad():
        q_next = task.action_map(qt, torch.as_tensor(action, dtype=qt.dtype))
    return np.clip(action, -1.0, 1.0), q_next.numpy()


def test_exported_graph_takes_q_ik_and_matches_sb3(exported):
    run, onnx_path, loaded = exported
    rt = PolicyRuntime(onnx_path)
    meta = rt.meta
    n = meta.n_joints
    assert meta.input_names == ["q", "q_target", "goal", "q_ik"] and rt.goal_input_names == ["q_ik"]
    assert next(i for i in meta.inputs if i.name == "q_ik").shape == ("batch", n + 1)
    gi = meta.goal_ik
    assert gi.solver == f"{goal_ik.__name__}.{goal_ik.solve_goal_ik.__name__}"
    assert (gi.seeds, gi.reseeds, gi.tol_m, gi.rng_seed) == (goal_ik.GOAL_IK_SEEDS, goal_ik.GOAL_IK_RESEEDS,
                                                              goal_ik.GOAL_IK_TOL, goal_ik.GOAL_IK_RNG_SEED)
    assert meta.check["max_abs_diff"]["q_target_next"] < TOL_ONNX
    task = loaded["task"]
    states = random_states(task, 64, seed=11)
    flags = states[3][:, n]
    assert bool((flags[::CHECK_INVALID_EVERY] == 0).all()) and float(flags.sum()) > 50  # both cases present
    ref_action, ref_next = _sb3_reference(loaded, states)
    out = rt.run(**{k: v.numpy() for k, v in zip(("q", "q_target", "goal", "q_ik"), states)})
    assert np.max(np.abs(out["action"] - ref_action)) < TOL_ONNX
    assert np.max(np.abs(out["q_target_next"] - ref_next)) < TOL_ONNX
    # the answer matters to the graph: zeroing the valid flag changes the targets of converged rows
    off = states[3].clone()
    off[:, n] = 0
    out_off = rt.run(q=states[0].numpy(), q_target=states[1].numpy(), goal=states[2].numpy(), q_ik=off.numpy())
    assert np.max(np.abs(out_off["q_target_next"] - out["q_target_next"])) > 1e-3


def test_runtime_goal_inputs_are_the_training_solve(exported):
    run, onnx_path, loaded = exported
    rt = PolicyRuntime(onnx_path)
    task = loaded["task"]
    g = torch.Generator().manual_seed(3)  # states without random_states' own LM solve (not needed here)
    q = task.lower + torch.rand((4, task.n), generator=g, dtype=task.dtype) * (task.upper - task.lower)
    goal = task.goals_from_uniform(torch.rand((4, task.n), generator=g, dtype=torch.float64)).to(task.dtype)
    got = rt.goal_inputs(goal.double().numpy(), q.double().numpy())["q_ik"]
    want = goal_ik.solve_goal_ik(task.robot, goal, q, torch.Generator().manual_seed(goal_ik.GOAL_IK_RNG_SEED))
    np.testing.assert_array_equal(got.astype(np.float32), want.numpy())
    one = rt.goal_inputs(goal[0].double().numpy(), q[0].double().numpy())["q_ik"]
    assert one.shape == (task.n + 1,) and one[-1] == 1.0
    # a missing q_ik is a one-line error that says where it comes from
    with pytest.raises(Exception, match=r"missing \['q_ik'\].*goal_inputs"):
        rt.step(q[0].numpy(), q[0].numpy(), goal[0].numpy())


def test_onnx_rollout_matches_torch_rollout(paper6r):
    """The evaluation's rollout (dhlearn.evaluate, ideal actuator, random starts), once with SB3's
    predict on the env's observation and once through ONNX Runtime with the host's q_ik."""
    run, onnx_path, loaded = paper6r
    kwargs = {**loaded["task_kwargs"], "actuator": None}
    from dhlearn.reach.task import MAX_EPISODE_STEPS, ReachTask

    task = ReachTask(**kwargs)
    model = loaded["model"]
    rt = PolicyRuntime(onnx_path)
    rng = np.random.default_rng(5)
    u = torch.from_numpy(rng.random((32, task.n_draw)))
    q0, qt0, goal = task.reset_from_uniform(u)
    q_ik = torch.as_tensor(rt.goal_inputs(goal.double().numpy(), q0.double().numpy())["q_ik"], dtype=task.dtype)
    final = {}
    for via in ("torch", "onnx"):
        q, qt = q0.clone(), qt0.clone()
        with torch.no_grad():
            for _ in range(MAX_EPISODE_STEPS):
                if via == "torch":
                    a = model.predict(task.observe(q, qt, goal, q_ik).numpy(), deterministic=True)[0]
                else:
                    a = rt.run(q=q.numpy(), q_target=qt.numpy(), goal=goal.numpy(), q_ik=q_ik.numpy())["action"]
                res = task.step(q, qt, goal, torch.as_tensor(a, dtype=task.dtype), q_ik=q_ik)
                q, qt = res.q, res.q_target
        final[via] = res.distance.double().numpy()
    assert np.max(np.abs(final["onnx"] - final["torch"])) < TOL_ROLLOUT
    assert (final["onnx"] < TOL_REACH).mean() == (final["torch"] < TOL_REACH).mean() >= 0.95


def _drive_to(port: str, meta, q_start: np.ndarray, deadline_s: float = 15.0) -> np.ndarray:
    """Move the simulated arm to ``q_start`` over the protocol and leave it disabled there."""
    with McuClient(port, timeout=2.0) as c:
        c.handshake(meta)
        c.enable()
        t_end = time.monotonic() + deadline_s
        while True:
            c.set_joint_targets(q_start)
            st = c.get_state()
            if np.max(np.abs(st.q - q_start)) < TOL_HOLD or time.monotonic() > t_end:
                break
            time.sleep(0.05)
        c.disable()
    assert np.max(np.abs(st.q - q_start)) < TOL_HOLD, f"the simulator did not reach the start: {st.q} vs {q_start}"
    return st.q


def test_deploy_from_random_start_reaches_within_1mm(paper6r, sim, tmp_path, capsys):
    run, onnx_path, loaded = paper6r
    rt = PolicyRuntime(onnx_path)
    meta = rt.meta
    lo, hi = np.asarray(meta.lower), np.asarray(meta.upper)
    rng = np.random.default_rng(21)
    q_start = (lo + (0.1 + 0.8 * rng.random(meta.n_joints)) * (hi - lo)).astype(np.float32).astype(np.float64)
    from dhlearn.robot import load_robot

    robot = load_robot("paper6r").double()
    q_goal = lo + rng.random(meta.n_joints) * (hi - lo)
    goal = robot.fk(torch.as_tensor(q_goal))[:3, 3].numpy()
    start = _drive_to(sim.port, meta, q_start)
    assert np.linalg.norm(robot.fk(torch.as_tensor(start))[:3, 3].numpy() - goal) > 0.05  # a real move
    out_json = tmp_path / "r.json"
    from dhlearn.cli import main

    # the CLI in this process (the mcu-sim subprocess is the other end): argument parsing, the
    # policy loaded from its file, the goal-time solve, the loop and --json, without a second start-up
    rc = main(["deploy", str(onnx_path), "--port", sim.port, "--goal", *[repr(float(v)) for v in goal],
               "--tol-mm", str(TOL_REACH * 1e3), "--timeout", "20", "--json", str(out_json), "--quiet", *LINK])
    cap = capsys.readouterr()
    assert rc == 0, cap.out + cap.err
    res = json.loads(out_json.read_text())
    assert res["outcome"] == "success" and res["error_m"] < TOL_REACH
    np.testing.assert_allclose(res["q"][0], start, atol=TOL_HOLD)  # the run started where we left the arm
    # the q_ik it fed is the goal-time solve from that start
    task = loaded["task"]  # the training task's solve (float32, like the export)
    want = task.solve_ik(torch.as_tensor(goal[None], dtype=task.dtype), torch.as_tensor(np.asarray(res["q"][:1]), dtype=task.dtype),
                         torch.Generator().manual_seed(goal_ik.GOAL_IK_RNG_SEED))
    np.testing.assert_array_equal(np.asarray(res["goal_inputs"]["q_ik"], dtype=np.float32), want[0].numpy())
    # the simulator's own joints, after the run: disabled, holding, within 1 mm of the goal
    st = sim.state()
    assert st.state == McuState.DISABLED
    d = float(np.linalg.norm(robot.fk(torch.as_tensor(st.q, dtype=torch.float64))[:3, 3].numpy() - goal))
    assert d < TOL_REACH, f"mcu-sim's final tool point is {d * 1e3:.3f} mm from the goal"


def test_unreachable_goal_refused_before_enable(paper6r, sim):
    _, onnx_path, _ = paper6r
    rt = PolicyRuntime(onnx_path)
    # independent of LM: no in-limit configuration comes near the goal, though it is within the reach bound
    from dhlearn.reach.task import ReachTask

    task = ReachTask("paper6r", dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    q = task.lower + torch.rand((100_000, task.n), generator=g, dtype=torch.float64) * (task.upper - task.lower)
    goal = torch.tensor(UNREACHABLE_GOAL, dtype=torch.float64)
    assert float((task.robot.fk_position(q) - goal).norm(dim=-1).min()) > UNREACHABLE_MARGIN
    assert float(goal.norm()) < rt.meta.reach
    home = sim.state().q
    with pytest.raises(DeployError, match=r"goal \[0\.0, 0\.0, -0\.05\] m has no in-limit IK answer.*refused"):
        deploy(rt, sim.port, UNREACHABLE_GOAL, link_timeout_s=2.0)
    st = sim.state()
    assert st.state == McuState.DISABLED  # never enabled, never moved
    np.testing.assert_array_equal(st.q, home)


def test_on_mcu_modes_refuse_lm_ik_policies(paper6r, tmp_path, capsys):
    _, onnx_path, _ = paper6r
    from dhlearn.cli import main
    from dhlearn.deploy_goal import deploy_on_mcu

    # refused before any port is opened (this one does not exist)
    with pytest.raises(DeployError, match="host mode"):
        deploy_on_mcu(onnx_path, str(tmp_path / "no-such-port"), (0.3, 0.1, 0.2))
    assert main(["mcu-sim", "--policy", str(onnx_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert NOT_ON_MCU in err and "\n" not in err
    from dhlearn.policy.export_c import CExportError, export_c

    with pytest.raises(CExportError, match="host mode"):
        export_c(onnx_path, onnx_path.with_suffix(".json"), tmp_path / "c")
    assert not (tmp_path / "c").exists()


def test_goal_ik_metadata_is_checked(paper6r, tmp_path):
    """A q_ik input with no goal_ik section, or a goal_ik arm edited after export, is refused by name."""
    from dhlearn.policy.metadata import PolicyError, load_metadata, parse_metadata

    _, onnx_path, _ = paper6r
    doc = json.loads(onnx_path.with_suffix(".json").read_text())
    no_section = {k: v for k, v in doc.items() if k != "goal_ik"}
    with pytest.raises(PolicyError, match=r"inputs\[3\]: 'q_ik' is neither a per-step input"):
        parse_metadata(no_section, "p.json")
    edited = json.loads(json.dumps(doc))
    edited["goal_ik"]["robot_config"]["joints"][1]["a"] += 0.01  # a different arm than robot.config_hash
    (tmp_path / "policy.json").write_text(json.dumps(edited))
    from dhlearn.policy.goal_inputs import GoalInputs

    with pytest.raises(PolicyError, match="edited after export"):
        GoalInputs(load_metadata(tmp_path / "policy.json")).solve((0.3, 0.1, 0.2), [0.0] * 6)
