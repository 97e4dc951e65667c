"""Run an exported reach policy with ONNX Runtime: NumPy in, NumPy out, no torch.

:class:`PolicyRuntime` loads ``policy.onnx`` and its ``policy.json``, checks that they belong
together (the graph's inputs and outputs are the ones the metadata names, the file's SHA-256 is
the recorded one), and runs one control step::

    rt = PolicyRuntime("out/policy.onnx")
    fixed = rt.goal_inputs(goal, q)        # once per goal: {} or, for lm_ik policies, {"q_ik": (n + 1,)}
    out = rt.step(q, q_target, goal, **fixed)  # (n,), (n,), (3,) -> PolicyStep
    out.q_target_next                      # (n,) rad, inside the joint limits

Graph inputs beyond ``(q, q_target, goal)`` are fixed when a goal is set
(:mod:`dhlearn.policy.goal_inputs`; ``policy.json`` says how each is made): a policy trained with
``env.lm_ik`` takes ``q_ik``, the goal's LM IK answer, which :meth:`PolicyRuntime.goal_inputs`
solves (that one call imports torch; a policy without goal-time inputs never does).

Inputs are validated before the graph runs (shape, finite values), and an output that is not
finite, or a target outside the joint limits, raises :class:`PolicyError` instead of being
returned: NaN never reaches a motor.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dhlearn.policy.goal_inputs import GoalInputs
from dhlearn.policy.metadata import BATCH_DIM, PolicyError, PolicyMetadata, load_metadata, metadata_path_for

__all__ = ["PolicyRuntime", "PolicyStep", "PolicyError", "LIMIT_SLACK"]

LIMIT_SLACK = 1e-6  # rad: float32 rounding of a target clipped to a limit stays within this
_F32_MAX = float(np.finfo(np.float32).max)  # the graph's inputs are float32


@dataclass(frozen=True)
class PolicyStep:
    """One step's outputs (single state: (n,), (3,), (n,); batch: with a leading B)."""

    q_target_next: np.ndarray  # rad, float64
    tool_position: np.ndarray  # m, tool point of the input q
    action: np.ndarray  # in [-1, 1]
    tool_rotation: np.ndarray | None = None  # pose-reach policies: (3, 3) or (B, 3, 3) tool orientation of q


