import json
import subprocess
import sys

import pytest

from dhlearn.cli import main


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for verb in ("demo", "fk", "urdf"):
        assert f"    {verb}" in out


def test_fk_json_degrees(capsys):
    assert main(["fk", "0", "0", "0", "0", "0", "0", "--format", "json"]) == 0
    out = json.loads(capsys.readouterr().out)
    # zero pose of the paper's arm: p = (a2, d2, -d4)
    assert out["xyz_m"] == pytest.approx([0.312, 0.015, -0.230], abs=1e-12)
    assert main(["fk", "0", "-30", "-20", "0", "45", "0", "--deg", "--format", "xyzrpy"]) == 0
    assert "xyz [m]" in capsys.readouterr().out


def test_fk_wrong_count_is_clear():
    with pytest.raises(SystemExit, match="has 6 joints, got 2"):
        main(["fk", "0", "1"])


def test_urdf_writes_file(tmp_path, root):
    out = tmp_path / "a.urdf"
    assert main(["urdf", "-o", str(out)]) == 0
    assert out.read_text() == (root / "configs/robots/paper6r.urdf").read_text()


def test_bad_config_exit_code(tmp_path, capsys):
    p = tmp_path / "bad.yaml"
    p.write_text("name: x\nconvention: modified\njoints: []\n")
    assert main(["fk", "0", "--robot", str(p)]) == 2
    assert "bad.yaml: joints:" in capsys.readouterr().err


def test_demo_fk_steps(tmp_path):
    # as a user runs it: a separate process
    r = subprocess.run(
        [sys.executable, "-m", "dhlearn.cli", "demo", "--out", str(tmp_path), "--n-check", "2000", "--steps", "fk-check", "poses-png"],
        capture_output=True, text=True, timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PASS  fk-check" in r.stdout
    png = tmp_path / "arm_poses.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
