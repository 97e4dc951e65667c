"""``dhlearn sweep``: sweep files, their trials, and a real 2-trial sweep on a local Ray.

Budget: about 30-60 s on 2 shared cores (Ray's start-up dominates; two ~2 s smoke trainings).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from dhlearn.config import ConfigError
from dhlearn.sweep import apply_overrides, load_sweep, trial_configs

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "configs" / "train" / "smoke_apg.yaml"


def _write(tmp_path, **data):
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump({"name": "s", "base": str(SMOKE), "out": str(tmp_path / "out"), **data}))
    return p


def test_shipped_sweeps_validate_and_expand():
    for p in sorted((ROOT / "configs" / "sweeps").glob("*.yaml")):
        cfg = load_sweep(p)
        trials = trial_configs(cfg, Path("/nowhere"))
        assert len(trials) == len(cfg.bases) * cfg.num_samples * max(1, __import__("math").prod(len(v) for v in cfg.grid.values()))
        assert len({t["_name"] for t in trials}) == len(trials)


def test_grid_and_search_are_reproducible_and_applied(tmp_path):
    p = _write(tmp_path, grid={"seed": [3, 4], "env.num_envs": [8]},
               search={"num_samples": 2, "space": {"apg.learning_rate": {"loguniform": [1e-4, 1e-2]}}})
    a, b = trial_configs(load_sweep(p), tmp_path), trial_configs(load_sweep(p), tmp_path)
    assert a == b and len(a) == 4 and {t["seed"] for t in a} == {3, 4}
    assert all(1e-4 <= t["apg.learning_rate"] <= 1e-2 for t in a)
    data = apply_overrides(yaml.safe_load(SMOKE.read_text()), {"env.num_envs": 8, "apg.window": 3})
    assert data["env"]["num_envs"] == 8 and data["apg"]["window"] == 3 and data["env"]["robot"] == "paper6r"


@pytest.mark.parametrize("data, field", [
    ({"grid": {"seed": []}}, "grid"),
    ({"search": {"num_samples": 0}}, "search.num_samples"),
    ({"search": {"space": {"apg.window": {"gaussian": [1, 2]}}}}, "search.space.apg.window"),
    ({"base": "no_such_recipe.yaml"}, "base"),
    ({"colour": 1}, "colour"),
])
def test_bad_sweep_files_name_the_field(tmp_path, data, field):
    with pytest.raises(ConfigError) as err:
        load_sweep(_write(tmp_path, **data))
    assert err.value.field == field


def test_two_trial_sweep_on_a_local_ray(tmp_path, capsys):
    import ray  # noqa: F401 - in the dev extra: a missing Ray is a failure, not a skip
    from dhlearn.cli import main

    p = _write(tmp_path, grid={"seed": [3, 4]}, max_concurrent=2)
    assert main(["sweep", str(p), "--num-cpus", "2"]) == 0
    root = tmp_path / "out" / "s"
    res = json.loads((root / "sweep.json").read_text())
    assert [t["trial"] for t in res["trials"]] == ["s_1", "s_2"]
    for t, seed in zip(res["trials"], (3, 4)):
        run = Path(t["run_dir"])
        assert run == root / t["trial"]
        for name in ("config.yaml", "model.zip", "eval.json", "learning_curve.png"):
            assert (run / name).is_file(), name
        rep = json.loads((run / "eval.json").read_text())
        assert rep["seed"] == seed and rep["algo"] == "apg" and t["timesteps"] == rep["timesteps"] > 0
        # the trial's recipe is a normal recipe: it loads as one
        from dhlearn.train import load_train_config

        assert load_train_config(run / "config.yaml").seed == seed
    assert "2 trials" in capsys.readouterr().out
