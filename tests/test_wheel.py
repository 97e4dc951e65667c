"""The wheel works outside the checkout, and its packaged data cannot drift.

Builds the wheel from a copy of the tracked tree (``pip wheel --no-deps --no-build-isolation``:
nothing is written into the checkout), installs it into a fresh venv whose only other packages
are the shared venv's (a ``.pth`` line naming its site-packages, so its editable dhlearn is not
picked up), and from a temporary folder: checks that ``dhlearn`` is the installed copy, loads
the arm, solves an IK query, trains nothing and runs ``dhlearn demo --steps fk-check ik-query
export``. About 30-60 s on 2 shared cores.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from _build_data import shipped_files  # noqa: E402  (the build step's own list of shipped files)

pytestmark = pytest.mark.slow

PROBE = r"""
import json, sys, sysconfig
import torch
import dhlearn
from dhlearn.resources import shipped_dir
robot = dhlearn.load_robot("paper6r")
T = robot.fk(torch.tensor([0.6, -0.9, -0.6, 0.4, -0.7, 0.3], dtype=torch.float64))
res = robot.ik(T)
err = (robot.fk(res.q) - T).abs().max().item()
print(json.dumps({"file": dhlearn.__file__, "site": sysconfig.get_paths()["purelib"], "robots": str(shipped_dir("robots")),
                  "ik_ok": bool(res.converged.all()), "ik_err": err, "n": robot.n_joints,
                  "recipe": __import__("dhlearn.train", fromlist=["x"]).load_train_config("reach_ppo").name,
                  "fastkin": __import__("dhlearn.kinematics.fast", fromlist=["x"]).available()}))
"""


def _tracked_copy(dst: Path) -> None:
    """The files git tracks (and untracked ones it does not ignore): no build outputs, no venv."""
    r = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True)
    if r.returncode != 0:  # not a git checkout (an unpacked sdist): the tree without build outputs
        shutil.copytree(ROOT, dst, ignore=shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.so", "*.egg-info",
                                                                  "__pycache__", "tb", "out"))
        return
    files = r.stdout.decode().split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("src") / "dhlearn"
    _tracked_copy(src)
    return src


@pytest.fixture(scope="module")
def wheel(source, tmp_path_factory) -> Path:
    src, dist = source, tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist),
                    str(src)], check=True, capture_output=True, timeout=300)
    (whl,) = dist.glob("dhlearn-*.whl")
    return whl


def test_packaged_data_equals_the_top_level_files(wheel):
    """Every shipped file is in the wheel, byte for byte the checkout's; nothing else is under _data."""
    expected = {f"dhlearn/{rel}": src.read_bytes() for src, rel in shipped_files()}
    assert {"dhlearn/_data/robots/paper6r.yaml", "dhlearn/_data/runs/reach_ppo/model.zip",
            "dhlearn/_data/train/reach_ppo.yaml"} <= set(expected)
    with zipfile.ZipFile(wheel) as z:
        packaged = {n: z.read(n) for n in z.namelist() if n.startswith("dhlearn/_data/")}
        names = z.namelist()
    assert packaged.keys() == expected.keys()
    assert any(n.startswith("dhlearn/_fastkin") and n.endswith(".so") for n in names)  # setup.py's C core
    drifted = [n for n in expected if packaged[n] != expected[n]]
    assert not drifted, f"packaged copies differ from the top-level files: {drifted}"
    assert not any(n.startswith(("tests/", "benchmarks/", "_build_data")) for n in names)


def _setuptools_only(tmp_path: Path) -> Path:
    """A folder holding only the shared venv's setuptools (links): the build backend of an
    editable install runs in the new venv, which must not see the shared venv's dhlearn."""
    import importlib.metadata

    import setuptools

    folder = tmp_path / "build_backend"
    folder.mkdir()
    dist = importlib.metadata.distribution("setuptools")
    site = Path(setuptools.__file__).parent.parent
    for name in ("setuptools", "_distutils_hack", Path(dist._path).name):  # type: ignore[attr-defined]
        if (site / name).exists():
            (folder / name).symlink_to(site / name)
    return folder


def _venv_with(tmp_path: Path, *install: str) -> tuple[Path, Path, dict[str, str]]:
    """A fresh venv with ``pip install --no-deps *install``, then the shared venv's packages:
    -> (its python, its site-packages, an environment without PYTHONPATH)."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    build_env = dict(env, PYTHONPATH=str(_setuptools_only(tmp_path)))
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index",
                        "--no-build-isolation", "-q", *install], capture_output=True, text=True, env=build_env, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    # then the shared venv's packages (torch, SB3, ...) as a plain path: its .pth files (the
    # editable dhlearn of the checkout) are not run, and the installed dhlearn comes first
    (site / "_shared_venv.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env["PYTHONSAFEPATH"] = "1"  # not even the current folder on sys.path
    return py, site, env


def test_wheel_works_from_any_folder(wheel, tmp_path):
    py, site, env = _venv_with(tmp_path, str(wheel))
    venv = py.parent.parent
    work = tmp_path / "elsewhere"
    work.mkdir()
    probe = subprocess.run([str(py), "-c", PROBE], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert probe.returncode == 0, probe.stderr
    out = json.loads(probe.stdout.strip().splitlines()[-1])
    assert Path(out["file"]).is_relative_to(site) and not Path(out["file"]).is_relative_to(ROOT), out
    assert Path(out["robots"]).is_relative_to(site / "dhlearn" / "_data"), out
    assert out["n"] == 6 and out["ik_ok"] and out["ik_err"] < 1e-9 and out["recipe"] == "reach_ppo"
    assert out["fastkin"], "the wheel was built without its C core (setup.py's dhlearn._fastkin)"
    demo = subprocess.run([str(venv / "bin" / "dhlearn"), "demo", "--steps", "fk-check", "ik-query", "export",
                           "--n-check", "500", "--out", str(work / "demo")], cwd=work, env=env, capture_output=True,
                          text=True, timeout=400)
    assert demo.returncode == 0, demo.stdout[-3000:] + demo.stderr[-3000:]
    assert (work / "demo" / "policy" / "policy.onnx").stat().st_size > 0
    meta = json.loads((work / "demo" / "policy" / "policy.json").read_text())
    assert Path(meta["run"]["dir"]).is_relative_to(site) and meta["robot"]["name"] == "paper6r"
    assert sorted(p.name for p in work.iterdir()) == ["demo"]  # it wrote only where it was told


def test_editable_install_reads_the_checkouts_folders(source, tmp_path):
    """``pip install -e``: no packaged copies; the names resolve to the checkout's configs/ and runs/."""
    py, site, env = _venv_with(tmp_path, "-e", str(source))
    work = tmp_path / "elsewhere"
    work.mkdir()
    probe = subprocess.run([str(py), "-c", PROBE], cwd=work, env=env, capture_output=True, text=True, timeout=300)
    assert probe.returncode == 0, probe.stderr
    out = json.loads(probe.stdout.strip().splitlines()[-1])
    assert Path(out["file"]).is_relative_to(source) and Path(out["robots"]) == source / "configs" / "robots", out
    assert out["ik_ok"] and out["recipe"] == "reach_ppo"
    assert not (source / "dhlearn" / "_data").exists()
