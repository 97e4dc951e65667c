"""``dhlearn calibrate``: identify an arm's DH table from measured tool positions (docs/calibration.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

NAME = "calibrate"
HELP = "identify the DH table, tool point and device frame from measured tool positions; plan and measure poses"
DESCRIPTION = """\
Calibrate the arm's geometry from tool positions measured by an external device (laser tracker,
camera and marker). The workflow (docs/calibration.md):

  dhlearn calibrate plan N --robot ROBOT -o poses.csv
        N in-limit poses chosen for observability (D-optimal over the identification Jacobian)
  dhlearn calibrate measure poses.csv --port PORT --true-robot TRUE.yaml -o measurements.csv
        drive the arm over the MCU protocol to each pose, read the joints, read the (simulated)
        device; without --port the simulated arm is read directly
  dhlearn calibrate MEASUREMENTS.csv --robot ROBOT -o OUT.yaml [--report REPORT.json] [--frame base]
        identify alpha, a, d, theta_offset of every joint, the tool point and (unless --frame base)
        the device-to-base transform; write a full robot config OUT.yaml with a calibration record,
        a residual PNG and optionally a JSON report
  dhlearn calibrate simulate --robot ROBOT -o TRUE.yaml
        a simulated built arm: the nominal one with DH errors (+-2 mm, +-0.5 deg) and a 1 mm tool error

MEASUREMENTS.csv: a header, then one row per pose: q1..qn (rad, as read from the MCU), x,y,z (m,
the tool point in the device's frame), optionally qx,qy,qz,qw (the tool's orientation).

Each form has its own --help, e.g. `dhlearn calibrate plan --help`, `dhlearn calibrate fit --help`
(`fit` may be omitted before the measurement file). exit codes: 0 done, 1 failed, 2 bad input
(nothing written).
"""

FORMS = ("plan", "measure", "simulate", "fit")
_FORM_HELP = {
    "fit": "Identify the DH table, tool point and device frame from a measurement CSV; write the calibrated "
           "robot YAML, a residual PNG and optionally a JSON report (docs/calibration.md).",
    "plan": "Propose N in-limit poses chosen for observability (D-optimal over the identification Jacobian).",
    "measure": "Drive each pose over the MCU protocol (--port) and read the simulated device measuring the true arm.",
    "simulate": "Write a simulated built arm: the nominal one with random DH and tool errors, limits unchanged.",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("form", metavar="MEASUREMENTS.csv | plan | measure | simulate",
                   help="a measurement file to calibrate from, or one of the other forms")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="that form's arguments (see its --help)")


def _parser(form: str) -> argparse.ArgumentParser:
    from dhlearn.calibrate.device import DEFAULT_NOISE_M
    from dhlearn.calibrate.identify import DEFAULT_LOSS_SCALE, DEFAULT_ROT_WEIGHT, LOSSES

    p = argparse.ArgumentParser(prog=f"dhlearn calibrate {form}" if form != "fit" else "dhlearn calibrate [fit]",
                                description=_FORM_HELP[form])
    p.add_argument("--robot", default="paper6r", help="nominal robot: name or YAML path (default: paper6r)")
    if form == "fit":
        p.add_argument("measurements", help="measurement CSV (q1..qn, x, y, z[, qx, qy, qz, qw])")
        p.add_argument("-o", "--output", required=True, type=Path, help="calibrated robot YAML to write")
        p.add_argument("--report", type=Path, default=None, help="JSON report to write (parameters, std, identifiability, residuals)")
        p.add_argument("--png", type=Path, default=None,
                       help="residual PNG before/after (default: OUTPUT with suffix _residuals.png)")
        p.add_argument("--frame", choices=("device", "base"), default="device",
                       help="device: the device's frame is unknown and estimated (default); base: it reports in the base frame")
        p.add_argument("--holdout", type=float, default=0.25,
                       help="fraction of poses held out for validation (default 0.25; 0: none)")
        p.add_argument("--seed", type=int, default=0, help="seed of the held-out split (default 0)")
        p.add_argument("--loss", choices=LOSSES, default="linear", help="per-pose loss (default linear; huber, soft_l1: robust)")
        p.add_argument("--loss-scale", type=float, default=DEFAULT_LOSS_SCALE, metavar="M",
                       help=f"robust loss scale (m, default {DEFAULT_LOSS_SCALE:g})")
        p.add_argument("--rot-weight", type=float, default=DEFAULT_ROT_WEIGHT, metavar="M_PER_RAD",
                       help=f"weight of orientation residuals (m/rad, default {DEFAULT_ROT_WEIGHT:g})")
    elif form == "plan":
        p.add_argument("n", type=int, help="number of poses")
        p.add_argument("-o", "--output", required=True, type=Path, help="pose CSV to write (q1..qn, rad)")
        p.add_argument("--frame", choices=("device", "base"), default="device", help="as for the fit (default device)")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--candidates", type=int, default=2000, help="random in-limit candidates (default 2000)")
        p.add_argument("--margin", type=float, default=0.05, help="fraction of each joint range avoided at the limits (default 0.05)")
    elif form == "measure":
        p.add_argument("poses", help="pose CSV (q1..qn, rad), e.g. from `dhlearn calibrate plan`")
        p.add_argument("-o", "--output", required=True, type=Path, help="measurement CSV to write")
        p.add_argument("--port", default=None, help="MCU port (pty path, device or socket://host:port); "
                                                     "without it the simulated true arm is read directly")
        p.add_argument("--true-robot", required=True,
                       help="the simulated arm as built (YAML, e.g. from `dhlearn calibrate simulate`): the device measures it")
        p.add_argument("--device-noise", type=float, default=DEFAULT_NOISE_M, metavar="M",
                       help=f"device noise per axis (m, default {DEFAULT_NOISE_M:g})")
        p.add_argument("--device-seed", type=int, default=0, help="sets the device's frame and noise stream (default 0)")
        p.add_argument("--orientation", action="store_true", help="the device also measures the tool orientation")
        p.add_argument("--device-noise-rad", type=float, default=1e-4, help="orientation noise (rad, default 1e-4)")
        p.add_argument("--timeout", type=float, default=1.0, help="MCU link timeout (s, default 1)")
    elif form == "simulate":
        p.add_argument("-o", "--output", required=True, type=Path, help="true-arm YAML to write")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--length-err", type=float, default=2e-3, metavar="M", help="+- error of a and d (m, default 0.002)")
        p.add_argument("--angle-err-deg", type=float, default=0.5, help="+- error of alpha and theta_offset (deg, default 0.5)")
        p.add_argument("--tool-err", type=float, default=1e-3, metavar="M", help="tool point error (m, default 0.001)")
    return p


def _check_out(path: Path) -> None:
    """Refuse before any work when an output's folder is missing (nothing is written then)."""
    if not path.parent.is_dir():
        raise _BadInput(f"{path}: folder {path.parent} does not exist")


