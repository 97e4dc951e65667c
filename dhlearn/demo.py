"""The main job (`dhlearn demo`): the whole chain on the embedded defaults, step by step.

Steps, in order (each a function of a :class:`DemoConfig` returning rows for the summary):

1. ``fk-check``: dhlearn's FK against pytorch-kinematics on the generated URDF;
2. ``poses-png``: the arm in four poses;
3. ``ik-query``: a tool pose (FK of ``DemoConfig.ik_q``) solved in closed form (8 branches) and by
   Levenberg-Marquardt (``robot.ik``); its position becomes the reach goal;
4. ``export``: the shipped policy (``runs/reach_ppo``) to ``<out>/policy/policy.onnx`` + json;
5. ``deploy``: the microcontroller (``dhlearn mcu-sim``: the C firmware under QEMU where its
   toolchain is installed, else the Python simulator; ``DemoConfig.firmware``) started as a
   subprocess on a pty, and the exported policy driving the arm to the goal over the protocol
   (:func:`dhlearn.deploy.deploy`);
6. ``reach-png``: the arm at the start and the end of the reach, the tool's path, the goal, and
   the distance over time;
7. ``calibrate``: DH calibration of a simulated built arm (:mod:`dhlearn.calibrate.demo_step`).

Steps share results through ``DemoConfig.context``; a step whose input is missing (no shipped
policy, IK step not run, no export) fails with a message that says what to run, and the steps
after it report their own missing inputs: nothing is faked.
"""

from __future__ import annotations

import json
import math
import select
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from dhlearn.resources import shipped_dir

__all__ = ["DemoConfig", "run_demo", "STEPS", "DemoStepError", "SHIPPED_RUN", "DEMO_IK_Q"]

# FK agreement demanded of pytorch-kinematics (which parses the URDF in float32)
PK_TOL = {"float64": 1e-7, "float32": 1e-5}
# the shipped policy (dhlearn train configs/train/reach_ppo.yaml): runs/reach_ppo, or the wheel's copy
SHIPPED_RUN = shipped_dir("runs/reach_ppo", must_exist=False)
# the IK query's configuration (rad); the tool pose there is the IK target and its position the reach goal
DEMO_IK_Q = (0.6, -0.9, -0.6, 0.4, -0.7, 0.3)
IK_POS_TOL = 1e-6  # m: a solution counts as exact below this (both solvers reach ~1e-12 here)
IK_ROT_TOL = 1e-6  # rad
REACH_TOL = 0.005  # m: the deployed reach must end within this of the goal
HOLD_PERIODS = 10  # control periods (0.5 s at 20 Hz) the tool must stay within REACH_TOL: shows it settle
SIM_START_TIMEOUT = 20.0  # s: for mcu-sim to print its pty path


class DemoStepError(RuntimeError):
    """A step could not run: a missing input or a failed check; the message says what to do."""


@dataclass
class DemoConfig:
    robot: str = "paper6r"
    out: Path = Path("out/demo")
    n_check: int = 10_000
    seed: int = 0
    steps: list[str] = field(default_factory=list)  # empty: all
    run: Path = SHIPPED_RUN  # the training run exported and deployed
    ik_q: tuple[float, ...] = DEMO_IK_Q
    deploy_timeout: float = 10.0  # s
    firmware: str = "auto"  # the deploy step's MCU: "python" (mcu-sim), "qemu" (the C firmware), "auto"
    # the deploy step's MCU watchdog in control periods (mcu-sim --watchdog-periods; for the C
    # firmware the shipping value or the schema's test_watchdog_periods, a test build); None: as shipped
    watchdog_periods: int | None = None
    link_timeout: float | None = None  # s: deploy's link timeout; None: its default
    context: dict[str, Any] = field(default_factory=dict)  # results passed between steps


@dataclass
class StepResult:
    name: str
    ok: bool
    rows: list[tuple[str, str]]
    files: list[Path] = field(default_factory=list)


