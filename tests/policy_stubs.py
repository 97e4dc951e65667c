"""Hand-built policies for the runtime and deploy guard tests: an identity ONNX graph (its
q_target_next is its q_target input) with a minimal valid policy.json, and a stub ONNX Runtime
session. No training, no export: a few ONNX nodes, built in milliseconds."""

from __future__ import annotations

import hashlib
import json
import struct
from pathlib import Path

import numpy as np

from dhlearn.policy.metadata import BATCH_DIM

__all__ = ["N", "LOWER", "UPPER", "OUTPUTS", "WIDTH", "REACH_M", "RATE_HZ", "LIMITS_HASH", "write_policy", "StubSession"]

REACH_M = 1.0
RATE_HZ = 20.0

N = 3
LOWER = [-1.0, -2.0, -0.5]
UPPER = [1.0, 0.5, 2.0]
OUTPUTS = ("q_target_next", "tool_position", "action")
WIDTH = {"q": N, "q_target": N, "goal": 3, "q_target_next": N, "tool_position": 3, "action": N}


def _limits_hash(lower, upper, velocity) -> int:
    """docs/protocol.md section 8, written out: the first 4 bytes (little-endian u32) of SHA-256
    over the little-endian float64 sequence n, lower_1, upper_1, velocity_1, ..."""
    values = [float(len(lower))] + [x for row in zip(lower, upper, velocity) for x in row]
    return int.from_bytes(hashlib.sha256(b"".join(struct.pack("<d", v) for v in values)).digest()[:4], "little")


LIMITS_HASH = _limits_hash(LOWER, UPPER, [1.0] * N)


def _io(names, widths=None):
    w = {**WIDTH, **(widths or {})}
    return [{"name": k, "shape": [BATCH_DIM, w[k]], "dtype": "float32"} for k in names]


def write_policy(folder: Path, *, inputs=("q", "q_target", "goal"), outputs=OUTPUTS, blob: bytes | None = None,
                 sha: str | None | bool = True, nodes=None, limits_hash: int | None = None,
                 widths: dict[str, int] | None = None, sections: dict | None = None) -> Path:
    """An identity policy: q_target_next = q_target, tool_position = goal, action = q - q_target.

    ``blob`` replaces the graph's bytes; ``sha`` True records the right SHA-256, a string records
    that one, None records none. ``widths`` gives the metadata widths of names :data:`WIDTH` lacks
    (or overrides them), ``sections`` adds top-level policy.json sections (``goal_ik``, ``goal_pose``):
    with a ``blob`` of the test's own graph, a policy with goal-time inputs or more outputs.
    """
    from onnx import TensorProto, helper, save_model

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "policy.onnx"
    if blob is None:
        vi = lambda k: helper.make_tensor_value_info(k, TensorProto.FLOAT, [BATCH_DIM, WIDTH[k]])  # noqa: E731
        nodes = nodes or [
            helper.make_node("Identity", ["q_target"], ["q_target_next"]),
            helper.make_node("Identity", ["goal"], ["tool_position"]),
            helper.make_node("Sub", ["q", "q_target"], ["action"]),
        ]
        g = helper.make_graph(nodes, "identity_policy", [vi(k) for k in ("q", "q_target", "goal")],
                              [vi(k) for k in ("q_target_next", "tool_position", "action")])
        save_model(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    else:
        path.write_bytes(blob)
    digest = hashlib.sha256(path.read_bytes()).hexdigest() if sha is True else sha
    meta = {
        "format": "dhlearn-policy",
        "format_version": 1,
        "robot": {"name": "toy3", "n_joints": N, "joint_names": ["a", "b", "c"], "lower": LOWER, "upper": UPPER,
                  "velocity": [1.0] * N, "limits_hash": LIMITS_HASH if limits_hash is None else limits_hash, "config_hash": "x", "reach_m": REACH_M},
        "control": {"rate_hz": RATE_HZ},
        "inputs": _io(inputs, widths),
        "outputs": _io(outputs, widths),
        "observation": {},
        "action": {},
        "onnx": {"file": "policy.onnx", "opset": 17, **({"sha256": digest} if digest is not None else {})},
        **(sections or {}),
    }
    (folder / "policy.json").write_text(json.dumps(meta))
    return path



class StubSession:
    """Stands in for an ONNX Runtime session: returns the outputs it was given, records calls."""

    def __init__(self, outputs: dict[str, np.ndarray]):
        self.outputs = outputs
        self.calls: list[dict] = []

    def run(self, names, feed):
        self.calls.append(feed)
        return [self.outputs[k] for k in names]


