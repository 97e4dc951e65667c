"""The exported policy step as C source: ``dhlearn export --target c``.

The ONNX graph written by :func:`dhlearn.policy.export.export_policy` is the whole step
(observation with FK and the closed-form IK feature, normalisation, MLP, action scaling,
clipping to the limits). This module fixes its batch to 1, lets ONNX Runtime fold every shape
computation into constants, and translates the remaining graph node by node into one C function
with static buffers (no allocation, float32 like the graph)::

    void dhl_policy_step(const float q[N], const float q_target[N], const float goal[3],
                         float q_target_next[N], float tool_position[3], float action[N]);

Data movement (Gather, Slice, Concat, Split, Transpose, ScatterND, broadcasting, reductions,
matrix products) is emitted as loops over constant index tables computed here with NumPy on
index arrays, so the C code has no shape logic of its own. Elementwise math maps to C99 float
functions (``atanf``, ``sinf``, ``tanhf``, ...). The weights and every other constant become
``static const`` arrays. The header also carries the limits hash of the policy's metadata, so a
firmware can refuse a policy built for other limits.

Parity with ONNX Runtime is checked by the caller (tests/test_firmware.py) on recorded states.
"""

from __future__ import annotations

import json
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from dhlearn.actuator import track_targets
from dhlearn.policy.goal_inputs import NOT_ON_MCU

__all__ = ["CExportError", "CStep", "export_c", "fold_batch1", "run_c_step", "check_c_parity", "closed_loop"]


class CExportError(ValueError):
    """The graph has an operator or a layout this translator does not handle."""


_C_TYPE = {1: "float", 7: "int64_t", 9: "uint8_t", 11: "double", 6: "int32_t"}
_NP_TYPE = {1: np.float32, 7: np.int64, 9: np.bool_, 11: np.float64, 6: np.int32}

_BINARY = {
    "Add": "({a} + {b})", "Sub": "({a} - {b})", "Mul": "({a} * {b})", "Div": "({a} / {b})",
    "Max": "({a} > {b} ? {a} : {b})", "Min": "({a} < {b} ? {a} : {b})",
    "Less": "({a} < {b})", "Greater": "({a} > {b})", "LessOrEqual": "({a} <= {b})",
    "GreaterOrEqual": "({a} >= {b})", "Equal": "({a} == {b})", "And": "({a} && {b})", "Or": "({a} || {b})",
}
_UNARY = {
    "Atan": "atanf({a})", "Abs": "fabsf({a})", "Sqrt": "sqrtf({a})", "Sin": "sinf({a})", "Cos": "cosf({a})",
    "Neg": "(-{a})", "Tanh": "tanhf({a})", "Floor": "floorf({a})", "Reciprocal": "(1.0f / {a})",
    "Log": "logf({a})", "IsInf": "(isinf({a}) != 0)", "IsNaN": "(isnan({a}) != 0)", "Not": "(!{a})",
    "Exp": "expf({a})",
}
_ALIAS = {"Reshape", "Squeeze", "Unsqueeze", "Flatten", "Identity"}


def fold_batch1(onnx_path: Path):  # type: ignore[no-untyped-def]
    """The graph with batch 1 and every shape computation folded by ONNX Runtime (ModelProto)."""
    # lazy: onnx and ONNX Runtime are needed only to export
    import onnx
    import onnxruntime as ort

    m = onnx.load(str(onnx_path))
    for v in list(m.graph.input) + list(m.graph.output):
        d = v.type.tensor_type.shape.dim[0]
        d.Clear()
        d.dim_value = 1
    m = onnx.shape_inference.infer_shapes(m)
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "b1.onnx", Path(tmp) / "b1_folded.onnx"
        onnx.save(m, str(src))
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        so.optimized_model_filepath = str(dst)
        ort.InferenceSession(str(src), so, providers=["CPUExecutionProvider"])
        folded = onnx.load(str(dst))
    return onnx.shape_inference.infer_shapes(folded)


