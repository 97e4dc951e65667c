"""Calibration's identification (dhlearn/calibrate/identify.py), function by function.

Fast and focused (mutation testing runs it once per mutant; test_calibrate.py fits simulated arms
end to end, seconds a test). Tiny float64 problems whose answer is known independently:

- measurements generated from a known :class:`Geometry` moved by a known perturbation of
  identifiable parameters only, so the fit must return that perturbation (to RECOVER_TOL);
- parameter selection on stub Jacobians built column by column (unit, scaled, zero, dependent,
  a new direction exactly at the tolerance), so which parameters are kept, which are held and
  with which partners is known by construction;
- Levenberg-Marquardt's first steps on a problem that is linear in the free parameters (only DH
  lengths free: the frames do not move), against the damped least squares written as an
  augmented ``lstsq``; the covariance against ``s^2 (J^T W J)^-1`` with an explicit inverse;
- the robust losses against their textbook formulas (Huber, soft-L1) and autograd (weight =
  rho'(s) / s);
- the pose-count check at the minimum and one below, the held-out split's sizes at the rounding
  boundaries, leave-one-out cross-validation against fits on the other poses.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from dhlearn.calibrate import identify as I
from dhlearn.calibrate.identify import (
    DEFAULT_ROT_WEIGHT,
    IDENT_TOL,
    STRUCTURE_POSES,
    Held,
    calibrate,
    check_pose_count,
    fit,
    pose_errors,
    select_parameters,
    start_geometry,
    structural_parameters,
)
from dhlearn.calibrate.io import MeasurementError, Measurements
from dhlearn.calibrate.model import (DEVICE_PARAMS, TOOL_ROT_PARAMS, Geometry, matrix_to_quat, param_names, rigid_fit,
                                     so3_exp)
from dhlearn.config import load_robot_config

F64 = torch.float64
CFG = load_robot_config("paper6r")
NAMES = param_names(6)
EXACT_TOL = 1e-12  # float64 closed forms of O(1) size through a few products
RECOVER_TOL = 1e-9  # m and rad: a noise-free fit returns the perturbation it was generated with
REF_RTOL = 1e-8  # relative: the fit's statistics vs the same quantity computed directly here
HELD_ANGLE = "moves the measurements only as the kept parameters do"
HELD_ZERO = "does not move the measured tool point in these poses"
HELD_DEVICE = "device frame given (--frame base)"
HELD_TOOL_ROT = "tool orientation: a point measurement does not see it"

# paper6r's identifiable sets, from its structure (a rich pose set; test_calibrate checks the
# reasons on a fit): with the device frame free, the first joint's row moves the points as the
# device frame does; z2 || z3 (d3 as d2), alpha4 / a4 as d2 / theta_offset3; the tool point is the
# wrist centre (the wrist angles do not move it) and d6 is tool_z. In the base frame the first
# row is seen. Orientation sees the tool's turn and the wrist angles (theta_offset6 is tool_rz).
DEVICE_SET = ["dev_rx", "dev_ry", "dev_rz", "dev_tx", "dev_ty", "dev_tz", "tool_x", "tool_y", "tool_z", "alpha2",
              "a2", "theta_offset2", "d2", "alpha3", "a3", "theta_offset3", "d4", "a5", "d5", "a6"]
BASE_SET = ["tool_x", "tool_y", "tool_z", "alpha1", "a1", "theta_offset1", "d1", "alpha2", "a2", "theta_offset2",
            "d2", "alpha3", "a3", "theta_offset3", "d4", "a5", "d5", "a6"]
ORIENT_SET = ["dev_rx", "dev_ry", "dev_rz", "dev_tx", "dev_ty", "dev_tz", "tool_x", "tool_y", "tool_z", "tool_rx",
              "tool_ry", "tool_rz", "alpha2", "a2", "theta_offset2", "d2", "alpha3", "a3", "theta_offset3", "alpha4",
              "a4", "theta_offset4", "d4", "alpha5", "a5", "theta_offset5", "d5", "alpha6", "a6"]
# DH lengths and the tool point: the model is linear in them (they do not turn any frame)
LENGTHS = ["tool_x", "tool_y", "tool_z", "a1", "d1", "a2", "d2", "a3", "d4", "a5", "d5", "a6"]


# ----------------------------------------------------------------------------- helpers


def _q(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(CFG.lower, dtype=F64), torch.tensor(CFG.upper, dtype=F64)
    return lo + torch.rand(n, 6, generator=g, dtype=F64) * (hi - lo)


def _delta(names, scale: float, seed: int) -> torch.Tensor:
    d = torch.zeros(len(NAMES), dtype=F64)
    g = torch.Generator().manual_seed(seed)
    for k in names:
        d[NAMES.index(k)] = scale * (0.5 + torch.rand(1, generator=g, dtype=F64)) * (1 if NAMES.index(k) % 2 else -1)
    return d


def _meas(g: Geometry, q: torch.Tensor, *, noise: float = 0.0, orientation: bool = False, seed: int = 0,
          source: str = "<test>") -> Measurements:
    p, R = g.predict(q)
    gen = torch.Generator().manual_seed(seed)
    p = p + noise * torch.randn(p.shape, generator=gen, dtype=F64)
    quat = None
    if orientation:
        quat = matrix_to_quat(so3_exp(noise * torch.randn(p.shape, generator=gen, dtype=F64)) @ R).numpy()
    n = q.shape[0]
    return Measurements(q.numpy(), p.numpy(), quat, np.arange(2, n + 2), source)


def _device_frame() -> tuple[torch.Tensor, torch.Tensor]:
    return so3_exp(torch.tensor([0.4, -0.9, 1.7], dtype=F64)), torch.tensor([1.2, -0.8, 0.6], dtype=F64)


def _dummy(n: int, orientation: bool = False, source: str = "m.csv") -> Measurements:
    """n poses of no particular values (for the count check, which looks at the count only)."""
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)) if orientation else None
    return Measurements(np.zeros((n, 6)), np.zeros((n, 3)), quat, np.arange(2, n + 2), source)


class _StubGeom:
    """What select_parameters reads of a geometry: n_joints and a designed (N, 6, P) Jacobian."""

    n_joints = 6

    def __init__(self, J: torch.Tensor):
        self.J = J

    def jacobian(self, q):
        assert q.shape[0] == self.J.shape[0]
        return self.J


def _stub_from_point_rows(S: torch.Tensor) -> _StubGeom:
    """A (3N, P) matrix of point rows (pose-major) -> a stub whose orientation rows are zero."""
    N = S.shape[0] // 3
    J = torch.zeros(N, 6, S.shape[1], dtype=F64)
    J[:, :3] = S.reshape(N, 3, S.shape[1])
    return _StubGeom(J)


def _col(name: str) -> int:
    return NAMES.index(name)


# ----------------------------------------------------------------------------- small pieces


def test_held_to_dict_rounds_the_partner_coefficients_to_six_places():
    h = Held("d6", "why", (("tool_z", 0.99999987654), ("d2", -0.1234564)))
    assert h.to_dict() == {"name": "d6", "reason": "why", "moves_with": {"tool_z": 1.0, "d2": -0.123456}}
    assert Held("a1", "r").to_dict() == {"name": "a1", "reason": "r", "moves_with": {}}


@pytest.mark.parametrize("frame", ["device", "base"])
@pytest.mark.parametrize("orientation", [False, True])
def test_candidates_leave_out_the_device_frame_in_base_and_the_tool_turn_without_orientation(frame, orientation):
    cand, skip = I._candidates(6, frame, orientation)
    out = (list(DEVICE_PARAMS) if frame == "base" else []) + ([] if orientation else list(TOOL_ROT_PARAMS))
    assert cand == [k for k in NAMES if k not in out]
    assert [h.name for h in skip] == out  # device frame first, then the tool's turn
    assert [h.reason for h in skip] == [HELD_DEVICE if k in DEVICE_PARAMS else HELD_TOOL_ROT for k in out]
    assert all(h.partners == () for h in skip)


def test_stack_keeps_each_poses_rows_together_and_weights_the_orientation_rows():
    J = torch.randn(3, 6, 5, generator=torch.Generator().manual_seed(1), dtype=F64)
    pts = I._stack(J, False, 7.0)
    assert pts.shape == (9, 5)
    assert torch.equal(pts, torch.cat([J[i, :3] for i in range(3)]))
    both = I._stack(J, True, 0.25)
    assert both.shape == (18, 5)
    assert torch.equal(both, torch.cat([torch.cat((J[i, :3], 0.25 * J[i, 3:])) for i in range(3)]))


def test_residual_rows_weight_the_orientation_residual():
    g = Geometry.from_config(CFG)
    q = _q(3, seed=2)
    p, R = g.predict(q)
    dp = torch.tensor([1e-3, -2e-3, 3e-3], dtype=F64)
    w = torch.tensor([0.02, -0.01, 0.03], dtype=F64)
    r3 = I._residual_rows(g, q, p - dp, None, 0.3)
    assert r3.shape == (3, 3) and torch.allclose(r3, dp.expand(3, 3), rtol=0, atol=EXACT_TOL)
    r6 = I._residual_rows(g, q, p - dp, so3_exp(-w) @ R, 0.3)
    assert r6.shape == (3, 6)
    assert torch.allclose(r6[:, :3], dp.expand(3, 3), rtol=0, atol=EXACT_TOL)
    assert torch.allclose(r6[:, 3:], 0.3 * w.expand(3, 3), rtol=0, atol=EXACT_TOL)


# ----------------------------------------------------------------------------- robust losses

SCALE = 0.5e-3
S_POINTS = torch.tensor([0.0, 0.25, 0.5, 0.999999, 1.0, 1.000001, 1.5, 3.0, 100.0], dtype=F64) * SCALE


def _huber(s, c):  # textbook: s^2/2 inside, c (|s| - c/2) outside; weight rho'(s)/s
    return [(0.5 * x * x, 1.0) if x <= c else (c * (x - 0.5 * c), c / x) for x in s.tolist()]


def _soft_l1(s, c):  # scipy's soft_l1 with f_scale c, times 1/2: c^2 (sqrt(1 + (s/c)^2) - 1)
    return [(c * c * (math.sqrt(1 + (x / c) ** 2) - 1), 1 / math.sqrt(1 + (x / c) ** 2)) for x in s.tolist()]


@pytest.mark.parametrize("loss", ["linear", "huber", "soft_l1"])
def test_rho_and_weight_are_the_textbook_losses_below_at_and_above_the_scale(loss):
    rho, w = I._rho_and_weight(S_POINTS, loss, SCALE)
    assert rho.shape == w.shape == S_POINTS.shape and rho.dtype == w.dtype == F64
    ref = {"linear": [(0.5 * x * x, 1.0) for x in S_POINTS.tolist()], "huber": _huber(S_POINTS, SCALE),
           "soft_l1": _soft_l1(S_POINTS, SCALE)}[loss]
    assert rho.tolist() == pytest.approx([r for r, _ in ref], rel=1e-12, abs=0)
    assert w.tolist() == pytest.approx([v for _, v in ref], rel=1e-12, abs=0)
    # the IRLS weight is rho'(s) / s (autograd), away from s = 0
    s = S_POINTS[1:].clone().requires_grad_(True)
    (drho,) = torch.autograd.grad(I._rho_and_weight(s, loss, SCALE)[0].sum(), s)
    assert torch.allclose(drho / s.detach(), w[1:], rtol=1e-10, atol=0)


def test_huber_weight_is_one_up_to_the_scale_and_discounts_above_it():
    _, w = I._rho_and_weight(torch.tensor([SCALE, 2 * SCALE, 4 * SCALE], dtype=F64), "huber", SCALE)
    assert w.tolist() == [1.0, 0.5, 0.25]


def test_unknown_loss_is_refused_naming_the_choices():
    with pytest.raises(ValueError, match=r"^unknown loss 'cauchy' \(choose from linear, huber, soft_l1\)$"):
        I._rho_and_weight(torch.zeros(1, dtype=F64), "cauchy", SCALE)


# ----------------------------------------------------------------------------- parameter selection


def _basis_design():
    """Point rows of a 12-pose stub (36 rows) with every candidate (device frame, no orientation:
    33 columns) designed. Each kept column is a scaled standard basis vector of its own row (its
    position among the non-zero columns), so the QR is exact and the answer known."""
    cand, _ = I._candidates(6, "device", False)
    S = torch.zeros(36, len(NAMES), dtype=F64)
    plan = {  # name -> the column, as a function of the basis vectors e(row)
        "theta_offset4": "zero",
        "alpha5": "tiny_zero",  # norm exactly 1e-12 x the largest: does not move the point
        "theta_offset5": "tiny_kept",  # one step above it: a new direction, kept
        "d6": "dup_tool_z",  # -2.5 x tool_z's column: tool_z with coefficient -1
        "d3": "combo4",  # four earlier columns: the three largest are the partners
        "alpha4": "combo_keep",  # 1, 0.8, 0.051: the last just above 5 % of the largest (not of 1)
        "a4": "combo_cut",  # 1, 0.049: the last just below 5 % of the largest
        "theta_offset6": "zero",
    }
    e = lambda r: torch.eye(36, dtype=F64)[r]  # noqa: E731
    big = 8.0  # the largest column norm (alpha2's)
    pos = 0
    rows_of = {}
    for name in cand:
        kind = plan.get(name, "basis")
        c = _col(name)
        if kind in ("zero", "tiny_zero"):  # not in the QR: no row of their own
            if kind == "tiny_zero":
                S[:, c] = (1e-12 * big) * e(pos)
            continue
        if kind == "basis":
            scale = big if name == "alpha2" else 10.0 ** ((pos % 4) - 3) * 0.7
            S[:, c] = scale * e(pos)
            rows_of[name] = pos
        elif kind == "tiny_kept":
            S[:, c] = np.nextafter(1e-12 * big, 1.0) * e(pos)
            rows_of[name] = pos
        elif kind == "dup_tool_z":
            S[:, c] = -2.5 * S[:, _col("tool_z")]
        elif kind == "combo4":
            S[:, c] = 3.0 * (1.0 * e(rows_of["dev_tx"]) + 0.6 * e(rows_of["tool_x"]) - 0.3 * e(rows_of["a2"])
                             + 0.2 * e(rows_of["dev_rx"]))
        elif kind == "combo_keep":
            S[:, c] = 1.0 * e(rows_of["d2"]) + 0.8 * e(rows_of["alpha3"]) - 0.051 * e(rows_of["a3"])
        elif kind == "combo_cut":
            S[:, c] = 1.0 * e(rows_of["d2"]) - 0.049 * e(rows_of["a3"])
        pos += 1
    return S


def test_select_keeps_new_directions_and_holds_zero_and_dependent_columns_with_their_partners():
    S = _basis_design()
    assert float(torch.linalg.vector_norm(S, dim=0).max()) == 8.0
    free, held = select_parameters(_stub_from_point_rows(S), torch.zeros(12, 6, dtype=F64))
    held_names = ["tool_rx", "tool_ry", "tool_rz", "d3", "alpha4", "a4", "theta_offset4", "alpha5", "theta_offset6",
                  "d6"]
    assert [h.name for h in held] == held_names  # in param_names order
    assert free == [k for k in NAMES if k not in held_names]  # theta_offset5 (one step above zero) kept
    h = {x.name: x for x in held}
    for k in ("theta_offset4", "alpha5", "theta_offset6"):
        assert h[k].reason == HELD_ZERO and h[k].partners == ()
    for k in ("tool_rx", "tool_ry", "tool_rz"):
        assert h[k].reason == HELD_TOOL_ROT
    # coefficients on unit-norm columns: the dependent column's own unit components
    assert h["d6"].reason == HELD_ANGLE
    assert [p for p, _ in h["d6"].partners] == ["tool_z"] and h["d6"].partners[0][1] == pytest.approx(-1, abs=1e-14)
    n4 = math.sqrt(1 + 0.36 + 0.09 + 0.04)
    assert [p for p, _ in h["d3"].partners] == ["dev_tx", "tool_x", "a2"]  # largest first, three at most
    assert [c for _, c in h["d3"].partners] == pytest.approx([1 / n4, 0.6 / n4, -0.3 / n4], abs=1e-14)
    n3 = math.sqrt(1 + 0.64 + 0.051 ** 2)
    assert [p for p, _ in h["alpha4"].partners] == ["d2", "alpha3", "a3"]  # 0.051 > 5 % of the largest
    assert [c for _, c in h["alpha4"].partners] == pytest.approx([1 / n3, 0.8 / n3, -0.051 / n3], abs=1e-14)
    n2 = math.sqrt(1 + 0.049 ** 2)
    assert h["a4"].partners == (("d2", pytest.approx(1 / n2, abs=1e-14)),)  # a3's 0.049 < 5 % of the largest


def _threshold_design(y: float, x: float = 3.0):
    """Device-frame candidates all unit basis columns but theta_offset2 = x e_dev_tx + y e_new."""
    cand, _ = I._candidates(6, "device", False)
    S = torch.zeros(36, len(NAMES), dtype=F64)
    for pos, name in enumerate(cand):
        S[pos, _col(name)] = 1.0
    c = _col("theta_offset2")
    S[:, c] = 0.0
    S[cand.index("dev_tx"), c] = x
    S[cand.index("theta_offset2"), c] = y
    return _stub_from_point_rows(S)


def test_new_direction_exactly_at_the_tolerance_is_held_and_one_step_below_it_kept():
    q = torch.zeros(12, 6, dtype=F64)
    g = _threshold_design(4.0)  # unit column (0.6, 0.8): new direction 0.8, exactly
    free, held = select_parameters(g, q, tol=0.8)
    assert "theta_offset2" not in free
    assert [(h.reason, h.partners[0][0]) for h in held if h.name == "theta_offset2"] == [(HELD_ANGLE, "dev_tx")]
    free, _ = select_parameters(g, q, tol=float(np.nextafter(0.8, 0.0)))
    assert "theta_offset2" in free and len(free) == 33


@pytest.mark.parametrize("factor, kept", [(2.0, True), (0.5, False)])
def test_default_tolerance_is_ident_tol(factor, kept):
    y = factor * IDENT_TOL  # new direction y / sqrt(1 + y^2) ~ y
    free, _ = select_parameters(_threshold_design(y, x=1.0), torch.zeros(12, 6, dtype=F64))
    assert ("theta_offset2" in free) is kept


def test_fewer_rows_than_columns_keeps_as_many_as_there_are_rows():
    """2 poses (6 rows) and 33 candidates: the first six independent columns are kept, the rest
    (in their span, however generic) held with partners."""
    cand, _ = I._candidates(6, "device", False)
    S = torch.randn(6, len(NAMES), generator=torch.Generator().manual_seed(3), dtype=F64)
    S[:, [_col(k) for k in cand[:6]]] = torch.eye(6, dtype=F64) * 2.0
    S[:, _col("a6")] = 0.0  # and a zero column is still the "does not move" kind
    free, held = select_parameters(_stub_from_point_rows(S), torch.zeros(2, 6, dtype=F64))
    assert free == cand[:6]
    h = {x.name: x for x in held}
    assert h["a6"].reason == HELD_ZERO
    assert all(h[k].reason == HELD_ANGLE and len(h[k].partners) >= 1 for k in cand[6:] if k != "a6")
    assert len(held) == len(NAMES) - 6


def test_orientation_rows_count_and_are_weighted_by_rot_weight():
    """A column seen only in the orientation rows, and one whose new direction lies there
    (1e-4 rad per unit: weighted 0.1 m/rad, 1e-5 > IDENT_TOL; weighted 1e-3, 1e-7 < IDENT_TOL)."""
    cand, _ = I._candidates(6, "device", True)
    N = 12
    J = torch.zeros(N, 6, len(NAMES), dtype=F64)
    flat = lambda pos: (pos // 6, pos % 6)  # noqa: E731  (pose, row) of the stacked row pos
    for pos, name in enumerate(cand):  # 36 columns: rows of poses 0..5; pose 11 is left free
        i, r = flat(pos if name != "d6" else cand.index("tool_x"))
        J[i, r, _col(name)] = 1.0
    assert flat(cand.index("tool_x"))[1] < 3  # a point row
    J[11, 5, _col("d6")] = 1e-4  # d6: along tool_x's row, and 1e-4 in an orientation row of its own
    J[:, :, _col("theta_offset6")] = 0.0
    J[11, 3, _col("theta_offset6")] = 1.0  # orientation only
    q = torch.zeros(N, 6, dtype=F64)
    free, _ = select_parameters(_StubGeom(J), q, orientation=True)
    assert "d6" in free and "theta_offset6" in free and {"tool_rx", "tool_ry", "tool_rz"} <= set(free)
    free, held = select_parameters(_StubGeom(J), q, orientation=True, rot_weight=1e-3)
    assert "d6" not in free and "theta_offset6" in free and len(free) == len(cand) - 1
    free, held = select_parameters(_StubGeom(J), q, orientation=False)
    h = {x.name: x for x in held}
    assert h["theta_offset6"].reason == HELD_ZERO and h["tool_rx"].reason == HELD_TOOL_ROT


def test_base_frame_holds_the_device_frame_and_sees_the_first_joint():
    free, held = select_parameters(Geometry.from_config(CFG), _q(30, seed=4), frame="base")
    assert free == BASE_SET
    h = {x.name: x for x in held}
    assert all(h[k].reason == HELD_DEVICE for k in DEVICE_PARAMS)
    assert h["d6"].partners[0][0] == "tool_z" and h["d6"].partners[0][1] == pytest.approx(1, abs=1e-9)


# ----------------------------------------------------------------------------- structural set


def test_structural_parameters_of_paper6r_for_each_frame_and_measurement(monkeypatch):
    monkeypatch.setattr(I, "_STRUCTURAL", {})
    # asked in an order where a cache key missing the frame or the orientation would answer wrongly
    assert structural_parameters(CFG, frame="base") == BASE_SET
    assert structural_parameters(CFG) == DEVICE_SET
    assert structural_parameters(CFG, orientation=True) == ORIENT_SET
    assert structural_parameters(CFG, frame="base") == BASE_SET
    assert len(I._STRUCTURAL) == 3


def test_structural_poses_are_many_random_in_limit_poses_and_the_limits_key_the_cache(monkeypatch):
    monkeypatch.setattr(I, "_STRUCTURAL", {})
    seen = []
    real = I.select_parameters

    def spy(geom, q, **kw):
        seen.append((q, kw))
        return real(geom, q, **kw)

    monkeypatch.setattr(I, "select_parameters", spy)
    structural_parameters(CFG, frame="base", orientation=True)
    (q, kw), = seen
    assert kw == {"frame": "base", "orientation": True}
    lo, hi = torch.tensor(CFG.lower, dtype=F64), torch.tensor(CFG.upper, dtype=F64)
    assert q.shape == (STRUCTURE_POSES, 6) and q.dtype == F64
    assert bool(((q >= lo) & (q <= hi)).all())
    span = (q.max(0).values - q.min(0).values) / (hi - lo)
    assert bool((span > 0.9).all())  # spread over each joint's whole range
    structural_parameters(CFG, frame="base", orientation=True)
    assert len(seen) == 1  # cached
    narrow = dataclasses.replace(CFG, joints=(dataclasses.replace(CFG.joints[0], upper=0.1),) + tuple(CFG.joints[1:]))
    structural_parameters(narrow, frame="base", orientation=True)
    assert len(seen) == 2  # other limits (the same geometry hash): another pose set
    q2, _ = seen[1]
    assert float(q2[:, 0].max()) <= 0.1


# ----------------------------------------------------------------------------- pose count


@pytest.mark.parametrize("frame, orientation, n_struct, k, need", [
    ("device", False, 20, 3, 7),   # 7 x 3 = 21 > 20; 6 x 3 = 18
    ("base", False, 18, 3, 7),     # 6 x 3 = 18: exactly as many values as parameters is too few
    ("device", True, 29, 6, 5),    # 5 x 6 = 30 > 29; 4 x 6 = 24
])
def test_pose_count_at_the_minimum_and_one_below(frame, orientation, n_struct, k, need):
    check_pose_count(CFG, _dummy(need, orientation), frame=frame)
    n = need - 1
    msg = (f"m.csv: {n} poses give {n * k} values for {n_struct} identifiable parameters of paper6r: "
           f"measure at least {need} poses; 30 or more for a good fit")
    with pytest.raises(MeasurementError) as e:
        check_pose_count(CFG, _dummy(n, orientation), frame=frame)
    assert str(e.value) == msg


def test_pose_count_names_what_was_held_out_and_the_remedy():
    with pytest.raises(MeasurementError) as e:
        check_pose_count(CFG, _dummy(6), held_out=3)
    assert str(e.value) == ("m.csv: 6 poses left after holding out 3 for validation give 18 values for 20 "
                            "identifiable parameters of paper6r: measure at least 10 poses (or use --holdout 0); "
                            "30 or more for a good fit")
    with pytest.raises(MeasurementError) as e:
        check_pose_count(CFG, _dummy(6), held_out=6, remedy="fewer --folds")
    assert str(e.value).endswith("measure at least 13 poses (or use fewer --folds); 30 or more for a good fit")


@pytest.mark.parametrize("n_struct, good", [(29, 30), (30, 33)])  # need 10 -> 30; need 11 -> 33
def test_pose_count_advice_is_three_times_the_minimum_or_30(monkeypatch, n_struct, good):
    monkeypatch.setattr(I, "structural_parameters", lambda *a, **k: [f"p{i}" for i in range(n_struct)])
    with pytest.raises(MeasurementError) as e:
        check_pose_count(CFG, _dummy(2))
    assert str(e.value).endswith(f"measure at least {n_struct // 3 + 1} poses; {good} or more for a good fit")


# ----------------------------------------------------------------------------- start geometry


def test_start_geometry_in_the_base_frame_is_the_nominal_geometry():
    meas = _meas(Geometry.from_config(CFG, *_device_frame()), _q(5, seed=5))
    g = start_geometry(CFG, meas, "base")
    n = Geometry.from_config(CFG)
    for a in ("dh", "tool_xyz", "tool_R", "dev_R", "dev_t"):
        assert torch.equal(getattr(g, a), getattr(n, a)), a


@pytest.mark.parametrize("n, orientation", [(3, False), (1, True), (2, True)])
def test_start_geometry_registers_the_device_frame_exactly(n, orientation):
    """Data of the nominal arm seen from a known device frame: the registration is that frame,
    from points (3 poses) or from orientations (1 or 2 poses: two points leave a turn free)."""
    R, t = _device_frame()
    meas = _meas(Geometry.from_config(CFG, R, t), _q(n, seed=6), orientation=orientation)
    g = start_geometry(CFG, meas)
    assert torch.allclose(g.dev_R, R, rtol=0, atol=1e-9) and torch.allclose(g.dev_t, t, rtol=0, atol=1e-9)
    n0 = Geometry.from_config(CFG)
    assert torch.equal(g.dh, n0.dh) and torch.equal(g.tool_xyz, n0.tool_xyz) and torch.equal(g.tool_R, n0.tool_R)


@pytest.mark.parametrize("n", [1, 2])
def test_start_geometry_from_fewer_than_three_points_is_their_rigid_fit(n):
    """Without orientations the points are registered however few (the pose count check stands
    before a fit); the orientation average is only for oriented poses."""
    R, t = _device_frame()
    q = _q(n, seed=6)
    meas = _meas(Geometry.from_config(CFG, R, t), q)
    g = start_geometry(CFG, meas)
    R_ref, t_ref = rigid_fit(Geometry.from_config(CFG).base_points(q), torch.as_tensor(meas.p))
    assert torch.equal(g.dev_R, R_ref) and torch.equal(g.dev_t, t_ref)


def test_start_geometry_with_three_oriented_poses_registers_the_points():
    """From three poses on, the points are registered (Kabsch), even with orientations: on a
    built arm that differs from the orientation average."""
    R, t = _device_frame()
    true = Geometry.from_config(CFG, R, t).apply(_delta(["a2", "d4", "theta_offset2"], 5e-3, seed=7))
    q = _q(3, seed=8)
    meas = _meas(true, q, orientation=True)
    g = start_geometry(CFG, meas)
    R_ref, t_ref = rigid_fit(Geometry.from_config(CFG).base_points(q), torch.as_tensor(meas.p))
    assert torch.allclose(g.dev_R, R_ref, rtol=0, atol=EXACT_TOL) and torch.allclose(g.dev_t, t_ref, rtol=0,
                                                                                      atol=EXACT_TOL)
    two = start_geometry(CFG, meas.subset(np.arange(2)))  # orientation average
    assert float((two.dev_R - g.dev_R).abs().max()) > 1e-4


# ----------------------------------------------------------------------------- the fit


def test_fit_refuses_a_bad_frame_and_an_unknown_loss_before_counting_poses():
    meas = _dummy(2)
    with pytest.raises(ValueError, match=r"^frame must be 'device' or 'base', got 'tool'$"):
        fit(CFG, meas, frame="tool")
    with pytest.raises(ValueError, match=r"^unknown loss 'l2'"):
        fit(CFG, meas, loss="l2")
    with pytest.raises(MeasurementError, match=r"^m\.csv: 2 poses give 6 values for 20 identifiable"):
        fit(CFG, meas)


@pytest.mark.parametrize("frame", ["base", "device"])
def test_fit_recovers_the_perturbation_the_data_was_made_with(frame):
    """Noise-free points of the nominal arm moved by 1-3 mm / mrad in every identifiable DH and
    tool parameter (and, for frame="device", seen from a known device frame): every free parameter
    returns to its true value, every held one stays nominal."""
    dev = _device_frame() if frame == "device" else (None, None)
    ident = [k for k in (BASE_SET if frame == "base" else DEVICE_SET) if not k.startswith("dev_")]
    d = _delta(ident, 2e-3, seed=9)
    true = Geometry.from_config(CFG, *dev).apply(d)
    meas = _meas(true, _q(12, seed=10))
    f = fit(CFG, meas, frame=frame)
    assert f.free == (BASE_SET if frame == "base" else DEVICE_SET)
    nominal = Geometry.from_config(CFG)
    for k in NAMES[6:9] + NAMES[12:]:
        ref = true.value(k) if k in f.free else nominal.value(k)
        assert abs(f.geometry.value(k) - ref) < RECOVER_TOL, k
    if frame == "device":
        assert torch.allclose(f.geometry.dev_R, dev[0], rtol=0, atol=RECOVER_TOL)
        assert torch.allclose(f.geometry.dev_t, dev[1], rtol=0, atol=RECOVER_TOL)
        st = start_geometry(CFG, meas)
        assert torch.equal(f.start.dev_R, st.dev_R) and torch.equal(f.start.dev_t, st.dev_t)
    else:
        assert torch.equal(f.geometry.dev_R, torch.eye(3, dtype=F64)) and torch.equal(f.start.dh, nominal.dh)
        assert all(h.reason == HELD_DEVICE for h in f.held if h.name in DEVICE_PARAMS)
    assert f.sigma < 1e-10 and f.cost_history[-1] < 1e-20 < f.cost_history[0]
    assert all(b <= a for a, b in zip(f.cost_history, f.cost_history[1:]))
    assert len(f.cost_history) == f.iterations + 1 and 1 < f.iterations < I._MAX_ITER
    assert f.orientation is False and f.wall_s > 0
    assert len(f.singular_values) == len(f.free) and set(f.std) == set(f.free)
    assert f.condition == pytest.approx(f.singular_values[0] / f.singular_values[-1], rel=1e-15)


def test_fit_with_orientation_recovers_the_tools_turn():
    ident = [k for k in ORIENT_SET if not k.startswith("dev_")]
    true = Geometry.from_config(CFG, *_device_frame()).apply(_delta(ident, 2e-3, seed=11))
    f = fit(CFG, _meas(true, _q(8, seed=12), orientation=True))
    assert f.free == ORIENT_SET and f.orientation is True
    assert torch.allclose(f.geometry.tool_R, true.tool_R, rtol=0, atol=RECOVER_TOL)
    for k in ident:
        if k not in TOOL_ROT_PARAMS:
            assert abs(f.geometry.value(k) - true.value(k)) < RECOVER_TOL, k


def test_fit_at_the_exact_solution_stops_after_one_try(monkeypatch):
    """No step lowers a zero cost: every try fails, lam grows by 4 from 1e-3 until it reaches 1e12
    (ceil(log4(1e15)) = 25 tries), and the fit returns the start after one iteration."""
    evaluated = []
    real = I._residual_rows

    def spy(g, *a):
        evaluated.append(g)
        return real(g, *a)

    monkeypatch.setattr(I, "_residual_rows", spy)
    f = fit(CFG, _meas(Geometry.from_config(CFG), _q(8, seed=13)), frame="base")
    assert f.iterations == 1 and f.cost_history == [0.0, 0.0]
    assert torch.equal(f.geometry.dh, f.start.dh) and f.sigma == 0.0
    assert len(evaluated) == 1 + math.ceil(math.log(1e12 / 1e-3, 4)) == 26  # the start, then each try


def test_fit_passes_its_frame_orientation_and_rot_weight_to_the_selection(monkeypatch):
    seen = []
    real = I.select_parameters

    def spy(geom, q, **kw):
        seen.append((geom, q, kw))
        return real(geom, q, **kw)

    monkeypatch.setattr(I, "select_parameters", spy)
    meas = _meas(Geometry.from_config(CFG), _q(6, seed=14), orientation=True)
    f = fit(CFG, meas, frame="base", rot_weight=0.3, max_iter=1, check_count=False)
    (geom, q, kw), = seen
    assert kw == {"frame": "base", "orientation": True, "rot_weight": 0.3}
    assert geom is f.start and torch.equal(q, torch.as_tensor(meas.q))


def _linear_problem(monkeypatch, n=8, noise=1e-4, blunder=3e-3, free=None):
    """Base frame, only DH lengths free: the model is linear in them. Truth: the nominal arm moved
    by 1-3 mm in those lengths; points with noise, one pose with a blunder."""
    free = list(LENGTHS if free is None else free)
    monkeypatch.setattr(I, "select_parameters", lambda *a, **k: (list(free), []))
    true = Geometry.from_config(CFG).apply(_delta(free, 2e-3, seed=15))
    q = _q(n, seed=16)
    meas = _meas(true, q, noise=noise, seed=17)
    p = meas.p.copy()
    p[1] += blunder
    meas = Measurements(meas.q, p, None, meas.rows, meas.source)
    g0 = Geometry.from_config(CFG)
    A = I._stack(g0.jacobian(q), False, DEFAULT_ROT_WEIGHT)[:, [NAMES.index(k) for k in free]]
    r0 = g0.residuals(q, torch.as_tensor(p))
    return meas, A, r0, free


def _rho_sum(r, loss, c):
    s = torch.linalg.vector_norm(r, dim=1).tolist()
    ref = {"linear": [(0.5 * x * x, 1.0) for x in s], "huber": _huber(torch.tensor(s, dtype=F64), c),
           "soft_l1": _soft_l1(torch.tensor(s, dtype=F64), c)}[loss]
    return sum(v for v, _ in ref), torch.tensor([w for _, w in ref], dtype=F64)


def _marquardt(A, r, w, lam):
    """argmin_d  sum_i w_i |r_i + A_i d|^2 + lam |diag(D) d|^2, D the weighted columns' norms."""
    sw = w.sqrt().repeat_interleave(3)
    Aw = A * sw[:, None]
    D = torch.linalg.vector_norm(Aw, dim=0)
    aug = torch.cat((Aw, math.sqrt(lam) * torch.diag(D)))
    rhs = torch.cat((-(r.reshape(-1) * sw), torch.zeros(A.shape[1], dtype=F64)))
    return torch.linalg.lstsq(aug, rhs[:, None], driver="gelsd").solution[:, 0]


