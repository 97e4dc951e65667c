"""Small batches: one FK, one Jacobian, one full-pose IK goal per call, dhlearn beside Pinocchio,
robotics-toolbox and TRAC-IK, in one process on the same inputs; then 10,000 goals.

Peers (benchmark only, the ``bench`` extra: ``pip install -e ".[bench]"``):

* Pinocchio (``pin``): ``framesForwardKinematics`` + the tool frame's placement, and
  ``computeFrameJacobian(..., LOCAL_WORLD_ALIGNED)`` (the same [v; omega] at the tool point in
  base axes as dhlearn's);
* robotics-toolbox (``roboticstoolbox-python``): ``ETS.eval`` / ``ETS.jacob0`` and the C++
  ``ETS.ik_LM`` with ``tol`` tightened to 5e-11 (its default 1e-6 is a squared-error bound
  that meets 1e-5 m / 1e-5 rad on few goals);
* TRAC-IK (``pytracik``, C++): 5 ms timeout, eps 1e-5 / sqrt(3) (it checks eps per twist
  component), the goal rotation given as a quaternion computed outside the timed call.

All three read the URDF that dhlearn writes for the arm (``Robot.to_urdf()``); their FK agrees
with dhlearn's to rounding (checked and printed below). Goals: tool poses by FK (dhlearn's
torch kernel, float64) of uniformly random in-limit configurations. Every IK answer is judged by
one checker, independent of the solvers: Pinocchio's FK of the returned angles, position error
|p_goal - p|, rotation angle of R_goal R^T, and the joint limits (float64, no slack).

Batch 1: the median over goals of the wall time of one call (``time.perf_counter_ns`` around
each call, the solvers taking turns goal by goal; FK and Jacobian: each call timed too, one
library's pass through the configurations after the other, `--repeat` rounds, the timer's own
overhead subtracted). A call of microseconds
is rarely cut by another job's time slice, so medians of single calls hold on a loaded machine.
Batch 10,000: throughput, one thread (torch's intra-op threads set to 1; the peers are
single-threaded). dhlearn's calls go through ``robot.fk`` / ``robot.jacobian`` / ``robot.ik``,
which send small batches to the C core (``dhlearn.kinematics.fast``) and large ones to torch.

    python benchmarks/bench_small.py --quick
    nice python benchmarks/bench_small.py --results benchmarks/results/small_batch.md \\
        --import-before /tmp/dhlearn_before     # a checkout of the commit before the fast path
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy / torch start their thread pools

import numpy as np  # noqa: E402
import torch  # noqa: E402

import dhlearn  # noqa: E402
from dhlearn.kinematics import fast  # noqa: E402
from dhlearn.machine import machine_summary  # noqa: E402
from dhlearn.urdf import BASE_LINK, TOOL_LINK  # noqa: E402

TOL = (1e-5, 1e-5)  # m, rad: the success criterion for every solver
RTB_TOL = 5e-11  # robotics-toolbox ik_LM's tol (half the squared weighted error) that meets TOL
TRACIK_TIMEOUT = 0.005  # s
TRACIK_EPS = 1e-5 / math.sqrt(3)  # per twist component
ROOT = Path(__file__).resolve().parent.parent


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


class Checker:
    """Pinocchio FK of returned angles against the goals: success at TOL within the limits."""

    def __init__(self, pin, model, fid: int, lower: np.ndarray, upper: np.ndarray) -> None:
        self.pin, self.model, self.data, self.fid = pin, model, model.createData(), fid
        self.lower, self.upper = lower, upper

    def errors(self, q: np.ndarray, T_goal: np.ndarray) -> tuple[float, float]:
        self.pin.framesForwardKinematics(self.model, self.data, q)
        T = self.data.oMf[self.fid].homogeneous
        pe = float(np.linalg.norm(T[:3, 3] - T_goal[:3, 3]))
        M = T_goal[:3, :3] @ T[:3, :3].T
        v = np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
        re = float(math.atan2(0.5 * np.linalg.norm(v), 0.5 * (np.trace(M) - 1.0)))
        return pe, re

    def ok(self, q, T_goal: np.ndarray) -> bool:
        if q is None:
            return False
        q = np.asarray(q, dtype=np.float64)
        if not np.all(np.isfinite(q)) or np.any(q < self.lower) or np.any(q > self.upper):
            return False
        pe, re = self.errors(q, T_goal)
        return pe <= TOL[0] and re <= TOL[1]


def _timed(fn, x) -> float:
    t0 = time.perf_counter()
    fn(x)
    return time.perf_counter() - t0


def per_call_blocks(fn, inputs: list, repeat: int, reduce=statistics.median) -> float:
    """Median (or `reduce`) over `repeat` blocks of the mean time of one call (s), each block
    calling fn on every input once."""
    for x in inputs[:50]:
        fn(x)  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for x in inputs:
            fn(x)
        times.append((time.perf_counter() - t0) / len(inputs))
    return reduce(times)


def per_goal(fns: dict, goals: list) -> dict[str, tuple[float, list]]:
    """For each solver in `fns`: median wall time (s) of one call over the goals, and the answers.
    The solvers take turns goal by goal, so that a burst of load hits them alike."""
    for fn in fns.values():
        for g in goals[:20]:
            fn(g)  # warm-up
    times = {k: [] for k in fns}
    out = {k: [] for k in fns}
    for g in goals:
        for k, fn in fns.items():
            t0 = time.perf_counter_ns()
            r = fn(g)
            times[k].append(time.perf_counter_ns() - t0)
            out[k].append(r)
    return {k: (statistics.median(times[k]) * 1e-9, out[k]) for k in fns}


def interleaved_calls(fns: dict, repeat: int) -> tuple[dict[str, float], float]:
    """``fns``: name -> (fn, inputs). Each call is timed on its own (``perf_counter_ns``); a
    library makes one pass through its inputs (its code and data hot, as in a loop), then the next
    library, `repeat` rounds; returns the median per library (s) less the timer's own overhead,
    and that overhead (s). A call of a few microseconds is rarely preempted, so the median is
    what an undisturbed call costs even on a loaded machine (blocks of calls would be cut by other
    jobs' time slices)."""
    ns = time.perf_counter_ns
    for fn, inputs in fns.values():
        for x in inputs[:50]:
            fn(x)
    empty = []
    for _ in range(20_000):
        t0 = ns()
        empty.append(ns() - t0)
    overhead = statistics.median(empty)
    times = {k: [] for k in fns}
    items = list(fns.items())
    for _ in range(repeat):
        for k, (fn, inputs) in items:
            tk = times[k]
            for x in inputs:
                t0 = ns()
                fn(x)
                tk.append(ns() - t0)
    return {k: (statistics.median(v) - overhead) * 1e-9 for k, v in times.items()}, overhead * 1e-9


def _import_run(checkout: Path, mod: str) -> tuple[float, frozenset]:
    """One fresh interpreter: cumulative import time (ms) of `mod` and the modules it loaded."""
    env = dict(os.environ, PYTHONPATH=str(checkout))
    r = subprocess.run([sys.executable, "-X", "importtime", "-c", f"import {mod}"], env=env, cwd=checkout,
                       capture_output=True, text=True, check=True)
    t, names = float("nan"), set()
    for line in r.stderr.splitlines():
        parts = [p.strip() for p in line.split("|")]
        if len(parts) == 3 and parts[1].isdigit():
            names.add(parts[2])
            if parts[2] == mod:
                t = int(parts[1]) / 1000.0
    return t, frozenset(names)


def import_times(after: Path, before: Path | None, runs: int = 11) -> dict[str, dict]:
    """Import time (ms) of dhlearn, dhlearn.robot and envs, before and after, runs interleaved
    (so that load hits both alike): min and median over `runs` fresh interpreters, and the
    modules that one side loads and the other does not (a load-independent comparison)."""
    out = {}
    for mod in ("dhlearn", "dhlearn.robot", "envs"):
        ta, tb, sa, sb = [], [], set(), set()
        for _ in range(runs):
            t, names = _import_run(after, mod)
            ta.append(t)
            sa = names
            if before is not None:
                t, names = _import_run(before, mod)
                tb.append(t)
                sb = names
        out[mod] = dict(after=(min(ta), statistics.median(ta)), before=(min(tb), statistics.median(tb)) if tb else None,
                        only_after=sorted(sa - sb) if before is not None else None,
                        only_before=sorted(sb - sa) if before is not None else None)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", default="paper6r", help="robot name or YAML (default paper6r)")
    ap.add_argument("--goals", type=int, default=10_000, help="goals of the batch section (default 10,000)")
    ap.add_argument("--single", type=int, default=1000, help="goals timed one per call (default 1,000)")
    ap.add_argument("--repeat", type=int, default=7, help="rounds of the FK / Jacobian timings")
    # not 0: dhlearn's solvers draw their initial configurations from seed 0 by default, and goals
    # made from the same stream would hand the batched solver its answers as seeds
    ap.add_argument("--seed", type=int, default=2026, help="seed of the goal configurations (default 2026)")
    ap.add_argument("--quick", action="store_true", help="1,000 goals, 200 single, 3 blocks")
    ap.add_argument("--import-before", type=Path, help="checkout of the commit before the fast path (import times)")
    ap.add_argument("--results", type=Path, help="write a markdown report here")
    args = ap.parse_args(argv)
    if args.quick:
        args.goals, args.single, args.repeat = 1000, 200, 3
    torch.set_num_threads(1)
    load0 = os.getloadavg()
    started = dt.datetime.now().isoformat(timespec="seconds")

    import pinocchio as pin
    import pytracik
    import roboticstoolbox as rtb
    from scipy.spatial.transform import Rotation

    robot = dhlearn.load_robot(args.robot)
    n = robot.n_joints
    lower, upper = robot.lower.numpy().copy(), robot.upper.numpy().copy()
    tmp = Path(tempfile.mkdtemp(prefix="bench_small_"))
    urdf = robot.to_urdf()
    (tmp / "arm.urdf").write_text(urdf)
    model = pin.buildModelFromXML(urdf)
    pdata = model.createData()
    fid = model.getFrameId(TOOL_LINK)
    ets = rtb.Robot.URDF(str(tmp / "arm.urdf")).ets(end=TOOL_LINK)
    tracik = pytracik.TRAC_IK(BASE_LINK, TOOL_LINK, urdf, TRACIK_TIMEOUT, TRACIK_EPS, pytracik.SolveType.Speed)
    checker = Checker(pin, model, fid, lower, upper)

    g = torch.Generator().manual_seed(args.seed)
    q_goal = robot.random_q(args.goals, g)
    with fast.disabled():
        T_goal = robot.fk(q_goal)  # the batched torch kernel, float64
    T_np = T_goal.numpy()
    q_np = q_goal.numpy()
    quats = Rotation.from_matrix(T_np[:, :3, :3]).as_quat()  # x, y, z, w (outside the timed calls)
    seeds_np = robot.random_q(args.goals, g).numpy()  # TRAC-IK's initial guesses
    lines: list[str] = []

    def say(s: str = "") -> None:
        print(s, flush=True)
        lines.append(s)

    # ---- agreement of the models (so that the peers solve the same arm)
    k = min(200, args.goals)
    d_pin = d_rtb = d_jpin = 0.0
    for i in range(k):
        pin.framesForwardKinematics(model, pdata, q_np[i])
        d_pin = max(d_pin, float(np.abs(pdata.oMf[fid].homogeneous - T_np[i]).max()))
        d_rtb = max(d_rtb, float(np.abs(ets.eval(q_np[i]) - T_np[i]).max()))
        J = pin.computeFrameJacobian(model, pdata, q_np[i], fid, pin.LOCAL_WORLD_ALIGNED)
        d_jpin = max(d_jpin, float(np.abs(J - robot.jacobian(q_goal[i]).numpy()).max()))

    # ---- 1. batch 1: FK and Jacobian
    single = min(args.single, args.goals)
    q_list = list(q_goal[:single].unbind(0))
    q_np_list = [q_np[i].copy() for i in range(single)]
    T_list = list(T_goal[:single].unbind(0))

    def pin_fk(q):
        pin.framesForwardKinematics(model, pdata, q)
        return pdata.oMf[fid].homogeneous

    def pin_fk_only(q):
        pin.framesForwardKinematics(model, pdata, q)

    def pin_jac(q):
        return pin.computeFrameJacobian(model, pdata, q, fid, pin.LOCAL_WORLD_ALIGNED)

    rep = args.repeat
    fk_t, timer_ns = interleaved_calls({
        "Pinocchio framesForwardKinematics + oMf[tool].homogeneous": (pin_fk, q_np_list),
        "Pinocchio framesForwardKinematics only": (pin_fk_only, q_np_list),
        "robotics-toolbox ETS.eval": (ets.eval, q_np_list),
        "dhlearn robot.fk (C core)": (robot.fk, q_list),
    }, rep)
    with fast.disabled():
        fk_t["dhlearn robot.fk, torch path (before)"] = interleaved_calls({"t": (robot.fk, q_list)}, 1)[0]["t"]
    fk_rows = [(k, v, None) for k, v in fk_t.items()]
    jac_t, _ = interleaved_calls({
        "Pinocchio computeFrameJacobian (LOCAL_WORLD_ALIGNED)": (pin_jac, q_np_list),
        "robotics-toolbox ETS.jacob0": (ets.jacob0, q_np_list),
        "dhlearn robot.jacobian (C core)": (robot.jacobian, q_list),
        "dhlearn robot.fk_and_jacobian (C core)": (robot.fk_and_jacobian, q_list),
    }, rep)
    with fast.disabled():
        jac_t["dhlearn robot.jacobian, torch path (before)"] = interleaved_calls({"t": (robot.jacobian, q_list)}, 1)[0]["t"]
    jac_rows = [(k, v, None) for k, v in jac_t.items()]

    # ---- 1. batch 1: IK
    def rtb_ik(i):
        return ets.ik_LM(T_np[i], tol=RTB_TOL)

    def tracik_ik(i):
        x, y, z, w = quats[i]
        p = T_np[i, :3, 3]
        return pytracik.ik(tracik, seeds_np[i], p[0], p[1], p[2], x, y, z, w)

    def ours_ik(i):
        return robot.ik(T_list[i])

    idx = list(range(single))
    r1 = per_goal({"rtb": rtb_ik, "tracik": tracik_ik, "ours": ours_ik}, idx)
    (t_rtb, a_rtb), (t_tr, a_tr), (t_ours, a_ours) = r1["rtb"], r1["tracik"], r1["ours"]
    with fast.disabled():
        t_torch1, a_torch1 = per_goal({"torch": ours_ik}, idx[: max(20, single // 10)])["torch"]
    ok_rtb = sum(checker.ok(a[0], T_np[i]) for i, a in zip(idx, a_rtb))
    ok_tr = sum(checker.ok(a[1:] if a[0] >= 0 else None, T_np[i]) for i, a in zip(idx, a_tr))
    ok_ours = sum(checker.ok(a.q.numpy(), T_np[i]) for i, a in zip(idx, a_ours))
    ok_torch1 = sum(checker.ok(a.q.numpy(), T_np[i]) for i, a in zip(idx, a_torch1))

    # ---- 2. batch 10,000
    N = args.goals
    all_idx = list(range(N))

    def loop(fn):
        t0 = time.perf_counter()
        out = [fn(i) for i in all_idx]
        return time.perf_counter() - t0, out

    robot.ik(T_goal[: 2 * fast.MAX_IK_BATCH])  # warm-up of the batched solver
    tb_on, tb_off = [], []
    for _ in range(3):  # alternating, so that load hits both alike; median of 3
        t0 = time.perf_counter()
        res_batch = robot.ik(T_goal)  # > fast.MAX_IK_BATCH goals: the batched torch solver
        tb_on.append(time.perf_counter() - t0)
        with fast.disabled():  # the same call with the C core off everywhere (its LM tail included)
            t0 = time.perf_counter()
            res_torch = robot.ik(T_goal)
            tb_off.append(time.perf_counter() - t0)
    t_batch, t_torch_all = statistics.median(tb_on), statistics.median(tb_off)
    ok_batch = sum(checker.ok(res_batch.q[i].numpy(), T_np[i]) for i in all_idx)
    ok_torch_all = sum(checker.ok(res_torch.q[i].numpy(), T_np[i]) for i in all_idx)
    T_all = list(T_goal.unbind(0))
    tb_ours, b_ours = loop(lambda i: robot.ik(T_all[i]))
    ok_b_ours = sum(checker.ok(a.q.numpy(), T_np[i]) for i, a in zip(all_idx, b_ours))
    tb_rtb, b_rtb = loop(rtb_ik)
    ok_b_rtb = sum(checker.ok(a[0], T_np[i]) for i, a in zip(all_idx, b_rtb))
    tb_tr, b_tr = loop(tracik_ik)
    ok_b_tr = sum(checker.ok(a[1:] if a[0] >= 0 else None, T_np[i]) for i, a in zip(all_idx, b_tr))
    # FK of the whole batch
    robot.fk(q_goal)
    tf_batch = min(_timed(robot.fk, q_goal) for _ in range(5))
    t0 = time.perf_counter()
    for i in all_idx:
        pin_fk(q_np[i])
    tf_pin = time.perf_counter() - t0

    # ---- 3. where the dispatch threshold sits: C core vs torch at growing batch sizes
    cross = []
    saved = fast.MAX_FK_BATCH, fast.MAX_IK_BATCH
    fast.MAX_FK_BATCH = fast.MAX_IK_BATCH = 1 << 30  # let the C core take every size here
    try:
        for B in (1, 16, 64, 256, 1024, 4096):
            if B > N:
                break
            qb, Tb = q_goal[:B].clone(), T_goal[:B].clone()
            reps = max(3, 2048 // B)
            t_c = per_call_blocks(robot.fk_and_jacobian, [qb] * reps, 5, min)
            with fast.disabled():
                t_t = per_call_blocks(robot.fk_and_jacobian, [qb] * reps, 5, min)
            if B <= 1024:
                ireps = max(1, 64 // B)
                t_ic = per_call_blocks(robot.ik, [Tb] * ireps, 5, min)
                with fast.disabled():
                    t_it = per_call_blocks(robot.ik, [Tb] * ireps, 5, min)
            else:
                t_ic = t_it = float("nan")
            cross.append((B, t_c / B, t_t / B, t_ic / B, t_it / B))
    finally:
        fast.MAX_FK_BATCH, fast.MAX_IK_BATCH = saved

    load1 = os.getloadavg()
    imp = import_times(ROOT, args.import_before)

    # ---- report
    us = lambda s: f"{s * 1e6:.2f}"  # noqa: E731
    ms = lambda s: f"{s * 1e3:.3f}"  # noqa: E731
    say("# Small-batch benchmark: one call at a time, and 10,000 goals")
    say()
    say(f"- date: {started}")
    say(f"- machine: {machine_summary()}; torch {torch.__version__} (1 intra-op thread), pin {_version('pin')}, "
        f"roboticstoolbox-python {_version('roboticstoolbox-python')}, pytracik {_version('pytracik')}, "
        f"dhlearn C core {'built' if fast.available() else 'NOT built (torch fallback)'}")
    say(f"- load average (1, 5, 15 min) at start {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}, at end "
        f"{load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f} (a shared 2-core VM: above 1, another job held a core)")
    say(f"- command: `python benchmarks/bench_small.py {' '.join(argv if argv is not None else sys.argv[1:])}`")
    say(f"- arm: {robot.name} ({n} joints, {robot.convention.value} DH); goals: FK of uniform in-limit "
        f"configurations (seed {args.seed}); the peers read `Robot.to_urdf()`: their FK differs from dhlearn's "
        f"by at most {d_pin:.1e} (Pinocchio) and {d_rtb:.1e} (rtb), Pinocchio's Jacobian by {d_jpin:.1e}")
    say(f"- success: returned q inside the limits and within {TOL[0]:g} m / {TOL[1]:g} rad, judged by Pinocchio's "
        f"FK of the returned q (one checker for all). rtb `ik_LM(tol={RTB_TOL:g})`, defaults otherwise "
        f"(30 iterations x 100 searches, joint limits on); TRAC-IK Speed, {TRACIK_TIMEOUT * 1e3:g} ms, "
        f"eps {TRACIK_EPS:.2e}, random in-limit initial guesses; dhlearn `robot.ik(T)` at its defaults")
    say()
    say(f"## 1. One call at a time (batch 1), median over {single} different inputs")
    say()
    say(f"Each call timed on its own; each library makes a pass through the inputs in turn ({rep} rounds for "
        f"FK and Jacobian, 1 for the torch path; timer overhead {timer_ns * 1e9:.0f} ns subtracted). IK: the "
        f"solvers take turns goal by goal.")
    say()
    say("| FK: one tool pose | us per call | ratio to Pinocchio |")
    say("|---|---|---|")
    pin_fk_t = fk_rows[0][1]
    for name, t, _ in fk_rows:
        say(f"| {name} | {us(t)} | {t / pin_fk_t:.1f}x |")
    say()
    say("| Jacobian: one 6 x n geometric Jacobian | us per call | ratio to Pinocchio |")
    say("|---|---|---|")
    pin_j_t = jac_rows[0][1]
    for name, t, _ in jac_rows:
        say(f"| {name} | {us(t)} | {t / pin_j_t:.1f}x |")
    say()
    say("| IK: one full-pose goal | ms per goal (median) | ratio to rtb ik_LM | success @1e-5 |")
    say("|---|---|---|---|")
    n_t1 = len(a_torch1)
    for name, t, ok, cnt in (("robotics-toolbox ik_LM (C++)", t_rtb, ok_rtb, single),
                             ("TRAC-IK (C++)", t_tr, ok_tr, single),
                             ("dhlearn robot.ik (C core)", t_ours, ok_ours, single),
                             ("dhlearn robot.ik, torch path (before)", t_torch1, ok_torch1, n_t1)):
        say(f"| {name} | {ms(t)} | {t / t_rtb:.2f}x | {100.0 * ok / cnt:.2f} % ({ok}/{cnt}) |")
    say()
    say(f"dhlearn C core, batch 1: seeds per goal mean {np.mean([int(a.seeds) for a in a_ours]):.2f}, "
        f"LM iterations per goal mean {np.mean([int(a.iterations) for a in a_ours]):.1f}, "
        f"max {max(int(a.iterations) for a in a_ours)}.")
    say()
    say(f"## 2. {N:,} goals (throughput, 1 thread)")
    say()
    say("Wall time: median of 3 alternating rounds for the one-call rows, one pass for the loops.")
    say()
    say("| solver | how | wall s | goals/s | success @1e-5 |")
    say("|---|---|---|---|---|")
    for name, how, t, ok in (
        ("dhlearn robot.ik", f"one call, {N:,} goals (batched torch LM)", t_batch, ok_batch),
        ("dhlearn robot.ik, C core off (before)", f"one call, {N:,} goals (batched torch LM)", t_torch_all, ok_torch_all),
        ("dhlearn robot.ik", "one goal per call (C core)", tb_ours, ok_b_ours),
        ("robotics-toolbox ik_LM", "one goal per call", tb_rtb, ok_b_rtb),
        ("TRAC-IK", "one goal per call", tb_tr, ok_b_tr),
    ):
        say(f"| {name} | {how} | {t:.3f} | {N / t:,.0f} | {100.0 * ok / N:.2f} % ({ok}/{N}) |")
    say()
    say("The batched solver's own FK + Jacobian calls go to the C core once its pool of unsolved seeds is "
        f"{fast.MAX_FK_BATCH} or fewer (the tail of hard goals); 'C core off' is the same call without that.")
    say()
    say(f"FK of the {N:,} configurations: dhlearn `robot.fk(q)` in one call (torch) {tf_batch * 1e3:.2f} ms "
        f"({N / tf_batch / 1e6:.2f} M poses/s); Pinocchio one call each {tf_pin * 1e3:.2f} ms "
        f"({N / tf_pin / 1e6:.2f} M poses/s).")
    say()
    say("## 3. C core vs torch kernels by batch size (where robot.* switch)")
    say()
    say(f"Per configuration / goal; robot.fk / jacobian / fk_and_jacobian use the C core up to "
        f"{fast.MAX_FK_BATCH} configurations and robot.ik up to {fast.MAX_IK_BATCH} goals (set in "
        f"dhlearn/kinematics/fast.py); both paths forced here at every size; fastest of 5 blocks "
        f"(the least disturbed by other jobs).")
    say()
    say("| batch | fk_and_jacobian C core, us/config | torch, us/config | IK C core, us/goal | torch LM, us/goal |")
    say("|---|---|---|---|---|")
    for B, tc, tt, tic, tit in cross:
        say(f"| {B} | {tc * 1e6:.3f} | {tt * 1e6:.3f} | {tic * 1e6:.1f} | {tit * 1e6:.1f} |")
    say()
    say("## 4. Import time (python -X importtime, cumulative ms; 11 fresh interpreters each, before and after "
        "interleaved; min / median)")
    say()
    say("| module | before | after | modules loaded only after | only before |")
    say("|---|---|---|---|---|")
    for mod, r in imp.items():
        b = f"{r['before'][0]:.1f} / {r['before'][1]:.1f}" if r["before"] else "not measured"
        oa = ", ".join(f"`{m}`" for m in r["only_after"]) if r["only_after"] else ("none" if r["before"] else "")
        ob = ", ".join(f"`{m}`" for m in r["only_before"]) if r["only_before"] else ("none" if r["before"] else "")
        say(f"| `import {mod}` | {b} | {r['after'][0]:.1f} / {r['after'][1]:.1f} | {oa} | {ob} |")
    say()
    say("`import dhlearn` loads neither torch nor the C core; `dhlearn.robot` imports "
        "`dhlearn.kinematics.fast`, which loads the C core on the first small-batch call.")
    if args.results:
        args.results.parent.mkdir(parents=True, exist_ok=True)
        args.results.write_text("\n".join(lines) + "\n")
        print(f"wrote {args.results}")
    sys.stdout.flush()
    sys.stderr.flush()
    # robotics-toolbox's nanobind modules print reference-leak reports at interpreter exit
    os._exit(0)


if __name__ == "__main__":
    main()
