"""DH calibration (dhlearn.calibrate, `dhlearn calibrate`): the identification Jacobian against
autograd and finite differences, recovery of a simulated built arm, identifiability, the
covariance, robust loss, orientation measurements, pose planning, bad input, the CLI workflow,
and the calibrated arm downstream (URDF, pytorch-kinematics, IK, env, export, deploy, MCU)."""

from __future__ import annotations

import json
import math
import select
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import dhlearn
from dhlearn.calibrate.device import SimulatedDevice, perturb_config
from dhlearn.calibrate.geometry import geometry_hash
from dhlearn.calibrate.identify import calibrate, fit, structural_parameters
from dhlearn.calibrate.io import MeasurementError, Measurements, read_measurements, write_measurements
from dhlearn.calibrate.model import Geometry, param_names
from dhlearn.calibrate.plan import plan_poses
from dhlearn.cli import main
from dhlearn.config import load_robot_config

CFG = load_robot_config("paper6r")
F64 = torch.float64
JAC_AUTOGRAD_TOL = 1e-12  # analytic vs autograd through fk_chain, float64 (same arithmetic, reordered)
JAC_FD_TOL = 1e-7  # analytic vs central differences (step 1e-6: truncation ~1e-12, rounding ~1e-10)
# the targets: 60 poses, 0.05 mm noise per axis, held-out model error vs the true arm
HELDOUT_RMS_TARGET_M = 0.06e-3
HELDOUT_MAX_TARGET_M = 0.2e-3
NOISE_M = 0.05e-3
PK_TOL = 1e-7  # m and rad: the calibrated URDF vs pytorch-kinematics (float64 parse)
IK_TOL = 1e-5  # m and rad


