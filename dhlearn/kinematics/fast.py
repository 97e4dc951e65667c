"""Small-batch fast path: FK, Jacobian and LM IK through the C core ``dhlearn._fastkin``.

One FK call through the torch kernels costs tens of microseconds of dispatch at batch 1, one
IK goal milliseconds; the arithmetic costs well under a microsecond per pose. For a few
configurations or goals at a time (a ROS node answering one Cartesian goal, a teleoperation
loop, a planner calling IK in sequence) :class:`~dhlearn.robot.Robot` hands the work to this
module, which passes raw buffers to the C core (csrc/fastkin.c, built at install time).

The fast path applies (each ``try_*`` returns None otherwise, and the caller uses torch) when:

* the extension imported (``available()``) and is not switched off (``DHLEARN_FASTKIN=0`` in
  the environment, or :func:`disabled`);
* the input is a plain CPU ``torch.Tensor`` of float64 or float32 of the right shape, with at
  most :data:`MAX_FK_BATCH` configurations (:data:`MAX_IK_BATCH` IK goals); above that, the
  batched torch kernels are faster per pose and stay in charge;
* no gradient is asked for: not while autograd records a graph through ``q`` or the robot's
  tensors, not with learnable DH parameters, not while tracing (ONNX export) or under
  ``torch.func`` transforms.

Results have the types, shapes and dtypes of the torch path (float32 in, float32 out; the C core
computes in double). The robot's parameters are read into a C structure once; every call hands
the C core the buffers' current addresses, and it compares them and the values there with those
it was built from (a few dozen loads) before using it, rebuilding on any difference. So an edit
of any kind (in place, through ``.data`` or a numpy view, which leave ``_version`` alone, or
``robot.to(...)``) is never missed.

IK follows :func:`dhlearn.ik.lm.solve_lm` (same keywords, error, damping, limit handling,
re-seeding, polishing and fallback; see ``ik_one`` in csrc/fastkin.c), with a goal's seeds tried
one after another instead of side by side (``initial_seeds``, ``tail_pool`` and ``max_parallel``
only schedule the batched pool and have no effect here): the same promises (``q`` within the
limits, converged at the tolerances), not the same solution branch. Two differences, both for
solutions at a joint limit, which free steps cross: the distance outside the limits is measured
either way round the circle (lm.py's ``qw - upper`` makes an angle just below a lower limit look
far out, so such seeds were dropped as duds), and a seed that converges just outside a limit
gets a few projected steps from the nearer limit. The random configurations come from a
generator inside the C core (xoshiro256**) seeded by ``seed``, or by one draw from
``generator``; ``seed=None`` draws that seed from torch's global generator, as documented for
the torch solver.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import weakref
from typing import Iterator, Optional

import numpy as np
import torch
from torch import Tensor

from dhlearn.convention import DHConvention

__all__ = ["available", "disabled", "try_fk", "try_jacobian", "try_fk_and_jacobian", "try_ik",
           "MAX_FK_BATCH", "MAX_IK_BATCH", "MAX_JOINTS"]

# Largest batch sent to the C core. Above these sizes the batched torch kernels are faster per
# pose on this machine (measured by benchmarks/bench_small.py; the crossover is reported there).
MAX_FK_BATCH = 256
MAX_IK_BATCH = 256
MAX_JOINTS = 16  # the C core's fixed arrays (MAXJ in csrc/fastkin.c)

_ENV_SWITCH = "DHLEARN_FASTKIN"  # "0": always use the torch kernels
_ext = None  # the extension module once imported; False when it is not importable
_off = 0  # nesting depth of disabled()
_NP = {torch.float64: np.float64, torch.float32: np.float32}
_IK_CALL_KEYS = frozenset({"q0", "options", "seed", "generator", "dtype", "method"})  # besides LMOptions' fields
_SEED_MAX = 2 ** 63 - 1


def _load():
    global _ext
    if _ext is None:
        if os.environ.get(_ENV_SWITCH, "1") == "0":
            _ext = False
        else:
            try:
                from dhlearn import _fastkin  # the C core; absent if it was not built
                _ext = _fastkin
            except ImportError:
                _ext = False
    return _ext


def available() -> bool:
    """Whether the C core is importable and switched on."""
    return bool(_load())


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within this block every call takes the torch path (tests and benchmarks compare both)."""
    global _off
    _off += 1
    try:
        yield
    finally:
        _off -= 1


_ORDER = ("alpha", "a", "d", "theta_offset", "lower", "upper", "T_last_tool")  # make_arm's layout


