"""Calibration: how well `dhlearn calibrate`'s identification recovers a built arm, and what it
buys a controller, on simulated arms (dhlearn.calibrate.device).

Setup (the issue's): the paper's arm with DH errors uniform in +-2 mm / +-0.5 deg on every
alpha, a, d, theta_offset and a 1 mm tool-point error (one random arm per seed); a measuring
device in its own, unknown frame (random rotation, 2 m away) with Gaussian noise per axis. The
model error is |model - true| of the tool point (device frame, noise-free truth) on 1,000
held-out random in-limit poses that were never measured; "before" is the nominal model with the
device frame registered rigidly to the same measurements.

Sections:
1. 60 poses, 0.05 mm: D-optimal planned and random poses, several arms; peer: SciPy's
   ``least_squares(method="lm")`` (MINPACK) with finite-difference Jacobian on the same residuals,
   free parameters and start, in the same process.
2. residual vs number of poses (10 ... 200) and vs noise (0.01 ... 0.5 mm): table and PNG.
3. reach on the simulated true arm: 1,000 held-out goals (device frame), the controller's model
   (nominal+registration, or calibrated) solves position IK (dhlearn LM), the true arm executes
   the joint angles; success = true tool point within 1 mm of the goal.
4. wall time of a calibration (`identify.fit`: selection, LM, covariance) for 60 and 1,000
   poses, median of 5, and SciPy's on the same problem.
5. full-pose IK on the calibrated arm (10,000 goals, 1e-5 m / 1e-5 rad): dhlearn's LM from
   random seeds, and seeded by the nominal arm's closed form (``dhlearn.calibrate.ik``), against
   the same LM on the nominal arm (today's); median of 3.

    python benchmarks/bench_calibrate.py --quick
    nice python benchmarks/bench_calibrate.py --results benchmarks/results/calibrate.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

import dhlearn
from dhlearn.calibrate.device import SimulatedDevice, perturb_config
from dhlearn.calibrate.identify import fit, select_parameters, start_geometry
from dhlearn.calibrate.io import Measurements
from dhlearn.calibrate.model import param_names
from dhlearn.calibrate.output import calibrated_config
from dhlearn.calibrate.plan import plan_poses
from dhlearn.config import load_robot_config
from dhlearn.machine import machine_summary

NOISE_M = 0.05e-3
N_POSES = 60
N_TEST = 1000
REACH_TOL_M = 1e-3
TARGET_RMS_M, TARGET_MAX_M = 0.06e-3, 0.2e-3


def random_q(cfg, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(cfg.lower), np.asarray(cfg.upper)
    return lo + rng.random((n, cfg.n_joints)) * (hi - lo)


def model_error(geom, dev, q: np.ndarray) -> np.ndarray:
    """|model - true| of the tool point in the device frame per pose (m)."""
    p_true, _ = dev.exact(q)
    return np.linalg.norm(geom.predict(torch.as_tensor(q))[0].numpy() - p_true, axis=1)


def rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e ** 2)))


def scipy_fit(cfg, meas: Measurements):
    """The peer: MINPACK LM with a finite-difference Jacobian, same residuals, free set and start."""
    from scipy.optimize import least_squares

    q = torch.as_tensor(meas.q)
    p = torch.as_tensor(meas.p)
    g0 = start_geometry(cfg, meas)
    free, _ = select_parameters(g0, q)
    names = param_names(cfg.n_joints)
    idx = torch.tensor([names.index(k) for k in free])

    def full(x: np.ndarray) -> torch.Tensor:
        d = torch.zeros(len(names), dtype=torch.float64)
        d[idx] = torch.as_tensor(x)
        return d

    def res(x: np.ndarray) -> np.ndarray:
        return g0.apply(full(x)).residuals(q, p).reshape(-1).numpy()

    sol = least_squares(res, np.zeros(len(free)), method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12)
    return g0.apply(full(sol.x)), sol.nfev


def case(cfg, seed: int, n: int, noise: float, planned: np.ndarray | None = None, peer: bool = False) -> dict:
    true = perturb_config(cfg, seed=seed)
    dev = SimulatedDevice(true, noise_m=noise, seed=100 + seed)
    q = planned if planned is not None else random_q(cfg, n, seed=1000 + seed)
    meas = dev.measure(q)
    q_test = random_q(cfg, N_TEST, seed=5000 + seed)
    t0 = time.perf_counter()
    f = fit(cfg, meas)
    wall = time.perf_counter() - t0
    before, after = model_error(f.start, dev, q_test), model_error(f.geometry, dev, q_test)
    test_meas = dev.measure(q_test)  # what a held-out measurement would show (noise included)
    meas_after = np.linalg.norm(f.geometry.predict(torch.as_tensor(q_test))[0].numpy() - test_meas.p, axis=1)
    out = {"seed": seed, "n": n, "noise": noise, "before_rms": rms(before), "before_max": float(before.max()),
           "after_rms": rms(after), "after_max": float(after.max()), "measured_rms": rms(meas_after),
           "wall": wall, "iters": f.iterations, "free": len(f.free), "cond": f.condition, "fit": f, "dev": dev,
           "true": true, "meas": meas}
    if peer:
        t0 = time.perf_counter()
        g_sp, nfev = scipy_fit(cfg, meas)
        out["peer_wall"] = time.perf_counter() - t0
        e = model_error(g_sp, dev, q_test)
        out.update(peer_rms=rms(e), peer_max=float(e.max()), peer_nfev=nfev)
    return out


def reach(cfg, geom, dev, seed: int, n_goals: int) -> dict:
    """Position IK on the controller's model (geom), executed on the true arm (dev)."""
    model = dhlearn.Robot(calibrated_config(cfg, geom))
    goals_q = random_q(cfg, n_goals, seed=9000 + seed)
    g_dev, _ = dev.exact(goals_q)  # reachable goals, in the device (world) frame
    g = torch.as_tensor(g_dev)
    g_base = (g - geom.dev_t) @ geom.dev_R  # R^T (g - t), row-wise
    t0 = time.perf_counter()
    res = model.ik(g_base, pos_tol=1e-6)
    wall = time.perf_counter() - t0
    p_true, _ = dev.exact(res.q.numpy())
    err = np.linalg.norm(p_true - g_dev, axis=1)
    return {"success": float(np.mean(err <= REACH_TOL_M)), "median": float(np.median(err)),
            "p95": float(np.quantile(err, 0.95)), "max": float(err.max()), "ik_wall": wall,
            "ik_converged": float(res.converged.double().mean())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer arms and sweep points")
    ap.add_argument("--results", type=Path, default=None, help="write the markdown results here")
    ap.add_argument("--png", type=Path, default=None, help="sweep PNG (default: beside --results)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_robot_config("paper6r")
    seeds = [0, 1, 2] if args.quick else [0, 1, 2, 3, 4]
    load0 = os.getloadavg()
    t_start = time.time()
    lines: list[str] = []
    say = lambda s="": (print(s, flush=True), lines.append(s))  # noqa: E731

    # ---- 1
    plan = plan_poses(cfg, N_POSES, seed=0)
    main_rows = []
    for s in seeds:
        for kind in ("planned", "random"):
            r = case(cfg, s, N_POSES, NOISE_M, planned=plan.q.numpy() if kind == "planned" else None, peer=True)
            r["kind"] = kind
            main_rows.append(r)
            print(f"  seed {s} {kind}: {r['before_rms'] * 1e3:.3f} -> {r['after_rms'] * 1e3:.4f} mm RMS", flush=True)

    # ---- 2
    n_list = [10, 15, 20, 30, 60, 100, 200] if not args.quick else [10, 30, 60, 200]
    noise_list = [0.01e-3, 0.02e-3, 0.05e-3, 0.1e-3, 0.2e-3, 0.5e-3] if not args.quick else [0.01e-3, 0.05e-3, 0.5e-3]
    sweep_seeds = seeds[:3]
    by_n = {n: [case(cfg, s, n, NOISE_M) for s in sweep_seeds] for n in n_list}
    by_noise = {z: [case(cfg, s, N_POSES, z) for s in sweep_seeds] for z in noise_list}

    # ---- 3
    r0 = next(r for r in main_rows if r["seed"] == 0 and r["kind"] == "planned")
    n_goals = 1000
    reach_before = reach(cfg, r0["fit"].start, r0["dev"], 0, n_goals)
    reach_after = reach(cfg, r0["fit"].geometry, r0["dev"], 0, n_goals)

    # ---- 4
    timing = {}
    for n in (60, 1000):
        true = perturb_config(cfg, seed=0)
        dev = SimulatedDevice(true, noise_m=NOISE_M, seed=100)
        meas = dev.measure(random_q(cfg, n, seed=77))
        fit(cfg, meas)  # warm-up (structural parameter cache, allocator)
        ours = []
        for _ in range(5):
            t0 = time.perf_counter()
            fit(cfg, meas)
            ours.append(time.perf_counter() - t0)
        peer = []
        for _ in range(3 if n == 60 else 1):
            t0 = time.perf_counter()
            scipy_fit(cfg, meas)
            peer.append(time.perf_counter() - t0)
        timing[n] = (statistics.median(ours), statistics.median(peer))
    # ---- 5
    from dhlearn.calibrate.ik import seeded_ik
    from dhlearn.ik import solve_lm

    cal_robot = dhlearn.Robot(calibrated_config(cfg, r0["fit"].geometry))
    nom_robot = dhlearn.Robot(cfg)
    n_ik = 2000 if args.quick else 10_000
    ik_rows = []
    for name, rob, fn in (("nominal arm, LM (random seeds)", nom_robot, solve_lm),
                          ("calibrated arm, LM (random seeds)", cal_robot, solve_lm),
                          ("calibrated arm, LM seeded by the nominal closed form", cal_robot,
                           lambda r, T, **kw: seeded_ik(r, T, nominal=nom_robot, **kw))):
        # goals from a generator of their own (LM's seeds use seed 0: the goals must not be its seeds)
        T_goal = rob.fk(rob.random_q(n_ik, torch.Generator().manual_seed(4242)))
        walls = []
        for _ in range(3):
            t0 = time.perf_counter()
            res = fn(rob, T_goal, pos_tol=1e-5, rot_tol=1e-5)
            walls.append(time.perf_counter() - t0)
        from dhlearn.kinematics import rotation_angle

        T = rob.fk(res.q)  # checked here, independently of the solver
        pe = (T[:, :3, 3] - T_goal[:, :3, 3]).norm(dim=-1)
        re = rotation_angle(T_goal[:, :3, :3] @ T[:, :3, :3].transpose(-1, -2))
        ok = (pe <= 1e-5) & (re <= 1e-5) & rob.within_limits(res.q)
        ik_rows.append((name, float(ok.double().mean()), statistics.median(walls), float(res.iterations.double().mean()),
                        float(res.seeds.double().mean())))
    load1 = os.getloadavg()

    # ---- write
    import scipy

    say("# Calibration benchmark")
    say()
    say(f"- date: {dt.datetime.now().isoformat(timespec='seconds')}")
    say(f"- machine: {machine_summary()}; torch {torch.__version__}, SciPy {scipy.__version__}, {args.threads} thread(s); "
        f"a shared VM: load average at start {load0[0]:.2f}, at end {load1[0]:.2f} (above 1, other jobs held a core "
        f"and timings are pessimistic); total {time.time() - t_start:.0f} s")
    say(f"- command: `python benchmarks/bench_calibrate.py{' --quick' if args.quick else ''}"
        f"{f' --results {args.results}' if args.results else ''}`")
    say(f"- arms: paper6r with DH errors uniform +-2 mm / +-0.5 deg on all 24 DH parameters, tool error 1 mm "
        f"(seeds {seeds}); device frame unknown (random rotation, 2 m away); model error = |model - true| tool point "
        f"on {N_TEST:,} held-out random in-limit poses (never measured), noise-free truth")
    say()
    say(f"## 1. {N_POSES} poses, {NOISE_M * 1e3:g} mm noise per axis (target: <= {TARGET_RMS_M * 1e3:g} mm RMS, "
        f"<= {TARGET_MAX_M * 1e3:g} mm max)")
    say()
    say(f"Planned: `plan_poses` (D-optimal, one plan for all arms, O1 {plan.o1:.3f} vs {plan.o1_random:.3f} for random "
        "poses). Peer: SciPy least_squares(method='lm'), finite-difference Jacobian, same residuals/free set/start. "
        "'measured' = RMS of |model - measurement| on the held-out poses, noise included (its floor is "
        f"sqrt(3) x {NOISE_M * 1e3:g} = {math.sqrt(3) * NOISE_M * 1e3:.3f} mm).")
    say()
    say("| arm | poses | before RMS / max (mm) | after RMS / max (mm) | measured RMS (mm) | identified | cond | iterations | SciPy after RMS / max (mm) |")
    say("|---|---|---|---|---|---|---|---|---|")
    for r in main_rows:
        say(f"| {r['seed']} | {r['kind']} | {r['before_rms'] * 1e3:.3f} / {r['before_max'] * 1e3:.3f} | "
            f"{r['after_rms'] * 1e3:.4f} / {r['after_max'] * 1e3:.4f} | {r['measured_rms'] * 1e3:.4f} | {r['free']} | "
            f"{r['cond']:.2f} | {r['iters']} | {r['peer_rms'] * 1e3:.4f} / {r['peer_max'] * 1e3:.4f} |")
    for kind in ("planned", "random"):
        rr = [r for r in main_rows if r["kind"] == kind]
        worst_rms, worst_max = max(r["after_rms"] for r in rr), max(r["after_max"] for r in rr)
        ok = worst_rms <= TARGET_RMS_M and worst_max <= TARGET_MAX_M
        say()
        say(f"- {kind}: before {statistics.mean(r['before_rms'] for r in rr) * 1e3:.2f} mm RMS (mean over arms); after: "
            f"worst arm {worst_rms * 1e3:.4f} mm RMS, worst max {worst_max * 1e3:.4f} mm: "
            f"**{'meets' if ok else 'misses'} the target**")
    say()
    say("## 2. Model error vs number of poses and vs noise")
    say()
    say(f"Random poses, median over arms {sweep_seeds} of the held-out RMS / max model error (mm).")
    say()
    say(f"| poses (noise {NOISE_M * 1e3:g} mm) | before RMS | after RMS | after max |")
    say("|---|---|---|---|")
    for n, rs in by_n.items():
        say(f"| {n} | {statistics.median(r['before_rms'] for r in rs) * 1e3:.3f} | "
            f"{statistics.median(r['after_rms'] for r in rs) * 1e3:.4f} | {statistics.median(r['after_max'] for r in rs) * 1e3:.4f} |")
    say()
    say(f"| noise per axis (mm, {N_POSES} poses) | after RMS | after max | after RMS / noise |")
    say("|---|---|---|---|")
    for z, rs in by_noise.items():
        a = statistics.median(r["after_rms"] for r in rs)
        say(f"| {z * 1e3:g} | {a * 1e3:.4f} | {statistics.median(r['after_max'] for r in rs) * 1e3:.4f} | {a / z:.2f} |")
    png = args.png or (args.results.with_name("calibrate.png") if args.results else None)
    if png is not None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(10, 4))
        FigureCanvasAgg(fig)
        ax1, ax2 = fig.subplots(1, 2)
        ns = list(by_n)
        ax1.loglog(ns, [statistics.median(r["after_rms"] for r in by_n[n]) * 1e3 for n in ns], "o-", label="after, RMS")
        ax1.loglog(ns, [statistics.median(r["after_max"] for r in by_n[n]) * 1e3 for n in ns], "s--", label="after, max")
        ax1.axhline(TARGET_RMS_M * 1e3, color="gray", lw=0.8, ls=":", label="target RMS")
        ax1.set_xlabel("measured poses")
        ax1.set_ylabel("held-out model error (mm)")
        ax1.set_title(f"noise {NOISE_M * 1e3:g} mm per axis")
        ax1.legend(fontsize=8)
        ax1.grid(True, which="both", alpha=0.3)
        zs = list(by_noise)
        ax2.loglog([z * 1e3 for z in zs], [statistics.median(r["after_rms"] for r in by_noise[z]) * 1e3 for z in zs], "o-", label="after, RMS")
        ax2.loglog([z * 1e3 for z in zs], [statistics.median(r["after_max"] for r in by_noise[z]) * 1e3 for z in zs], "s--", label="after, max")
        ax2.set_xlabel("device noise per axis (mm)")
        ax2.set_title(f"{N_POSES} poses")
        ax2.legend(fontsize=8)
        ax2.grid(True, which="both", alpha=0.3)
        fig.suptitle("paper6r calibration: held-out model error")
        fig.tight_layout()
        fig.savefig(png, dpi=110)
        say()
        say(f"![model error vs poses and noise]({png.name})")
    say()
    say(f"## 3. Reach on the simulated true arm ({n_goals:,} held-out goals, arm 0, planned poses)")
    say()
    say("Goals: tool points (device frame) of random in-limit configurations of the true arm. The controller's model "
        "solves position IK (dhlearn LM, pos_tol 1e-6 m) for the goal mapped into its base frame by its device-frame "
        "estimate; the true arm executes those joint angles; error = |true tool point - goal|.")
    say()
    say(f"| controller's model | success within {REACH_TOL_M * 1e3:g} mm | median error (mm) | 95 % (mm) | max (mm) | IK converged on the model |")
    say("|---|---|---|---|---|---|")
    for name, rr in (("nominal (device frame registered)", reach_before), ("calibrated", reach_after)):
        say(f"| {name} | {rr['success'] * 100:.1f} % | {rr['median'] * 1e3:.3f} | {rr['p95'] * 1e3:.3f} | "
            f"{rr['max'] * 1e3:.3f} | {rr['ik_converged'] * 100:.1f} % |")
    say()
    say("## 4. Calibration wall time")
    say()
    say("`identify.fit` end to end (structural check, device registration, parameter selection, LM, covariance), "
        "median of 5 after a warm-up; SciPy: MINPACK LM with finite differences on the same problem (median of 3 at 60, one run at 1,000).")
    say()
    say("| poses | dhlearn fit (s) | SciPy LM, FD Jacobian (s) | ratio |")
    say("|---|---|---|---|")
    for n, (o, p) in timing.items():
        say(f"| {n:,} | {o:.3f} | {p:.3f} | {p / o:.1f}x |")
    say()
    say(f"## 5. Full-pose IK on the calibrated arm ({n_ik:,} goals, 1e-5 m / 1e-5 rad)")
    say()
    say("Goals: FK of random in-limit configurations of each arm; success checked here (FK of the answer, limits). "
        "The calibrated arm (arm 0's) has no exact closed form; the nominal arm's seeds LM on it.")
    say()
    say("| solver | success | wall s (median of 3) | solves/s | LM iterations / goal | seeds / goal |")
    say("|---|---|---|---|---|---|")
    for name, succ, wall, it, sd in ik_rows:
        say(f"| {name} | {succ * 100:.2f} % | {wall:.3f} | {n_ik / wall:,.0f} | {it:.1f} | {sd:.2f} |")
    if args.results:
        args.results.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
