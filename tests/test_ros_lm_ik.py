"""The ROS bridge's policy goal mode with goal-time inputs (an ``lm_ik`` policy's ``q_ik``), no ROS.

The bridge's control loop (:class:`dhlearn.ros.core.BridgeCore`) runs against the simulated
firmware in this process on a fake clock, as in tests/test_ros.py part 1. Checked:

- the shipped ``runs/reach_apg_lmik`` export, loaded by ``load_policy`` as ``dhlearn ros-bridge
  --goal-mode policy`` does: the goal's IK is solved once, when the goal is accepted, from the
  joints measured then (``PolicyRuntime.goal_inputs``, bit for bit), while the loop keeps
  streaming the hold target (no motion toward the goal before its answer, the watchdog fed);
  the arm then reaches the goal within 1 mm (FK of the simulator's joints);
- an unreachable goal is refused on the rejection channel with the reason: from rest the arm
  holds; during an active goal, that goal stays in charge (as for any refused message);
- two goals solved at once (a stub runtime whose solve blocks until the test releases it): the
  answer installed is the later goal's, always fed with that goal; the earlier answer, finished
  last, is dropped and reported; a stop (disable) while a solve runs drops its answer too.
"""

from __future__ import annotations

import threading
import time
import types

import numpy as np
import pytest
import torch

from dhlearn.config import load_robot_config
from dhlearn.mcu.firmware import Firmware, FirmwareSettings
from dhlearn.policy.runtime import PolicyStep
from dhlearn.protocol.client import McuClient
from dhlearn.protocol.messages import McuState
from dhlearn.ros.core import BridgeCore
from dhlearn.ros.goals import PolicyEpisode, PolicyGoalHandler, RuntimePolicy, load_policy
from dhlearn.ros.validate import RejectedMessage, check_point_goal
from policy_helpers import LM_IK_EXPORT_CHECK_STATES
from test_lm_ik_deploy import TOL_REACH, UNREACHABLE_GOAL
from test_ros import _FirmwareSerial, _request

CFG = load_robot_config("paper6r")
NAMES = list(CFG.joint_names)
TOL_START = 1e-5  # rad: the simulator at the start the trajectory sent it to (float32 on the wire)
SOLVE_WAIT_S = 30.0  # s: a blocked solve released by the test finishes within this (loaded host)
# s of real time between two spins while a goal is solved in its thread: the real bridge spins at
# its control rate; a flat-out spin here would starve the solving thread of the GIL (~20 s a test)
SPIN_PAUSE_S = 0.001


def _core(handler: PolicyGoalHandler):
    """A bridge core on the in-process firmware: (fw, core, advance, rejected)."""
    t = [100.0]
    fw = Firmware(CFG, FirmwareSettings(), now=t[0])
    client = McuClient("inproc", serial_port=_FirmwareSerial(fw, lambda: t[0]), timeout=0.2)
    client.handshake(CFG)
    rejected: list[str] = []
    core = BridgeCore(client, CFG, handler, on_rejected=rejected.append)

    def advance(seconds: float, dt: float = 0.005) -> None:
        for _ in range(int(round(seconds / dt))):
            t[0] += dt
            core.spin_once(t[0])

    advance(0.05)
    assert _request(core, advance, "enable")[0]
    return fw, core, advance, rejected


def _submit_while_spinning(core, advance, goal, during=lambda: None):  # type: ignore[no-untyped-def]
    """``core.submit_goal`` in a thread (as rospy's subscriber thread), the loop spun here
    meanwhile; ``during()`` is called after every spin. Returns the exception it raised, or None."""
    res: dict = {}

    def run() -> None:
        try:
            core.submit_goal(goal)
        except RejectedMessage as e:
            res["e"] = e

    th = threading.Thread(target=run)
    th.start()
    while th.is_alive():
        advance(0.005)
        during()
        time.sleep(SPIN_PAUSE_S)
    return res.get("e")


@pytest.fixture(scope="module")
def lm_ik_policy(shipped_exports):
    onnx_path = shipped_exports("reach_apg_lmik", LM_IK_EXPORT_CHECK_STATES)  # shared with tests/test_lm_ik_deploy.py
    policy = load_policy(str(onnx_path), CFG)
    assert isinstance(policy, RuntimePolicy) and policy.runtime.goal_input_names == ["q_ik"]
    return policy


