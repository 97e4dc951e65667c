"""What importing a module costs: the torch-free modules stay torch-free, `dhlearn --help`
loads neither numpy nor torch, and every function-level import left in dhlearn says why."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("torch", "stable_baselines3", "matplotlib", "onnxruntime", "rospy", "gymnasium")
# module -> the heavy packages it may load at import
TORCH_FREE = {
    "dhlearn": (), "dhlearn.cli": (), "dhlearn.config": (), "dhlearn.schema": (), "dhlearn.resources": (),
    "dhlearn.train": (), "dhlearn.pretrain": (), "dhlearn.evaluate": (), "dhlearn.demo": (),
    "dhlearn.policy.metadata": (), "dhlearn.policy.runtime": (), "dhlearn.deploy": (), "dhlearn.urdf": (),
    "dhlearn.rotations": (), "dhlearn.protocol.client": (), "dhlearn.mcu.firmware": (), "dhlearn.ros.validate": (),
    "dhlearn.ros.goals": (), "dhlearn.ros.core": (),
}
PROBE = """
import importlib, json, sys
mod = importlib.import_module(sys.argv[1])
if sys.argv[1] == "dhlearn.cli":
    mod.build_parser()  # what `dhlearn --help` does: imports every command module
print(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))
"""


@pytest.mark.parametrize("module", sorted(TORCH_FREE))
def test_torch_free_modules_load_no_heavy_package(module):
    r = subprocess.run([sys.executable, "-c", PROBE.format(heavy=HEAVY), module], cwd=ROOT, capture_output=True,
                       text=True, timeout=120, check=True)
    assert r.stdout.strip() == repr(list(TORCH_FREE[module])).replace("'", '"'), (module, r.stdout)


def test_cli_help_loads_no_numpy():
    probe = "import sys, dhlearn.cli; dhlearn.cli.build_parser(); print('numpy' in sys.modules, 'yaml' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=120, check=True)
    assert r.stdout.split() == ["False", "False"]


# dhlearn/calibrate and its command are still being written by their own engineer (its lazy imports are theirs to
# sort out); every other package is checked
NOT_YET_CHECKED = ("dhlearn/calibrate/", "dhlearn/commands/calibrate.py")


def test_every_function_level_import_says_why():
    """A lazy import is for a heavy optional dependency and carries a comment: on its own line, on
    the line above its block, or at the end of the line."""
    bare = []
    for path in sorted((ROOT / "dhlearn").rglob("*.py")):
        if str(path.relative_to(ROOT)).startswith(NOT_YET_CHECKED):
            continue
        lines = path.read_text().splitlines()
        for fn in ast.walk(ast.parse("\n".join(lines))):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if not isinstance(node, (ast.Import, ast.ImportFrom)):
                    continue
                k = node.lineno - 1
                while k > 0 and (lines[k - 1].strip().startswith(("import ", "from ", "global ", "nonlocal "))
                                 or not lines[k - 1].strip()):
                    k -= 1  # up to the first line of the block of imports
                said = "#" in lines[node.lineno - 1] or (k > 0 and lines[k - 1].strip().startswith("#"))
                if not said:
                    bare.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert sorted(set(bare)) == []
