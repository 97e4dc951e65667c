"""What a calibration writes: the calibrated robot YAML, the JSON report and the residual PNG.

The YAML is a full robot config in the format of ``configs/robots/*.yaml`` (joint limits,
velocities, home, control and gripper unchanged; DH table and tool point identified) with a
``calibration:`` mapping recording the nominal file, its config hash, the date, what was held
and the residuals. Files are written to a temporary name and renamed: an error leaves nothing.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

from dhlearn.calibrate.identify import Calibration, FitResult
from dhlearn.calibrate.model import DEVICE_PARAMS, Geometry
from dhlearn.kinematics import matrix_to_rpy

__all__ = ["calibration_section", "calibrated_config", "robot_yaml_text", "write_robot_yaml", "report_dict", "write_report",
           "plot_residuals", "write_atomic_text"]


def write_atomic_text(path: str | Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, then rename it into place."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=str(path.parent) if str(path.parent) else ".")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def calibrated_config(nominal: Any, geom: Geometry, keep_tool_rpy: bool = True):
    """The nominal :class:`~dhlearn.config.RobotConfig` with the identified DH table and tool."""
    dh = geom.dh.tolist()
    joints = tuple(replace(j, alpha=float(dh[0][i]), a=float(dh[1][i]), d=float(dh[2][i]), theta_offset=float(dh[3][i]))
                   for i, j in enumerate(nominal.joints))
    rpy = nominal.tool.rpy if keep_tool_rpy else tuple(float(v) for v in matrix_to_rpy(geom.tool_R).tolist())
    tool = replace(nominal.tool, xyz=tuple(float(v) for v in geom.tool_xyz.tolist()), rpy=rpy)
    return replace(nominal, joints=joints, tool=tool)


def _device_frame(geom: Geometry) -> dict[str, list[float]]:
    return {"xyz": [float(v) for v in geom.dev_t.tolist()], "rpy": [float(v) for v in matrix_to_rpy(geom.dev_R).tolist()]}


def robot_yaml_text(config: Any, calibration: dict[str, Any] | None = None, header: str | None = None) -> str:
    """YAML text of a full robot config (joints one per line), with an optional ``calibration:``."""
    import yaml  # local: keeps `import dhlearn` light

    d = config.to_dict()
    d.pop("calibration", None)
    body = {k: d[k] for k in ("name", "convention")}
    out = yaml.safe_dump(body, sort_keys=False)
    out += "joints:\n" + "".join(f"  - {yaml.safe_dump(j, default_flow_style=True, sort_keys=False, width=1000).strip()}\n"
                                 for j in d["joints"])
    rest = {k: d[k] for k in ("home", "tool", "control", "gripper")}
    out += yaml.safe_dump(rest, sort_keys=False, default_flow_style=None, width=1000)
    if calibration is not None:
        out += yaml.safe_dump({"calibration": calibration}, sort_keys=False, default_flow_style=None, width=1000)
    if header:
        out = "".join(f"# {ln}\n" for ln in header.splitlines()) + out
    return out


def write_robot_yaml(path: str | Path, config: Any, calibration: dict[str, Any] | None = None,
                     header: str | None = None) -> None:
    """Write :func:`robot_yaml_text` atomically."""
    write_atomic_text(path, robot_yaml_text(config, calibration, header))


def _round(x: float, nd: int = 9) -> float:
    return float(f"{x:.{nd}g}") if math.isfinite(x) else x


def calibration_section(nominal_source: str, nominal_hash: str, cal: Calibration, measurements: str,
                        frame: str, fit_errors: dict[str, Any]) -> dict[str, Any]:
    """The ``calibration:`` mapping of the calibrated YAML (free-form; the loader keeps it as is)."""
    f = cal.fit
    sec: dict[str, Any] = {
        "nominal": nominal_source,
        "nominal_config_hash": nominal_hash,
        "date": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "measurements": measurements,
        "n_poses": len(fit_errors["after"]["per_pose_m"]),
        "frame": frame,
        "identified": list(f.free),
        "held_at_nominal": [h.name for h in f.held],
        "fit_rms_before_m": _round(fit_errors["before"]["rms_m"]),
        "fit_rms_after_m": _round(fit_errors["after"]["rms_m"]),
        "fit_max_after_m": _round(fit_errors["after"]["max_m"]),
        "condition_number": _round(f.condition, 6),
    }
    if frame == "device":
        sec["device_frame"] = {k: [_round(v, 12) for v in vs] for k, vs in _device_frame(f.geometry).items()}
    v = cal.validation
    if v:
        sec["heldout"] = {"n_train": v["n_train"], "n_test": v["n_test"],
                          "rms_before_m": _round(v["before"]["rms_m"]), "max_before_m": _round(v["before"]["max_m"]),
                          "rms_after_m": _round(v["after"]["rms_m"]), "max_after_m": _round(v["after"]["max_m"])}
    return sec


def report_dict(config: Any, cal: Calibration, fit_errors: dict[str, Any], extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON report: parameters (nominal, identified, change, standard deviation), what was
    held and why, the singular values and condition number, and the residuals before/after."""
    f: FitResult = cal.fit
    params = {}
    for name in f.free:
        if name in DEVICE_PARAMS:
            continue
        nom, val = f.start.value(name), f.geometry.value(name)
        params[name] = {"nominal": nom, "identified": val, "change": val - nom, "std": f.std[name]}
    dev = None
    if any(n in f.free for n in DEVICE_PARAMS):
        dev = {**_device_frame(f.geometry), "std": {n: f.std[n] for n in DEVICE_PARAMS if n in f.std}}
    rep = {
        "robot": config.name, "nominal": str(config.source),
        "n_poses": len(fit_errors["after"]["per_pose_m"]),
        "orientation_measured": f.orientation,
        "parameters": params,
        "device_frame": dev,
        "held_at_nominal": [h.to_dict() for h in f.held],
        "singular_values": f.singular_values, "condition_number": f.condition,
        "sigma_m": f.sigma, "iterations": f.iterations, "cost_history": f.cost_history, "fit_wall_s": f.wall_s,
        "fit": fit_errors,
        "heldout": cal.validation or None,
        "note": ("residuals are |model - measurement| per pose (m): they include the device's noise, "
                 "about sqrt(3) x its per-axis sigma for a point"),
    }
    if extra:
        rep.update(extra)
    return rep