def _sources(robot) -> Optional[tuple[int, ...]]:
    """Addresses of the robot's parameter buffers (in make_arm's order), or None where the fast
    path does not apply: learnable DH parameters (they live in ``_parameters``), or buffers that
    need gradients. Written out, not looped: this runs on every call."""
    b = robot._buffers
    try:
        t1, t2, t3, t4 = b["alpha"], b["a"], b["d"], b["theta_offset"]
        t5, t6, t7 = b["lower"], b["upper"], b["T_last_tool"]
    except KeyError:
        return None
    if torch.is_grad_enabled() and (t1.requires_grad or t2.requires_grad or t3.requires_grad or t4.requires_grad
                                    or t5.requires_grad or t6.requires_grad or t7.requires_grad):
        return None  # requires_grad_() on a buffer: autograd must see the parameters
    return (t1.data_ptr(), t2.data_ptr(), t3.data_ptr(), t4.data_ptr(), t5.data_ptr(), t6.data_ptr(), t7.data_ptr())


def _build(robot):
    """A C structure of the robot's current parameters, or None (too many joints, buffers on
    another device, or of another dtype). Not stored on the robot itself: copying or pickling
    the robot must not meet a C pointer."""
    b = robot._buffers
    ts = [b[k] for k in _ORDER]
    n = ts[0].numel()
    if not 1 <= n <= MAX_JOINTS or any(t.numel() != n for t in ts[:6]) or ts[6].numel() != 16:
        return None
    if any(not t.is_cpu or t.dtype not in _NP or not t.is_contiguous() for t in ts):
        return None
    params = [float(n)]
    for t in ts:
        params += t.detach().double().reshape(-1).tolist()  # the values the torch path reads
    srcs = tuple((t.data_ptr(), t.dtype is torch.float32) for t in ts)
    arm = _ext.make_arm(int(robot.convention is DHConvention.MODIFIED), np.asarray(params, np.float64), srcs)
    _ARMS[id(robot)] = (weakref.ref(robot, lambda _r, k=id(robot): _ARMS.pop(k, None)), arm)
    return arm


# id(robot) -> (weak reference to it, its C structure). The C core checks on every call that
# the buffers' addresses and contents are those the structure was made from (csrc: fresh), and
# the call is repeated after a rebuild when they are not.
_ARMS: dict[int, tuple] = {}


def _applies(x: Tensor, inner: tuple[int, ...], max_batch: int) -> Optional[int]:
    """Batch size B if the fast path applies to x (..., *inner), else None."""
    if _off or not (_ext or _load()):
        return None
    if type(x) is not Tensor or not x.is_cpu or x.dtype not in _NP or (x.requires_grad and torch.is_grad_enabled()):
        return None
    if torch._C._get_tracing_state() is not None or torch._C._functorch.is_functorch_wrapped_tensor(x):
        return None
    shape = x.shape
    k = len(inner)
    if len(shape) < k or shape[-k:] != inner:
        return None  # the torch path raises the shape error
    B = x.numel() // (16 if k == 2 else inner[0])
    if B < 1 or B > max_batch:
        return None
    return B


def _kin(robot, q: Tensor, want_T: bool, want_J: bool):
    n = robot.config.n_joints
    B = _applies(q, (n,), MAX_FK_BATCH)
    if B is None:
        return None
    ptrs = _sources(robot)
    if ptrs is None:
        return None
    hit = _ARMS.get(id(robot))
    arm = hit[1] if hit is not None and hit[0]() is robot else _build(robot)
    if arm is None:
        return None
    if not q.is_contiguous():
        q = q.contiguous()
    dt = _NP[q.dtype]
    batch = q.shape[:-1]
    T = np.empty((*batch, 4, 4), dt) if want_T else None
    J = np.empty((*batch, 6, n), dt) if want_J else None
    f32 = dt is np.float32
    if not _ext.kin(arm, ptrs, q.data_ptr(), f32, B, T, J):  # parameters changed: read them again
        arm = _build(robot)
        if arm is None or not _ext.kin(arm, ptrs, q.data_ptr(), f32, B, T, J):
            return None
    return (torch.from_numpy(T) if want_T else None), (torch.from_numpy(J) if want_J else None)


def try_fk(robot, q: Tensor) -> Optional[Tensor]:
    """Tool pose q (..., n) -> (..., 4, 4) through the C core, or None where it does not apply."""
    r = _kin(robot, q, True, False)
    return None if r is None else r[0]


def try_jacobian(robot, q: Tensor) -> Optional[Tensor]:
    """Geometric Jacobian q (..., n) -> (..., 6, n) through the C core, or None."""
    r = _kin(robot, q, False, True)
    return None if r is None else r[1]


def try_fk_and_jacobian(robot, q: Tensor) -> Optional[tuple[Tensor, Tensor]]:
    """``(T (..., 4, 4), J (..., 6, n))`` through the C core, or None."""
    return _kin(robot, q, True, True)  # type: ignore[return-value]


_IK = None  # (IKResult, LMOptions, LMOptions(), keywords try_ik takes), read once from dhlearn.ik


def _load_ik() -> None:
    # on first use, not at import: dhlearn.robot imports this module, and most robots never solve IK
    global _IK
    from dhlearn.ik.lm import LMOptions
    from dhlearn.ik.result import IKResult

    keys = _IK_CALL_KEYS | {f.name for f in dataclasses.fields(LMOptions)}
    _IK = (IKResult, LMOptions, LMOptions(), keys)