@pytest.mark.parametrize("loss, scale", [("linear", I.DEFAULT_LOSS_SCALE), ("huber", I.DEFAULT_LOSS_SCALE),
                                         ("huber", 1e-5)])  # weights ~3e-3: weighted columns' norms < 1
def test_first_lm_steps_are_the_damped_weighted_least_squares(monkeypatch, loss, scale):
    """Marquardt's first two steps (lam = 1e-3, then 1e-3 / 3 after a success; a failed try
    multiplies lam by 4), with the IRLS weights of the current residuals."""
    meas, A, r, _ = _linear_problem(monkeypatch)
    kw = {} if scale == I.DEFAULT_LOSS_SCALE else {"loss_scale": scale}
    f = fit(CFG, meas, frame="base", loss=loss, max_iter=2, **kw)
    costs = []
    cost, w = _rho_sum(r, loss, scale)
    costs.append(cost)
    lam = 1e-3
    for _ in range(2):
        while True:
            d = _marquardt(A, r, w, lam)
            r_new = r + (A @ d).reshape(-1, 3)
            c_new, w_new = _rho_sum(r_new, loss, scale)
            if c_new < cost:
                r, cost, w, lam = r_new, c_new, w_new, lam / 3
                break
            lam *= 4
        costs.append(cost)
    assert f.iterations == 2 and f.cost_history == pytest.approx(costs, rel=1e-9, abs=0)
    if loss == "huber":
        assert float(w.min()) < 1  # the blunder is discounted: the weights mattered
    if scale < 1e-4:
        assert float(torch.linalg.vector_norm(A * w.sqrt().repeat_interleave(3)[:, None], dim=0).max()) < 1