class _BadInput(Exception):
    pass


def run(args: argparse.Namespace) -> int:
    form, rest = args.form, list(args.rest)
    if form not in FORMS:
        form, rest = "fit", [form] + rest
    ns = _parser(form).parse_args(rest)
    from dhlearn.calibrate.io import MeasurementError

    try:
        return {"fit": _fit, "plan": _plan, "measure": _measure, "simulate": _simulate}[form](ns)
    except (MeasurementError, _BadInput) as e:
        print(f"dhlearn calibrate: {e}", file=sys.stderr)
        return 2


def _fit(a: argparse.Namespace) -> int:
    from dhlearn.calibrate.identify import calibrate, pose_errors
    from dhlearn.calibrate.io import read_measurements
    from dhlearn.calibrate.output import (calibrated_config, calibration_section, plot_residuals, report_dict,
                                          robot_yaml_text, write_atomic_text, write_report)
    from dhlearn.config import RobotConfig, load_robot_config

    cfg = load_robot_config(a.robot)
    png = a.png or a.output.with_name(a.output.stem + "_residuals.png")
    for p in (a.output, a.report, png):
        if p is not None:
            _check_out(p)
    meas = read_measurements(a.measurements, cfg)
    if not 0 <= a.holdout < 1:
        raise _BadInput(f"--holdout must be in [0, 1), got {a.holdout}")
    cal = calibrate(cfg, meas, holdout=a.holdout, seed=a.seed, frame=a.frame, loss=a.loss,
                    loss_scale=a.loss_scale, rot_weight=a.rot_weight)
    f = cal.fit
    errs = {"before": pose_errors(f.start, meas), "after": pose_errors(f.geometry, meas)}
    new = calibrated_config(cfg, f.geometry, keep_tool_rpy=not f.orientation)
    section = calibration_section(str(cfg.source), cfg.config_hash(), cal, str(a.measurements), a.frame, errs)
    text = robot_yaml_text(new, section, header=f"{cfg.name} calibrated by `dhlearn calibrate` from {a.measurements}; "
                                                f"nominal: {cfg.source}")
    import yaml

    RobotConfig.from_dict(yaml.safe_load(text), str(a.output))  # what is written must load
    v = cal.validation
    shown = (v["before"], v["after"], "held-out") if v else (errs["before"], errs["after"], "fitted")
    write_atomic_text(a.output, text)
    plot_residuals(png, shown[0], shown[1], f"{cfg.name}: tool-point error per {shown[2]} pose ({a.measurements})")
    if a.report is not None:
        write_report(a.report, report_dict(cfg, cal, errs, {"measurements": str(a.measurements), "output": str(a.output),
                                                              "png": str(png)}))
    mm = 1e3
    print(f"calibrated {cfg.name} from {meas.n_poses} poses in {f.wall_s:.2f} s ({f.iterations} iterations): "
          f"{len(f.free)} parameters identified, {len(f.held)} held at nominal, condition number {f.condition:.3g}")
    if v:
        print(f"held-out ({v['n_test']} poses): RMS {v['before']['rms_m'] * mm:.4f} -> {v['after']['rms_m'] * mm:.4f} mm, "
              f"max {v['before']['max_m'] * mm:.4f} -> {v['after']['max_m'] * mm:.4f} mm")
    print(f"all poses (fit):   RMS {errs['before']['rms_m'] * mm:.4f} -> {errs['after']['rms_m'] * mm:.4f} mm, "
          f"max {errs['before']['max_m'] * mm:.4f} -> {errs['after']['max_m'] * mm:.4f} mm")
    print(f"wrote {a.output}, {png}" + (f", {a.report}" if a.report else ""))
    return 0


