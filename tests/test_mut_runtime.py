"""PolicyRuntime's goal-time inputs and pose outputs, on hand-built ONNX graphs whose outputs are
known in closed form (the survivors of runtime.py's mutation run: scripts/mutation_notes.d/runtime.toml).

- ``lm_ik`` stub: inputs q, q_target, goal, q_ik (B, n + 1); tool_position = q + q_ik[:, :n] + q_ik[:, n]
  (so it is q exactly when q_ik is zeros of the right width and batch);
- pose stub: inputs q, q_target, goal, goal_rot (B, 9); output tool_rotation = goal_rot (B, 9), row-major;
- pose-IK stub: both goal-time inputs (q_ik, goal_rot), for the hint that names them.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from dhlearn.policy.metadata import BATCH_DIM, GOAL_IK_POSE_SOLVER, GOAL_IK_SOLVER
from dhlearn.policy.runtime import PolicyError, PolicyRuntime
from tests.policy_stubs import N, write_policy

STEP = ("q", "q_target", "goal")
OUTS = ("q_target_next", "tool_position", "action")
GOAL_IK = {"seeds": 1, "reseeds": 1, "tol_m": 1e-4, "rng_seed": 0, "robot_config": {}}
GOAL_POSE = {"input": "goal_rot"}
HINT_TAIL = ": from goal_inputs(goal, q), once per goal)"


def _graph(goal_inputs: tuple[str, ...], rotation_out: bool) -> bytes:
    from onnx import TensorProto, helper

    width = {"q": N, "q_target": N, "goal": 3, "q_ik": N + 1, "goal_rot": 9, "q_target_next": N,
             "tool_position": 3, "action": N, "tool_rotation": 9}
    vi = lambda k: helper.make_tensor_value_info(k, TensorProto.FLOAT, [BATCH_DIM, width[k]])  # noqa: E731
    const = lambda name, v: helper.make_node("Constant", [], [name], value=helper.make_tensor(  # noqa: E731
        name, TensorProto.INT64, [len(v)], v))
    nodes = [helper.make_node("Identity", ["q_target"], ["q_target_next"]),
             helper.make_node("Sub", ["q", "q_target"], ["action"])]
    if "q_ik" in goal_inputs:  # tool_position = q + q_ik[:, :N] + q_ik[:, N:]
        nodes += [const("s0", [0]), const("sN", [N]), const("sE", [N + 1]), const("ax", [1]),
                  helper.make_node("Slice", ["q_ik", "s0", "sN", "ax"], ["ik_q"]),
                  helper.make_node("Slice", ["q_ik", "sN", "sE", "ax"], ["ik_flag"]),
                  helper.make_node("Add", ["q", "ik_q"], ["t0"]),
                  helper.make_node("Add", ["t0", "ik_flag"], ["tool_position"])]
    else:
        nodes.append(helper.make_node("Identity", ["q"], ["tool_position"]))
    outs = list(OUTS)
    if rotation_out:
        nodes.append(helper.make_node("Identity", ["goal_rot"], ["tool_rotation"]))
        outs.append("tool_rotation")
    g = helper.make_graph(nodes, "goal_input_stub", [vi(k) for k in STEP + goal_inputs], [vi(k) for k in outs])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]).SerializeToString()


def _runtime(tmp_path, goal_inputs: tuple[str, ...] = (), rotation_out: bool = False) -> PolicyRuntime:
    if not goal_inputs:
        return PolicyRuntime(write_policy(tmp_path / "plain"))
    sections = {}
    if "q_ik" in goal_inputs:
        pose = "goal_rot" in goal_inputs
        sections["goal_ik"] = {**GOAL_IK, "target": "pose" if pose else "position",
                               "solver": GOAL_IK_POSE_SOLVER if pose else GOAL_IK_SOLVER}
    if "goal_rot" in goal_inputs:
        sections["goal_pose"] = GOAL_POSE
    outs = OUTS + (("tool_rotation",) if rotation_out else ())
    path = write_policy(tmp_path / "_".join(goal_inputs), inputs=STEP + goal_inputs, outputs=outs,
                        blob=_graph(goal_inputs, rotation_out),
                        widths={"q_ik": N + 1, "goal_rot": 9, "tool_rotation": 9}, sections=sections)
    return PolicyRuntime(path)


def _rotations(b: int) -> np.ndarray:
    """(b, 3, 3) distinct rotations about z (compared after float32 rounding, as the graph sees them)."""
    t = 0.3 + 0.4 * np.arange(b)
    c, s = np.cos(t), np.sin(t)
    z, o = np.zeros(b), np.ones(b)
    return np.stack([c, -s, z, s, c, z, z, z, o], -1).reshape(b, 3, 3)


Q = np.array([0.1, -0.2, 0.3])
GOAL = np.array([0.2, 0.1, 0.4])


# ----------------------------------------------------------------- step: tool_rotation
def test_step_returns_the_graphs_tool_rotation_for_one_state(tmp_path):
    rt = _runtime(tmp_path, ("goal_rot",), rotation_out=True)
    R = _rotations(1)[0]
    fixed = rt.goal_inputs(GOAL, Q, R)
    out = rt.step(Q, Q, GOAL, **fixed)
    assert out.tool_rotation is not None and out.tool_rotation.shape == (3, 3)
    np.testing.assert_array_equal(out.tool_rotation, R.astype(np.float32).astype(np.float64))


def test_step_returns_the_graphs_tool_rotation_for_a_batch(tmp_path):
    rt = _runtime(tmp_path, ("goal_rot",), rotation_out=True)
    R = _rotations(2)
    q = np.stack([Q, -Q])
    goal = np.stack([GOAL, -GOAL])
    out = rt.step(q, q, goal, **rt.goal_inputs(goal, q, R))
    assert out.tool_rotation is not None and out.tool_rotation.shape == (2, 3, 3)
    np.testing.assert_array_equal(out.tool_rotation, R.astype(np.float32).astype(np.float64))


def test_step_has_no_tool_rotation_without_the_output(tmp_path):
    rt = _runtime(tmp_path)
    assert rt.step(Q, Q, GOAL).tool_rotation is None
    assert rt.step(np.stack([Q, Q]), np.stack([Q, Q]), np.stack([GOAL, GOAL])).tool_rotation is None


def test_step_feeds_the_goal_time_inputs_to_the_graph(tmp_path):
    rt = _runtime(tmp_path, ("q_ik",))
    q_ik = np.array([0.5, 0.25, -0.125, 1.0])
    out = rt.step(Q, Q, GOAL, q_ik=q_ik)
    np.testing.assert_allclose(out.tool_position, Q + q_ik[:N] + q_ik[N], rtol=0, atol=1e-6)


# ----------------------------------------------------------------- goal_inputs
def test_goal_inputs_passes_goal_q_and_rotation_to_the_solver(tmp_path, monkeypatch):
    rt = _runtime(tmp_path, ("q_ik",))
    calls, answer = [], {"q_ik": np.arange(N + 1.0)}

    def solve(goal, q, rotation=None):
        calls.append((goal, q, rotation))
        return answer

    monkeypatch.setattr(rt._goal_inputs, "solve", solve)
    goal, q, rot = object(), object(), object()
    assert rt.goal_inputs(goal, q, rot) is answer
    assert rt.goal_inputs(goal, q) is answer
    assert len(calls) == 2
    assert calls[0][0] is goal and calls[0][1] is q and calls[0][2] is rot
    assert calls[1][0] is goal and calls[1][1] is q and calls[1][2] is None


def test_goal_inputs_of_a_pose_policy_is_the_goal_rotation_row_major(tmp_path):
    rt = _runtime(tmp_path, ("goal_rot",), rotation_out=True)
    R = _rotations(1)[0]
    got = rt.goal_inputs(GOAL, Q, R)
    assert list(got) == ["goal_rot"]
    np.testing.assert_array_equal(got["goal_rot"], R.reshape(9))


# ----------------------------------------------------------------- run: the missing-input hint
def _missing_message(rt, **inputs) -> str:
    with pytest.raises(PolicyError) as e:
        rt.run(**inputs)
    return str(e.value)


def test_run_names_both_goal_time_inputs_when_one_is_missing(tmp_path):
    rt = _runtime(tmp_path, ("q_ik", "goal_rot"))
    msg = _missing_message(rt, q=Q, q_target=Q, goal=GOAL, goal_rot=np.eye(3).reshape(9))
    assert msg == ("inputs must be exactly ['q', 'q_target', 'goal', 'q_ik', 'goal_rot']; missing ['q_ik'], "
                   "unexpected [] (q_ik, goal_rot" + HINT_TAIL)


def test_run_names_the_goal_time_input_of_an_lm_ik_policy(tmp_path):
    rt = _runtime(tmp_path, ("q_ik",))
    msg = _missing_message(rt, q=Q, q_target=Q, goal=GOAL)
    assert msg == ("inputs must be exactly ['q', 'q_target', 'goal', 'q_ik']; missing ['q_ik'], unexpected [] (q_ik"
                   + HINT_TAIL)


def test_run_gives_no_hint_when_only_a_step_input_is_missing(tmp_path):
    rt = _runtime(tmp_path, ("q_ik",))
    msg = _missing_message(rt, q=Q, q_target=Q, q_ik=np.zeros(N + 1))
    assert msg == "inputs must be exactly ['q', 'q_target', 'goal', 'q_ik']; missing ['goal'], unexpected []"
    msg = _missing_message(rt, q=Q, q_target=Q, goal=GOAL, q_ik=np.zeros(N + 1), extra=Q)
    assert msg == "inputs must be exactly ['q', 'q_target', 'goal', 'q_ik']; missing [], unexpected ['extra']"


def test_run_gives_no_hint_for_a_policy_without_goal_time_inputs(tmp_path):
    rt = _runtime(tmp_path)
    msg = _missing_message(rt, q=Q, q_target=Q)
    assert msg == "inputs must be exactly ['q', 'q_target', 'goal']; missing ['goal'], unexpected []"


# ----------------------------------------------------------------- tool_position
def test_tool_position_feeds_zeros_of_each_goal_inputs_width(tmp_path):
    rt = _runtime(tmp_path, ("q_ik",))
    # the graph adds q_ik's angles and its flag to q: only zeros of width n + 1 leave q itself
    assert not np.allclose(rt.run(q=Q, q_target=Q, goal=GOAL, q_ik=np.ones(N + 1))["tool_position"], Q)
    np.testing.assert_array_equal(rt.tool_position(Q), Q.astype(np.float32).astype(np.float64))
    assert rt.tool_position(Q).shape == (3,)
    q = np.stack([Q, -Q, 2 * Q, Q / 2, -Q / 2])  # 5 rows, not n = 3: the zeros follow the batch
    np.testing.assert_array_equal(rt.tool_position(q), q.astype(np.float32).astype(np.float64))


# ----------------------------------------------------------------- _as_input
def test_as_input_casts_float64_arrays_and_lists_to_float32(tmp_path):
    rt = _runtime(tmp_path)
    x = np.array([0.1, -0.2, 0.3])  # float64: ONNX Runtime refuses it for a float32 input
    for given in (x, x.tolist(), [1, 0, -1]):
        a = rt._as_input("q", given)
        assert a.dtype == np.float32 and a.shape == (1, 3) and a.flags.c_contiguous
        np.testing.assert_array_equal(a, np.asarray(given, dtype=np.float64).astype(np.float32).reshape(1, 3))
    np.testing.assert_array_equal(rt.run(q=x, q_target=x.tolist(), goal=GOAL)["q_target_next"][0],
                                  x.astype(np.float32).astype(np.float64))


def test_a_list_with_a_missing_value_is_a_non_finite_input(tmp_path):
    # the float64 conversion makes None a NaN, refused by name; without it an object array reaches isfinite (TypeError)
    rt = _runtime(tmp_path)
    with pytest.raises(PolicyError, match=r"^input 'q' has non-finite values: \[0\.1, nan, 0\.3\]$"):
        rt.run(q=[0.1, None, 0.3], q_target=Q, goal=GOAL)


def test_an_input_beyond_float32s_range_is_refused_and_the_largest_float32_is_accepted(tmp_path):
    """Finite in float64 but past float32's range, a value would reach the graph as inf: refused by
    name. The largest float32 itself, and a float64 that rounds to it, are inputs like any other."""
    rt = _runtime(tmp_path)
    f32_max = float(np.finfo(np.float32).max)
    past = 3.5e38  # > float32 max (3.4028235e38) and far from its rounding boundary
    for bad in (past, -past, 1e39):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # reported once, as the PolicyError: not also as NumPy's overflow warning
            with pytest.raises(PolicyError, match=r"^input 'goal' has values beyond float32's range \(\+-3\.40282e\+38\): "):
                rt._as_input("goal", [0.1, bad, 0.3])
    for ok in (f32_max, -f32_max, np.nextafter(f32_max, 0.0)):
        a = rt._as_input("goal", [0.1, ok, 0.3])
        assert np.all(np.isfinite(a)) and a[0, 1] == np.float32(ok)