def test_fit_returns_the_least_squares_minimum(monkeypatch):
    """The linear problem's minimum in closed form (lstsq of A d = -r0): the fit stops there, not
    merely near it (to LS_TOL, a millionth of the smallest standard deviation)."""
    meas, A, r0, free = _linear_problem(monkeypatch)
    d = torch.linalg.lstsq(A, -r0.reshape(-1, 1), driver="gelsd").solution[:, 0]
    f = fit(CFG, meas, frame="base")
    g0 = Geometry.from_config(CFG)
    LS_TOL = 1e-6 * min(f.std.values())
    assert max(abs(f.geometry.value(k) - g0.value(k) - float(d[i])) for i, k in enumerate(free)) < LS_TOL


@pytest.mark.parametrize("loss", ["huber", "soft_l1"])
def test_robust_fit_stops_where_the_weighted_gradient_vanishes(monkeypatch, loss):
    """IRLS's fixed point: sum_i w_i A_i^T r_i = 0 with the weights of the final residuals (to a
    millionth of the gradient at the start)."""
    meas, A, r0, free = _linear_problem(monkeypatch)
    f = fit(CFG, meas, frame="base", loss=loss, loss_scale=1e-3)
    q = torch.as_tensor(meas.q)
    grad = []
    for r in (r0, f.geometry.residuals(q, torch.as_tensor(meas.p))):
        _, w = _rho_sum(r, loss, 1e-3)
        grad.append(A.T @ (r * w[:, None]).reshape(-1))
    assert float(grad[0].norm()) > 0 and float(grad[1].norm()) < 1e-6 * float(grad[0].norm())