def _plan(a: argparse.Namespace) -> int:
    from dhlearn.calibrate.identify import structural_parameters
    from dhlearn.calibrate.io import write_poses
    from dhlearn.calibrate.plan import plan_poses
    from dhlearn.config import load_robot_config

    cfg = load_robot_config(a.robot)
    _check_out(a.output)
    n_par = len(structural_parameters(cfg, frame=a.frame))
    if a.n * 3 <= n_par:
        raise _BadInput(f"N = {a.n} poses give {3 * a.n} values for {n_par} identifiable parameters: ask for at least {n_par // 3 + 1}")
    if not 0 <= a.margin < 0.5:
        raise _BadInput(f"--margin must be in [0, 0.5), got {a.margin}")
    pl = plan_poses(cfg, a.n, frame=a.frame, seed=a.seed, candidates=a.candidates, margin=a.margin)
    write_poses(a.output, pl.q.numpy(), comment=f"{a.n} calibration poses for {cfg.name} (D-optimal, seed {a.seed}); "
                                               f"observability O1 {pl.o1:.4g} (random poses {pl.o1_random:.4g})")
    print(f"wrote {a.n} poses to {a.output}: {len(pl.free)} identifiable parameters, observability index O1 "
          f"{pl.o1:.4g} (random in-limit poses: {pl.o1_random:.4g}), log det {pl.logdet:.4g}")
    return 0


def _measure(a: argparse.Namespace) -> int:
    from dhlearn.calibrate.device import SimulatedDevice
    from dhlearn.calibrate.io import read_poses, write_measurements
    from dhlearn.config import load_robot_config

    cfg = load_robot_config(a.robot)
    true = load_robot_config(a.true_robot)
    if true.n_joints != cfg.n_joints or true.lower != cfg.lower or true.upper != cfg.upper:
        raise _BadInput(f"{a.true_robot}: the true arm must have {cfg.name}'s joints and limits")
    _check_out(a.output)
    poses = read_poses(a.poses, cfg)
    dev = SimulatedDevice(true, noise_m=a.device_noise, noise_rad=a.device_noise_rad, seed=a.device_seed)
    if a.port is None:
        m = dev.measure(poses.q, orientation=a.orientation)
    else:
        from dhlearn.calibrate.measure import MeasureError, measure_over_mcu
        from dhlearn.protocol.client import McuClient, McuError

        try:
            with McuClient(a.port, timeout=a.timeout) as mcu:
                m = measure_over_mcu(mcu, cfg, poses.q, dev, orientation=a.orientation)
        except (McuError, MeasureError) as e:
            print(f"dhlearn calibrate measure: {e}; nothing written", file=sys.stderr)
            return 1
    write_measurements(a.output, m.q, m.p, m.quat,
                       comment=f"simulated device (seed {a.device_seed}, noise {a.device_noise:g} m per axis) "
                               f"measuring {a.true_robot}" + (f" over {a.port}" if a.port else ""))
    print(f"wrote {m.n_poses} measurements to {a.output}")
    return 0


def _simulate(a: argparse.Namespace) -> int:
    import math

    from dhlearn.calibrate.device import perturb_config
    from dhlearn.calibrate.output import write_robot_yaml
    from dhlearn.config import load_robot_config

    cfg = load_robot_config(a.robot)
    _check_out(a.output)
    true = perturb_config(cfg, seed=a.seed, length_m=a.length_err, angle_rad=math.radians(a.angle_err_deg),
                          tool_m=a.tool_err)
    write_robot_yaml(a.output, true, header=f"simulated built {cfg.name} (seed {a.seed}): DH errors +-{a.length_err:g} m, "
                                            f"+-{a.angle_err_deg:g} deg, tool error {a.tool_err:g} m; limits as {cfg.source}")
    print(f"wrote the simulated true arm to {a.output}")
    return 0
