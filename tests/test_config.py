import dataclasses
import math
import struct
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
        (lambda d: d["control"].__setitem__("rate_hz", -5), "control.rate_hz", ">= 1"),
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


# ----------------------------------------------------------------------------- bad files

PAPER = Path(__file__).resolve().parent.parent / "configs" / "robots" / "paper6r.yaml"


def test_duplicate_key_is_refused_naming_file_field_and_lines(tmp_path):
    # YAML keeps the last of two equal keys: a second `velocity` would silently win
    text = PAPER.read_text().replace("velocity: 1.5, effort: 40}", "velocity: 1.5, velocity: 150, effort: 40}", 1)
    p = tmp_path / "dup.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_robot_config(p)
    assert e.value.field == "joints[0].velocity" and str(p) in str(e.value)
    line = next(i for i, s in enumerate(text.splitlines(), 1) if "velocity: 150" in s)
    assert f"key given twice (lines {line} and {line})" in str(e.value)
    p.write_text(PAPER.read_text() + "\ncontrol:\n  rate_hz: 50\n")
    with pytest.raises(ConfigError, match=r"dup.yaml: control: key given twice"):
        load_robot_config(p)


@pytest.mark.parametrize("blob, fragment", [
    (b"name: x\n\xff\xfe\x00\x01", "not a UTF-8 text file (byte 0xff at offset 8)"),
    (b"name: x\x00\x00\n", "not a text file (NUL byte at offset 7)"),
    (bytes(range(256)), "not a"),
])
def test_binary_file_is_one_line_error_naming_file(tmp_path, blob, fragment):
    p = tmp_path / "blob.yaml"
    p.write_bytes(blob)
    with pytest.raises(ConfigError) as e:
        load_robot_config(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: <file>: ") and fragment in msg and "\n" not in msg


def test_bad_yaml_error_is_one_line_with_position(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("name: x\njoints: [unclosed\n")
    with pytest.raises(ConfigError) as e:
        load_robot_config(p)
    assert "\n" not in str(e.value) and "line " in str(e.value) and "column " in str(e.value)


def test_unknown_robot_and_bad_files_are_one_line_cli_errors(tmp_path, capsys):
    from dhlearn.cli import main

    assert main(["fk", "--robot", "nosuch", "0", "0", "0", "0", "0", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "nosuch" in err and "paper6r" in err
    p = tmp_path / "b.yaml"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    assert main(["fk", "--robot", str(p), "0", "0", "0", "0", "0", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(p) in err and "UTF-8" in err


def test_fk_refuses_non_finite_angles(capsys):
    from dhlearn.cli import main

    for bad in ("nan", "inf", "1e999", "one"):  # (a leading "-inf" argparse takes for an option: exit 2 too)
        with pytest.raises(SystemExit) as e:
            main(["fk", "0", bad, "0", "0", "0", "0"])
        assert e.value.code == 2
        err = capsys.readouterr()
        assert "argument q:" in err.err and repr(bad) in err.err and err.out == ""


def test_joint_count_is_bounded_by_what_the_protocol_carries(tmp_path, paper_dict):
    from dhlearn.config import MAX_JOINTS
    from dhlearn.protocol import messages

    assert 6 <= MAX_JOINTS <= messages.MAX_JOINTS
    j = paper_dict["joints"][0]
    paper_dict["joints"] = [dict(j, name=f"j{i}") for i in range(30)]
    paper_dict.pop("home")
    with pytest.raises(ConfigError) as e:
        load_robot_config(_write(tmp_path, paper_dict))
    assert e.value.field == "joints" and f"at most {MAX_JOINTS}" in str(e.value) and "30 joints" in str(e.value)
    paper_dict["joints"] = paper_dict["joints"][:MAX_JOINTS]
    assert load_robot_config(_write(tmp_path, paper_dict)).n_joints == MAX_JOINTS


def test_rate_bounds_keep_the_watchdog_representable(tmp_path, paper_dict):
    """INFO carries watchdog_ms as a u16; the watchdog is watchdog_periods control periods."""
    from dhlearn.config import RATE_HZ_MAX, RATE_HZ_MIN
    from dhlearn.mcu.firmware import Firmware, FirmwareSettings
    from dhlearn.protocol.messages import Info

    u16_max = 2 ** (8 * struct.calcsize("<H")) - 1
    assert Info._S.format[1:].startswith("BBBBBBHIHHH")  # v2: ..., servo_rate_hz, state_rate_hz, watchdog_ms (u16), ...
    for rate in (RATE_HZ_MIN, RATE_HZ_MAX):
        paper_dict["control"]["rate_hz"] = rate
        cfg = load_robot_config(_write(tmp_path, paper_dict))
        settings = FirmwareSettings()
        info = Firmware(cfg, settings).info
        exact = settings.watchdog_periods / rate * 1000
        assert 1 <= info.watchdog_ms <= u16_max and info.watchdog_ms == round(exact)  # not clamped
        assert rate <= settings.servo_rate_hz
    for bad in (0.01, RATE_HZ_MIN * 0.99, RATE_HZ_MAX * 1.01, float("inf")):
        paper_dict["control"]["rate_hz"] = bad
        with pytest.raises(ConfigError) as e:
            load_robot_config(_write(tmp_path, paper_dict))
        assert e.value.field == "control.rate_hz"


def test_calibration_section_round_trips_and_leaves_nominal_hash(tmp_path, paper_dict):
    nominal = load_robot_config("paper6r")
    assert "calibration" not in nominal.to_dict() and nominal.calibration is None
    p = tmp_path / "cal.yaml"
    p.write_text(PAPER.read_text() + "\ncalibration:\n  nominal: configs/robots/paper6r.yaml\n  date: 2026-12-15\n"
                 "  residuals: {rms_mm: 0.12, max_mm: 0.4, poses: 200}\n")
    cal = load_robot_config(p)
    assert cal.calibration == {"nominal": "configs/robots/paper6r.yaml", "date": "2026-12-15",
                               "residuals": {"rms_mm": 0.12, "max_mm": 0.4, "poses": 200}}
    assert RobotConfig.from_dict(cal.to_dict()) == dataclasses.replace(cal, source="<memory>")
    assert cal.config_hash() != nominal.config_hash() and cal.limits_hash() == nominal.limits_hash()
    assert hash(cal) == hash(dataclasses.replace(cal, calibration=None)) and len({cal, nominal}) == 2  # hashable
    p.write_text(PAPER.read_text() + "\ncalibration: 3\n")
    with pytest.raises(ConfigError, match="calibration: expected a mapping"):
        load_robot_config(p)


def test_every_field_default_is_stated_once_on_the_field():
    """The walker reads defaults from the dataclasses: a file that omits a section gets exactly
    the dataclass's default, and the config classes define no second copy."""
    from dhlearn.config import ControlConfig, GripperConfig, ToolConfig

    d = load_robot_config("paper6r").to_dict()
    for key in ("tool", "control", "gripper", "home"):
        d.pop(key)
    for j in d["joints"]:
        j.pop("theta_offset")
        j.pop("effort")
    cfg = RobotConfig.from_dict(d)
    assert cfg.tool == ToolConfig() and cfg.control == ControlConfig() and cfg.gripper == GripperConfig()
    assert all(j.effort == 10.0 and j.theta_offset == 0.0 for j in cfg.joints)
    assert cfg.home == tuple(min(max(0.0, j.lower), j.upper) for j in cfg.joints)


def test_schema_walker_type_errors():
    from dhlearn.schema import parse, spec

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Inner:
        k: int = spec(1, ge=0)

    @dataclasses.dataclass(frozen=True, kw_only=True)
    class Outer:
        x: float = spec()
        flag: bool = spec(False)
        items: tuple[Inner, ...] = spec(())
        opt: float | str | None = spec(None)

    assert parse(Outer, {"x": 1, "items": [{"k": 2}, {}], "opt": "auto"}) == Outer(x=1.0, items=(Inner(k=2), Inner()), opt="auto")
    cases = [({"x": True}, "x", "expected a number, got True"), ({"x": 1, "flag": 1}, "flag", "expected true or false"),
             ({"x": 1, "items": [{"k": -1}]}, "items[0].k", "must be >= 0"), ({"x": 1, "items": [{"k": 1.5}]}, "items[0].k", "integer"),
             ({"x": 1, "opt": [1]}, "opt", "expected a number or a string"), ({"x": 1, "y": 2}, "y", "unknown field (allowed: flag, items, opt, x)"),
             ({}, "x", "missing required field"), ([1], "<root>", "expected a mapping")]
    for data, field, fragment in cases:
        with pytest.raises(ConfigError) as e:
            parse(Outer, data, "f.yaml")
        assert e.value.field == field and fragment in str(e.value), str(e.value)


def test_shipped_folders_resolve_to_the_checkout():
    """In a checkout the names read the top-level folders a user edits (tests/test_wheel.py covers
    the wheel's packaged copies and that they equal these files)."""
    from dhlearn.config import ROBOTS_DIR
    from dhlearn.resources import checkout_dir, packaged_dir, shipped_dir
    from dhlearn.train import load_train_config

    root = Path(__file__).resolve().parent.parent
    assert ROBOTS_DIR == shipped_dir("robots") == checkout_dir("robots") == root / "configs" / "robots"
    assert shipped_dir("runs/reach_ppo") == root / "runs" / "reach_ppo" and packaged_dir("robots") is None
    assert load_train_config("reach_ppo").source == str(root / "configs" / "train" / "reach_ppo.yaml")
    with pytest.raises(ConfigError, match="no_such_recipe: <file>: cannot read"):
        load_train_config("no_such_recipe")
