"""The limits hash, checked against the value the protocol document gives and an independent
computation from the robot YAML (not from RobotConfig), and at one-ulp changes of every field
it covers; the config hash at one-ulp changes of the geometry.

docs/protocol.md section 8: ``limits_hash`` = the first 4 bytes, read as a little-endian u32, of
SHA-256 over the little-endian float64 sequence ``n, lower_1, upper_1, velocity_1, ...``;
paper6r: ``0x138ED6CB``.
"""

from __future__ import annotations

import hashlib
import math
import struct

import pytest
import yaml

from dhlearn.config import RobotConfig, load_robot_config, reach_bound, robot_config_path

PAPER6R_LIMITS_HASH = 0x138ED6CB  # docs/protocol.md, section 8


def independent_limits_hash(path) -> int:
    """From the YAML file's numbers, with hashlib and struct only."""
    data = yaml.safe_load(open(path))
    values = [float(len(data["joints"]))]
    for j in data["joints"]:
        values += [float(j["lower"]), float(j["upper"]), float(j["velocity"])]
    digest = hashlib.sha256(b"".join(struct.pack("<d", v) for v in values)).digest()
    return digest[0] | digest[1] << 8 | digest[2] << 16 | digest[3] << 24


def test_paper6r_limits_hash_is_the_documented_value():
    cfg = load_robot_config("paper6r")
    assert cfg.limits_hash() == PAPER6R_LIMITS_HASH
    assert independent_limits_hash(robot_config_path("paper6r")) == PAPER6R_LIMITS_HASH


@pytest.mark.parametrize("name", ["paper6r", "ur5"])
def test_limits_hash_equals_the_independent_computation(name):
    assert load_robot_config(name).limits_hash() == independent_limits_hash(robot_config_path(name))


def _with(cfg: RobotConfig, joint: int, field: str, value: float) -> RobotConfig:
    d = cfg.to_dict()
    d["joints"][joint][field] = value
    return RobotConfig.from_dict(d)


@pytest.mark.parametrize("field", ["lower", "upper", "velocity"])
def test_limits_hash_changes_with_one_ulp_of_any_limit_of_any_joint(field):
    cfg = load_robot_config("paper6r")
    h = cfg.limits_hash()
    for j in range(cfg.n_joints):
        v = cfg.to_dict()["joints"][j][field]
        toward = 0.0 if field == "velocity" else (math.inf if field == "lower" else -math.inf)
        changed = _with(cfg, j, field, math.nextafter(v, toward))
        assert changed.limits_hash() != h, (j, field)
        assert 0 <= changed.limits_hash() <= 0xFFFFFFFF


def test_limits_hash_ignores_the_geometry_and_config_hash_does_not():
    cfg = load_robot_config("paper6r")
    for field in ("a", "d", "alpha", "theta_offset"):
        v = cfg.to_dict()["joints"][3][field]
        changed = _with(cfg, 3, field, math.nextafter(v, math.inf))
        assert changed.limits_hash() == cfg.limits_hash(), field
        assert changed.config_hash() != cfg.config_hash(), field
    assert len(cfg.config_hash()) == 64 and int(cfg.config_hash(), 16) >= 0
    assert RobotConfig.from_dict(cfg.to_dict()).config_hash() == cfg.config_hash()


def test_limits_hash_covers_the_joint_count():
    """n is part of the hashed sequence: dropping a joint with the same limits changes it."""
    cfg = load_robot_config("paper6r")
    d = cfg.to_dict()
    d["joints"] = d["joints"][:5]
    d.pop("home", None)
    short = RobotConfig.from_dict(d)
    values = [5.0] + [x for j in d["joints"] for x in (j["lower"], j["upper"], j["velocity"])]
    want = int.from_bytes(hashlib.sha256(struct.pack("<16d", *values)).digest()[:4], "little")
    assert short.limits_hash() == want != cfg.limits_hash()


def test_reach_bound_is_the_sum_of_link_lengths_and_tool_offset():
    cfg = load_robot_config("paper6r")
    # SPEC: d2 = 0.015, a2 = 0.312, d4 = 0.23 m, no tool offset
    assert reach_bound(cfg) == pytest.approx(0.015 + 0.312 + 0.23, rel=1e-15)
    d = cfg.to_dict()
    d["tool"] = {"xyz": [0.03, -0.04, 0.0], "rpy": [0.0, 0.0, 0.0]}
    d["joints"][1]["d"] = -0.5  # negative lengths count by their size
    c2 = RobotConfig.from_dict(d)
    want2 = sum(abs(j.a) + abs(j.d) for j in c2.joints) + 0.05
    assert reach_bound(c2) == pytest.approx(want2, rel=1e-15)


# ---------------------------------------------------------------- the geometry hash (calibration)

from dhlearn.calibrate.geometry import geometry_hash, geometry_of  # noqa: E402


