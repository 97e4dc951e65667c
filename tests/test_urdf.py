"""The generated URDF: checked in, accepted by check_urdf, and equal in FK to dhlearn when
parsed by pytorch-kinematics (an independent implementation)."""

import shutil
import subprocess
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

import dhlearn
from dhlearn.convention import DHConvention
from dhlearn.kinematics import rotation_angle
from dhlearn.urdf import TOOL_LINK, robot_to_urdf
from test_kinematics import N_RANDOM, _random_arm, edge_cases

# pytorch-kinematics parses URDF origins in float32, which limits float64 agreement to ~1e-8
PK_TOL_F64 = 1e-7  # m and rad
PK_TOL_F32 = 1e-5  # m and rad
# arbitrary twists and offsets: each of 7+ joint origins carries float32-rounded rpy (~6e-8 rad
# each), which accumulates along the chain; the paper's +-90 deg twists round exactly
PK_TOL_F64_ARBITRARY = 1e-6  # m and rad


def _pk_chain(urdf: str, dtype):
    import pytorch_kinematics as pk

    return pk.build_serial_chain_from_urdf(urdf.encode(), TOOL_LINK).to(dtype=dtype)


def _errors(T_a, T_b):
    pos = (T_a[..., :3, 3] - T_b[..., :3, 3]).norm(dim=-1)
    rot = rotation_angle(T_a[..., :3, :3].transpose(-1, -2) @ T_b[..., :3, :3])
    return pos.max().item(), rot.max().item()


def test_checked_in_urdf_is_generator_output(root):
    cfg = dhlearn.load_robot_config("paper6r")
    assert (root / "configs/robots/paper6r.urdf").read_text() == robot_to_urdf(cfg), "run: dhlearn urdf -o configs/robots/paper6r.urdf"


def test_check_urdf_accepts_file(root, tmp_path):
    exe = shutil.which("check_urdf")
    assert exe, "check_urdf missing: scripts/setup.sh installs Debian's liburdfdom-tools"
    out = subprocess.run([exe, str(root / "configs/robots/paper6r.urdf")], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "Successfully Parsed XML" in out.stdout
    # the standard-DH writer too (flange joint)
    p = tmp_path / "std.urdf"
    p.write_text(robot_to_urdf(_random_arm(DHConvention.STANDARD, seed=11)))
    out = subprocess.run([exe, str(p)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_urdf_limits_come_from_config():
    cfg = dhlearn.load_robot_config("paper6r")
    tree = ET.fromstring(robot_to_urdf(cfg))
    joints = [j for j in tree.iter("joint") if j.get("type") == "revolute"]
    assert [j.get("name") for j in joints] == list(cfg.joint_names)
    for j, jc in zip(joints, cfg.joints):
        lim = j.find("limit")
        assert float(lim.get("lower")) == jc.lower and float(lim.get("upper")) == jc.upper
        assert float(lim.get("velocity")) == jc.velocity


# the paper's arm: motors of 0.4 kg and 3 kg/m of link (dhlearn.urdf's model) over the links
# d2 + a2 + d4 = 15 + 312 + 230 mm, written here from the DH table, not read from the module
PAPER_TOTAL_MASS = 6 * 0.4 + 3.0 * (0.015 + 0.312 + 0.230)  # kg
MASS_TOL = 1e-12


def test_urdf_masses_follow_the_segment_lengths_of_the_fk():
    """Each moving link's mass is its motor plus its segment, whose length is the distance from
    its frame to the next one in the FK (to the tool point for the last); the inertia is a
    physically valid tensor about the segment's middle."""
    from dhlearn.urdf import _LINEAR_DENSITY, _MOTOR_MASS

    robot = dhlearn.load_robot("paper6r")
    T, frames = robot.fk(robot.home.double(), all_frames=True)
    origins = torch.cat([frames[1:, :3, 3], T[None, :3, 3]])  # frames 1..n, then the tool point
    lengths = (origins[1:] - origins[:-1]).norm(dim=-1).tolist()  # link i: frame i -> next
    tree = ET.fromstring(robot.to_urdf())
    links = {link.get("name"): link.find("inertial") for link in tree.iter("link")}
    total = 0.0
    for i, length in enumerate(lengths, start=1):
        inertial = links[f"link{i}"]
        m = float(inertial.find("mass").get("value"))
        assert m == pytest.approx(_MOTOR_MASS + _LINEAR_DENSITY * length, abs=MASS_TOL), i
        centre = [float(v) for v in inertial.find("origin").get("xyz").split()]
        assert float(np.linalg.norm(centre)) == pytest.approx(length / 2, abs=MASS_TOL)
        I = sorted(float(inertial.find("inertia").get(k)) for k in ("ixx", "iyy", "izz"))
        assert I[0] > 0 and I[0] + I[1] >= I[2]  # the triangle inequality of principal moments
        total += m
    assert total == pytest.approx(PAPER_TOTAL_MASS, abs=1e-9)
    assert links["base_link"] is None  # the base is bolted down (KDL rejects a root inertia)


@pytest.mark.parametrize("dtype, tol", [(torch.float64, PK_TOL_F64), (torch.float32, PK_TOL_F32)])
def test_paper_arm_matches_pytorch_kinematics(dtype, tol):
    robot = dhlearn.load_robot("paper6r")
    q = torch.cat([robot.random_q(N_RANDOM, torch.Generator().manual_seed(7)), edge_cases(robot)]).to(dtype)
    chain = _pk_chain(robot.to_urdf(), dtype)
    T_pk = chain.forward_kinematics(q).get_matrix()
    T = robot.fk(q)
    pos, rot = _errors(T, T_pk)
    assert pos < tol and rot < tol, (pos, rot)


@pytest.mark.parametrize("convention", list(DHConvention))
def test_random_arms_with_tool_match_pytorch_kinematics(convention):
    """Both DH conventions, non-zero offsets and a tool transform, through the URDF writer."""
    robot = dhlearn.Robot(_random_arm(convention, seed=21))
    q = robot.random_q(2000, torch.Generator().manual_seed(8))
    T_pk = _pk_chain(robot.to_urdf(), torch.float64).forward_kinematics(q).get_matrix()
    pos, rot = _errors(robot.fk(q), T_pk)
    assert pos < PK_TOL_F64_ARBITRARY and rot < PK_TOL_F64_ARBITRARY, (pos, rot)