def _lit(v: Any, ctype: str) -> str:
    if ctype == "float":
        f = float(v)
        if np.isnan(f):
            return "NAN"
        if np.isinf(f):
            return "INFINITY" if f > 0 else "-INFINITY"
        return f"{float(np.float32(f))!r}f"  # the float32 value, exactly (C rounds it back to itself)
    if ctype == "double":
        return repr(float(v))
    if ctype == "uint8_t":
        return "1" if v else "0"
    return str(int(v))


class _Emitter:
    def __init__(self, model) -> None:  # type: ignore[no-untyped-def]
        from onnx import numpy_helper  # lazy: onnx is needed only to export

        self.m = model
        self.consts: dict[str, np.ndarray] = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
        self.info: dict[str, tuple[int, tuple[int, ...]]] = {}
        for v in list(model.graph.value_info) + list(model.graph.input) + list(model.graph.output):
            t = v.type.tensor_type
            self.info[v.name] = (t.elem_type, tuple(int(d.dim_value) for d in t.shape.dim))
        self.cname: dict[str, str] = {}
        self.decl: list[str] = []  # static buffers and constant tables
        self.body: list[str] = []
        self.n_tables = 0
        self.ram = 0
        self.flash = 0

    # ---------------------------------------------------------------- tensors
    def shape(self, name: str) -> tuple[int, ...]:
        if name in self.consts:
            return tuple(self.consts[name].shape)
        return self.info[name][1]

    def etype(self, name: str) -> int:
        if name in self.consts:
            return {np.dtype(v): k for k, v in _NP_TYPE.items()}[self.consts[name].dtype]
        return self.info[name][0]

    def ref(self, name: str) -> str:
        if name in self.cname:
            return self.cname[name]
        if name in self.consts:
            a = self.consts[name]
            ct = _C_TYPE[self.etype(name)]
            c = f"k{len(self.cname)}"
            vals = ", ".join(_lit(v, ct) for v in a.ravel()) or "0"
            self.decl.append(f"static const {ct} {c}[{max(a.size, 1)}] = {{{vals}}};")
            self.flash += max(a.size, 1) * np.dtype(_NP_TYPE[self.etype(name)]).itemsize
            self.cname[name] = c
            return c
        raise CExportError(f"tensor {name!r} used before it is computed")

    def out(self, name: str) -> str:
        et, shp = self.info[name]
        c = f"t{len(self.cname)}"
        n = max(int(np.prod(shp)), 1)
        self.decl.append(f"static {_C_TYPE[et]} {c}[{n}];")
        self.ram += n * np.dtype(_NP_TYPE[et]).itemsize
        self.cname[name] = c
        return c

    def table(self, idx: np.ndarray) -> str:
        idx = np.asarray(idx).ravel()
        c = f"m{self.n_tables}"
        self.n_tables += 1
        self.decl.append(f"static const uint16_t {c}[{max(idx.size, 1)}] = {{{', '.join(str(int(i)) for i in idx) or '0'}}};")
        self.flash += 2 * max(idx.size, 1)
        return c

    def index(self, name: str, out_shape: tuple[int, ...]) -> str:
        """The C index expression of ``name`` broadcast to ``out_shape`` at loop index i."""
        shp = self.shape(name)
        size = int(np.prod(shp)) if shp else 1
        if size == 1:
            return "0"
        if tuple(shp) == tuple(out_shape):
            return "i"
        ar = np.arange(size).reshape(shp)
        return f"{self.table(np.broadcast_to(ar, out_shape))}[i]"

    def const_value(self, name: str) -> np.ndarray:
        if name not in self.consts:
            raise CExportError(f"{name!r} must be a constant after folding")
        return self.consts[name]

    # ---------------------------------------------------------------- nodes
    def node(self, n) -> None:  # type: ignore[no-untyped-def]
        from onnx import helper  # lazy: onnx is needed only to export

        op = n.op_type
        attrs = {a.name: helper.get_attribute_value(a) for a in n.attribute}
        if op in _ALIAS:
            self.cname[n.output[0]] = self.ref(n.input[0])
            return
        o = n.output[0]
        oshape = self.info[o][1]
        size = max(int(np.prod(oshape)), 1)
        loop = f"for (int i = 0; i < {size}; i++) "
        if op in _BINARY or op in ("Max", "Min"):
            ins = list(n.input)
            if len(ins) > 2 and op not in ("Max", "Min"):
                raise CExportError(f"{op} with {len(ins)} inputs")
            c = self.out(o)
            expr = f"{self.ref(ins[0])}[{self.index(ins[0], oshape)}]"
            for other in ins[1:]:
                b = f"{self.ref(other)}[{self.index(other, oshape)}]"
                expr = _BINARY[op].format(a=expr, b=b)
            self.body.append(loop + f"{c}[i] = {expr};")
        elif op in _UNARY:
            a = f"{self.ref(n.input[0])}[{self.index(n.input[0], oshape)}]"
            c = self.out(o)
            self.body.append(loop + f"{c}[i] = {_UNARY[op].format(a=a)};")
        elif op == "Cast":
            a = f"{self.ref(n.input[0])}[{self.index(n.input[0], oshape)}]"
            c = self.out(o)
            ct = _C_TYPE[self.info[o][0]]
            self.body.append(loop + f"{c}[i] = ({ct})({a});")
        elif op == "Where":
            cnd, x, y = (f"{self.ref(t)}[{self.index(t, oshape)}]" for t in n.input)
            c = self.out(o)
            self.body.append(loop + f"{c}[i] = {cnd} ? {x} : {y};")
        elif op == "Clip":
            a = f"{self.ref(n.input[0])}[{self.index(n.input[0], oshape)}]"
            c = self.out(o)
            expr = a
            if len(n.input) > 1 and n.input[1]:
                lo = f"{self.ref(n.input[1])}[0]"
                expr = f"(({expr}) < {lo} ? {lo} : ({expr}))"
            if len(n.input) > 2 and n.input[2]:
                hi = f"{self.ref(n.input[2])}[0]"
                self.body.append(loop + f"{{ float v = {expr}; {c}[i] = v > {hi} ? {hi} : v; }}")
            else:
                self.body.append(loop + f"{c}[i] = {expr};")
        elif op in ("Gather", "Slice", "Transpose", "Concat", "Expand"):
            self.gather_like(n, op, attrs, o, oshape, loop)
        elif op == "Split":
            src = n.input[0]
            shp = self.shape(src)
            axis = attrs.get("axis", 0) % len(shp)
            ar = np.arange(int(np.prod(shp))).reshape(shp)
            sizes = self.const_value(n.input[1]).tolist() if len(n.input) > 1 and n.input[1] else attrs.get("split")
            if sizes is None:
                sizes = [shp[axis] // len(n.output)] * len(n.output)
            parts = np.split(ar, np.cumsum(sizes)[:-1], axis=axis)
            for name, part in zip(n.output, parts):
                c = self.out(name)
                m = self.table(part)
                self.body.append(f"for (int i = 0; i < {part.size}; i++) {c}[i] = {self.ref(src)}[{m}[i]];")
        elif op == "ScatterND":
            data = self.const_value(n.input[0]) if n.input[0] in self.consts else None
            idx = self.const_value(n.input[1])
            upd = n.input[2]
            c = self.out(o)
            shp = self.shape(n.input[0])
            if data is not None:
                src = self.ref(n.input[0])
            else:
                src = self.ref(n.input[0])
            self.body.append(loop + f"{c}[i] = {src}[i];")
            ar = np.arange(int(np.prod(shp))).reshape(shp)
            k = idx.shape[-1]
            targets = np.stack([ar[tuple(ix)] for ix in idx.reshape(-1, k)])  # (updates, rest...)
            ushape = self.shape(upd)
            ua = np.arange(int(np.prod(ushape))).reshape(ushape).reshape(targets.shape)
            tm, um = self.table(targets), self.table(ua)
            self.body.append(f"for (int i = 0; i < {targets.size}; i++) {c}[{tm}[i]] = {self.ref(upd)}[{um}[i]];")
        elif op in ("ReduceSum", "ReduceMax"):
            src = n.input[0]
            shp = self.shape(src)
            if op == "ReduceSum":
                axes = self.const_value(n.input[1]).tolist() if len(n.input) > 1 and n.input[1] else list(range(len(shp)))
            else:
                axes = attrs.get("axes", list(range(len(shp))))
            axes = sorted(a % len(shp) for a in axes)
            keep = [a for a in range(len(shp)) if a not in axes]
            ar = np.arange(int(np.prod(shp))).reshape(shp).transpose(keep + axes)
            groups = ar.reshape(int(np.prod([shp[a] for a in keep])) if keep else 1, -1)
            r = groups.shape[1]
            m = self.table(groups)
            c = self.out(o)
            s = self.ref(src)
            if op == "ReduceSum":
                self.body.append(loop + f"{{ float acc = 0.0f; for (int j = 0; j < {r}; j++) acc += {s}[{m}[i * {r} + j]]; {c}[i] = acc; }}")
            else:
                self.body.append(loop + f"{{ float acc = {s}[{m}[i * {r}]]; for (int j = 1; j < {r}; j++) {{ float v = {s}[{m}[i * {r} + j]]; if (v > acc) acc = v; }} {c}[i] = acc; }}")
        elif op in ("MatMul", "Gemm"):
            self.matmul(n, op, attrs, o, oshape, loop)
        else:
            raise CExportError(f"operator {op} is not translated to C")

    def gather_like(self, n, op, attrs, o, oshape, loop) -> None:  # type: ignore[no-untyped-def]
        if op == "Concat":
            axis = attrs["axis"] % len(oshape)
            arrays, srcs, off = [], [], 0
            for k, t in enumerate(n.input):
                shp = self.shape(t)
                size = int(np.prod(shp))
                arrays.append(np.stack([np.full(shp, k), np.arange(size).reshape(shp)], axis=-1))
                srcs.append(t)
                off += size
            cat = np.concatenate(arrays, axis=axis).reshape(-1, 2)
            c = self.out(o)
            for k, t in enumerate(srcs):  # one loop per input over the output places it fills
                where = np.nonzero(cat[:, 0] == k)[0]
                if where.size == 0:
                    continue
                dst, src = self.table(where), self.table(cat[where, 1])
                self.body.append(f"for (int i = 0; i < {where.size}; i++) {c}[{dst}[i]] = {self.ref(t)}[{src}[i]];")
            return
        src = n.input[0]
        shp = self.shape(src)
        ar = np.arange(int(np.prod(shp))).reshape(shp)
        if op == "Gather":
            idx = self.const_value(n.input[1])
            mapped = np.take(ar, idx, axis=attrs.get("axis", 0))
        elif op == "Slice":
            starts, ends = self.const_value(n.input[1]), self.const_value(n.input[2])
            axes = self.const_value(n.input[3]) if len(n.input) > 3 and n.input[3] else np.arange(len(starts))
            steps = self.const_value(n.input[4]) if len(n.input) > 4 and n.input[4] else np.ones(len(starts), int)
            sl = [slice(None)] * len(shp)
            for s, e, a, st in zip(starts, ends, axes, steps):
                sl[int(a) % len(shp)] = slice(int(s), int(e), int(st))
            mapped = ar[tuple(sl)]
        elif op == "Transpose":
            mapped = ar.transpose(attrs.get("perm", list(reversed(range(len(shp))))))
        else:  # Expand
            mapped = np.broadcast_to(ar, oshape)
        mapped = np.asarray(mapped).reshape(oshape)
        c = self.out(o)
        self.body.append(loop + f"{c}[i] = {self.ref(src)}[{self.table(mapped)}[i]];")

    def matmul(self, n, op, attrs, o, oshape, loop) -> None:  # type: ignore[no-untyped-def]
        a_name, b_name = n.input[0], n.input[1]
        sa, sb = self.shape(a_name), self.shape(b_name)
        A = np.arange(int(np.prod(sa))).reshape(sa)
        B = np.arange(int(np.prod(sb))).reshape(sb)
        if op == "Gemm":
            if attrs.get("transA", 0):
                A = A.T
            if attrs.get("transB", 0):
                B = B.T
        if A.ndim == 1:
            A = A[None, :]
        if B.ndim == 1:
            B = B[:, None]
        K = A.shape[-1]
        batch = np.broadcast_shapes(A.shape[:-2], B.shape[:-2])
        M, N = A.shape[-2], B.shape[-1]
        ai = np.broadcast_to(A[..., :, None, :], batch + (M, N, K)).reshape(-1, K)
        bi = np.broadcast_to(np.swapaxes(B, -1, -2)[..., None, :, :], batch + (M, N, K)).reshape(-1, K)
        if ai.shape[0] != int(np.prod(oshape)):
            raise CExportError(f"{op} output {oshape} does not match {batch + (M, N)}")
        c = self.out(o)
        ta, tb = self.table(ai), self.table(bi)
        ra, rb = self.ref(a_name), self.ref(b_name)
        acc = f"float acc = 0.0f; for (int k = 0; k < {K}; k++) acc += {ra}[{ta}[i * {K} + k]] * {rb}[{tb}[i * {K} + k]];"
        if op == "Gemm":
            alpha, beta = float(attrs.get("alpha", 1.0)), float(attrs.get("beta", 1.0))
            tail = f"acc * {alpha!r}f"
            if len(n.input) > 2 and n.input[2]:
                bias = f"{self.ref(n.input[2])}[{self.index(n.input[2], oshape)}]"
                tail = f"{tail} + {beta!r}f * {bias}"
            self.body.append(loop + f"{{ {acc} {c}[i] = {tail}; }}")
        else:
            self.body.append(loop + f"{{ {acc} {c}[i] = acc; }}")


def export_c(onnx_path: str | Path, meta_path: str | Path | None, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``dhl_policy.h`` and ``dhl_policy.c`` for the exported step into ``out_dir``.

    Returns ``(header, source)``. Raises :class:`CExportError` on a graph it cannot translate."""
    onnx_path = Path(onnx_path)
    out = Path(out_dir)
    meta: dict[str, Any] = json.loads(Path(meta_path).read_text()) if meta_path else {}
    if meta.get("goal_ik") is not None:  # before anything is written
        raise CExportError(f"{meta_path}: {NOT_ON_MCU}")
    if meta.get("goal_pose") is not None:  # a pose-reach graph: SET_GOAL carries a position only
        raise CExportError(f"{meta_path}: the policy takes the goal orientation (goal_rot, policy.json goal_pose), which "
                           "SET_GOAL does not carry: deploy it in host mode (dhlearn deploy --rpy)")
    out.mkdir(parents=True, exist_ok=True)
    model = fold_batch1(onnx_path)
    e = _Emitter(model)
    ins = [i.name for i in model.graph.input]
    outs = [o.name for o in model.graph.output]
    if ins != ["q", "q_target", "goal"] or outs[:2] != ["q_target_next", "tool_position"]:
        raise CExportError(f"{onnx_path}: expected inputs q, q_target, goal and outputs q_target_next, tool_position, "
                           f"action; got {ins} -> {outs}")
    n = e.info["q"][1][1]
    for name in ins:
        e.cname[name] = name
    for node in model.graph.node:
        e.node(node)
    copy = []
    for name in outs:
        size = int(np.prod(e.info[name][1]))
        copy.append(f"    for (int i = 0; i < {size}; i++) {name}[i] = {e.ref(name)}[i];")
    limits_hash = meta.get("robot", {}).get("limits_hash")
    # one state and ONNX Runtime's answer to it: the firmware's boot self-test of the compiled step
    import onnxruntime as ort

    lower = np.asarray(meta.get("robot", {}).get("lower", [-1.0] * n), dtype=np.float64)
    upper = np.asarray(meta.get("robot", {}).get("upper", [1.0] * n), dtype=np.float64)
    q0 = (0.3 * lower + 0.7 * upper).astype(np.float32)[None]
    qt0 = (0.35 * lower + 0.65 * upper).astype(np.float32)[None]
    g0 = np.asarray([[0.25, 0.1, -0.15]], dtype=np.float32)
    ref = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"]).run(
        None, {"q": q0, "q_target": qt0, "goal": g0})[0]

    def arr(a: np.ndarray) -> str:
        return "{" + ", ".join(_lit(v, "float") for v in np.ravel(a)) + "}"

    guard = "DHL_POLICY_H"
    header = [
        "/* Generated by `dhlearn export --target c` from " + onnx_path.name + ". Do not edit. */",
        f"#ifndef {guard}", f"#define {guard}", "", "#include <stdint.h>", "",
        f"#define DHL_POLICY_N_JOINTS {n}u",
        f"#define DHL_POLICY_LIMITS_HASH 0x{int(limits_hash):08x}u" if limits_hash is not None else "",
        f"#define DHL_POLICY_NODES {len(model.graph.node)}u",
        "/* a self-test state (rad, rad, m) and ONNX Runtime's q_target_next for it (rad) */",
        f"#define DHL_POLICY_CHECK_Q {arr(q0)}",
        f"#define DHL_POLICY_CHECK_Q_TARGET {arr(qt0)}",
        f"#define DHL_POLICY_CHECK_GOAL {arr(g0)}",
        f"#define DHL_POLICY_CHECK_Q_TARGET_NEXT {arr(ref)}",
        "",
        "/* q, q_target: (n,) rad; goal: (3,) m -> q_target_next (n,) rad, tool_position (3,) m,",
        " * action (n,) in [-1, 1]: the exported step of the policy, float32, batch 1. Not reentrant",
        " * (static buffers). */",
        f"void dhl_policy_step(const float q[{n}], const float q_target[{n}], const float goal[3],",
        f"                     float q_target_next[{n}], float tool_position[3], float action[{n}]);",
        "", f"#endif /* {guard} */", "",
    ]
    source = [
        "/* Generated by `dhlearn export --target c` from " + onnx_path.name + " (" +
        f"{len(model.graph.node)} ONNX nodes after folding). Do not edit. */",
        "#include \"dhl_policy.h\"", "", "#include <math.h>", "#include <stdint.h>", "",
        *e.decl, "",
        f"void dhl_policy_step(const float q[{n}], const float q_target[{n}], const float goal[3],",
        f"                     float q_target_next[{n}], float tool_position[3], float action[{n}])",
        "{",
        *("    " + line for line in e.body),
        *copy,
        "}", "",
    ]
    h, c = out / "dhl_policy.h", out / "dhl_policy.c"
    h.write_text("\n".join(line for line in header if line is not None))
    c.write_text("\n".join(source))
    return h, c


_PARITY_MAIN = r"""
#include <stdio.h>
#include "dhl_policy.h"
#define N DHL_POLICY_N_JOINTS
int main(void)
{
    float q[N], qt[N], g[3], qn[N], tool[3], act[N];
    for (;;) {
        for (unsigned i = 0; i < N; i++) if (scanf("%a", &q[i]) != 1) return 0;
        for (unsigned i = 0; i < N; i++) if (scanf("%a", &qt[i]) != 1) return 0;
        for (unsigned i = 0; i < 3; i++) if (scanf("%a", &g[i]) != 1) return 0;
        dhl_policy_step(q, qt, g, qn, tool, act);
        for (unsigned i = 0; i < N; i++) printf("%a ", (double)qn[i]);
        for (unsigned i = 0; i < 3; i++) printf("%a ", (double)tool[i]);
        for (unsigned i = 0; i < N; i++) printf("%a ", (double)act[i]);
        printf("\n");
    }
}
"""


class CStep:
    """The generated step compiled with the host compiler (ASan + UBSan unless ``sanitize=False``)
    into a temporary folder; call it on (B, n), (B, n), (B, 3) float32 states ->
    ``(q_target_next, tool_position, action)``. Use as a context manager (removes the folder)."""

    def __init__(self, c_dir: str | Path, cc: str = "gcc", sanitize: bool = True) -> None:
        self._tmp = tempfile.TemporaryDirectory()
        main = Path(self._tmp.name) / "main.c"
        main.write_text(_PARITY_MAIN)
        self.exe = Path(self._tmp.name) / "step"
        flags = ["-std=c11", "-O2" if not sanitize else "-O1", "-Wall", "-Wextra", "-Werror", "-Wdouble-promotion"]
        if sanitize:
            flags += ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]
        c_dir = Path(c_dir)
        r = subprocess.run([cc, *flags, f"-I{c_dir}", str(main), str(c_dir / "dhl_policy.c"), "-lm", "-o", str(self.exe)],
                           capture_output=True, text=True)
        if r.returncode != 0:
            self.close()
            raise CExportError(f"the generated C does not compile: {r.stderr[-2000:]}")

    def __call__(self, q: np.ndarray, q_target: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rows = np.concatenate([q, q_target, goal], axis=1).astype(np.float32)
        text = "\n".join(" ".join(float(v).hex() for v in row) for row in rows) + "\n"
        r = subprocess.run([str(self.exe)], input=text, capture_output=True, text=True)
        if r.returncode != 0:
            raise CExportError(f"the generated C failed: {r.stderr[-2000:]}")
        out = np.array([[float.fromhex(v) for v in line.split()] for line in r.stdout.splitlines() if line.strip()])
        n = q.shape[1]
        return out[:, :n], out[:, n:n + 3], out[:, n + 3:]

    def close(self) -> None:
        self._tmp.cleanup()

    def __enter__(self) -> "CStep":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_c_step(c_dir: str | Path, q: np.ndarray, q_target: np.ndarray, goal: np.ndarray,
               cc: str = "gcc", sanitize: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Compile the generated step (see :class:`CStep`) and run it once on a batch of states."""
    with CStep(c_dir, cc, sanitize) as step:
        return step(q, q_target, goal)


def closed_loop(step, q: np.ndarray, q_target: np.ndarray, goal: np.ndarray, v_max: np.ndarray, dt: float,  # type: ignore[no-untyped-def]
                steps: int, tol_m: float) -> dict[str, np.ndarray]:
    """Roll a step function ``(q, q_target, goal) -> (q_target_next, tool, action)`` out with the
    env's actuator model (:func:`dhlearn.actuator.track_targets`, one control period ``dt`` per
    step), all goals at once: (B, n), (B, n), (B, 3) -> ``success`` (B,) (the tool came within
    ``tol_m``), ``final_distance`` (B,) m, ``q`` (B, n) final positions. float32 like the MCU."""
    q, qt, g = (np.asarray(a, dtype=np.float32) for a in (q, q_target, goal))
    v = np.asarray(v_max, dtype=np.float32)
    success = np.zeros(len(q), dtype=bool)
    dist = np.full(len(q), np.inf)
    for _ in range(steps):
        qt_next, tool, _ = step(q, qt, g)
        dist = np.linalg.norm(np.asarray(tool, dtype=np.float64) - g, axis=1)  # tool point of q (before the move)
        success |= dist < tol_m
        qt = np.asarray(qt_next, dtype=np.float32)
        q, _ = track_targets(q, qt, v, np.float32(dt))
        q = q.astype(np.float32)
    _, tool, _ = step(q, qt, g)
    dist = np.linalg.norm(np.asarray(tool, dtype=np.float64) - g, axis=1)
    success |= dist < tol_m
    return {"success": success, "final_distance": dist, "q": q}


def check_c_parity(onnx_path: str | Path, c_dir: str | Path, states: tuple[np.ndarray, np.ndarray, np.ndarray]) -> dict[str, float]:
    """Max |C - ONNX Runtime| over the given states, per output."""
    import onnxruntime as ort  # lazy: ONNX Runtime is needed only to check

    q, qt, g = (np.asarray(a, dtype=np.float32) for a in states)
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    ref = sess.run(None, {"q": q, "q_target": qt, "goal": g})
    got = run_c_step(c_dir, q, qt, g)
    return {name: float(np.max(np.abs(a - b))) for name, a, b in zip(("q_target_next", "tool_position", "action"), got, ref)}
