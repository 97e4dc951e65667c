"""solve_analytic's results follow the target's device, not torch's default device.

The kernels promise "dtype and device follow the input": every tensor a solver makes must be
made on the target's device. On a CPU-only machine that promise is testable by moving torch's
*default* device away from the inputs' (``with torch.device("meta")``): a tensor created without
``device=`` then lands on the meta device and the result no longer lives beside its target. (On a
GPU the same slip puts CPU tensors beside CUDA ones.) The closed-form path only (``fallback=False``):
LM's seed generator is a CPU ``torch.Generator`` whose draws are moved to the target's device, which
a meta default cannot hold.
"""

from __future__ import annotations

import pytest
import torch

import dhlearn
from dhlearn.ik.select import solve_analytic

F64 = torch.float64


@pytest.fixture(scope="module")
def paper():
    return dhlearn.load_robot("paper6r")


def _targets(robot) -> torch.Tensor:
    """Two reachable poses and one 10 m away: (3, 4, 4) float64."""
    q = robot.home.to(F64).unsqueeze(0).repeat(3, 1)
    q[1, 0] += 0.3
    T = robot.fk(q).clone()
    T[2, 0, 3] += 10.0
    return T


def test_results_are_made_on_the_targets_device_not_the_default_one(paper):
    T = _targets(paper)
    ref = solve_analytic(paper, T, fallback=False)  # also warms the robot's cached constants on the CPU
    with torch.device("meta"):
        res = solve_analytic(paper, T, fallback=False)
    for name in ("q", "converged", "pos_err", "rot_err", "iterations", "seeds"):
        got, want = getattr(res, name), getattr(ref, name)
        assert got.device == T.device, name
        assert torch.equal(got, want), name
    assert res.converged.tolist() == [True, True, False]
    assert res.iterations.dtype == torch.long and res.seeds.dtype == torch.long
    assert res.iterations.tolist() == [0, 0, 0] and res.seeds.tolist() == [1, 1, 1]


# ------------------------------------------------- a calibrated arm: closed-form seeded LM (dhlearn/ik/seeded.py)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory, root):
    """paper6r with the elbow link 1.5 mm longer and a 0.6 mm offset: no exact closed form; its
    calibration record names paper6r as the nominal arm (as dhlearn calibrate writes it)."""
    src = (root / "configs" / "robots" / "paper6r.yaml").read_text()
    assert "a: 0.312, d: 0.0," in src
    src = src.replace("name: paper6r", "name: paper6r_cal").replace("a: 0.312, d: 0.0,", "a: 0.3135, d: 0.0006,")
    path = tmp_path_factory.mktemp("cal") / "paper6r_cal.yaml"
    path.write_text(src + "\ncalibration:\n  nominal: paper6r\n")
    return dhlearn.load_robot(path)


def _same(a, b) -> None:
    for name in ("q", "converged", "pos_err", "rot_err", "iterations", "seeds"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("kwargs", [{}, dict(pos_tol=1.0, rot_tol=1.0), dict(pos_tol=1.0), dict(rot_tol=1.0),
                                    dict(max_iter=1, max_seeds=1)])
def test_a_calibrated_arm_is_solved_by_seeded_lm_with_every_setting_handed_on(calibrated, paper, kwargs):
    """solve_analytic on an arm without the closed form is seeded_ik from its nominal arm, with the
    tolerances and LM's settings handed on: the same numbers as calling seeded_ik directly. The
    settings are chosen so that each one changes the result (a tolerance of 1 m or 1 rad accepts
    the closed-form seed of the first target after one iteration; the defaults do not)."""
    from dhlearn.ik.lm import DEFAULT_POS_TOL, DEFAULT_ROT_TOL
    from dhlearn.ik.seeded import seeded_ik

    q = calibrated.random_q(2, torch.Generator().manual_seed(3)).to(F64)
    T = calibrated.fk(q)
    res = solve_analytic(calibrated, T, **kwargs)
    full = dict(pos_tol=DEFAULT_POS_TOL, rot_tol=DEFAULT_ROT_TOL) | kwargs
    _same(res, seeded_ik(calibrated, T, paper, **full))
    assert res.q.shape == (2, 6) and bool(calibrated.within_limits(res.q).all())
    if kwargs:  # each setting matters here: the defaults give other numbers
        default = solve_analytic(calibrated, T)
        assert not torch.equal(res.iterations, default.iterations)
    else:
        assert bool(res.converged.all()) and bool((res.iterations > 0).all())
        assert bool((res.pos_err <= DEFAULT_POS_TOL).all()) and bool((res.rot_err <= DEFAULT_ROT_TOL).all())
    # q0 and fallback are unused on this path
    _same(solve_analytic(calibrated, T, q0=q, fallback=False, **kwargs), res)


def test_a_calibrated_arm_takes_poses_only(calibrated):
    with pytest.raises(ValueError, match=r"^IK target must have shape \(\.\.\., 4, 4\) poses, got \(2, 3\)$"):
        solve_analytic(calibrated, torch.zeros(2, 3, dtype=F64))


def test_an_arm_with_neither_closed_form_nor_nominal_is_refused():
    """UR5 (standard DH, no calibration record): the closed form's own error, not a seeded solve."""
    ur5 = dhlearn.load_robot("ur5")
    T = ur5.fk(torch.zeros(1, 6, dtype=F64))
    with pytest.raises(ValueError, match=r"^analytic IK needs the paper.s 6R structure \(modified DH, 6 joints\); ur5 is standard"):
        solve_analytic(ur5, T)
