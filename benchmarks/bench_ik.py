"""IK: dhlearn's batched LM vs pytorch-kinematics' PseudoInverseIK, side by side in one process,
plus the closed-form IK's throughput.

Goals: full poses made by FK from random in-limit configurations of the arm (float64), the
same for both solvers. Ours starts from random seeds within the limits (no analytic seeding).
Every returned solution is checked here, independently of either solver: FK of the returned
joint angles by dhlearn's exact DH chain, position error |p_goal - p| and rotation angle of
R_goal R^T, and the joint limits. A goal counts as solved if the returned configuration is
inside the limits and within tolerance (pytorch-kinematics: the best in-limit retry).

Near-singular goal sets are reported separately: wrist (|theta5| < 1e-3), elbow stretched
(theta3 within 1e-3 of -90 deg), and the wrist centre within 1 mm of the shoulder-singular
cylinder (r = a2 c2 - d4 s23 = 0: the wrist centre at distance d2 from the base axis).

    python benchmarks/bench_ik.py --quick                    # a fast look
    nice python benchmarks/bench_ik.py --results benchmarks/results/ik.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import os
import statistics
import sys
import time

import torch

import dhlearn
from dhlearn.ik import analytic_ik, solve_lm
from dhlearn.kinematics import rotation_angle
from dhlearn.machine import machine_summary
from dhlearn.urdf import TOOL_LINK

TIGHT = (1e-5, 1e-5)  # m, rad: TRAC-IK's published tolerance
LOOSE = (1e-3, 1e-2)  # m, rad: pytorch-kinematics' defaults


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def errors(robot, q: torch.Tensor, T_goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Independent check: (pos_err (N,) m, rot_err (N,) rad) of q (N, n) against goals (N, 4, 4)."""
    T = robot.fk(q.double())
    pe = (T[:, :3, 3] - T_goal[:, :3, 3]).norm(dim=-1)
    re = rotation_angle(T_goal[:, :3, :3] @ T[:, :3, :3].transpose(-1, -2))
    return pe, re


def success(robot, q, T_goal, tol) -> torch.Tensor:
    pe, re = errors(robot, q, T_goal)
    return (pe <= tol[0]) & (re <= tol[1]) & robot.within_limits(q.double())