@pytest.mark.parametrize("loss", ["linear", "huber", "soft_l1"])
def test_covariance_is_s2_times_the_inverse_weighted_normal_matrix(monkeypatch, loss):
    """At the solution: std_k = sqrt(s^2 [(A^T W A)^-1]_kk), s^2 = sum w_i |r_i|^2 / (3N - P);
    singular values of the column-normalised sqrt(W) A, largest first; condition their ratio."""
    meas, A, _, free = _linear_problem(monkeypatch)
    f = fit(CFG, meas, frame="base", loss=loss, loss_scale=1e-3)
    q = torch.as_tensor(meas.q)
    r = f.geometry.residuals(q, torch.as_tensor(meas.p))
    _, w = _rho_sum(r, loss, 1e-3)
    if loss != "linear":
        assert float(w.min()) < 0.9
    sw = w.sqrt().repeat_interleave(3)[:, None]
    Aw = A * sw
    s2 = float((w * (r * r).sum(1)).sum()) / (A.shape[0] - len(free))
    cov = s2 * torch.linalg.inv(Aw.T @ Aw)
    assert f.sigma == pytest.approx(math.sqrt(s2), rel=REF_RTOL)
    assert [f.std[k] for k in free] == pytest.approx(torch.diagonal(cov).sqrt().tolist(), rel=REF_RTOL)
    sv = np.linalg.svd((Aw / torch.linalg.vector_norm(Aw, dim=0)).numpy(), compute_uv=False)
    assert f.singular_values == pytest.approx(sv.tolist(), rel=REF_RTOL)
    assert f.condition == pytest.approx(sv[0] / sv[-1], rel=REF_RTOL)
    assert f.free == free and f.held == []


