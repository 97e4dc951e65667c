"""The main job (`dhlearn demo`): the whole chain on the embedded defaults, step by step.

Each step is a function taking a :class:`DemoConfig` and returning rows for the summary, so
later steps (IK, export, simulated microcontroller, deploy) slot in without touching others.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

__all__ = ["DemoConfig", "run_demo", "STEPS"]

# FK agreement demanded of pytorch-kinematics (which parses the URDF in float32)
PK_TOL = {"float64": 1e-7, "float32": 1e-5}


@dataclass
class DemoConfig:
    robot: str = "paper6r"
    out: Path = Path("out/demo")
    n_check: int = 10_000
    seed: int = 0
    steps: list[str] = field(default_factory=list)  # empty: all


@dataclass
class StepResult:
    name: str
    ok: bool
    rows: list[tuple[str, str]]
    files: list[Path] = field(default_factory=list)


def step_fk_check(cfg: DemoConfig) -> StepResult:
    """FK of dhlearn vs pytorch-kinematics on the generated URDF, float64 and float32."""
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


STEPS: dict[str, Callable[[DemoConfig], StepResult]] = {
    "fk-check": step_fk_check,
    "poses-png": step_poses_png,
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
        r = STEPS[n](cfg)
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