def write_report(path: str | Path, report: dict[str, Any]) -> None:
    write_atomic_text(path, json.dumps(report, indent=1) + "\n")


def plot_residuals(path: str | Path, before: dict[str, Any], after: dict[str, Any], title: str) -> Path:
    """PNG: per-pose tool-point error before and after calibration (mm), and their histograms."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    b = [v * 1e3 for v in before["per_pose_m"]]
    a = [v * 1e3 for v in after["per_pose_m"]]
    fig = Figure(figsize=(10, 4))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    idx = list(range(len(b)))
    ax1.semilogy(idx, b, "o", ms=3, label=f"nominal: RMS {before['rms_m'] * 1e3:.3f}, max {before['max_m'] * 1e3:.3f} mm")
    ax1.semilogy(idx, a, "o", ms=3, label=f"calibrated: RMS {after['rms_m'] * 1e3:.3f}, max {after['max_m'] * 1e3:.3f} mm")
    ax1.set_xlabel("pose")
    ax1.set_ylabel("|model - measured| (mm)")
    ax1.legend(fontsize=8)
    ax1.grid(True, which="both", alpha=0.3)
    import numpy as np

    bins = np.logspace(np.log10(max(min(a + b), 1e-4)), np.log10(max(a + b)), 30)
    ax2.hist(b, bins=bins, alpha=0.6, label="nominal")
    ax2.hist(a, bins=bins, alpha=0.6, label="calibrated")
    ax2.set_xscale("log")
    ax2.set_xlabel("error (mm)")
    ax2.set_ylabel("poses")
    ax2.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    return path