def test_bridge_runs_an_lm_ik_policy_from_a_random_start(lm_ik_policy):
    from dhlearn.robot import load_robot

    robot = load_robot("paper6r").double()
    fw, core, advance, rejected = _core(PolicyGoalHandler(lm_ik_policy))
    lo, hi = np.asarray(CFG.lower), np.asarray(CFG.upper)
    rng = np.random.default_rng(7)
    q_start = (lo + (0.2 + 0.6 * rng.random(CFG.n_joints)) * (hi - lo)).astype(np.float32).astype(np.float64)
    core.submit_trajectory(NAMES, [(q_start, 0.0)])
    advance(4.0)
    np.testing.assert_allclose(fw.q, q_start, atol=TOL_START)
    goal = robot.fk(torch.as_tensor(lo + rng.random(CFG.n_joints) * (hi - lo)))[:3, 3].numpy()
    assert np.linalg.norm(robot.fk(torch.as_tensor(fw.q))[:3, 3].numpy() - goal) > 0.05  # a real move

    # an unreachable goal from rest: refused with the reason on the rejection channel, the arm holds
    hold, q_rest, n_applied = fw.target, fw.q, fw.counters.targets_applied
    err = _submit_while_spinning(core, advance, check_point_goal(CFG, UNREACHABLE_GOAL))
    assert isinstance(err, RejectedMessage)
    assert len(rejected) == 1 and "goal: goal [0.0, 0.0, -0.05] m has no in-limit IK answer" in rejected[0]
    advance(0.5)
    np.testing.assert_array_equal(fw.target, hold)
    np.testing.assert_array_equal(fw.q, q_rest)
    assert core.goal_handler.episode is None
    assert fw.state == McuState.ENABLED and fw.counters.targets_applied > n_applied  # still streaming the hold
    rejected.clear()

    q_measured = core.joint_positions
    moved: list[float] = []

    def during() -> None:  # while the answer is not installed, nothing can have moved toward the goal
        if core.goal_handler.episode is None:
            moved.append(float(np.max(np.abs(fw.target - hold))))

    err = _submit_while_spinning(core, advance, check_point_goal(CFG, goal), during)
    assert err is None and not rejected, rejected
    assert len(moved) > 10 and max(moved) == 0.0  # the loop streamed the hold target while the IK was solved
    assert fw.state == McuState.ENABLED  # and fed the watchdog
    ep = core.goal_handler.episode
    assert isinstance(ep, PolicyEpisode)
    np.testing.assert_array_equal(ep.goal, goal)
    np.testing.assert_array_equal(ep.q_start, q_measured)  # solved from the joints measured at arrival
    want = lm_ik_policy.runtime.goal_inputs(goal, q_measured)["q_ik"]
    np.testing.assert_array_equal(ep.goal_inputs["q_ik"], want)
    assert want[-1] == 1.0  # converged: the policy follows its answer
    advance(6.0)  # the training episode's 100 control periods at 20 Hz, and a second to settle
    d = float(np.linalg.norm(robot.fk(torch.as_tensor(fw.q))[:3, 3].numpy() - goal))
    assert d < TOL_REACH, f"the simulator's tool point is {d * 1e3:.3f} mm from the goal"
    assert not rejected and fw.counters.rx_rejected == 0
    # an unreachable goal while that goal is active: refused like any bad goal (nothing changes),
    # the policy keeps the arm at the goal it reached; the arm never heads for the refused one
    ep_before = core.goal_handler.episode
    err = _submit_while_spinning(core, advance, check_point_goal(CFG, UNREACHABLE_GOAL))
    assert isinstance(err, RejectedMessage) and len(rejected) == 1 and "no in-limit IK answer" in rejected[0]
    advance(0.5)
    assert core.goal_handler.episode is ep_before
    d = float(np.linalg.norm(robot.fk(torch.as_tensor(fw.q))[:3, 3].numpy() - goal))
    assert d < TOL_REACH and fw.state == McuState.ENABLED


# ----------------------------------------------------------------------------- concurrent goals
class _BlockingRuntime:
    """A PolicyRuntime stand-in: ``goal_inputs`` answers ``q_ik = (goal, 0, 0, 0, flag)`` (so an
    answer names its goal), blocking on ``gates[goal x]`` when one is set; ``step`` records what
    it was fed and holds the arm (returns the measured joints)."""

    def __init__(self) -> None:
        self.meta = types.SimpleNamespace(goal_ik=types.SimpleNamespace(input="q_ik", seeds=4, reseeds=2, tol_m=1e-6))
        self.gates: dict[float, threading.Event] = {}
        self.started: dict[float, threading.Event] = {}
        self.fed: list[tuple[np.ndarray, np.ndarray]] = []

    def prepare_goal_inputs(self) -> None:
        pass

    def goal_inputs(self, goal, q):  # type: ignore[no-untyped-def]
        x = float(goal[0])
        self.started.setdefault(x, threading.Event()).set()
        gate = self.gates.get(x)
        if gate is not None:
            assert gate.wait(SOLVE_WAIT_S)
        return {"q_ik": np.array([*goal, 0.0, 0.0, 0.0, 1.0])}

    def step(self, q, q_target, goal, **fixed):  # type: ignore[no-untyped-def]
        self.fed.append((np.asarray(goal).copy(), np.asarray(fixed["q_ik"]).copy()))
        return PolicyStep(np.asarray(q, dtype=np.float64), np.zeros(3), np.zeros(CFG.n_joints))


