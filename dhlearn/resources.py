"""Where the shipped files are: the robot configs, the training recipes and the shipped policy.

In a checkout (or an editable install) they are the top-level folders a user edits and trains
in, ``configs/robots``, ``configs/train`` and ``runs/reach_ppo``. A wheel carries copies of
them as package data, ``dhlearn/_data/...``, made when the wheel is built
(:mod:`_build_data` at the repository root, named in ``pyproject.toml``'s
``[tool.setuptools.cmdclass]``); git holds one copy of each file. Lookup: the checkout's
folder where there is a checkout, else the packaged copy (found with :mod:`importlib.resources`).
The wheel test (tests/test_wheel.py) checks that every packaged file equals its top-level
original byte for byte, so the two cannot drift.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["SHIPPED", "CHECKOUT", "DATA_PACKAGE_DIR", "shipped_dir", "packaged_dir", "checkout_dir"]

# packaged name -> the folder of the checkout it is copied from (relative to the repository root);
# runs/reach_ppo ships only what `dhlearn demo`, `dhlearn export` and `dhlearn eval` read
SHIPPED: dict[str, tuple[str, tuple[str, ...]]] = {
    "robots": ("configs/robots", ("*.yaml", "*.urdf")),
    "train": ("configs/train", ("*.yaml",)),
    "runs/reach_ppo": ("runs/reach_ppo", ("config.yaml", "model.zip", "eval.json")),
}
DATA_PACKAGE_DIR = "_data"  # dhlearn/_data/<packaged name>/ in a wheel
CHECKOUT = Path(__file__).resolve().parent.parent


def checkout_dir(name: str) -> Path | None:
    """The top-level folder of ``name`` (``"robots"``, ``"train"``, ``"runs/reach_ppo"``) when dhlearn
    runs from a checkout (the folder above the package holds dhlearn's pyproject.toml), else None."""
    if not (CHECKOUT / "pyproject.toml").is_file():
        return None
    p = CHECKOUT / SHIPPED[name][0]
    return p if p.is_dir() else None


def packaged_dir(name: str) -> Path | None:
    """The packaged copy of ``name`` inside the installed package, or None (a checkout has none)."""
    import importlib.resources  # lazy: only an installed wheel needs it, and it costs a few ms at import

    root = importlib.resources.files("dhlearn").joinpath(DATA_PACKAGE_DIR, *name.split("/"))
    # pip installs wheels unzipped: the traversable is a real folder
    return Path(str(root)) if root.is_dir() else None


def shipped_dir(name: str, must_exist: bool = True) -> Path:
    """The folder of shipped files ``name``: the checkout's, else the packaged copy.

    Args:
        must_exist: False: where neither exists, the checkout's path (for a message naming it).
    Raises:
        FileNotFoundError: neither exists (a broken install) and ``must_exist``.
    """
    if name not in SHIPPED:
        raise KeyError(f"unknown shipped folder {name!r} (known: {', '.join(SHIPPED)})")
    found = checkout_dir(name) or packaged_dir(name)
    if found is None and not must_exist:
        return CHECKOUT / SHIPPED[name][0]
    if found is None:
        raise FileNotFoundError(f"dhlearn's shipped {SHIPPED[name][0]} is missing: neither a checkout at {CHECKOUT} "
                                f"nor package data dhlearn/{DATA_PACKAGE_DIR}/{name}; reinstall dhlearn")
    return found