def test_covariance_with_orientation_weights_the_rotation_rows():
    ident = [k for k in ORIENT_SET if not k.startswith("dev_")]
    true = Geometry.from_config(CFG).apply(_delta(ident, 2e-3, seed=18))
    meas = _meas(true, _q(10, seed=19), noise=1e-4, orientation=True, seed=20)
    f = fit(CFG, meas, frame="base", rot_weight=0.2)
    q = torch.as_tensor(meas.q)
    Rm = torch.as_tensor(I._tensors(meas)[2])
    r = f.geometry.residuals(q, torch.as_tensor(meas.p), Rm)
    r = torch.cat((r[:, :3], 0.2 * r[:, 3:]), 1)
    J = f.geometry.jacobian(q)
    A = torch.cat((J[:, :3], 0.2 * J[:, 3:]), 1).reshape(-1, len(NAMES))[:, [NAMES.index(k) for k in f.free]]
    s2 = float((r * r).sum()) / (A.shape[0] - len(f.free))
    cov = s2 * torch.linalg.inv(A.T @ A)
    assert f.sigma == pytest.approx(math.sqrt(s2), rel=1e-6)
    assert [f.std[k] for k in f.free] == pytest.approx(torch.diagonal(cov).sqrt().tolist(), rel=1e-6)
    norms = torch.linalg.vector_norm(A, dim=0)
    assert float(norms.min()) < 1  # the tool's turn is seen through 0.2 m/rad rows only
    sv = np.linalg.svd((A / norms).numpy(), compute_uv=False)
    assert f.singular_values == pytest.approx(sv.tolist(), rel=1e-6)


