"""deploy's control loop ``_run`` for the two features test_mut_deploy.py does not reach in process
(issue 16): goal-time inputs (an ``lm_ik`` policy's ``q_ik``, solved once before ENABLE from the
measured joints and fed to every step) and pose goals (the orientation error angle of
``R_goal R_tool^T`` per period, success only within ``tol_rad`` as well, the angle in the end
message, the echo line and the result), and the refused-command path reading the MCU's state.

No ONNX graph: a stand-in runtime whose ``step`` records its keyword inputs and returns a
:class:`PolicyStep` with a tool point and a tool rotation chosen by the test, and a spy for
``_solve_goal_inputs``; ``_run`` is called directly (deploy's own checks are test_mut_deploy's).
The angles put in are rotations about a generic axis by a known angle, checked against that angle
and against scipy's Rotation.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from policy_stubs import LIMITS_HASH
from scipy.spatial.transform import Rotation
from test_mut_deploy import FakeTime, LoopClient, clock, info, names, nack, state  # noqa: F401  (clock: a fixture)

import dhlearn.deploy as D
from dhlearn.policy.runtime import PolicyStep
from dhlearn.protocol.messages import ErrorCode, McuState

GOAL = np.array([0.1, 0.2, 0.3])
DT = 1.0 / 1024.0  # a period of 2**-10 s: the fake clock's sums are exact
ANGLE_TOL = 1e-12  # rad: an angle put in comes back to this (float64 rounding of a few products)
AXIS = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)  # generic: every off-diagonal of the error rotation differs
R_GOAL = Rotation.from_euler("xyz", [0.3, -0.5, 1.1]).as_matrix()  # the goal orientation
TOL_RAD = math.radians(10.0)
OFF = np.array([0.0125, 0.0, 0.0])  # a tool point 12.5 mm from the goal: outside the default 5 mm
Q_IK = {"q_ik": np.array([0.7, -0.2, 0.4, 1.0])}  # what the spy "solves"


def tool_rotation(angle: float) -> np.ndarray:
    """The tool orientation whose error from R_GOAL is ``angle`` about AXIS: R_goal R^T = Rot(AXIS, angle)."""
    return Rotation.from_rotvec(-angle * AXIS).as_matrix() @ R_GOAL


class StandIn:
    """A runtime for ``_run``: ``angles(k)`` the k-th step's error angle (rad; None: no tool_rotation,
    a position policy), ``offset`` the tool point's offset from the goal (m)."""

    n = 3
    meta = SimpleNamespace(limits_hash=lambda: LIMITS_HASH)

    def __init__(self, angles=lambda k: 0.5, offset=np.zeros(3)):  # type: ignore[no-untyped-def]  # noqa: D107
        self.angles = angles
        self.offset = offset
        self.kwargs: list[dict] = []

    def step(self, q, q_target, goal, **fixed):  # type: ignore[no-untyped-def]
        a = self.angles(len(self.kwargs))
        self.kwargs.append(fixed)
        return PolicyStep(np.asarray(q_target, dtype=np.float64), np.asarray(goal) + self.offset, np.zeros(3),
                          None if a is None else tool_rotation(a))


@pytest.fixture
def solve(monkeypatch):  # type: ignore[no-untyped-def]
    """The spy for _solve_goal_inputs: records (rt, goal, q, rotation), returns Q_IK."""
    seen: list[tuple] = []

    def spy(rt, goal, q, rotation=None):  # type: ignore[no-untyped-def]
        seen.append((rt, goal, q, rotation))
        return Q_IK

    monkeypatch.setattr(D, "_solve_goal_inputs", spy)
    return seen


def run(rt, c, *, rotation=R_GOAL, tol_rad=TOL_RAD, tol_m=0.005, timeout_s=4 * DT, hold=1, dt=DT, echo=None):  # type: ignore[no-untyped-def]
    return D._run(rt, c, GOAL, dt, timeout_s, tol_m, hold, 0.3, True, True, echo, 0.0, "loop://mcu", rotation, tol_rad)


def test_the_angle_is_the_rotation_angle_of_the_goal_times_the_tool_transposed(clock, solve):
    angles = [0.05 * (k + 1) for k in range(5)] + [3.0]  # up to near pi, where the atan2 form stays exact
    rt = StandIn(angles=lambda k: angles[k], offset=OFF)
    r = run(rt, LoopClient(), timeout_s=5 * DT)
    assert r.outcome == "timeout" and len(r.t) == 6
    assert r.angle.dtype == np.float64 and r.angle.shape == (6,)
    assert np.max(np.abs(r.angle - angles)) < ANGLE_TOL
    ref = [(Rotation.from_matrix(R_GOAL) * Rotation.from_matrix(tool_rotation(a)).inv()).magnitude() for a in angles]
    assert np.max(np.abs(r.angle - ref)) < ANGLE_TOL
    assert r.angle_rad == r.angle[-1]


