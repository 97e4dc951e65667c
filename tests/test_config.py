import math
from pathlib import Path

import pytest
import yaml

from dhlearn.config import ConfigError, RobotConfig, load_robot_config
from dhlearn.convention import DHConvention


def _write(tmp_path: Path, data) -> Path:
    p = tmp_path / "arm.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.fixture
def paper_dict():
    return load_robot_config("paper6r").to_dict()


def test_paper_config_values():
    cfg = load_robot_config("paper6r")
    assert cfg.convention is DHConvention.MODIFIED
    assert cfg.n_joints == 6
    # the paper's table: d2 = 15 mm, a2 = 312 mm, d4 = 230 mm, alpha = (0, -90, 0, -90, 90, -90) deg
    assert [j.d for j in cfg.joints] == [0.0, 0.015, 0.0, 0.230, 0.0, 0.0]
    assert [j.a for j in cfg.joints] == [0.0, 0.0, 0.312, 0.0, 0.0, 0.0]
    assert [round(math.degrees(j.alpha), 9) for j in cfg.joints] == [0, -90, 0, -90, 90, -90]
    for j in cfg.joints:
        assert j.lower < j.upper and j.velocity > 0
    assert all(lo <= h <= hi for h, lo, hi in zip(cfg.home, cfg.lower, cfg.upper))


def test_round_trip_and_hashes(tmp_path, paper_dict):
    cfg = RobotConfig.from_dict(paper_dict)
    again = load_robot_config(_write(tmp_path, paper_dict))
    assert again.config_hash() == cfg.config_hash() == load_robot_config("paper6r").config_hash()
    assert 0 <= cfg.limits_hash() < 2**32
    paper_dict["joints"][0]["upper"] = 2.9
    changed = RobotConfig.from_dict(paper_dict)
    assert changed.limits_hash() != cfg.limits_hash()
    assert changed.config_hash() != cfg.config_hash()


@pytest.mark.parametrize(
    "mutate, field, fragment",
    [
        (lambda d: d["joints"][1].pop("d"), "joints[1].d", "missing"),
        (lambda d: d["joints"][2].__setitem__("a", "long"), "joints[2].a", "expected a number"),
        (lambda d: d["joints"][0].__setitem__("alpha", float("nan")), "joints[0].alpha", "finite"),
        (lambda d: d["joints"][3].__setitem__("upper", float("inf")), "joints[3].upper", "finite"),
        (lambda d: d["joints"][4].update(lower=1.0, upper=0.5), "joints[4].lower", "lower (1.0) > upper (0.5)"),
        (lambda d: d["joints"][5].__setitem__("velocity", 0.0), "joints[5].velocity", "> 0"),
        (lambda d: d.__setitem__("convention", "craig"), "convention", "unknown convention 'craig'"),
        (lambda d: d.__setitem__("home", [0.0] * 5), "home", "list of 6"),
        (lambda d: d.__setitem__("home", [9.0] + [0.0] * 5), "home[0]", "outside"),
        (lambda d: d["joints"][0].__setitem__("lenght", 1.0), "joints[0].lenght", "unknown field"),
        (lambda d: d["tool"].__setitem__("xyz", [0, 0]), "tool.xyz", "list of 3"),
        (lambda d: d["control"].__setitem__("rate_hz", -5), "control.rate_hz", "> 0"),
        (lambda d: d.__setitem__("joints", []), "joints", "non-empty"),
        (lambda d: d["joints"][1].__setitem__("name", "j1"), "joints[1].name", "duplicate"),
    ],
)
def test_bad_config_names_file_and_field(tmp_path, paper_dict, mutate, field, fragment):
    mutate(paper_dict)
    path = _write(tmp_path, paper_dict)
    with pytest.raises(ConfigError) as e:
        load_robot_config(path)
    msg = str(e.value)
    assert str(path) in msg
    assert f": {field}: " in msg
    assert fragment in msg
    assert e.value.field == field


def test_not_yaml_and_unknown_robot(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("joints: [unclosed\n")
    with pytest.raises(ConfigError, match="broken.yaml: <yaml>: not valid YAML"):
        load_robot_config(p)
    with pytest.raises(FileNotFoundError, match="paper6r"):
        load_robot_config("no_such_robot")