@pytest.mark.parametrize("n_free, dof", [(11, 1), (12, 1)])  # 12 rows: one redundant, none (clamped to 1)
def test_degrees_of_freedom_at_their_lower_bound(monkeypatch, n_free, dof):
    meas, A, _, free = _linear_problem(monkeypatch, n=4, free=LENGTHS[:n_free])
    f = fit(CFG, meas, frame="base", check_count=False)
    r = f.geometry.residuals(torch.as_tensor(meas.q), torch.as_tensor(meas.p))
    ssr = float((r * r).sum())
    assert f.sigma == pytest.approx(math.sqrt(ssr / dof), rel=1e-6, abs=1e-12)
    if n_free == 11:
        assert ssr > 1e-8  # one redundant equation: the blunder leaves a residual


def test_max_iter_bounds_the_iterations():
    true = Geometry.from_config(CFG).apply(_delta(BASE_SET, 2e-3, seed=21))
    meas = _meas(true, _q(10, seed=22))
    for m in (0, 1, 2):
        f = fit(CFG, meas, frame="base", max_iter=m)
        assert f.iterations == m and len(f.cost_history) == m + 1
        if m == 0:  # no step: the start, with its statistics
            assert torch.equal(f.geometry.dh, f.start.dh) and f.sigma > 1e-4
        else:
            assert f.cost_history[-1] < f.cost_history[0]


# ----------------------------------------------------------------------------- errors and merging


