"""solve_lm's settings as one LMOptions object; tests/test_ik.py covers the
solver itself and is unchanged by the split into named steps."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from dhlearn import load_robot
from dhlearn.ik.lm import LMOptions, solve_lm


def test_options_object_and_keywords_give_the_same_result():
    robot = load_robot("paper6r")
    T = robot.fk(robot.random_q(40, torch.Generator().manual_seed(1)))
    opts = LMOptions(max_seeds=8, max_iter=12, rot_weight=0.5)
    a = solve_lm(robot, T, options=opts)
    b = solve_lm(robot, T, max_seeds=8, max_iter=12, rot_weight=0.5)
    c = solve_lm(robot, T, options=dataclasses.replace(opts, max_iter=30), max_iter=12)  # keywords override
    for x, y in ((a, b), (a, c)):
        assert all(torch.equal(getattr(x, f.name), getattr(y, f.name)) for f in dataclasses.fields(x))
    assert a.success_rate >= 0.9, a.success_rate


def test_bad_settings_are_refused():
    robot = load_robot("paper6r")
    T = robot.fk(robot.home)
    with pytest.raises(TypeError, match="max_seed"):
        solve_lm(robot, T, max_seed=3)  # a misspelt setting is not ignored
    with pytest.raises(ValueError, match="max_seeds, max_iter and initial_seeds must be >= 1"):
        LMOptions(max_iter=0)
    assert LMOptions().damping_floor(torch.float64) == 1e-9 and LMOptions(lambda_min=1e-3).damping_floor(torch.float32) == 1e-3