def step_fk_check(cfg: DemoConfig) -> StepResult:
    """FK of dhlearn vs pytorch-kinematics on the generated URDF, float64 and float32."""
    # lazy: pytorch-kinematics, torch, numpy only in the steps that use it (`dhlearn --help` imports this module)
    import pytorch_kinematics as pk
    import torch

    from dhlearn.kinematics import rotation_angle
    from dhlearn.robot import load_robot
    from dhlearn.urdf import TOOL_LINK

    robot = load_robot(cfg.robot)
    urdf = robot.to_urdf()
    q = robot.random_q(cfg.n_check, torch.Generator().manual_seed(cfg.seed))
    rows, ok = [], True
    for dtype in (torch.float64, torch.float32):
        chain = pk.build_serial_chain_from_urdf(urdf.encode(), TOOL_LINK).to(dtype=dtype)
        qd = q.to(dtype)
        T_pk = chain.forward_kinematics(qd).get_matrix()
        T = robot.fk(qd)
        pos = (T[..., :3, 3] - T_pk[..., :3, 3]).norm(dim=-1).max().item()
        rot = rotation_angle(T[..., :3, :3].transpose(-1, -2) @ T_pk[..., :3, :3]).max().item()
        name = str(dtype).removeprefix("torch.")
        tol = PK_TOL[name]
        good = pos < tol and rot < tol
        ok &= good
        rows.append((f"FK vs pytorch-kinematics, {cfg.n_check} configs, {name}",
                     f"max {pos:.1e} m, {rot:.1e} rad (tol {tol:.0e}) {'OK' if good else 'FAIL'}"))
    # one quick side-by-side timing (the benchmark script does this properly)
    qf = q.float()
    chain32 = pk.build_serial_chain_from_urdf(urdf.encode(), TOOL_LINK)

    def med(f, k=5):
        ts = []
        for _ in range(k):
            t = time.perf_counter()
            f()
            ts.append(time.perf_counter() - t)
        return sorted(ts)[k // 2]

    t_ours, t_pk = med(lambda: robot.fk(qf)), med(lambda: chain32.forward_kinematics(qf))
    rows.append((f"FK time, {cfg.n_check} configs float32", f"dhlearn {t_ours * 1e3:.2f} ms, pytorch-kinematics {t_pk * 1e3:.1f} ms ({t_pk / t_ours:.0f}x)"))
    return StepResult("fk-check", ok, rows)


def step_poses_png(cfg: DemoConfig) -> StepResult:
    """PNG of the arm in a few poses."""
    # lazy: torch, numpy only in the steps that use it (`dhlearn --help` imports this module)
    import torch

    from dhlearn.robot import load_robot
    from dhlearn.viz import plot_poses

    robot = load_robot(cfg.robot)
    qs = torch.stack([
        torch.zeros(robot.n_joints, dtype=torch.float64),
        robot.home,
        robot.random_q((), torch.Generator().manual_seed(cfg.seed + 1)),
        robot.random_q((), torch.Generator().manual_seed(cfg.seed + 2)),
    ])
    labels = ["zero", "home"] + [f"random {i}" for i in (1, 2)]
    T, frames = robot.fk(qs, all_frames=True)
    reach = float(sum(abs(j.a) + abs(j.d) for j in robot.config.joints)) * 1.05
    path = plot_poses(frames.numpy(), T.numpy(), labels, cfg.out / "arm_poses.png", f"{robot.name}: DH frames in four poses", reach)
    rows = [(f"pose {lab}", "q = [" + ", ".join(f"{math.degrees(v):.0f}" for v in qv.tolist()) + "] deg, tool at ["
             + ", ".join(f"{v:.3f}" for v in Tv[:3, 3].tolist()) + "] m") for lab, qv, Tv in zip(labels, qs, T)]
    return StepResult("poses-png", True, rows, [path])


def step_ik_query(cfg: DemoConfig) -> StepResult:
    """IK query: closed form (8 branches) and Levenberg-Marquardt for one tool pose; sets the reach goal."""
    # lazy: torch only in the steps that use it (`dhlearn --help` imports this module)
    import torch

    from dhlearn.kinematics import pose_error
    from dhlearn.robot import load_robot

    robot = load_robot(cfg.robot)
    q_ref = torch.tensor(cfg.ik_q, dtype=torch.float64)
    if q_ref.shape != (robot.n_joints,) or not bool(robot.within_limits(q_ref)):
        raise DemoStepError(f"ik_q {list(cfg.ik_q)} is not an in-limit configuration of {robot.name}")
    T = robot.fk(q_ref)
    rows = [("target pose", "FK of q = [" + ", ".join(f"{math.degrees(v):.0f}" for v in cfg.ik_q) + "] deg: p = ["
             + ", ".join(f"{v:.4f}" for v in T[:3, 3].tolist()) + "] m")]
    ok = True
    methods = ["analytic", "lm"]
    for method in methods:
        t = time.perf_counter()
        try:
            res = robot.ik(T, method=method)
        except (ValueError, NotImplementedError) as e:  # e.g. an arm without the paper's structure
            if method == "analytic":
                rows.append(("closed form", f"not available for this arm ({e})"))
                continue
            raise
        wall = time.perf_counter() - t
        dp, dw = pose_error(robot.fk(res.q), T)
        pe, re = float(dp.norm()), float(dw.norm())
        good = bool(res.converged) and pe < IK_POS_TOL and re < IK_ROT_TOL and bool(robot.within_limits(res.q))
        ok &= good
        rows.append((f"IK {method}", "q = [" + ", ".join(f"{math.degrees(v):.1f}" for v in res.q.tolist())
                     + f"] deg, error {pe:.1e} m / {re:.1e} rad, {wall * 1e3:.1f} ms {'OK' if good else 'FAIL'}"))
    try:
        # lazy: torch only in the steps that use it (`dhlearn --help` imports this module)
        from dhlearn.ik import analytic_ik

        sols = analytic_ik(robot, T)
        rows.append(("closed-form branches", f"{int(sols.reachable.sum())} reachable, {int(sols.within_limits.sum())} within the limits"))
    except (ImportError, ValueError):
        pass
    cfg.context["goal"] = T[:3, 3].numpy().copy()
    cfg.context["ik_q"] = q_ref.numpy().copy()
    rows.append(("reach goal (next steps)", "[" + ", ".join(f"{v:.4f}" for v in cfg.context["goal"].tolist()) + "] m"))
    return StepResult("ik-query", ok, rows)


def step_export(cfg: DemoConfig) -> StepResult:
    """Export the shipped policy to ONNX (observation, scaling, clipping inside) + metadata."""
    run = Path(cfg.run)
    if not (run / "model.zip").exists():
        raise DemoStepError(f"no shipped policy at {run}/model.zip: train it with "
                            "`dhlearn train configs/train/reach_ppo.yaml` (about 10 min)")
    # lazy: torch only in the steps that use it (`dhlearn --help` imports this module)
    from dhlearn.policy.export import export_policy

    onnx_path, meta_path = export_policy(run, cfg.out / "policy")
    meta = json.loads(meta_path.read_text())
    cfg.context["policy"] = onnx_path
    d = meta["check"]["max_abs_diff"]
    rows = [
        ("run", f"{meta['run']['name']}: {meta['run']['algo']}, {meta['run']['timesteps']:,} steps, held-out success "
                + (f"{meta['run']['eval_success_rate']:.1%}" if meta["run"]["eval_success_rate"] is not None else "n/a")),
        ("graph", f"opset {meta['onnx']['opset']}, inputs {meta['inputs'][0]['name']}/{meta['inputs'][1]['name']}/"
                  f"{meta['inputs'][2]['name']} -> {meta['outputs'][0]['name']}, {onnx_path.stat().st_size / 1024:.0f} KiB"),
        (f"ONNX Runtime vs torch, {meta['check']['states']} states", f"max {d['q_target_next']:.1e} rad"),
        ("robot", f"{meta['robot']['name']}, limits hash {meta['robot']['limits_hash_hex']}, {meta['control']['rate_hz']:g} Hz"),
    ]
    return StepResult("export", d["q_target_next"] < 1e-5, rows, [onnx_path, meta_path])


def _firmware_choice(cfg: DemoConfig) -> str:
    """"auto": the C firmware under QEMU where its toolchain is installed and the robot is the one
    compiled in (paper6r), else the Python simulator."""
    if cfg.firmware != "auto":
        return cfg.firmware
    from dhlearn.mcu.qemu import toolchain_missing  # lazy: dhlearn.mcu loads numpy, only "auto" needs it

    return "qemu" if cfg.robot == "paper6r" and not toolchain_missing() else "python"


def _start_sim(robot: str, firmware: str = "python", watchdog_periods: int | None = None):
    """``dhlearn mcu-sim`` as a subprocess on a new pty: -> (Popen, pty path)."""
    extra = ["--firmware", "qemu"] if firmware == "qemu" else ["--robot", robot]
    if watchdog_periods is not None:
        extra += ["--watchdog-periods", str(watchdog_periods)]
    proc = subprocess.Popen([sys.executable, "-m", "dhlearn.cli", "mcu-sim", *extra, "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    r, _, _ = select.select([proc.stdout], [], [], SIM_START_TIMEOUT)
    line = proc.stdout.readline().strip() if r else ""  # type: ignore[union-attr]
    if not line:
        proc.kill()
        err = proc.stderr.read() if proc.stderr else ""  # type: ignore[union-attr]
        raise DemoStepError(f"dhlearn mcu-sim did not start within {SIM_START_TIMEOUT:g} s: {err.strip()[-300:]}")
    return proc, line


def step_deploy(cfg: DemoConfig) -> StepResult:
    """Simulated microcontroller on a pty (subprocess) and the exported policy reaching the goal over the protocol."""
    # lazy: numpy only in the steps that use it (`dhlearn --help` imports this module)
    import numpy as np

    from dhlearn.deploy import deploy

    if "goal" not in cfg.context:
        raise DemoStepError("no reach goal: the ik-query step did not run or failed")
    if "policy" not in cfg.context:
        raise DemoStepError("no exported policy: the export step did not run or failed")
    goal = cfg.context["goal"]
    firmware = _firmware_choice(cfg)
    proc, port = _start_sim(cfg.robot, firmware, cfg.watchdog_periods)
    link = {} if cfg.link_timeout is None else {"link_timeout_s": cfg.link_timeout}
    try:
        res = deploy(cfg.context["policy"], port, goal, timeout_s=cfg.deploy_timeout, tol_m=REACH_TOL, **link,
                     hold_periods=HOLD_PERIODS)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except Exception:
            proc.kill()
    cfg.context["deploy"] = res
    lat = res.latency_s
    rows = [
        ("microcontroller", f"{'C firmware under QEMU' if firmware == 'qemu' else 'mcu-sim'} on {port}: "
                            f"firmware {res.mcu.get('fw_version')}, limits hash "
                            f"{res.mcu.get('limits_hash')} (matches the policy), watchdog {res.mcu.get('watchdog_ms')} ms"),
        ("outcome", res.message),
        ("final tool error", f"{res.error_m * 1e3:.2f} mm (goal within {REACH_TOL * 1e3:g} mm)"),
        ("steps", f"{res.steps} in {res.t[-1] if len(res.t) else 0:.2f} s at {res.rate_hz:.1f} Hz"),
    ]
    if lat.size:
        rows.append(("step latency (state in -> frame out)",
                     f"p50 {np.median(lat) * 1e3:.2f} ms, p99 {np.quantile(lat, 0.99) * 1e3:.2f} ms"))
    rows.append(("link", f"{res.link.get('frames_tx', 0)} frames out, {res.link.get('frames_rx', 0)} in, "
                         f"{res.link.get('frames_lost', 0)} lost, {res.link.get('corrupted', 0)} corrupted"))
    return StepResult("deploy", res.ok and res.error_m < REACH_TOL, rows)


def step_reach_png(cfg: DemoConfig) -> StepResult:
    """PNGs of the deployed reach: the arm at start and end with the tool's path, and the distance over time."""
    # lazy: matplotlib only in the steps that use it (`dhlearn --help` imports this module)
    import matplotlib

    matplotlib.use("Agg")
    # lazy: matplotlib, numpy, torch only in the steps that use it (`dhlearn --help` imports this module)
    import matplotlib.pyplot as plt
    import numpy as np
    import torch

    from dhlearn.robot import load_robot
    from dhlearn.viz import plot_poses

    res = cfg.context.get("deploy")
    if res is None or len(res.q) == 0:
        raise DemoStepError("no deployed reach to draw: the deploy step did not run or failed")
    robot = load_robot(cfg.robot)
    qs = torch.as_tensor(np.stack([res.q[0], res.q[-1]]))
    T, frames = robot.fk(qs, all_frames=True)
    goal, path = res.goal, res.tool

    def extra(ax) -> None:  # type: ignore[no-untyped-def]
        ax.plot(path[:, 0], path[:, 1], path[:, 2], "-", color="C3", lw=1.5, label="tool path (measured)")
        ax.scatter(*goal, color="k", marker="*", s=120, label="goal")

    reach = float(sum(abs(j.a) + abs(j.d) for j in robot.config.joints)) * 1.05
    p1 = plot_poses(frames.numpy(), T.numpy(), ["start (home)", f"end, {res.error_m * 1e3:.1f} mm from the goal"],
                    cfg.out / "reach_path.png", f"{robot.name}: deployed reach over the protocol ({res.steps} steps)",
                    reach, extra=extra)
    d = np.linalg.norm(path - goal, axis=1)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=110)
    ax.semilogy(res.t, np.maximum(d, 1e-6) * 1e3, "-o", ms=2)
    ax.axhline(REACH_TOL * 1e3, color="C2", ls="--", label=f"{REACH_TOL * 1e3:g} mm")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tool distance to goal (mm)")
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    ax.set_title("deployed reach: distance to the goal")
    fig.tight_layout()
    p2 = cfg.out / "reach_distance.png"
    fig.savefig(p2)
    plt.close(fig)
    return StepResult("reach-png", True, [("path", f"{len(path)} tool points, from {d[0] * 1e3:.0f} mm to {d[-1] * 1e3:.2f} mm")], [p1, p2])


def step_calibrate(cfg: DemoConfig) -> StepResult:
    """Calibration of a simulated built arm: plan, measure, identify; before/after and residual PNGs."""
    # lazy: torch, matplotlib only in the steps that use them (`dhlearn --help` imports this module)
    from dhlearn.calibrate.demo_step import run_step

    ok, rows, files = run_step(cfg.robot, cfg.out, cfg.seed)
    return StepResult("calibrate", ok, rows, files)


STEPS: dict[str, Callable[[DemoConfig], StepResult]] = {
    "fk-check": step_fk_check,
    "poses-png": step_poses_png,
    "ik-query": step_ik_query,
    "export": step_export,
    "deploy": step_deploy,
    "reach-png": step_reach_png,
    "calibrate": step_calibrate,
}


def run_demo(cfg: DemoConfig, echo: Callable[[str], None] = print) -> bool:
    """Run the steps in order, print a summary table; True when every step passed."""
    names = cfg.steps or list(STEPS)
    unknown = [n for n in names if n not in STEPS]
    if unknown:
        raise ValueError(f"unknown demo step(s) {unknown}; known: {list(STEPS)}")
    results = []
    for n in names:
        echo(f"[{len(results) + 1}/{len(names)}] {n}: {STEPS[n].__doc__.strip().splitlines()[0]}")
        t = time.perf_counter()
        try:
            r = STEPS[n](cfg)
        except DemoStepError as e:
            r = StepResult(n, False, [("error", str(e))])
        r.rows.append(("step time", f"{time.perf_counter() - t:.1f} s"))
        results.append(r)
    width = max(len(k) for r in results for k, _ in r.rows)
    echo("")
    echo(f"dhlearn demo summary ({cfg.robot})")
    for r in results:
        echo(f"{'PASS' if r.ok else 'FAIL'}  {r.name}")
        for k, v in r.rows:
            echo(f"      {k:<{width}}  {v}")
        for f in r.files:
            echo(f"      {'wrote':<{width}}  {f}")
    return all(r.ok for r in results)