def test_pose_errors_are_the_distances_and_angles_to_the_measurements():
    g = Geometry.from_config(CFG)
    q = _q(4, seed=23)
    p, R = g.predict(q)
    lengths = torch.tensor([1e-3, 2e-3, 0.0, 5e-4], dtype=F64)
    u = torch.randn(4, 3, generator=torch.Generator().manual_seed(24), dtype=F64)
    off = u / u.norm(dim=1, keepdim=True) * lengths[:, None]
    w = torch.tensor([[0.01, 0, 0], [0, -0.02, 0], [0, 0, 0.005], [0.003, 0.004, 0]], dtype=F64)
    rows = np.array([5, 9, 2, 7])
    m = Measurements(q.numpy(), (p - off).numpy(), None, rows, "x")
    e = pose_errors(g, m)
    assert set(e) == {"rms_m", "max_m", "per_pose_m", "rows"}
    assert e["per_pose_m"] == pytest.approx(lengths.tolist(), rel=1e-9, abs=1e-15)
    assert e["rms_m"] == pytest.approx(math.sqrt(float((lengths ** 2).mean())), rel=1e-9)
    assert e["max_m"] == pytest.approx(2e-3, rel=1e-9) and e["rows"] == [5, 9, 2, 7]
    assert all(type(v) is int for v in e["rows"])
    mo = Measurements(q.numpy(), (p - off).numpy(), matrix_to_quat(so3_exp(-w) @ R).numpy(), rows, "x")
    eo = pose_errors(g, mo)
    ang = w.norm(dim=1)
    assert eo["per_pose_m"] == pytest.approx(lengths.tolist(), rel=1e-9, abs=1e-15)
    assert eo["rot_rms_rad"] == pytest.approx(math.sqrt(float((ang ** 2).mean())), rel=1e-8)
    assert eo["rot_max_rad"] == pytest.approx(0.02, rel=1e-8)


def test_merge_errors_puts_each_pose_back_in_place_and_weights_the_folds_by_size():
    a = {"rms_m": 0.0, "max_m": 3.0, "per_pose_m": [1.0, 3.0, 2.0], "rows": [10, 30, 40],
         "rot_rms_rad": 0.1, "rot_max_rad": 0.2}
    b = {"rms_m": 0.0, "max_m": 4.0, "per_pose_m": [4.0], "rows": [20], "rot_rms_rad": 0.4, "rot_max_rad": 0.5}
    out = I._merge_errors([(np.array([0, 2, 3]), a), (np.array([1]), b)], 4)
    assert out["per_pose_m"] == [1.0, 4.0, 3.0, 2.0] and out["rows"] == [10, 20, 30, 40]
    assert all(type(v) is int for v in out["rows"])  # file line numbers, as integers in the report
    assert out["rms_m"] == pytest.approx(math.sqrt((1 + 16 + 9 + 4) / 4), rel=1e-15)
    assert out["max_m"] == 4.0
    assert out["rot_rms_rad"] == pytest.approx(math.sqrt((3 * 0.01 + 1 * 0.16) / 4), rel=1e-15)
    assert out["rot_max_rad"] == 0.5
    b2 = {k: v for k, v in b.items() if not k.startswith("rot")}
    out = I._merge_errors([(np.array([0, 2, 3]), a), (np.array([1]), b2)], 4)
    assert set(out) == {"rms_m", "max_m", "per_pose_m", "rows"}


# ----------------------------------------------------------------------------- calibrate


def _built(n: int, noise: float = 1e-4, seed: int = 25, frame: str = "device") -> Measurements:
    """A built arm (identifiable DH and tool errors of 1-3 mm / mrad) seen from a device frame
    (or measured in the base frame)."""
    ident = [k for k in (DEVICE_SET if frame == "device" else BASE_SET) if not k.startswith("dev_")]
    dev = _device_frame() if frame == "device" else (None, None)
    true = Geometry.from_config(CFG, *dev).apply(_delta(ident, 2e-3, seed=seed))
    return _meas(true, _q(n, seed=seed + 1), noise=noise, seed=seed + 2, source="cal.csv")


def test_calibrate_refuses_holdout_and_folds_out_of_range():
    meas = _dummy(8)
    for h in (-1e-12, 1.0, 1.5):
        with pytest.raises(ValueError, match=rf"^holdout must be in \[0, 1\), got {h}$"):
            calibrate(CFG, meas, holdout=h)
    for k in (1, -1, 9):
        with pytest.raises(ValueError, match=rf"^folds must be 0 \(none\) or 2 \.\. 8 \(the number of poses\), "
                                             rf"got {k}$"):
            calibrate(CFG, meas, folds=k)


def test_calibrate_without_validation_is_the_fit_on_every_pose():
    meas = _built(8, frame="base")
    cal = calibrate(CFG, meas, holdout=0, frame="base", loss="huber")
    assert cal.validation == {}
    ref = fit(CFG, meas, frame="base", loss="huber")
    assert torch.equal(cal.fit.geometry.dh, ref.geometry.dh) and cal.fit.free == ref.free == BASE_SET


@pytest.mark.parametrize("holdout, n_test", [(0.04, 1), (0.125, 2), (0.25, 3), (0.375, 4)])
def test_holdout_split_sizes_at_the_rounding_boundaries(holdout, n_test):
    """n_test = max(1, round(holdout * n)), Python's round half to even: 12 x 0.04 = 0.48 -> 1
    (at least one), 1.5 -> 2, 4.5 -> 4."""
    meas = _built(12)
    v = calibrate(CFG, meas, holdout=holdout, seed=3, max_iter=3).validation
    assert (v["n_test"], v["n_train"], v["holdout"], v["seed"]) == (n_test, 12 - n_test, holdout, 3)
    assert len(v["after"]["rows"]) == len(v["before"]["rows"]) == n_test
    assert sorted(v["after"]["rows"] + v["train_after"]["rows"]) == list(meas.rows)
    assert v["after"]["rows"] == sorted(v["after"]["rows"])


def test_the_split_is_set_by_the_seed():
    meas = _built(14)

    def rows(seed):
        return calibrate(CFG, meas, holdout=0.5, seed=seed, max_iter=1).validation["after"]["rows"]

    assert rows(7) == rows(7) and rows(7) != rows(8)


def test_held_out_errors_come_from_a_fit_on_the_other_poses():
    meas = _built(12)
    v = calibrate(CFG, meas, holdout=0.25, seed=1).validation
    test_idx = np.flatnonzero(np.isin(meas.rows, v["after"]["rows"]))
    train = meas.subset(np.setdiff1d(np.arange(12), test_idx))
    ref = fit(CFG, train)
    assert v["after"] == pose_errors(ref.geometry, meas.subset(test_idx))
    assert v["before"] == pose_errors(start_geometry(CFG, train), meas.subset(test_idx))
    assert v["train_after"] == pose_errors(ref.geometry, train)
    assert v["train_before"] == pose_errors(ref.start, train)
    assert v["before"]["rms_m"] > 10 * v["after"]["rms_m"]


def test_holdout_leaving_too_few_poses_is_refused_with_the_remedy():
    with pytest.raises(MeasurementError) as e:
        calibrate(CFG, _built(8), holdout=0.25)
    assert str(e.value) == ("cal.csv: 6 poses left after holding out 2 for validation give 18 values for 20 "
                            "identifiable parameters of paper6r: measure at least 9 poses (or use --holdout 0); "
                            "30 or more for a good fit")


