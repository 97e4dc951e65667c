"""Sweeps of training runs as Ray Tune trials: ``dhlearn sweep SWEEP.yaml``.

A sweep file names a base recipe and what to vary, as dotted paths into the recipe::

    name: apg_arms_seeds
    base: configs/train/reach_apg.yaml     # relative to the sweep file; a list varies the recipe (algorithm)
    out: runs/sweeps                       # parent of the sweep folder (default: runs/sweeps)
    grid:                                  # every combination (Tune grid_search)
      seed: [0, 1, 2]
      env.robot: [paper6r, ur5]
    search:                                # optional random search on top of the grid
      num_samples: 1                       # samples of the search space per grid point
      space:
        apg.learning_rate: {loguniform: [1.0e-4, 3.0e-3]}
        apg.window: {choice: [5, 10, 20]}
    resources: {cpu: 1}                    # per trial
    max_concurrent: 2

Each trial is a normal run directory ``<out>/<name>/<name>_<k>/`` (config.yaml with the trial's
recipe, model.zip, tb/, eval.json, learning curve), written by :func:`dhlearn.train.train`
exactly as ``dhlearn train`` would; ``<out>/<name>/sweep.json`` lists the trials, their
overrides and their final metrics. Ray is local by default (``ray.init()`` starts one on this
machine); ``address`` joins an existing cluster (every node needs dhlearn installed, see the
README). Ray is an optional dependency (``pip install -e ".[sweep]"``), imported only here.
"""

from __future__ import annotations

import copy
import itertools
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from dhlearn.config import ConfigError

__all__ = ["SweepConfig", "load_sweep", "expand_grid", "trial_configs", "apply_overrides", "run_sweep", "DISTRIBUTIONS"]

DISTRIBUTIONS = ("choice", "uniform", "loguniform", "randint")
METRICS = ("success_final_rate", "within_1mm_final_rate", "success_rate", "train_wall_s", "timesteps")


@dataclass(frozen=True)
class SweepConfig:
    name: str
    bases: tuple[str, ...]  # absolute recipe paths
    out: str
    grid: dict[str, list[Any]] = field(default_factory=dict)
    num_samples: int = 1
    space: dict[str, dict[str, Any]] = field(default_factory=dict)
    resources: dict[str, float] = field(default_factory=lambda: {"cpu": 1})
    max_concurrent: int = 2
    source: str = "<memory>"


def _set(data: dict[str, Any], dotted: str, value: Any, src: str) -> None:
    keys = dotted.split(".")
    d = data
    for k in keys[:-1]:
        nxt = d.get(k)
        if nxt is None:
            nxt = d[k] = {}
        if not isinstance(nxt, dict):
            raise ConfigError(src, dotted, f"{k} is not a section of the recipe")
        d = nxt
    d[keys[-1]] = value


def apply_overrides(recipe: Mapping[str, Any], overrides: Mapping[str, Any], src: str = "<sweep>") -> dict[str, Any]:
    """A copy of the recipe data with each ``dotted.path: value`` set."""
    data = copy.deepcopy(dict(recipe))
    for k, v in overrides.items():
        _set(data, k, v, src)
    return data


def load_sweep(path: str | Path) -> SweepConfig:
    """Read and validate a sweep file; errors name the file and the field."""
    from dhlearn.config import read_yaml

    src = str(path)
    data = read_yaml(path)
    if not isinstance(data, Mapping):
        raise ConfigError(src, "<root>", "expected a mapping")
    allowed = {"name", "base", "out", "grid", "search", "resources", "max_concurrent"}
    extra = sorted(set(data) - allowed)
    if extra:
        raise ConfigError(src, extra[0], f"unknown field (allowed: {', '.join(sorted(allowed))})")
    name = data.get("name")
    if not isinstance(name, str) or not name or any(c in name for c in "/\\") or name.startswith("."):
        raise ConfigError(src, "name", f"must be a plain directory name, got {name!r}")
    base = data.get("base")
    bases = [base] if isinstance(base, str) else base
    if not isinstance(bases, list) or not bases or not all(isinstance(b, str) for b in bases):
        raise ConfigError(src, "base", "expected a recipe path or a list of them")
    here = Path(path).resolve().parent
    resolved = []
    for i, b in enumerate(bases):
        p = Path(b)
        cands = [p] if p.is_absolute() else [here / p, Path.cwd() / p]
        hit = next((c for c in cands if c.is_file()), None)
        if hit is None:
            raise ConfigError(src, "base" if isinstance(base, str) else f"base[{i}]", f"recipe {b} not found")
        resolved.append(str(hit.resolve()))
    grid = data.get("grid") or {}
    if not isinstance(grid, Mapping) or not all(isinstance(v, list) and v for v in grid.values()):
        raise ConfigError(src, "grid", "expected a mapping of dotted recipe paths to non-empty lists")
    search = data.get("search") or {}
    if not isinstance(search, Mapping) or set(search) - {"num_samples", "space"}:
        raise ConfigError(src, "search", "expected {num_samples, space}")
    n = search.get("num_samples", 1)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ConfigError(src, "search.num_samples", f"must be an int >= 1, got {n!r}")
    space = search.get("space") or {}
    if not isinstance(space, Mapping):
        raise ConfigError(src, "search.space", "expected a mapping")
    for k, v in space.items():
        if not (isinstance(v, Mapping) and len(v) == 1 and next(iter(v)) in DISTRIBUTIONS
                and isinstance(next(iter(v.values())), list)):
            raise ConfigError(src, f"search.space.{k}", f"expected {{one of {', '.join(DISTRIBUTIONS)}: [args]}}")
    res = data.get("resources") or {"cpu": 1}
    if not isinstance(res, Mapping) or not all(isinstance(x, (int, float)) and x >= 0 for x in res.values()):
        raise ConfigError(src, "resources", "expected e.g. {cpu: 1}")
    mc = data.get("max_concurrent", 2)
    if not isinstance(mc, int) or isinstance(mc, bool) or mc < 1:
        raise ConfigError(src, "max_concurrent", f"must be an int >= 1, got {mc!r}")
    out = data.get("out", "runs/sweeps")
    if not isinstance(out, str):
        raise ConfigError(src, "out", "expected a path")
    return SweepConfig(name=name, bases=tuple(resolved), out=str(Path(out).resolve()), grid=dict(grid), num_samples=n,
                       space=dict(space), resources=dict(res), max_concurrent=mc, source=src)