def _random_q(cfg, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(cfg.lower), np.asarray(cfg.upper)
    return lo + rng.random((n, cfg.n_joints)) * (hi - lo)


def _model_error_vs_truth(geom: Geometry, dev: SimulatedDevice, q: np.ndarray) -> np.ndarray:
    """|model prediction - noise-free true reading| per pose (m)."""
    p_true, _ = dev.exact(q)
    p_mod, _ = geom.predict(torch.as_tensor(q))
    return np.linalg.norm(p_mod.numpy() - p_true, axis=1)


@pytest.fixture(scope="module")
def simulated():
    """A built paper6r (seed 1), a device in its own frame, 60 measured poses, the fit."""
    true = perturb_config(CFG, seed=1)
    dev = SimulatedDevice(true, noise_m=NOISE_M, seed=3)
    meas = dev.measure(_random_q(CFG, 60, seed=10))
    return true, dev, meas, fit(CFG, meas)


# ----------------------------------------------------------------------------- the model


@pytest.mark.parametrize("robot", ["paper6r", "ur5"])  # modified and standard DH
def test_identification_jacobian_matches_autograd_and_finite_differences(robot):
    cfg = load_robot_config(robot)
    P = len(param_names(cfg.n_joints))
    g = Geometry.from_config(cfg).apply(0.05 * torch.randn(P, dtype=F64, generator=torch.Generator().manual_seed(0)))
    q = torch.as_tensor(_random_q(cfg, 9, seed=1))
    J = g.jacobian(q)  # (N, 6, P)
    p_meas, R_meas = g.predict(q)  # residual 0 here: its Jacobian is exactly the rotation rows

    def res(delta):
        return g.apply(delta).residuals(q, p_meas, R_meas)

    J_ad = torch.autograd.functional.jacobian(res, torch.zeros(P, dtype=F64))  # (N, 6, P)
    assert float((J - J_ad).abs().max()) < JAC_AUTOGRAD_TOL
    h = 1e-6
    eye = torch.eye(P, dtype=F64)
    J_fd = torch.stack([(res(h * eye[k]) - res(-h * eye[k])) / (2 * h) for k in range(P)], -1)
    assert float((J - J_fd).abs().max()) < JAC_FD_TOL


# ----------------------------------------------------------------------------- identification


def test_recovers_a_built_arm_within_the_target(simulated):
    true, dev, meas, f = simulated
    q_test = _random_q(CFG, 500, seed=20)  # held out: not measured
    before = _model_error_vs_truth(f.start, dev, q_test)
    after = _model_error_vs_truth(f.geometry, dev, q_test)
    assert np.sqrt(np.mean(before ** 2)) > 2e-3  # the built arm is millimetres off
    assert np.sqrt(np.mean(after ** 2)) <= HELDOUT_RMS_TARGET_M
    assert after.max() <= HELDOUT_MAX_TARGET_M
    # the fit's residual is the noise: sigma per coordinate within 25 % of the device's
    assert abs(f.sigma / NOISE_M - 1) < 0.25
    # the device frame is found (2 m away, turned by a random rotation), up to the first joint's
    # held errors it absorbs (alpha1, a1, d1, theta_offset1: 2 mm, 0.5 deg each at most)
    lever = float(torch.linalg.vector_norm(dev.dev_t))
    assert float(torch.linalg.vector_norm(f.geometry.dev_t - dev.dev_t)) < 4 * 2e-3 + lever * 2 * math.radians(0.5)
    assert float(torch.linalg.matrix_norm(f.geometry.dev_R - dev.dev_R)) < 3 * math.radians(0.5)


def test_identifiability_names_held_parameters_and_partners(simulated):
    _, _, _, f = simulated
    held = {h.name: h for h in f.held}
    # point measurements do not see the tool's orientation
    assert {"tool_rx", "tool_ry", "tool_rz"} <= set(held)
    # the first joint's row only moves the points as the device frame does
    for k in ("alpha1", "a1", "theta_offset1", "d1"):
        assert k in held and all(p.startswith("dev_") for p, _ in held[k].partners), held[k]
    # d6 moves the tool point along z6, exactly as tool_z does; z2 || z3: d3 as d2
    assert held["d6"].partners[0][0] == "tool_z" and abs(held["d6"].partners[0][1] - 1) < 1e-9
    assert held["d3"].partners[0][0] == "d2"
    # the tool point is the wrist centre: the last wrist angles do not move it at all
    assert "theta_offset6" in held and not held["theta_offset6"].partners
    assert set(f.free) | set(held) == set(param_names(6)) and not set(f.free) & set(held)
    assert f.free == structural_parameters(CFG)
    assert 1 <= f.condition < 1e3 and len(f.singular_values) == len(f.free)
    # with the device in the base frame, the first joint's offsets are identifiable
    base = structural_parameters(CFG, frame="base")
    assert {"theta_offset1", "d1"} <= set(base) and not any(k.startswith("dev_") for k in base)


def test_covariance_matches_the_errors():
    """A true arm differing only in identifiable parameters: each estimate is within a few of
    its standard deviations of the truth, and the spread of the z-scores is about 1."""
    free = structural_parameters(CFG)
    names = param_names(6)
    delta = torch.zeros(len(names), dtype=F64)
    gen = torch.Generator().manual_seed(4)
    for k in free:
        if not k.startswith("dev_"):
            delta[names.index(k)] = 1e-3 * torch.randn(1, generator=gen, dtype=F64)
    g_true = Geometry.from_config(CFG).apply(delta)
    q = _random_q(CFG, 200, seed=5)
    noise = 0.1e-3
    p = g_true.predict(torch.as_tensor(q))[0] + noise * torch.randn((200, 3), generator=gen, dtype=F64)
    f = fit(CFG, Measurements(q, p.numpy(), None, np.arange(200), "<test>"), frame="base")
    z = np.array([(f.geometry.value(k) - g_true.value(k)) / f.std[k] for k in f.free])
    assert np.abs(z).max() < 4.5, dict(zip(f.free, z.round(2)))
    assert 0.5 < np.sqrt(np.mean(z ** 2)) < 1.6
    assert abs(f.sigma / noise - 1) < 0.15


def test_robust_loss_discounts_outliers(simulated):
    true, dev, meas, _ = simulated
    p = meas.p.copy()
    p[::12] += 5e-3  # 5 poses with a 5 mm blunder each (a lost tracker lock)
    bad = Measurements(meas.q, p, None, meas.rows, meas.source)
    q_test = _random_q(CFG, 300, seed=21)
    rms = lambda g: float(np.sqrt(np.mean(_model_error_vs_truth(g, dev, q_test) ** 2)))  # noqa: E731
    plain = rms(fit(CFG, bad).geometry)
    robust = rms(fit(CFG, bad, loss="soft_l1", loss_scale=0.2e-3).geometry)
    assert plain > 0.3e-3 and robust < 0.1e-3, (plain, robust)


def test_orientation_measurements_identify_the_tool_orientation():
    cfg = dataclass_replace_tool_rpy(CFG, (0.0, 0.0, 0.0))
    true = perturb_config(cfg, seed=2)
    true = dataclass_replace_tool_rpy(true, (0.01, -0.02, 0.015))
    dev = SimulatedDevice(true, noise_m=NOISE_M, noise_rad=1e-4, seed=5)
    f = fit(cfg, dev.measure(_random_q(cfg, 60, seed=6), orientation=True))
    assert {"tool_rx", "tool_ry", "tool_rz", "alpha6", "theta_offset5"} <= set(f.free)
    # turning about z6 is what turning the tool about its z does
    assert [h.partners[0][0] for h in f.held if h.name == "theta_offset6"] == ["tool_rz"]
    # the tool's orientation is predicted on held-out poses (theta_offset6's error is in tool_rz)
    from dhlearn.kinematics import rotation_angle

    q = _random_q(cfg, 200, seed=7)
    _, R_true = dev.exact(q)
    _, R_mod = f.geometry.predict(torch.as_tensor(q))
    assert float(rotation_angle(R_mod.transpose(-1, -2) @ torch.as_tensor(R_true)).max()) < 3 * dev.noise_rad
    assert float(np.sqrt(np.mean(_model_error_vs_truth(f.geometry, dev, q) ** 2))) < HELDOUT_RMS_TARGET_M


def dataclass_replace_tool_rpy(cfg, rpy):
    import dataclasses

    return dataclasses.replace(cfg, tool=dataclasses.replace(cfg.tool, rpy=tuple(rpy)))


def test_validation_reports_held_out_residuals(simulated):
    _, _, meas, _ = simulated
    cal = calibrate(CFG, meas, holdout=0.25, seed=1)
    v = cal.validation
    assert v["n_test"] == 15 and v["n_train"] == 45 and len(v["after"]["per_pose_m"]) == 15
    assert set(v["after"]["rows"]).isdisjoint(v["train_after"]["rows"])
    # measured residuals include the noise: |noise| ~ sqrt(3) sigma
    assert v["before"]["rms_m"] > 2e-3 and v["after"]["rms_m"] < 2.5 * NOISE_M
    assert v["after"]["max_m"] >= v["after"]["rms_m"]


def test_plan_is_in_limits_and_more_observable_than_random():
    pl = plan_poses(CFG, 25, candidates=300, seed=0)
    q = pl.q.numpy()
    assert q.shape == (25, 6) and len({tuple(r) for r in q}) == 25
    assert (q >= np.asarray(CFG.lower)).all() and (q <= np.asarray(CFG.upper)).all()
    assert pl.o1 > pl.o1_random
    assert pl.free == structural_parameters(CFG)


# ----------------------------------------------------------------------------- bad input


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _good_rows(n: int = 40) -> tuple[list[str], np.ndarray, np.ndarray]:
    q = _random_q(CFG, n, seed=3)
    p = Geometry.from_config(CFG).predict(torch.as_tensor(q))[0].numpy()
    return ["q1", "q2", "q3", "q4", "q5", "q6", "x", "y", "z"], q, p


def _csv(header, q, p) -> str:
    return ",".join(header) + "\n" + "".join(",".join(repr(float(v)) for v in np.r_[a, b]) + "\n" for a, b in zip(q, p))


@pytest.mark.parametrize("case, row, column", [
    ("nan", 5, "column 8 (y)"),
    ("text", 7, "column 2 (q2)"),
    ("short_row", 4, None),
    ("limits", 6, "column 5 (q5)"),
    ("seven_joints", 1, None),
    ("unknown_column", 1, "column 10 (w)"),
])
def test_bad_measurement_file_one_line_error_nothing_written(tmp_path, capsys, case, row, column):
    header, q, p = _good_rows()
    text = _csv(header, q, p)
    lines = text.splitlines()
    if case == "nan":
        cells = lines[4].split(",")
        cells[7] = "nan"
        lines[4] = ",".join(cells)
    elif case == "text":
        cells = lines[6].split(",")
        cells[1] = "12;5"  # a decimal comma written with the wrong separator
        lines[6] = ",".join(cells)
    elif case == "short_row":
        lines[3] = ",".join(lines[3].split(",")[:-1])
    elif case == "limits":
        cells = lines[5].split(",")
        cells[4] = "2.5"  # j5 stops at 2.094 rad
        lines[5] = ",".join(cells)
    elif case == "seven_joints":
        lines = ["q1,q2,q3,q4,q5,q6,q7,x,y,z"] + [ln + ",0.0" for ln in lines[1:]]
    elif case == "unknown_column":
        lines = [lines[0] + ",w"] + [ln + ",1.0" for ln in lines[1:]]
    src = _write(tmp_path / "m.csv", "\n".join(lines) + "\n")
    out = tmp_path / "out.yaml"
    assert main(["calibrate", str(src), "--robot", "paper6r", "-o", str(out), "--report", str(tmp_path / "r.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert f"{src}: row {row}" in err and (column is None or column in err), err
    if case == "seven_joints":
        assert "7-joint" in err and "6 joints" in err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.csv"]


def test_too_few_poses_refused(tmp_path, capsys):
    header, q, p = _good_rows(8)  # 24 values for 20 parameters would fit, 6 poses would not
    src = _write(tmp_path / "m.csv", _csv(header, q[:6], p[:6]))
    assert main(["calibrate", str(src), "-o", str(tmp_path / "out.yaml")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{src}: 6 poses" in err and "20 identifiable parameters" in err, err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["m.csv"]
    with pytest.raises(MeasurementError):
        read_measurements(_write(tmp_path / "empty.csv", "q1,q2,q3,q4,q5,q6,x,y,z\n"), CFG)


# ----------------------------------------------------------------------------- the workflow


@pytest.fixture(scope="module")
def workflow(tmp_path_factory):
    """simulate -> plan -> measure -> calibrate through the CLI; returns the folder."""
    d = tmp_path_factory.mktemp("cal")
    assert main(["calibrate", "simulate", "-o", str(d / "true.yaml"), "--seed", "1"]) == 0
    assert main(["calibrate", "plan", "60", "-o", str(d / "poses.csv"), "--candidates", "500"]) == 0
    assert main(["calibrate", "measure", str(d / "poses.csv"), "--true-robot", str(d / "true.yaml"),
                 "-o", str(d / "m.csv"), "--device-noise", "0.05e-3"]) == 0
    assert main(["calibrate", str(d / "m.csv"), "--robot", "paper6r", "-o", str(d / "cal.yaml"),
                 "--report", str(d / "report.json")]) == 0
    return d


def test_cli_workflow_writes_config_report_and_png(workflow):
    d = workflow
    cal = load_robot_config(d / "cal.yaml")
    assert cal.lower == CFG.lower and cal.upper == CFG.upper and cal.velocity == CFG.velocity and cal.home == CFG.home
    assert cal.joints != CFG.joints and geometry_hash(cal) != geometry_hash(CFG)
    assert cal.limits_hash() == CFG.limits_hash()  # the MCU handshake still accepts it
    sec = cal.calibration
    assert sec["nominal"].endswith("paper6r.yaml") and sec["nominal_config_hash"] == CFG.config_hash()
    assert sec["n_poses"] == 60 and sec["heldout"]["rms_after_m"] < sec["heldout"]["rms_before_m"] / 20
    rep = json.loads((d / "report.json").read_text())
    assert set(rep["parameters"]) == {k for k in sec["identified"] if not k.startswith("dev_")}
    assert all(v["std"] > 0 for v in rep["parameters"].values())
    assert rep["heldout"]["n_test"] == 15 and len(rep["heldout"]["after"]["per_pose_m"]) == 15
    assert (d / "cal_residuals.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the truth is recovered: the calibrated arm predicts the true arm's points (device frame removed)
    true = load_robot_config(d / "true.yaml")
    q = torch.as_tensor(_random_q(CFG, 300, seed=30))
    # base frames differ by the first joint's held parameters (a rigid motion): compare after
    # registering the two point sets, which is what a base-frame goal means on the built arm
    from dhlearn.calibrate.model import rigid_fit

    a, b = dhlearn.Robot(cal).fk(q)[:, :3, 3], dhlearn.Robot(true).fk(q)[:, :3, 3]
    R, t = rigid_fit(a, b)
    assert float((a @ R.T + t - b).norm(dim=-1).max()) < HELDOUT_MAX_TARGET_M
    assert float((a - b).norm(dim=-1).max()) > 10 * HELDOUT_MAX_TARGET_M  # without registering: the base frames differ


def _pk_chain_float64(urdf: str, tip: str):
    """pytorch-kinematics' chain, parsed in float64: its URDF reader rounds each origin to
    float32 (pytorch_kinematics/urdf.py, _convert_transform; ~6e-8 rad per twist), which would
    measure pk's rounding, not the calibrated geometry."""
    import pytorch_kinematics as pk
    import pytorch_kinematics.transforms as tf
    import pytorch_kinematics.urdf as pku

    def convert(origin):
        if origin is None:
            return tf.Transform3d(dtype=F64)
        rot = tf.quaternion_from_euler(torch.tensor(origin.rpy, dtype=F64), "sxyz")
        return tf.Transform3d(rot=rot, pos=torch.tensor(origin.xyz, dtype=F64), dtype=F64)

    base = pku.chain.Chain

    class Chain64(base):  # type: ignore[misc, valid-type]
        def __init__(self, root, dtype=F64, device="cpu"):
            super().__init__(root, dtype=dtype, device=device)

    saved = pku._convert_transform
    pku._convert_transform, pku.chain.Chain = convert, Chain64
    try:
        return pk.build_serial_chain_from_urdf(urdf.encode(), tip).to(dtype=F64)
    finally:
        pku._convert_transform, pku.chain.Chain = saved, base


def test_calibrated_urdf_checks_and_matches_pytorch_kinematics(workflow, tmp_path):
    from dhlearn.kinematics import rotation_angle

    robot = dhlearn.load_robot(workflow / "cal.yaml")
    urdf = robot.to_urdf()
    p = tmp_path / "cal.urdf"
    p.write_text(urdf)
    exe = shutil.which("check_urdf")
    assert exe, "check_urdf missing: scripts/setup.sh installs Debian's liburdfdom-tools"
    out = subprocess.run([exe, str(p)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    tip = [ln.split('"')[1] for ln in urdf.splitlines() if "<link name=" in ln][-1]
    chain = _pk_chain_float64(urdf, tip)
    q = robot.random_q(2000, torch.Generator().manual_seed(9))
    T, T_pk = robot.fk(q), chain.forward_kinematics(q).get_matrix()
    assert float((T[:, :3, 3] - T_pk[:, :3, 3]).norm(dim=-1).max()) < PK_TOL
    assert float(rotation_angle(T[:, :3, :3].transpose(-1, -2) @ T_pk[:, :3, :3]).max()) < PK_TOL


def test_ik_and_env_work_on_the_calibrated_arm(workflow):
    robot = dhlearn.load_robot(workflow / "cal.yaml")
    q = robot.random_q(400, torch.Generator().manual_seed(11))
    res = robot.ik(robot.fk(q), pos_tol=IK_TOL, rot_tol=IK_TOL)
    assert float(res.converged.double().mean()) >= 0.999
    assert bool(robot.within_limits(res.q).all())
    # the nominal closed form seeds LM: the calibrated arm has no exact one
    from dhlearn.calibrate.ik import seeded_ik
    from dhlearn.ik.analytic import analytic_ik

    with pytest.raises(ValueError):
        analytic_ik(robot, robot.fk(q))
    res = seeded_ik(robot, robot.fk(q).reshape(20, 20, 4, 4), pos_tol=IK_TOL, rot_tol=IK_TOL)
    assert res.q.shape == (20, 20, 6) and float(res.converged.double().mean()) >= 0.999
    err = (robot.fk(res.q.reshape(-1, 6))[:, :3, 3] - robot.fk(q)[:, :3, 3]).norm(dim=-1)
    assert float(err.max()) <= 1.01 * IK_TOL
    from envs.reach import ReachEnv

    env = ReachEnv(robot)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert np.isfinite(obs).all() and np.isfinite(reward)
    env.close()


def test_export_carries_geometry_hash_and_deploy_checks_it(workflow, tmp_path, capsys):
    from policy_helpers import make_resolved_rate_run

    from dhlearn.policy.export import export_policy
    from dhlearn.policy.metadata import load_metadata

    run = make_resolved_rate_run(tmp_path / "rr")
    onnx_path = export_policy(run, run / "export", check_states=10)[0]
    meta = load_metadata(onnx_path)
    assert meta.geometry_hash == geometry_hash(CFG)
    cal = str(workflow / "cal.yaml")
    args = ["deploy", str(onnx_path), "--port", str(tmp_path / "absent"), "--goal", "0.3", "0.1", "-0.2"]
    # strict: refused on the geometry, before any port is opened
    assert main(args + ["--robot", cal, "--strict"]) == 2
    err = capsys.readouterr().err
    assert "refused" in err and "geometry" in err and "absent" not in err
    # not strict: a warning, then deploy goes on (and here fails on the missing port)
    assert main(args + ["--robot", cal]) == 2
    err = capsys.readouterr().err
    assert "warning" in err and "geometry" in err and "absent" in err
    # the nominal config matches: no warning
    main(args + ["--robot", "paper6r", "--strict"])
    assert "warning" not in capsys.readouterr().err


def test_measure_over_the_mcu_protocol(tmp_path):
    """Poses driven with the protocol client on `dhlearn mcu-sim`; the simulated device reads the
    true arm at the joint angles the MCU reports."""
    true = perturb_config(CFG, seed=1)
    from dhlearn.calibrate.output import write_robot_yaml

    write_robot_yaml(tmp_path / "true.yaml", true)
    home = np.asarray(CFG.home)
    poses = home + 0.1 * np.array([[1, -1, 1, 1, -1, 1], [-1, 1, 1, -1, 1, 1], [1, 1, -1, 1, 1, -1.0]])
    from dhlearn.calibrate.io import write_poses

    write_poses(tmp_path / "poses.csv", poses)
    p = subprocess.Popen([sys.executable, "-m", "dhlearn.cli", "mcu-sim", "--quiet"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        r, _, _ = select.select([p.stdout], [], [], 30)
        assert r, "mcu-sim printed no port"
        port = p.stdout.readline().strip()
        assert main(["calibrate", "measure", str(tmp_path / "poses.csv"), "--port", port, "--true-robot",
                     str(tmp_path / "true.yaml"), "--device-noise", "0", "-o", str(tmp_path / "m.csv")]) == 0
    finally:
        p.terminate()
        p.wait(10)
    m = read_measurements(tmp_path / "m.csv", CFG)
    assert np.abs(m.q - poses).max() < 1e-4  # float32 on the wire, arrival tolerance 1e-4 rad
    dev = SimulatedDevice(true, noise_m=0.0, seed=0)
    assert np.abs(m.p - dev.exact(m.q)[0]).max() < 1e-12


def test_writers_round_trip(tmp_path):
    q = _random_q(CFG, 5, seed=1)
    p = np.arange(15.0).reshape(5, 3)
    write_measurements(tmp_path / "m.csv", q, p, comment="a comment")
    m = read_measurements(tmp_path / "m.csv", CFG)
    assert np.array_equal(m.q, q) and np.array_equal(m.p, p) and list(m.rows) == [3, 4, 5, 6, 7]
    from dhlearn.calibrate.output import robot_yaml_text

    back = dhlearn.config.RobotConfig.from_dict(yaml.safe_load(robot_yaml_text(CFG)))
    assert back.joints == CFG.joints and back.tool == CFG.tool and back.config_hash() == CFG.config_hash()


def test_demo_calibration_step(tmp_path):
    from dhlearn.demo import DemoConfig, run_demo

    lines: list[str] = []
    assert run_demo(DemoConfig(out=tmp_path, steps=["calibrate"]), echo=lines.append)
    d = tmp_path / "calibration"
    for name in ("calibrated.yaml", "report.json", "calibrated_residuals.png", "before_after.png", "true.yaml",
                 "measurements.csv", "poses.csv"):
        assert (d / name).stat().st_size > 0, name
    text = "\n".join(lines)
    assert "PASS  calibrate" in text and "reach within 1 mm" in text


def test_plan_and_measure_refuse_bad_requests(tmp_path, capsys):
    # too few poses for the identifiable parameters
    assert main(["calibrate", "plan", "5", "-o", str(tmp_path / "poses.csv")]) == 2
    assert "N = 5 poses give 15 values for 20 identifiable parameters" in capsys.readouterr().err
    # a "true arm" with other limits than the MCU's config
    import dataclasses

    from dhlearn.calibrate.io import write_poses
    from dhlearn.calibrate.output import write_robot_yaml

    j0 = dataclasses.replace(CFG.joints[0], upper=CFG.joints[0].upper - 0.1)
    write_robot_yaml(tmp_path / "other.yaml", dataclasses.replace(CFG, joints=(j0,) + CFG.joints[1:]))
    write_poses(tmp_path / "poses.csv", np.asarray([CFG.home]))
    assert main(["calibrate", "measure", str(tmp_path / "poses.csv"), "--true-robot", str(tmp_path / "other.yaml"),
                 "-o", str(tmp_path / "m.csv")]) == 2
    assert "must have paper6r's joints and limits" in capsys.readouterr().err
    # an output folder that does not exist: refused before any work
    assert main(["calibrate", "plan", "30", "-o", str(tmp_path / "no" / "poses.csv")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert sorted(x.name for x in tmp_path.iterdir()) == ["other.yaml", "poses.csv"]