GOAL_A = (0.30, 0.10, 0.10)  # m: both inside the reach bound (the stub solves anything)
GOAL_B = (0.20, -0.10, 0.20)


def _solve_in_thread(core, goal):  # type: ignore[no-untyped-def]
    res: dict = {}

    def run() -> None:
        try:
            core.submit_goal(check_point_goal(CFG, goal))
            res["ok"] = True
        except RejectedMessage as e:
            res["e"] = e

    th = threading.Thread(target=run)
    th.start()
    return th, res


def test_an_answer_is_only_ever_fed_with_its_own_goal():
    rt = _BlockingRuntime()
    handler = PolicyGoalHandler(RuntimePolicy(rt))
    fw, core, advance, rejected = _core(handler)
    rt.gates[GOAL_A[0]] = threading.Event()
    th_a, res_a = _solve_in_thread(core, GOAL_A)  # A's solve blocks
    assert rt.started.setdefault(GOAL_A[0], threading.Event()).wait(SOLVE_WAIT_S)
    th_b, res_b = _solve_in_thread(core, GOAL_B)  # B arrives later and is solved first
    th_b.join(SOLVE_WAIT_S)
    assert res_b == {"ok": True}
    advance(0.2)
    rt.gates[GOAL_A[0]].set()  # A's answer comes last: it must not replace B's
    th_a.join(SOLVE_WAIT_S)
    assert "superseded" in str(res_a["e"]) and "[0.3, 0.1, 0.1]" in rejected[-1] and len(rejected) == 1
    advance(0.2)
    assert len(rt.fed) > 4
    for goal, q_ik in rt.fed:  # every step: B's goal with B's answer
        np.testing.assert_array_equal(goal, GOAL_B)
        np.testing.assert_array_equal(q_ik[:3], GOAL_B)
    assert fw.state == McuState.ENABLED

    # in arrival order when the earlier one finishes first: the later goal still wins
    rt.fed.clear()
    rt.gates[GOAL_A[0]] = threading.Event()
    rt.started.pop(GOAL_A[0])
    th_a, res_a = _solve_in_thread(core, GOAL_A)
    assert rt.started.setdefault(GOAL_A[0], threading.Event()).wait(SOLVE_WAIT_S)
    rt.gates[GOAL_B[0]] = threading.Event()
    rt.started.pop(GOAL_B[0])
    th_b, res_b = _solve_in_thread(core, GOAL_B)
    assert rt.started.setdefault(GOAL_B[0], threading.Event()).wait(SOLVE_WAIT_S)
    rt.gates[GOAL_A[0]].set()
    th_a.join(SOLVE_WAIT_S)
    advance(0.1)
    assert res_a == {"ok": True} and all(np.array_equal(g, GOAL_A) and np.array_equal(a[:3], GOAL_A) for g, a in rt.fed)
    rt.gates[GOAL_B[0]].set()
    th_b.join(SOLVE_WAIT_S)
    rt.fed.clear()
    advance(0.1)
    assert res_b == {"ok": True} and rt.fed and all(np.array_equal(g, GOAL_B) and np.array_equal(a[:3], GOAL_B) for g, a in rt.fed)


def test_a_stop_during_the_solve_drops_its_answer():
    rt = _BlockingRuntime()
    fw, core, advance, rejected = _core(PolicyGoalHandler(RuntimePolicy(rt)))
    rt.gates[GOAL_A[0]] = threading.Event()
    th_a, res_a = _solve_in_thread(core, GOAL_A)
    assert rt.started.setdefault(GOAL_A[0], threading.Event()).wait(SOLVE_WAIT_S)
    assert _request(core, advance, "disable")[0]
    assert _request(core, advance, "enable")[0]  # enabled again before the old answer arrives
    rt.gates[GOAL_A[0]].set()
    th_a.join(SOLVE_WAIT_S)
    advance(0.2)
    assert "superseded" in str(res_a["e"]) and len(rejected) == 1
    assert core.goal_handler.episode is None and rt.fed == []  # the goal from before the stop never runs
    assert fw.state == McuState.ENABLED