def try_ik(robot, target: Tensor, kwargs: dict):
    """:func:`dhlearn.ik.lm.solve_lm` (same keywords) through the C core, or None where it does
    not apply (other method, options it does not know, a dtype other than the target's, q0 that
    is not a finite tensor of the right shape: the torch path then answers, raising its errors).

    Raises:
        ValueError: NaN or infinite targets, poses that are not rigid (as :func:`check_target`).
    """
    if _IK is None:
        _load_ik()
    IKResult, LMOptions, default_options, keys = _IK
    if kwargs.get("method", "lm") != "lm" or not keys.issuperset(kwargs):
        return None  # another solver, or a keyword the torch path will refuse
    if type(target) is not Tensor or target.dim() == 0:
        return None
    is_pose = target.dim() >= 2 and tuple(target.shape[-2:]) == (4, 4)
    inner = (4, 4) if is_pose else (3,)
    G = _applies(target, inner, MAX_IK_BATCH)
    if G is None:
        return None
    dtype = kwargs.get("dtype")
    if dtype is not None and dtype != target.dtype:
        return None
    ptrs = _sources(robot)
    if ptrs is None:
        return None
    hit = _ARMS.get(id(robot))
    arm = hit[1] if hit is not None and hit[0]() is robot else _build(robot)
    if arm is None:
        return None
    n = robot.n_joints
    batch = tuple(target.shape[:-2] if is_pose else target.shape[:-1])
    q0 = kwargs.get("q0")
    q0_arr, q0_stride = None, 0
    if q0 is not None:
        if type(q0) is not Tensor or q0.dim() == 0 or q0.shape[-1] != n or not q0.is_floating_point():
            return None
        if q0.dim() == 1:
            q0_arr = q0.detach().to(torch.float64).contiguous()
        else:
            try:
                q0_arr = torch.broadcast_to(q0.detach().to(torch.float64), batch + (n,)).reshape(G, n).contiguous()
            except RuntimeError:
                return None
            q0_stride = n
    goal = target.detach()
    if goal.dtype is not torch.float64:
        goal = goal.to(torch.float64)
    if not goal.is_contiguous():
        goal = goal.contiguous()
    nonfinite, not_rigid, q0_bad = _ext.check(goal.data_ptr(), G, is_pose, 0 if q0_arr is None else q0_arr.data_ptr(),
                                              0 if q0_arr is None else q0_arr.numel())
    if q0_bad:
        return None  # the torch path raises its error
    if nonfinite:
        raise ValueError(f"IK target has NaN or infinite entries ({nonfinite} target(s)); nothing was solved")
    if not_rigid:
        raise ValueError(
            f"IK target poses must be rigid transforms (orthonormal rotation, det +1, last row 0 0 0 1); "
            f"{not_rigid} are not"
        )
    get = kwargs.get
    options = get("options")
    if options is not None and type(options) is not LMOptions:
        return None
    settings = {k: v for k, v in kwargs.items() if k not in _IK_CALL_KEYS}
    # the torch solver's settings object: one place for the defaults and their validation
    o = (options or default_options) if not settings else dataclasses.replace(options or default_options, **settings)
    generator, seed = get("generator"), get("seed", 0)
    if generator is not None:
        seed = int(torch.randint(0, _SEED_MAX, (), generator=generator))
    elif seed is None:
        seed = int(torch.randint(0, _SEED_MAX, ()))  # the documented "None: torch's global generator"
    opts = (float(o.pos_tol), float(o.rot_tol), float(o.rot_weight), float(o.lambda_scale),
            float(o.damping_floor(torch.float64)),  # the core computes in float64
            int(o.max_seeds), int(o.max_iter), bool(o.early_reseed), int(o.refine_iters), bool(o.polish),
            target.dtype is torch.float32)
    q = np.empty((G, n), np.float64)
    conv = np.empty(G, np.bool_)
    pe, re = np.empty(G, np.float64), np.empty(G, np.float64)
    iters, seeds = np.empty(G, np.int64), np.empty(G, np.int64)
    args = (goal.data_ptr(), G, is_pose, 0 if q0_arr is None else q0_arr.data_ptr(), q0_stride,
            int(seed) & 0xFFFFFFFFFFFFFFFF, opts, q, conv, pe, re, iters, seeds)
    if not _ext.ik(arm, ptrs, *args):  # parameters changed: read them again
        arm = _build(robot)
        if arm is None or not _ext.ik(arm, ptrs, *args):
            return None
    dt = _NP[target.dtype]
    if dt is not np.float64:
        q, pe, re = q.astype(dt), pe.astype(dt), re.astype(dt)
    return IKResult(
        q=torch.from_numpy(q.reshape(batch + (n,))),
        converged=torch.from_numpy(conv.reshape(batch)),
        pos_err=torch.from_numpy(pe.reshape(batch)),
        rot_err=torch.from_numpy(re.reshape(batch)),
        iterations=torch.from_numpy(iters.reshape(batch)),
        seeds=torch.from_numpy(seeds.reshape(batch)),
    )
