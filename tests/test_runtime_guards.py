"""Every guard of the policy runtime, each reached by a test of its own.

The exported graph clips its targets and maps NaN actions to "hold", so a real policy never
trips the runtime's output checks: those checks stand behind the graph. Here they are reached
through small hand-built ONNX graphs (an identity policy whose output is its input) and through
a stub session that returns chosen float64 outputs, which puts a target exactly at the joint
limit plus the slack, and one representable step past it.

No training and no export: each graph is a few ONNX nodes, so the file runs in seconds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from policy_stubs import LOWER, N, OUTPUTS, UPPER, WIDTH, StubSession, write_policy

from dhlearn.policy.metadata import PolicyError
from dhlearn.policy.runtime import LIMIT_SLACK, PolicyRuntime


@pytest.fixture(scope="module")
def identity(tmp_path_factory) -> Path:
    return write_policy(tmp_path_factory.mktemp("identity"))


def stubbed(rt: PolicyRuntime, **overrides) -> StubSession:
    outs = {"q_target_next": np.zeros((1, N)), "tool_position": np.zeros((1, 3)), "action": np.zeros((1, N))}
    outs.update({k: np.asarray(v, dtype=np.float64).reshape(1, -1) for k, v in overrides.items()})
    stub = StubSession(outs)
    rt.session = rt._session1 = stub
    return stub


# ------------------------------------------------------------------ loading


def test_identity_policy_steps(identity):
    rt = PolicyRuntime(identity)
    q, qt, goal = np.array([0.1, 0.2, 0.3]), np.array([0.5, -1.5, 1.5]), np.array([0.3, -0.2, 0.1])
    out = rt.step(q, qt, goal)
    assert out.q_target_next.shape == (N,) and out.tool_position.shape == (3,) and out.action.shape == (N,)
    assert out.q_target_next.dtype == np.float64
    np.testing.assert_allclose(out.q_target_next, qt, atol=1e-7)
    np.testing.assert_allclose(out.tool_position, goal, atol=1e-7)
    np.testing.assert_allclose(out.action, q - qt, atol=1e-7)
    batch = rt.step(np.tile(q, (4, 1)), np.tile(qt, (4, 1)), np.tile(goal, (4, 1)))
    assert batch.q_target_next.shape == (4, N) and batch.tool_position.shape == (4, 3) and batch.action.shape == (4, N)
    np.testing.assert_allclose(batch.q_target_next, np.tile(qt, (4, 1)), atol=1e-7)
    np.testing.assert_allclose(rt.tool_position(q), np.zeros(3))
    assert rt.tool_position(np.zeros((5, N))).shape == (5, 3)


def test_missing_policy_file_is_named(tmp_path):
    with pytest.raises(PolicyError, match=r"nope\.onnx: no such policy file"):
        PolicyRuntime(tmp_path / "nope.onnx")


def test_hash_mismatch_refused_unless_verification_is_off(tmp_path):
    path = write_policy(tmp_path, sha="0" * 64)
    with pytest.raises(PolicyError, match=r"policy\.onnx: SHA-256 differs from .*policy\.json: the graph and its "
                                          r"metadata come from different exports$"):
        PolicyRuntime(path)
    PolicyRuntime(path, verify_hash=False)  # the caller's explicit choice


def test_no_recorded_hash_is_not_checked(tmp_path):
    PolicyRuntime(write_policy(tmp_path, sha=None))


def test_metadata_read_from_elsewhere(tmp_path):
    path = write_policy(tmp_path / "a")
    moved = tmp_path / "b" / "meta.json"
    moved.parent.mkdir()
    (tmp_path / "a" / "policy.json").rename(moved)
    assert PolicyRuntime(path, moved).meta.source == str(moved)


def test_unloadable_graph_is_named(tmp_path):
    path = write_policy(tmp_path, blob=b"not an onnx graph")
    with pytest.raises(PolicyError, match=r"policy\.onnx: ONNX Runtime cannot load it"):
        PolicyRuntime(path)


@pytest.mark.parametrize(
    "inputs, outputs",
    [
        (("q", "goal", "q_target"), OUTPUTS),  # same names, other order
        (("q", "q_target"), OUTPUTS),
        (("q", "q_target", "goal"), ("q_target_next", "action", "tool_position")),
        (("q", "q_target", "goal"), ("q_target_next", "tool_position")),
    ],
)
def test_graph_and_metadata_names_must_agree(tmp_path, inputs, outputs):
    path = write_policy(tmp_path, inputs=inputs, outputs=outputs)
    with pytest.raises(PolicyError, match=r"graph has inputs \['q', 'q_target', 'goal'\] and outputs "
                                          r"\['q_target_next', 'tool_position', 'action'\], metadata says"):
        PolicyRuntime(path)


def test_sessions_are_single_threaded_and_batch_one_is_fixed(identity):
    rt = PolicyRuntime(identity, threads=2)
    for s in (rt.session, rt._session1):
        o = s.get_session_options()
        assert o.intra_op_num_threads == 2
        assert o.inter_op_num_threads == 1
    assert PolicyRuntime(identity).session.get_session_options().intra_op_num_threads == 1


def test_batch_one_runs_the_fixed_session_and_larger_batches_the_other(identity):
    rt = PolicyRuntime(identity)
    one, many = StubSession({}), StubSession({})
    one.outputs = many.outputs = {"q_target_next": np.zeros((1, N)), "tool_position": np.zeros((1, 3)),
                                  "action": np.zeros((1, N))}
    rt._session1, rt.session = one, many
    rt.step(np.zeros(N), np.zeros(N), np.zeros(3))
    assert len(one.calls) == 1 and not many.calls
    rt.step(np.zeros((2, N)), np.zeros((2, N)), np.zeros((2, 3)))
    assert len(one.calls) == 1 and len(many.calls) == 1
    # the graph gets float32, contiguous, (B, width)
    feed = many.calls[0]
    assert list(feed) == ["q", "q_target", "goal"]
    assert all(v.dtype == np.float32 and v.flags.c_contiguous for v in feed.values())
    assert feed["goal"].shape == (2, 3)


# ------------------------------------------------------------------ inputs


@pytest.mark.parametrize(
    "q, qt, goal, message",
    [
        (np.zeros(N - 1), np.zeros(N), np.zeros(3), r"input 'q' must have shape \(3,\) or \(B, 3\), got \(2,\)"),
        (np.zeros(N + 1), np.zeros(N), np.zeros(3), r"input 'q' must have shape \(3,\) or \(B, 3\), got \(4,\)"),
        (np.float64(0.0), np.zeros(N), np.zeros(3), r"input 'q' must have shape .*got \(\)"),
        (np.zeros((1, 1, N)), np.zeros(N), np.zeros(3), r"input 'q' must have shape .*got \(1, 1, 3\)"),
        (np.zeros(N), np.zeros(N), np.zeros(4), r"input 'goal' must have shape \(3,\) or \(B, 3\), got \(4,\)"),
        (np.array([0, np.nan, 0]), np.zeros(N), np.zeros(3), r"input 'q' has non-finite values: \[0\.0, nan, 0\.0\]"),
        (np.zeros(N), np.array([np.inf, 0, 0]), np.zeros(3), r"input 'q_target' has non-finite values"),
        (np.zeros(N), np.zeros(N), np.array([0, 0, -np.inf]), r"input 'goal' has non-finite values"),
        (np.zeros((2, N)), np.zeros((3, N)), np.zeros((2, 3)), r"inputs have different batch sizes"),
    ],
)
def test_bad_inputs_are_refused_before_the_graph_runs(identity, q, qt, goal, message):
    rt = PolicyRuntime(identity)
    stub = stubbed(rt)
    with pytest.raises(PolicyError, match=message):
        rt.step(q, qt, goal)
    assert not stub.calls


def test_inputs_must_be_exactly_the_graphs(identity):
    rt = PolicyRuntime(identity)
    z = np.zeros(N)
    with pytest.raises(PolicyError, match=r"inputs must be exactly \['q', 'q_target', 'goal'\]; "
                                          r"missing \['goal'\], unexpected \[\]"):
        rt.run(q=z, q_target=z)
    with pytest.raises(PolicyError, match=r"missing \[\], unexpected \['extra'\]"):
        rt.run(q=z, q_target=z, goal=np.zeros(3), extra=z)
    assert set(rt.run(q=z, q_target=z, goal=np.zeros(3))) == set(OUTPUTS)


# ------------------------------------------------------------------ outputs (behind the graph)


@pytest.mark.parametrize("name", OUTPUTS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_output_never_leaves_the_runtime(identity, name, bad):
    rt = PolicyRuntime(identity)
    value = np.zeros(WIDTH[name])
    value[-1] = bad
    stubbed(rt, **{name: value})
    with pytest.raises(PolicyError, match=rf"policy output {name!r} is not finite .*refusing to use it"):
        rt.step(np.zeros(N), np.zeros(N), np.zeros(3))


@pytest.mark.parametrize("joint", range(N))
def test_target_at_the_limit_plus_slack_passes_and_one_step_past_is_refused(identity, joint):
    rt = PolicyRuntime(identity)
    z = np.zeros(N), np.zeros(N), np.zeros(3)
    lo, hi = np.array(LOWER), np.array(UPPER)
    for edge, outward in ((lo - LIMIT_SLACK, -np.inf), (hi + LIMIT_SLACK, np.inf)):
        target = np.zeros(N)
        target[joint] = edge[joint]
        stubbed(rt, q_target_next=target)
        np.testing.assert_array_equal(rt.step(*z).q_target_next, target)  # exactly at the edge: allowed
        target[joint] = np.nextafter(edge[joint], outward)
        stubbed(rt, q_target_next=target)
        with pytest.raises(PolicyError, match=r"policy output q_target_next .* is outside the joint limits"):
            rt.step(*z)


def test_slack_is_what_float32_rounding_of_a_limit_needs():
    """LIMIT_SLACK covers a limit rounded to float32 (the graph's dtype), and is not much larger."""
    lim = np.array(LOWER + UPPER + [2.9670597, -3.3161256, 3.1415927])
    err = np.abs(lim.astype(np.float32).astype(np.float64) - lim).max()
    assert err <= LIMIT_SLACK < 100 * max(err, 1e-7)


def test_identity_graph_target_outside_limits_is_refused(identity):
    """Through a real graph too: the runtime checks what the graph returns, whatever it is."""
    rt = PolicyRuntime(identity)
    with pytest.raises(PolicyError, match="outside the joint limits"):
        rt.step(np.zeros(N), np.array([0.0, 0.6, 0.0]), np.zeros(3))
    rt.step(np.zeros(N), np.array(UPPER), np.zeros(3))