def expand_grid(cfg: SweepConfig) -> list[dict[str, Any]]:
    """The grid points (base recipe included as ``"base"``), in a fixed order."""
    axes = {"base": list(cfg.bases), **cfg.grid}
    keys = list(axes)
    return [dict(zip(keys, vals)) for vals in itertools.product(*(axes[k] for k in keys))]


def trial_configs(cfg: SweepConfig, out_root: Path) -> list[dict[str, Any]]:
    """One dict per trial: its base recipe, overrides (grid values, then sampled search values),
    ``_name`` (= its run directory name) and ``_out`` (the parent of its run directory)."""
    import math
    import random

    trials = []
    k = 0
    for point in expand_grid(cfg):
        for _ in range(cfg.num_samples):
            k += 1
            name = f"{cfg.name}_{k}"
            conf = dict(point, _name=name, _out=str(out_root))
            rng = random.Random(name)  # seeded by the trial's name: a rerun draws the same values
            for key, spec in cfg.space.items():
                (kind, args), = spec.items()
                if kind == "choice":
                    conf[key] = rng.choice(args)
                elif kind == "uniform":
                    conf[key] = rng.uniform(*args)
                elif kind == "loguniform":
                    conf[key] = math.exp(rng.uniform(math.log(args[0]), math.log(args[1])))
                else:
                    conf[key] = rng.randrange(args[0], args[1])
            trials.append(conf)
    return trials


def _overrides(conf: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in conf.items() if k != "base" and not k.startswith("_")}


def _trial(config: dict[str, Any]) -> dict[str, Any]:
    """One Ray Tune trial: build the recipe, train it into a normal run directory, return its metrics."""
    import yaml

    from dhlearn.config import read_yaml
    from dhlearn.train import parse_train_config, train

    conf = config["trial"]
    base = conf["base"]
    overrides = _overrides(conf)
    data = apply_overrides(read_yaml(base), overrides, base)
    data["name"] = conf["_name"]
    text = f"# sweep trial {conf['_name']}: {base} with {json.dumps(overrides)}\n" + yaml.safe_dump(data, sort_keys=False)
    cfg = parse_train_config(data, base)
    run = train(cfg, conf["_out"], progress=False, force=True, config_text=text)
    rep = json.loads((run / "eval.json").read_text())
    return {"run_dir": str(run), **{k: rep.get(k) for k in METRICS}}


def run_sweep(cfg: SweepConfig, address: str | None = None, num_cpus: int | None = None) -> Path:
    """Run every trial of ``cfg`` as a Ray Tune trial; returns ``<out>/<name>/`` (trials and sweep.json).

    ``address``: an existing Ray cluster (``"auto"``, ``"ray://host:10001"``, ``"host:6379"``);
    None starts a local Ray with ``num_cpus`` CPUs (default: all). Raises RuntimeError naming
    the first failed trial.
    """
    import os

    import ray
    from ray import tune

    root = Path(cfg.out) / cfg.name
    root.mkdir(parents=True, exist_ok=True)
    trials = trial_configs(cfg, root)
    if address is None:
        # local workers import this checkout, as the driver does (a cluster's nodes have dhlearn installed)
        pkg_root = str(Path(__file__).resolve().parent.parent)
        paths = [pkg_root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(paths)}})
    else:
        ray.init(address=address)
    try:
        tuner = tune.Tuner(
            tune.with_resources(_trial, dict(cfg.resources)),
            param_space={"trial": tune.grid_search(trials)},
            tune_config=tune.TuneConfig(max_concurrent_trials=cfg.max_concurrent),
            run_config=_run_config(str(root / "_ray"), cfg.name),
        )
        grid = tuner.fit()
        out = []
        for r in grid:
            conf = r.config["trial"]
            if r.error is not None:
                raise RuntimeError(f"sweep {cfg.name}: trial {conf['_name']} failed: {r.error}")
            out.append({"trial": conf["_name"], "base": conf["base"], "overrides": _overrides(conf),
                        **{m: r.metrics.get(m) for m in ("run_dir",) + METRICS}})
        out.sort(key=lambda t: int(t["trial"].rsplit("_", 1)[1]))
        (root / "sweep.json").write_text(json.dumps({"sweep": cfg.name, "source": cfg.source, "trials": out}, indent=2) + "\n")
        return root
    finally:
        ray.shutdown()


def _run_config(storage: str, name: str) -> Any:
    from ray import tune

    RunConfig = getattr(tune, "RunConfig", None)
    if RunConfig is None:  # Ray < 2.40
        from ray.train import RunConfig
    return RunConfig(storage_path=storage, name=name, verbose=0)
