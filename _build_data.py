"""Build step (setuptools ``build_py``) that copies the shipped files into the wheel.

The robot configs, the training recipes and the shipped policy live at the repository's top
level (``configs/``, ``runs/reach_ppo``), where a user edits and trains; git holds them once.
A wheel needs them inside the package: this copies them to ``dhlearn/_data/`` of the build,
as listed in :data:`dhlearn.resources.SHIPPED` (read from that file, so the table is written
once). Named in ``pyproject.toml`` under ``[tool.setuptools.cmdclass]``. An editable install
copies nothing: it reads the checkout's folders.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _resources():
    """dhlearn/resources.py, loaded by path (importing the dhlearn package is not needed to build)."""
    spec = importlib.util.spec_from_file_location("_dhlearn_resources", ROOT / "dhlearn" / "resources.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def shipped_files() -> list[tuple[Path, str]]:
    """(source file, path inside the package) of every shipped file, sorted."""
    res = _resources()
    out = []
    for name, (folder, patterns) in res.SHIPPED.items():
        for pattern in patterns:
            for src in sorted((ROOT / folder).glob(pattern)):
                if src.is_file():
                    out.append((src, f"{res.DATA_PACKAGE_DIR}/{name}/{src.name}"))
    return sorted(out, key=lambda t: t[1])


class BuildPyWithData(build_py):
    """``build_py`` that also copies the shipped files to ``<build_lib>/dhlearn/_data/``."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        files = shipped_files()
        if not files:
            raise RuntimeError(f"no shipped files found under {ROOT}: configs/ and runs/reach_ppo are missing")
        for src, rel in files:
            dst = Path(self.build_lib) / "dhlearn" / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)