def goal_sets(robot, n: int, n_sing: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    sets = {"random": robot.random_q(n, g)}
    q = robot.random_q(n_sing, g)
    q[:, 4] = (torch.rand(n_sing, generator=g, dtype=torch.float64) * 2 - 1) * 1e-3
    sets["wrist |theta5| < 1e-3"] = q
    q = robot.random_q(n_sing, g)
    q[:, 2] = -math.pi / 2 + (torch.rand(n_sing, generator=g, dtype=torch.float64) * 2 - 1) * 1e-3
    sets["elbow stretched (theta3 +- 1e-3 of -90 deg)"] = q
    # r = a2 c2 - d4 s23 = delta, |delta| < 1 mm: theta3 = asin((a2 c2 - delta) / d4) - theta2 (two roots)
    a2, d4 = float(robot.a[2]), float(robot.d[3])
    rows = []
    while sum(len(r) for r in rows) < n_sing:
        q = robot.random_q(4 * n_sing, g)
        delta = (torch.rand(4 * n_sing, generator=g, dtype=torch.float64) * 2 - 1) * 1e-3
        s = (a2 * q[:, 1].cos() - delta) / d4
        ok = s.abs() <= 1
        root = torch.where(torch.rand(4 * n_sing, generator=g) < 0.5, torch.asin(s.clamp(-1, 1)), math.pi - torch.asin(s.clamp(-1, 1)))
        q[:, 2] = torch.remainder(root - q[:, 1] - robot.lower[2], 2 * math.pi) + robot.lower[2]
        rows.append(q[ok & robot.within_limits(q)])
    sets["wrist centre near the base axis (|r| < 1 mm)"] = torch.cat(rows)[:n_sing]
    return sets


def run_ours(robot, T, tol, **kw):
    t0, c0 = time.perf_counter(), time.process_time()
    res = solve_lm(robot, T, pos_tol=tol[0], rot_tol=tol[1], seed=0, **kw)
    return res.q, time.perf_counter() - t0, time.process_time() - c0, res


def make_pk(robot, chain, retries: int, iters: int, tol, dtype, early_stop: bool = False):
    """PseudoInverseIK with its defaults except retries, iterations, tolerances, the joint limits
    it samples seeds in, and (optionally) stopping a goal as soon as one retry converged."""
    import pytorch_kinematics as pk

    limits = torch.stack((robot.lower, robot.upper), -1).to(dtype)
    return pk.PseudoInverseIK(
        chain.to(dtype=dtype), pos_tolerance=tol[0], rot_tolerance=tol[1], num_retries=retries,
        max_iterations=iters, joint_limits=limits, early_stopping_any_converged=early_stop,
    )


def run_pk(robot, ik, T, dtype):
    import pytorch_kinematics as pk

    t0, c0 = time.perf_counter(), time.process_time()
    sol = ik.solve(pk.Transform3d(matrix=T.to(dtype)))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    # best retry per goal by our own check (in-limit first, then smallest error)
    qs = sol.solutions.double()  # (N, R, n)
    N, R, n = qs.shape
    pe, re = errors(robot, qs.reshape(-1, n), T.repeat_interleave(R, 0))
    inl = robot.within_limits(qs.reshape(-1, n))
    key = (pe + re).masked_fill(~inl, math.inf).reshape(N, R)
    key = torch.nan_to_num(key, nan=math.inf)
    best = key.argmin(-1)
    return qs[torch.arange(N), best], wall, cpu


def median(xs):
    return statistics.median(xs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="paper6r")
    ap.add_argument("--goals", type=int, default=10_000)
    ap.add_argument("--pk-goals", type=int, default=1000, help="subset for pytorch-kinematics (slow)")
    ap.add_argument("--singular-goals", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=5, help="timing rounds for ours (median)")
    ap.add_argument("--pk-rounds", type=int, default=1)
    ap.add_argument("--analytic-batch", type=int, default=100_000)
    ap.add_argument("--analytic-threads", type=int, nargs="+", default=[1, 2],
                    help="torch thread counts to time the closed form with")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads for both sides (default 1: on a shared 2-core machine, an OpenMP "
                    "thread that shares a core with another job stalls every small op)")
    ap.add_argument("--quick", action="store_true", help="small sets, one round")
    ap.add_argument("--calm", type=float, default=0.0,
                    help="wait (up to 10 min) until the 1-min load average is below this before timing")
    ap.add_argument("--results", help="write a Markdown results file here")
    args = ap.parse_args()
    if args.quick:
        args.goals, args.pk_goals, args.singular_goals, args.rounds, args.analytic_batch = 2000, 200, 200, 1, 20_000
    torch.set_num_threads(args.threads)
    import pytorch_kinematics as pk

    robot = dhlearn.load_robot(args.robot)
    chain = pk.build_serial_chain_from_urdf(robot.to_urdf().encode(), TOOL_LINK)
    if args.calm > 0:
        t_wait = time.time()
        while os.getloadavg()[0] >= args.calm and time.time() - t_wait < 600:
            time.sleep(5)
    load0 = os.getloadavg()
    sets = goal_sets(robot, args.goals, args.singular_goals, seed=2026)
    qg = sets["random"]
    T = robot.fk(qg)
    T_pk = T[: args.pk_goals]
    lines: list[str] = []

    def out(s: str = "") -> None:
        print(s, flush=True)
        lines.append(s)

    solve_lm(robot, T[:200])  # warm-up

    # ---------------------------------------------------------------- main table
    out(f"## 1. {args.goals:,} random reachable full-pose goals ({robot.name}, float64 goals)")
    out()
    out("Success = returned q inside the limits and within tolerance, checked independently. Ours: "
        "random seeds within the limits, no analytic seeding; median of "
        f"{args.rounds} rounds (wall); CPU ms = process CPU time per solve.")
    out()
    out("| solver | goals | tolerance solved to | success @1e-5 m/1e-5 rad | success @1 mm/0.01 rad | wall s | solves/s | CPU ms/solve |")
    out("|---|---|---|---|---|---|---|---|")
    rows = {}

    def row(name, goalsT, tol, runs):
        walls, cpus = [r[1] for r in runs], [r[2] for r in runs]
        q = runs[-1][0]
        s_t = success(robot, q, goalsT, TIGHT).double().mean().item()
        s_l = success(robot, q, goalsT, LOOSE).double().mean().item()
        w = median(walls)
        N = goalsT.shape[0]
        rows[name] = dict(wall=w, sps=N / w, tight=s_t, loose=s_l, N=N)
        tol_s = f"{tol[0]:g} m / {tol[1]:g} rad"
        out(f"| {name} | {N:,} | {tol_s} | {100 * s_t:.2f} % | {100 * s_l:.2f} % | {w:.3f} | {N / w:,.0f} | {1e3 * median(cpus) / N:.3f} |")
        return runs[-1]

    r_ours = row("dhlearn LM (f64)", T, TIGHT, [run_ours(robot, T, TIGHT) for _ in range(args.rounds)])
    res = r_ours[3]
    row("dhlearn LM (f32 compute)", T, TIGHT, [run_ours(robot, T, TIGHT, dtype=torch.float32) for _ in range(args.rounds)])
    row("dhlearn LM, pk's tolerance", T, LOOSE, [run_ours(robot, T, LOOSE) for _ in range(args.rounds)])
    row(f"dhlearn LM (f64), pk's {args.pk_goals:,}-goal subset", T_pk, TIGHT, [run_ours(robot, T_pk, TIGHT) for _ in range(args.rounds)])
    f32, f64 = torch.float32, torch.float64
    pk_cfgs = [
        ("pk 10 retries x 30 it", 10, 30, LOOSE, f32, False),
        ("pk 10 retries x 30 it, early stop", 10, 30, LOOSE, f32, True),
        ("pk 50 retries x 100 it", 50, 100, LOOSE, f32, False),
        ("pk 50 retries x 100 it, tol 1e-5", 50, 100, TIGHT, f64, True),
    ]
    paired = {}
    for name, R, it, tol, dtype, es in pk_cfgs:
        ik = make_pk(robot, chain, R, it, tol, dtype, es)
        label = f"{name} ({str(dtype).replace('torch.', '')}, {args.pk_goals:,} goals)"
        # ours on the 10,000 goals right before and after this pk run: the load of the shared
        # machine drifts over minutes, so each ratio compares runs that saw the same load
        before = run_ours(robot, T, TIGHT)[1]
        row(label, T_pk, tol, [run_pk(robot, ik, T_pk, dtype) for _ in range(args.pk_rounds)])
        after = run_ours(robot, T, TIGHT)[1]
        paired[label] = args.goals / (0.5 * (before + after))
    out()
    ours = rows["dhlearn LM (f64)"]
    out(f"Ours (f64, 1e-5): {int(res.converged.sum()):,} of {args.goals:,} converged; seeds per goal mean "
        f"{res.seeds.double().mean():.2f}, max {int(res.seeds.max())}; LM iterations per goal mean "
        f"{res.iterations.double().mean():.1f}, max {int(res.iterations.max())}.")
    out()
    out(f"Throughput ratios: ours (f64, 1e-5, all {args.goals:,} goals) timed right before and after each "
        "pk run (mean of the two), vs that pk run; success in brackets:")
    out()
    for name, r in rows.items():
        if name in paired:
            out(f"- vs {name}: **{paired[name] / r['sps']:.0f}x** solves/s (ours {paired[name]:,.0f}/s "
                f"at {100 * ours['tight']:.2f} % @1e-5 / {100 * ours['loose']:.2f} % @1 mm; "
                f"pk {r['sps']:,.0f}/s at {100 * r['tight']:.2f} % / {100 * r['loose']:.2f} %)")
    out()

    # ---------------------------------------------------------------- near-singular goals
    out(f"## 2. Near-singular goals ({args.singular_goals:,} each; pk: 10 retries x 30 it, float32, its default tolerance)")
    out()
    out("| goal set | ours success @1e-5 | ours @1 mm | ours solves/s | pk success @1e-5 | pk @1 mm | pk solves/s |")
    out("|---|---|---|---|---|---|---|")
    ik_pk = make_pk(robot, chain, 10, 30, LOOSE, torch.float32)
    for name, qs in list(sets.items())[1:]:
        Ts = robot.fk(qs)
        q_o, w_o, _, _ = run_ours(robot, Ts, TIGHT)
        q_p, w_p, _ = run_pk(robot, ik_pk, Ts, torch.float32)
        N = Ts.shape[0]
        so = [success(robot, q_o, Ts, t).double().mean().item() for t in (TIGHT, LOOSE)]
        sp = [success(robot, q_p, Ts, t).double().mean().item() for t in (TIGHT, LOOSE)]
        out(f"| {name} | {100 * so[0]:.2f} % | {100 * so[1]:.2f} % | {N / w_o:,.0f} | {100 * sp[0]:.2f} % | {100 * sp[1]:.2f} % | {N / w_p:,.0f} |")
    out()

    # ---------------------------------------------------------------- analytic
    B = args.analytic_batch
    out(f"## 3. Closed-form IK throughput ({B:,} poses, all 8 branches, joint-limit filter included)")
    out()
    out("| dtype | threads | median ms | poses/s | branches/s | max FK error of in-limit branches | targets with >= 1 in-limit branch |")
    out("|---|---|---|---|---|---|---|")
    qa = robot.random_q(B, torch.Generator().manual_seed(7))
    Ta = robot.fk(qa)
    for dtype in (torch.float64, torch.float32):
        Tt = Ta.to(dtype)
        sol = analytic_ik(robot, Tt)
        ok = sol.within_limits
        err = (robot.fk(sol.q.double())[ok] - Ta.unsqueeze(1).expand(-1, 8, 4, 4)[ok]).abs().max().item()
        for threads in args.analytic_threads:
            torch.set_num_threads(threads)
            analytic_ik(robot, Tt)
            ts = []
            for _ in range(max(args.rounds, 5)):
                t0 = time.perf_counter()
                analytic_ik(robot, Tt)
                ts.append(time.perf_counter() - t0)
            w = median(ts)
            out(f"| {str(dtype).replace('torch.', '')} | {threads} | {1e3 * w:.1f} | {B / w:,.0f} | {8 * B / w:,.0f} | "
                f"{err:.1e} | {100 * ok.any(-1).double().mean():.2f} % |")
    torch.set_num_threads(args.threads)
    out()
    load1 = os.getloadavg()

    if args.results:
        head = [
            "# IK benchmark",
            "",
            f"- date: {dt.datetime.now().isoformat(timespec='seconds')}",
            f"- machine: {machine_summary()}; torch {torch.__version__}, pytorch-kinematics {_version('pytorch-kinematics')}, "
            f"{args.threads} thread(s) for sections 1-2; a shared VM: load average at start "
            f"{load0[0]:.2f}, at end {load1[0]:.2f} (above 1, other jobs held a core and timings are pessimistic)",
            f"- command: `python {' '.join(sys.argv)}`",
            f"- pytorch-kinematics runs on the first {args.pk_goals:,} of the goals (it is too slow for all "
            f"{args.goals:,} in a benchmark run); ours is shown on both.",
            "",
        ]
        with open(args.results, "w") as f:
            f.write("\n".join(head + lines) + "\n")
        print(f"wrote {args.results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