def independent_geometry_hash(path) -> str:
    """From the YAML's numbers: SHA-256 of the canonical JSON of convention, DH rows, tool."""
    import json

    data = yaml.safe_load(open(path))
    tool = data.get("tool") or {}
    doc = {
        "convention": data["convention"],
        "dh": [[float(j.get(k, 0.0)) for k in ("alpha", "a", "d", "theta_offset")] for j in data["joints"]],
        "tool": {"xyz": [float(v) for v in tool.get("xyz", [0.0, 0.0, 0.0])],
                 "rpy": [float(v) for v in tool.get("rpy", [0.0, 0.0, 0.0])]},
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


@pytest.mark.parametrize("name", ["paper6r", "ur5"])
def test_geometry_hash_equals_the_independent_computation(name):
    cfg = load_robot_config(name)
    assert geometry_hash(cfg) == independent_geometry_hash(robot_config_path(name))
    g = geometry_of(cfg)
    assert g["convention"] == cfg.convention.value and len(g["dh"]) == cfg.n_joints
    assert all(isinstance(v, float) for row in g["dh"] for v in row)


@pytest.mark.parametrize("field", ["alpha", "a", "d", "theta_offset"])
def test_geometry_hash_changes_with_one_ulp_of_any_dh_entry_and_not_with_limits(field):
    cfg = load_robot_config("paper6r")
    h = geometry_hash(cfg)
    for j in range(cfg.n_joints):
        v = cfg.to_dict()["joints"][j][field]
        assert geometry_hash(_with(cfg, j, field, math.nextafter(v, math.inf))) != h, (j, field)
    assert geometry_hash(_with(cfg, 2, "upper", 1.0)) == h


@pytest.mark.parametrize("part, k", [("xyz", 0), ("xyz", 2), ("rpy", 1)])
def test_geometry_hash_covers_the_tool_and_the_convention(part, k):
    cfg = load_robot_config("paper6r")
    d = cfg.to_dict()
    tool = d.setdefault("tool", {"xyz": [0.0, 0.0, 0.0], "rpy": [0.0, 0.0, 0.0]})
    tool[part] = list(tool[part])
    tool[part][k] = 5e-324
    assert geometry_hash(RobotConfig.from_dict(d)) != geometry_hash(cfg)
    d2 = cfg.to_dict()
    d2["convention"] = "standard"
    assert geometry_hash(RobotConfig.from_dict(d2)) != geometry_hash(cfg)


def test_config_hash_is_sha256_of_the_canonical_json():
    """Canonical: keys sorted, no spaces (``separators=(",", ":")``), so the hash does not
    depend on key order or formatting."""
    import json

    for name in ("paper6r", "ur5"):
        cfg = load_robot_config(name)
        d = cfg.to_dict()
        canonical = json.dumps(d, sort_keys=True, separators=(",", ":"))
        assert ": " not in canonical and ", " not in canonical
        assert cfg.config_hash() == hashlib.sha256(canonical.encode()).hexdigest()
        # the same document with its keys in another order hashes the same
        reordered = RobotConfig.from_dict(dict(reversed(list(d.items()))))
        assert reordered.config_hash() == cfg.config_hash()


def test_geometry_hash_takes_the_convention_as_enum_or_string():
    """geometry_of reads any config-like object; a convention given as its string value (as in a
    policy.json) hashes like the enum."""
    from types import SimpleNamespace

    cfg = load_robot_config("paper6r")
    plain = SimpleNamespace(convention="modified", joints=cfg.joints, tool=cfg.tool)
    assert geometry_of(plain)["convention"] == "modified"
    assert geometry_hash(plain) == geometry_hash(cfg)


# ---------------------------------------------------------------- protocol.limits (protocol v2)

from dhlearn.protocol.limits import limits_hash as protocol_limits_hash  # noqa: E402


def test_protocol_limits_hash_is_the_documented_value_and_the_configs():
    cfg = load_robot_config("paper6r")
    assert protocol_limits_hash(cfg.lower, cfg.upper, cfg.velocity) == PAPER6R_LIMITS_HASH
    ur5 = load_robot_config("ur5")
    assert protocol_limits_hash(ur5.lower, ur5.upper, ur5.velocity) == ur5.limits_hash() == \
        independent_limits_hash(robot_config_path("ur5"))
    # one joint: the smallest sequence
    assert protocol_limits_hash([-1.0], [1.0], [0.5]) == int.from_bytes(
        hashlib.sha256(struct.pack("<4d", 1.0, -1.0, 1.0, 0.5)).digest()[:4], "little")


@pytest.mark.parametrize("lo, hi, v", [([], [], []), ([0.0], [1.0, 2.0], [1.0]), ([0.0, 1.0], [1.0, 2.0], [1.0]),
                                        ([0.0], [1.0], [])])
def test_protocol_limits_hash_refuses_empty_or_ragged_limits(lo, hi, v):
    with pytest.raises(ValueError, match=rf"^limits_hash needs n >= 1 lower, upper and velocity values, got "
                                         rf"{len(lo)}, {len(hi)}, {len(v)}$"):
        protocol_limits_hash(lo, hi, v)