def test_leave_one_out_predicts_every_pose_from_a_fit_on_all_the_others():
    meas = _built(8)
    cal = calibrate(CFG, meas, folds=8, seed=4, max_iter=20)
    v = cal.validation
    after, before = [], []
    for i in range(8):
        train = meas.subset(np.setdiff1d(np.arange(8), [i]))
        ref = fit(CFG, train, check_count=False, max_iter=20)
        after.append(pose_errors(ref.geometry, meas.subset(np.array([i])))["per_pose_m"][0])
        before.append(pose_errors(ref.start, meas.subset(np.array([i])))["per_pose_m"][0])
    assert v["after"]["per_pose_m"] == pytest.approx(after, rel=1e-9) and v["after"]["rows"] == list(meas.rows)
    assert v["before"]["per_pose_m"] == pytest.approx(before, rel=1e-9)
    assert (v["folds"], v["seed"], v["n_train"], v["n_test"]) == (8, 4, 7, 8)
    assert [f["fold"] for f in v["per_fold"]] == list(range(1, 9))
    assert all(f["n_train"] == 7 and f["n_test"] == 1 for f in v["per_fold"])
    # each fold is one pose: its rms and max are that pose's error
    assert sorted(f["rms_after_m"] for f in v["per_fold"]) == pytest.approx(sorted(after), rel=1e-9)
    assert sorted(f["max_after_m"] for f in v["per_fold"]) == pytest.approx(sorted(after), rel=1e-9)
    assert sorted(f["rms_before_m"] for f in v["per_fold"]) == pytest.approx(sorted(before), rel=1e-9)
    assert sorted(f["max_before_m"] for f in v["per_fold"]) == pytest.approx(sorted(before), rel=1e-9)
    assert torch.equal(cal.fit.geometry.dh, fit(CFG, meas, max_iter=20).geometry.dh)


def test_k_folds_are_nearly_equal_and_the_smallest_training_set_is_reported():
    meas = _built(11)
    v = calibrate(CFG, meas, folds=3, seed=5, max_iter=3).validation
    assert [f["n_test"] for f in v["per_fold"]] == [4, 4, 3] and [f["n_train"] for f in v["per_fold"]] == [7, 7, 8]
    assert v["n_train"] == 7 and v["n_test"] == 11 and sorted(v["after"]["rows"]) == list(meas.rows)
    for f in v["per_fold"]:
        assert f["max_after_m"] >= f["rms_after_m"] and f["max_before_m"] >= f["rms_before_m"]


def test_k_fold_leaving_too_few_poses_is_refused_with_the_remedy():
    with pytest.raises(MeasurementError) as e:
        calibrate(CFG, _built(12), folds=2)
    assert str(e.value) == ("cal.csv: 6 poses left after holding out 6 for validation give 18 values for 20 "
                            "identifiable parameters of paper6r: measure at least 13 poses (or use fewer --folds); "
                            "30 or more for a good fit")


def test_calibrate_counts_poses_in_the_frame_it_fits_in():
    with pytest.raises(MeasurementError, match=r"^cal\.csv: 6 poses give 18 values for 18 identifiable parameters"):
        calibrate(CFG, _built(6, frame="base"), holdout=0, frame="base")
    # 2 poses out, 7 left: 21 values > 18
    v = calibrate(CFG, _built(9, frame="base"), holdout=0.2, frame="base", seed=0).validation
    assert v["n_train"] == 7
    # and so do the checks of what is left for training (18 parameters in the base frame, not 20)
    with pytest.raises(MeasurementError, match=r"^cal\.csv: 6 poses left after holding out 2 for validation give "
                                               r"18 values for 18 identifiable"):
        calibrate(CFG, _built(8, frame="base"), holdout=0.25, frame="base")
    with pytest.raises(MeasurementError, match=r"^cal\.csv: 6 poses left after holding out 6 for validation give "
                                               r"18 values for 18 identifiable"):
        calibrate(CFG, _built(12, frame="base"), folds=2, frame="base")


# ----------------------------------------------------------------------------- the frame and the seed by default
BAD_FRAME = r"^frame must be 'device' or 'base', got 'Base'$"


def test_every_entry_point_refuses_an_unknown_frame():
    """A misspelt frame is an error wherever it is given, never quietly the device frame."""
    meas = _built(8)
    geom = Geometry.from_config(CFG)
    calls = [lambda: I.select_parameters(geom, _q(4, seed=5), frame="Base"),
             lambda: I.structural_parameters(CFG, frame="Base"),
             lambda: I.check_pose_count(CFG, meas, frame="Base"),
             lambda: fit(CFG, meas, frame="Base"),
             lambda: calibrate(CFG, meas, frame="Base")]
    for call in calls:
        with pytest.raises(ValueError, match=BAD_FRAME):
            call()
    assert I.FRAMES == ("device", "base")


def test_the_default_frame_is_the_device_frame_everywhere():
    meas = _built(8)
    geom = Geometry.from_config(CFG)
    q = _q(12, seed=6)
    (free_a, held_a), (free_b, held_b) = I.select_parameters(geom, q), I.select_parameters(geom, q, frame="device")
    assert free_a == free_b  # (partner coefficients may differ in the last bit: LAPACK's lstsq)
    assert [(h.name, h.reason, [p for p, _ in h.partners]) for h in held_a] == \
        [(h.name, h.reason, [p for p, _ in h.partners]) for h in held_b]
    assert I.structural_parameters(CFG) == I.structural_parameters(CFG, frame="device") == DEVICE_SET
    I.check_pose_count(CFG, _built(7))  # 21 values > 20 device-frame parameters (18 in the base frame)
    with pytest.raises(MeasurementError, match=r"^cal\.csv: 6 poses give 18 values for 20 identifiable"):
        I.check_pose_count(CFG, _built(6))
    with pytest.raises(MeasurementError, match=r"^cal\.csv: 6 poses give 18 values for 20 identifiable"):
        calibrate(CFG, _built(6), holdout=0)  # calibrate's own count, in the fit's default frame
    free = calibrate(CFG, meas, holdout=0, max_iter=1).fit.free
    assert free == fit(CFG, meas, frame="device", max_iter=1).free and set(DEVICE_PARAMS) <= set(free)


def test_the_default_seed_is_zero():
    meas = _built(14)
    by_default = calibrate(CFG, meas, holdout=0.5, max_iter=1).validation
    assert by_default["seed"] == 0
    assert by_default["after"]["rows"] == calibrate(CFG, meas, holdout=0.5, seed=0, max_iter=1).validation["after"]["rows"]


def test_fit_counts_poses_in_its_own_frame_on_an_arm_where_the_frames_need_other_counts():
    """UR5: 23 identifiable parameters in the device frame, 19 in the base frame, so 7 poses (21
    values) are enough for a base-frame fit and not for a device-frame one (on paper6r, 20 vs 18,
    no pose count tells the two checks apart)."""
    from dhlearn.config import load_robot_config

    ur5 = load_robot_config("ur5")
    assert len(I.structural_parameters(ur5, frame="base")) == 19 and len(I.structural_parameters(ur5)) == 23
    geom = Geometry.from_config(ur5)
    q = _q(7, seed=8)
    p = geom.base_points(q).numpy()
    meas = Measurements(q.numpy(), p, None, np.arange(2, 9), "ur5.csv")
    assert fit(ur5, meas, frame="base", max_iter=1).free  # no MeasurementError
    with pytest.raises(MeasurementError, match=r"^ur5\.csv: 7 poses give 21 values for 23 identifiable"):
        fit(ur5, meas, max_iter=1)


@pytest.mark.parametrize("how", [dict(holdout=0.5), dict(folds=2)])
def test_the_validation_fits_take_the_fit_options(how):
    """The fits on the training poses are fitted as asked: with max_iter=0 each one's geometry is
    its start, so every held-out error after equals the one before."""
    v = calibrate(CFG, _built(14), seed=3, max_iter=0, **how).validation
    assert v["after"]["rms_m"] == v["before"]["rms_m"] and v["after"]["max_m"] == v["before"]["max_m"]
    v = calibrate(CFG, _built(14), seed=3, max_iter=2, **how).validation  # they move when they iterate
    assert v["after"]["rms_m"] != v["before"]["rms_m"]
