"""The calibration step of ``dhlearn demo``: the workflow on a simulated built arm.

simulate (a built arm, DH errors +-2 mm / +-0.5 deg, tool 1 mm) -> plan 60 poses -> measure
them with a simulated device in its own frame (0.05 mm per axis; read directly: the protocol
route ``dhlearn calibrate measure --port`` drives each pose in real time, minutes for 60) ->
``dhlearn calibrate`` -> check the calibrated model against the true arm on held-out poses and
in reach (position IK on the model, executed by the true arm). Writes the true arm, the poses,
the measurements, the calibrated YAML, its report, the residual PNG and a before/after PNG of
the model error over the workspace to ``<out>/calibration``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

__all__ = ["run_step", "N_POSES", "NOISE_M", "CHECK_RMS_M", "REACH_TOL_M", "REACH_SUCCESS"]

N_POSES = 60
NOISE_M = 0.05e-3
N_CHECK = 1000  # held-out poses for the model error and the reach goals
CHECK_RMS_M = 0.06e-3  # the calibrated model must predict the true arm this well (RMS)
REACH_TOL_M = 1e-3
REACH_SUCCESS = 0.99


def _plot(path: Path, p_base: np.ndarray, e_before: np.ndarray, e_after: np.ndarray, title: str) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2)
    norm = LogNorm(vmin=max(float(e_after.min()) * 1e3, 1e-4), vmax=float(e_before.max()) * 1e3)
    for ax, e, name in ((axes[0], e_before, "nominal model"), (axes[1], e_after, "calibrated model")):
        sc = ax.scatter(p_base[:, 0], p_base[:, 1], c=e * 1e3, s=6, cmap="viridis", norm=norm)
        ax.set_title(f"{name}: RMS {np.sqrt(np.mean(e ** 2)) * 1e3:.3f} mm, max {e.max() * 1e3:.3f} mm", fontsize=10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal")
    fig.colorbar(sc, ax=list(axes), label="|model - true arm| tool point (mm)")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)
    return path


def run_step(robot: str, out: Path, seed: int = 0) -> tuple[bool, list[tuple[str, str]], list[Path]]:
    """Run the workflow; returns ``(passed, summary rows, files written)``."""
    import contextlib
    import io as _io

    from dhlearn.calibrate.device import SimulatedDevice, perturb_config
    from dhlearn.calibrate.io import write_measurements, write_poses
    from dhlearn.calibrate.output import write_robot_yaml
    from dhlearn.calibrate.plan import plan_poses
    from dhlearn.cli import main
    from dhlearn.config import load_robot_config
    from dhlearn.robot import Robot

    d = Path(out) / "calibration"
    d.mkdir(parents=True, exist_ok=True)
    nominal = load_robot_config(robot)
    true = perturb_config(nominal, seed=seed + 1)
    write_robot_yaml(d / "true.yaml", true, header="the simulated built arm (dhlearn demo)")
    plan = plan_poses(nominal, N_POSES, seed=seed, candidates=1000)
    write_poses(d / "poses.csv", plan.q.numpy())
    dev = SimulatedDevice(true, noise_m=NOISE_M, seed=seed + 3)
    m = dev.measure(plan.q.numpy())
    write_measurements(d / "measurements.csv", m.q, m.p, comment=f"simulated device, {NOISE_M:g} m per axis")
    log = _io.StringIO()
    with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        rc = main(["calibrate", str(d / "measurements.csv"), "--robot", robot, "-o", str(d / "calibrated.yaml"),
                   "--report", str(d / "report.json")])
    if rc != 0:
        return False, [("error", f"dhlearn calibrate failed ({rc}): {log.getvalue().strip()[-300:]}")], []
    cal_cfg = load_robot_config(d / "calibrated.yaml")
    import json

    report = json.loads((d / "report.json").read_text())
    from dhlearn.calibrate.model import Geometry

    dev_frame = report["device_frame"]
    from dhlearn.kinematics import rpy_to_matrix

    R = rpy_to_matrix(torch.tensor(dev_frame["rpy"], dtype=torch.float64))
    t = torch.tensor(dev_frame["xyz"], dtype=torch.float64)
    g_after = Geometry.from_config(cal_cfg, R, t)
    # "before": the nominal model with the device frame registered to the same measurements
    from dhlearn.calibrate.identify import start_geometry

    g_before = start_geometry(nominal, m)
    rng = np.random.default_rng(seed + 7)
    lo, hi = np.asarray(nominal.lower), np.asarray(nominal.upper)
    q = lo + rng.random((N_CHECK, nominal.n_joints)) * (hi - lo)
    p_true, _ = dev.exact(q)
    qt = torch.as_tensor(q)
    e_b = np.linalg.norm(g_before.predict(qt)[0].numpy() - p_true, axis=1)
    e_a = np.linalg.norm(g_after.predict(qt)[0].numpy() - p_true, axis=1)
    png = _plot(d / "before_after.png", Robot(true).fk(qt)[:, :3, 3].numpy(), e_b, e_a,
                f"{nominal.name}: model error over {N_CHECK} held-out poses of the built arm")

    def reach(cfg, g) -> float:  # position IK on the model, executed by the true arm
        goals = torch.as_tensor(p_true)
        res = Robot(cfg).ik((goals - g.dev_t) @ g.dev_R, pos_tol=1e-6)
        return float(np.mean(np.linalg.norm(dev.exact(res.q.numpy())[0] - p_true, axis=1) <= REACH_TOL_M))

    s_b, s_a = reach(nominal, g_before), reach(cal_cfg, g_after)
    rms_b, rms_a = float(np.sqrt(np.mean(e_b ** 2))), float(np.sqrt(np.mean(e_a ** 2)))
    ho = report["heldout"]
    rows = [
        ("built arm", f"{true.name}: DH errors +-2 mm / +-0.5 deg, tool 1 mm; device {NOISE_M * 1e3:g} mm per axis, own frame"),
        ("poses", f"{N_POSES} planned (O1 {plan.o1:.3f}, random {plan.o1_random:.3f}), measured by the simulated device"),
        ("identified", f"{len(report['parameters'])} geometry + device frame; {len(report['held_at_nominal'])} held "
                       f"at nominal; condition number {report['condition_number']:.3g}"),
        ("held-out measured", f"RMS {ho['before']['rms_m'] * 1e3:.3f} -> {ho['after']['rms_m'] * 1e3:.4f} mm "
                              f"({ho['n_test']} poses, noise included)"),
        ("model vs true arm", f"RMS {rms_b * 1e3:.3f} -> {rms_a * 1e3:.4f} mm, max {e_b.max() * 1e3:.3f} -> "
                              f"{e_a.max() * 1e3:.4f} mm ({N_CHECK} held-out poses)"),
        ("reach within 1 mm", f"{s_b * 100:.1f} % -> {s_a * 100:.1f} % of {N_CHECK} goals (IK on the model, true arm moves)"),
    ]
    files = [d / "calibrated.yaml", d / "report.json", d / "calibrated_residuals.png", png]
    return rms_a <= CHECK_RMS_M and s_a >= REACH_SUCCESS, rows, files
