"""The ROS bridge's IK goal mode (its default) when goals are solved at once, no ROS.

Two goals solved in two subscribers' threads, or a stop while a goal is solved, must come out as
if the goals had been handled one at a time in arrival order (``dhlearn.ros.goals.ArrivalOrder``,
shared with the policy goal mode, tests/test_ros_lm_ik.py): the later goal's answer is the one the
arm is sent to, whichever solve finishes last; an answer solved for a stopped motion never moves
the arm. The bridge core runs against the simulated firmware in this process on a fake clock; the
IK is a stub whose solve blocks until the test releases it, and whose answer names its goal.
"""

from __future__ import annotations

import threading
import types

import numpy as np
import torch

from dhlearn.ros.goals import IkGoalHandler
from dhlearn.protocol.messages import McuState
from test_ros import _request
from test_ros_lm_ik import GOAL_A, GOAL_B, SOLVE_WAIT_S, _core, _solve_in_thread


class _BlockingIk:
    """A robot whose ``ik(target, q0)`` answers q = (x, y, z, 0, 0, 0) of the target's position
    (inside paper6r's limits for GOAL_A and GOAL_B), blocking on ``gates[x]`` when one is set."""

    def __init__(self) -> None:
        self.gates: dict[float, threading.Event] = {}
        self.started: dict[float, threading.Event] = {}

    def ik(self, target, q0=None):  # type: ignore[no-untyped-def]
        x = float(target[0])
        self.started.setdefault(x, threading.Event()).set()
        gate = self.gates.get(x)
        if gate is not None:
            assert gate.wait(SOLVE_WAIT_S)
        q = torch.zeros(6, dtype=torch.float64)
        q[:3] = target[:3]
        return types.SimpleNamespace(q=q, converged=torch.tensor(True), pos_err=torch.tensor(0.0),
                                     rot_err=torch.tensor(0.0))

    def answer(self, goal) -> np.ndarray:  # type: ignore[no-untyped-def]
        return np.array([*goal, 0.0, 0.0, 0.0])

    def wait_started(self, goal) -> None:  # type: ignore[no-untyped-def]
        assert self.started.setdefault(goal[0], threading.Event()).wait(SOLVE_WAIT_S)


def test_the_later_goal_wins_whichever_solve_ends_last():
    ik = _BlockingIk()
    fw, core, advance, rejected = _core(IkGoalHandler(ik))
    ik.gates[GOAL_A[0]] = threading.Event()
    th_a, res_a = _solve_in_thread(core, GOAL_A)  # A's solve blocks
    ik.wait_started(GOAL_A)
    th_b, res_b = _solve_in_thread(core, GOAL_B)  # B arrives later and is solved first
    th_b.join(SOLVE_WAIT_S)
    assert res_b == {"ok": True}
    advance(0.2)
    np.testing.assert_allclose(fw.target, ik.answer(GOAL_B), atol=1e-6)  # float32 on the wire
    ik.gates[GOAL_A[0]].set()  # A's answer comes last: it must not replace B's
    th_a.join(SOLVE_WAIT_S)
    assert "superseded" in str(res_a.get("e")) and len(rejected) == 1 and "[0.3, 0.1, 0.1]" in rejected[0]
    advance(0.2)
    np.testing.assert_allclose(fw.target, ik.answer(GOAL_B), atol=1e-6)
    assert fw.state == McuState.ENABLED

    # in arrival order when the earlier one finishes first: A is sent, then B replaces it
    rejected.clear()
    for g in (GOAL_A, GOAL_B):
        ik.gates[g[0]] = threading.Event()
        ik.started.pop(g[0], None)
    th_a, res_a = _solve_in_thread(core, GOAL_A)
    ik.wait_started(GOAL_A)
    th_b, res_b = _solve_in_thread(core, GOAL_B)
    ik.wait_started(GOAL_B)
    ik.gates[GOAL_A[0]].set()
    th_a.join(SOLVE_WAIT_S)
    advance(0.1)
    assert res_a == {"ok": True}
    np.testing.assert_allclose(fw.target, ik.answer(GOAL_A), atol=1e-6)
    ik.gates[GOAL_B[0]].set()
    th_b.join(SOLVE_WAIT_S)
    advance(0.1)
    assert res_b == {"ok": True} and not rejected
    np.testing.assert_allclose(fw.target, ik.answer(GOAL_B), atol=1e-6)


def test_a_stop_during_the_solve_drops_its_answer():
    ik = _BlockingIk()
    fw, core, advance, rejected = _core(IkGoalHandler(ik))
    advance(0.1)
    hold = fw.target.copy()
    ik.gates[GOAL_A[0]] = threading.Event()
    th_a, res_a = _solve_in_thread(core, GOAL_A)
    ik.wait_started(GOAL_A)
    assert _request(core, advance, "disable")[0]
    assert _request(core, advance, "enable")[0]  # enabled again before the old answer arrives
    ik.gates[GOAL_A[0]].set()
    th_a.join(SOLVE_WAIT_S)
    advance(0.3)
    assert "superseded" in str(res_a.get("e")) and len(rejected) == 1
    assert fw.state == McuState.ENABLED
    np.testing.assert_array_equal(fw.target, hold)  # the goal from before the stop never moves the arm
    assert core.goal_handler.step(fw.q) is None