class PolicyRuntime:
    """An exported policy, ready to step.

    Args:
        onnx_path: ``policy.onnx`` (its ``policy.json`` is read from the same folder unless
            ``meta_path`` is given).
        meta_path: the metadata file, if elsewhere.
        threads: ONNX Runtime intra-op threads (1: lowest latency at batch 1, and polite on a
            shared host).
        verify_hash: check the graph's SHA-256 against the metadata.
    """

    def __init__(self, onnx_path: str | Path, meta_path: str | Path | None = None, *, threads: int = 1,
                 verify_hash: bool = True) -> None:
        # lazy: ONNX Runtime (heavy); policy.json is read without it
        import onnxruntime as ort

        self.path = Path(onnx_path)
        if not self.path.is_file():
            raise PolicyError(f"{self.path}: no such policy file (dhlearn export writes policy.onnx)")
        self.meta: PolicyMetadata = load_metadata(meta_path if meta_path is not None else metadata_path_for(self.path))
        blob = self.path.read_bytes()
        want = self.meta.onnx.sha256
        if verify_hash and want and hashlib.sha256(blob).hexdigest() != want:
            raise PolicyError(f"{self.path}: SHA-256 differs from {self.meta.source}: the graph and its metadata "
                              "come from different exports")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(blob, sess_options=opts, providers=["CPUExecutionProvider"])
            # The control loop runs batch 1. A session with the symbolic batch fixed to 1 lets ONNX
            # Runtime fold the graph's shape arithmetic (FK, Jacobian): about 2.5x faster per step.
            opts1 = ort.SessionOptions()
            opts1.intra_op_num_threads = int(threads)
            opts1.inter_op_num_threads = 1
            opts1.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            opts1.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            opts1.add_free_dimension_override_by_name(BATCH_DIM, 1)
            self._session1 = ort.InferenceSession(blob, sess_options=opts1, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise PolicyError(f"{self.path}: ONNX Runtime cannot load it: {e}") from e
        got_in = [i.name for i in self.session.get_inputs()]
        got_out = [o.name for o in self.session.get_outputs()]
        if got_in != self.meta.input_names or got_out != self.meta.output_names:
            raise PolicyError(f"{self.path}: graph has inputs {got_in} and outputs {got_out}, metadata says "
                              f"{self.meta.input_names} and {self.meta.output_names}")
        self.n = self.meta.n_joints
        self._lower = np.asarray(self.meta.lower, dtype=np.float64)
        self._upper = np.asarray(self.meta.upper, dtype=np.float64)
        self._widths = {i.name: int(i.shape[-1]) for i in self.meta.inputs}
        self._outputs = list(got_out)
        self._in_names = list(got_in)
        self._goal_inputs = GoalInputs(self.meta)

    @property
    def goal_input_names(self) -> list[str]:
        """Inputs fixed when a goal is set (``[]``, or ``["q_ik"]`` for an lm_ik policy)."""
        return list(self._goal_inputs.names)

    def prepare_goal_inputs(self) -> None:
        """Load what :meth:`goal_inputs` needs (torch and the arm, for an lm_ik policy; nothing
        otherwise), so that the first goal costs only the solve (a deploy calls it before it
        opens a session with the MCU)."""
        self._goal_inputs.prepare()

    def goal_inputs(self, goal: Any, q: Any, rotation: Any = None) -> dict[str, np.ndarray]:
        """Solve the goal-time inputs once, when ``goal`` (3,) or (B, 3) m is set, from the
        measured joints ``q`` (n,) or (B, n) rad; pass the dict to every :meth:`step` for that
        goal. ``{}`` for policies without any. A goal IK that does not converge gives its flag 0
        (as in training); :func:`dhlearn.deploy.deploy` refuses such a goal before ENABLE.
        ``rotation`` (3, 3) or (B, 3, 3): the goal orientation, for a pose-reach policy only
        (``meta.goal_pose``; it becomes the ``goal_rot`` input)."""
        return self._goal_inputs.solve(goal, q, rotation)

    # ------------------------------------------------------------------ stepping
    def _as_input(self, name: str, x: Any) -> np.ndarray:
        a = np.asarray(x, dtype=np.float64)
        width = self._widths[name]
        if a.ndim not in (1, 2) or a.shape[-1] != width:
            raise PolicyError(f"input {name!r} must have shape ({width},) or (B, {width}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise PolicyError(f"input {name!r} has non-finite values: {a.tolist()}")
        with np.errstate(over="ignore"):  # an overflow is refused below, by name
            out = np.ascontiguousarray(a.reshape(-1, width), dtype=np.float32)
        if not np.all(np.isfinite(out)):  # finite in float64, past float32's range: the graph would see inf
            raise PolicyError(f"input {name!r} has values beyond float32's range (+-{_F32_MAX:.6g}): {a.tolist()}")
        return out

    def run(self, **inputs: Any) -> dict[str, np.ndarray]:
        """Run the graph on named inputs (each (width,) or (B, width)); returns every output as
        float64 (B, width), after the safety checks of :meth:`step`."""
        missing = [k for k in self._in_names if k not in inputs]
        extra = [k for k in inputs if k not in self._in_names]
        if missing or extra:
            hint = (f" ({', '.join(self._goal_inputs.names)}: from goal_inputs(goal, q), once per goal)"
                    if set(missing) & set(self._goal_inputs.names) else "")
            raise PolicyError(f"inputs must be exactly {self._in_names}; missing {missing}, unexpected {extra}{hint}")
        feed = {k: self._as_input(k, inputs[k]) for k in self._in_names}
        batch = {v.shape[0] for v in feed.values()}
        if len(batch) != 1:
            raise PolicyError(f"inputs have different batch sizes: { {k: v.shape for k, v in feed.items()} }")
        session = self._session1 if batch == {1} else self.session
        outs = session.run(self._outputs, feed)
        res = {name: np.asarray(o, dtype=np.float64) for name, o in zip(self._outputs, outs)}
        for name, v in res.items():
            if not np.all(np.isfinite(v)):
                raise PolicyError(f"policy output {name!r} is not finite ({v.tolist()}); refusing to use it")
        qn = res.get("q_target_next")
        if qn is not None and (np.any(qn < self._lower - LIMIT_SLACK) or np.any(qn > self._upper + LIMIT_SLACK)):
            raise PolicyError(f"policy output q_target_next {qn.tolist()} is outside the joint limits")
        return res

    def step(self, q: Any, q_target: Any, goal: Any, **fixed: Any) -> PolicyStep:
        """One control step.

        Args:
            q: (n,) or (B, n) measured joint positions (rad).
            q_target: same shape, the targets currently commanded (rad).
            goal: (3,) or (B, 3) goal of the tool point (m).
            fixed: the goal-time inputs from :meth:`goal_inputs` (none for most policies).
        Returns:
            :class:`PolicyStep` with float64 arrays, batch axis dropped for single inputs.
        Raises:
            PolicyError: wrong shapes, non-finite inputs, non-finite outputs.
        """
        single = np.ndim(q) == 1
        r = self.run(q=q, q_target=q_target, goal=goal, **fixed)
        rot = r["tool_rotation"].reshape(-1, 3, 3) if "tool_rotation" in r else None
        if single:
            return PolicyStep(r["q_target_next"][0], r["tool_position"][0], r["action"][0], None if rot is None else rot[0])
        return PolicyStep(r["q_target_next"], r["tool_position"], r["action"], rot)

    def tool_position(self, q: Any) -> np.ndarray:
        """Forward kinematics through the graph: (n,) or (B, n) rad -> (3,) or (B, 3) m."""
        single = np.ndim(q) == 1
        qa = np.asarray(q, dtype=np.float64).reshape(-1, self.n)
        goal = np.zeros((qa.shape[0], 3))
        # the tool point is FK of q alone: any goal-time input (zeros: an IK flagged invalid) leaves it alone
        fixed = {k: np.zeros((qa.shape[0], self._widths[k])) for k in self._goal_inputs.names}
        p = self.run(q=qa, q_target=qa, goal=goal, **fixed)["tool_position"]
        return p[0] if single else p