def test_success_needs_the_position_and_the_angle(clock, solve):
    # within 5 mm but 20 deg off: not a success (the angle must hold as well)
    r = run(StandIn(angles=lambda k: math.radians(20.0)), LoopClient())
    assert r.outcome == "timeout"
    # within the angle but 12.5 mm off: not a success either
    r = run(StandIn(angles=lambda k: math.radians(5.0), offset=OFF), LoopClient())
    assert r.outcome == "timeout"
    # both: success at once, the message names both tolerances
    c = LoopClient()
    r = run(StandIn(angles=lambda k: math.radians(5.0)), c)
    assert r.outcome == "success" and r.steps == 0 and names(c)[-1] == "disable"
    assert r.message == "tool within 5 mm of the goal and 10 deg of its orientation; arm disabled (holding)"
    assert r.angle.shape == (1,) and abs(r.angle[0] - math.radians(5.0)) < ANGLE_TOL


def test_the_angle_bound_is_exclusive(clock, solve):
    a = 0.2
    rt = lambda: StandIn(angles=lambda k: a)  # noqa: E731
    got = run(rt(), LoopClient(), tol_rad=1.0).angle[0]  # the angle _run computes for it, to the last bit
    assert abs(got - a) < ANGLE_TOL
    assert run(rt(), LoopClient(), tol_rad=got).outcome == "timeout"
    r = run(rt(), LoopClient(), tol_rad=math.nextafter(got, math.inf))
    assert r.outcome == "success" and r.steps == 0


def test_the_echo_line_shows_the_latest_angle_in_degrees(clock, solve):
    angles = [0.01 * k for k in range(64)]  # a different angle every period
    lines: list[str] = []
    r = run(StandIn(angles=lambda k: angles[k], offset=OFF), LoopClient(), dt=1.0 / 64, timeout_s=0.6, echo=lines.append)
    assert r.outcome == "timeout" and len(lines) == 1
    # the line at 0.5 s is sample 32's
    assert lines[0] == f"t  0.50 s  step {33:4d}  tool error {12.5:8.2f} mm  {math.degrees(angles[32]):7.3f} deg"


def test_text_numbers_for_the_rotation_are_read_as_float64(clock, solve):
    """The goal IK reads the rotation with np.asarray(float64), so text numbers pass there; the
    angle is computed from the same float64 matrix."""
    text = [[repr(float(x)) for x in row] for row in R_GOAL]
    r = run(StandIn(angles=lambda k: 0.3, offset=OFF), LoopClient(), rotation=text)
    assert r.angle.dtype == np.float64 and np.max(np.abs(r.angle - 0.3)) < ANGLE_TOL
    assert solve[0][3] is text


def test_goal_inputs_are_solved_once_from_the_measured_joints_and_fed_to_every_step(clock, solve):
    rt = StandIn(angles=lambda k: 0.5, offset=OFF)
    c = LoopClient(states=[state(q=(0.4, 0.5, 0.6)), state()])
    r = run(rt, c)
    ((srt, sgoal, sq, srot),) = solve
    assert srt is rt and sgoal is GOAL and srot is R_GOAL
    assert sq.tolist() == [0.4, 0.5, 0.6]  # the state read before ENABLE
    assert len(rt.kwargs) == len(r.t) == 5 and all(kw == {"q_ik": Q_IK["q_ik"]} for kw in rt.kwargs)
    assert all(kw["q_ik"] is Q_IK["q_ik"] for kw in rt.kwargs)
    assert r.goal_inputs is Q_IK


def test_a_position_policy_gets_no_rotation_and_an_empty_float64_angle(clock, solve):
    rt = StandIn(angles=lambda k: None, offset=OFF)
    r = run(rt, LoopClient(), rotation=None, tol_rad=None)
    assert solve[0][3] is None and r.outcome == "timeout"
    assert r.angle.dtype == np.float64 and r.angle.shape == (0,) and math.isnan(r.angle_rad)
    assert r.message == "goal not reached within 0.00390625 s; arm disabled (holding)"
    # a pose run that ends before any sample: empty too
    r = run(StandIn(), LoopClient(states=[state(), state(state=McuState.DISABLED)]))
    assert r.outcome == "fault" and r.angle.dtype == np.float64 and r.angle.shape == (0,)
    assert r.goal_inputs is Q_IK


def test_a_session_lost_mid_run_is_explained_by_the_mcus_state(clock, solve):
    """NO_SESSION to a target: _nack_outcome reads the state with the run's client and names the
    watchdog period of the run's INFO (250 ms here) when it finds FAULT latched."""
    e = nack(ErrorCode.NO_SESSION)
    fault = state(state=McuState.FAULT)
    c = LoopClient(info(watchdog_ms=250), states=[state(), state(), fault], fail={"wait_state": [e]})
    r = run(StandIn(offset=OFF), c)
    assert r.outcome == "fault" and r.steps == 0
    assert r.message == f"{e}: {D._left_enabled_text(fault, 250, 'loop://mcu')}"
    assert "(no command for 250 ms)" in r.message and "disable" not in names(c)
