"""Identification: which parameters the measurements determine, the least-squares fit, its
uncertainty, and a held-out validation.

1. **Start**: the nominal geometry; unless the device reports in the base frame, the device
   frame is first registered by a rigid (Kabsch) fit of the nominal tool points to the
   measured ones. That registered nominal model is also the "before" of the validation.
2. **Identifiability** (:func:`select_parameters`): the identification Jacobian, its columns
   scaled to unit norm, is orthogonalised column by column in the order of
   :func:`~dhlearn.calibrate.model.param_names` (device frame, tool, then the joints from the
   base out). A column that adds less than :data:`IDENT_TOL` of new direction only moves the
   measurements the way the parameters already kept do (e.g. ``d1`` and ``theta_offset1`` with
   the device frame, ``d6`` with the tool's z, every wrist angle when the tool point is the wrist
   centre): it is held at nominal and reported with the kept parameters it moves with.
3. **Fit** (:func:`fit`): Levenberg-Marquardt on the free parameters, columns scaled to unit
   norm (metres and radians on one footing), optionally with a robust loss (Huber or soft-L1 on
   each pose's residual, by iteratively reweighted least squares).
4. **At the solution**: the singular values and condition number of the scaled Jacobian, and
   each parameter's standard deviation from the covariance ``s^2 (J^T W J)^-1``, with ``s^2``
   the weighted residual sum of squares over the degrees of freedom.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from dhlearn.calibrate.geometry import geometry_hash
from dhlearn.calibrate.io import MeasurementError, Measurements
from dhlearn.calibrate.model import (DEVICE_PARAMS, TOOL_ROT_PARAMS, Geometry, param_names, quat_to_matrix,
                                     rigid_fit)

__all__ = ["IDENT_TOL", "LOSSES", "FRAMES", "Held", "FitResult", "Calibration", "start_geometry", "select_parameters",
           "structural_parameters", "check_pose_count", "fit", "calibrate", "pose_errors", "DEFAULT_ROT_WEIGHT", "DEFAULT_LOSS_SCALE"]

IDENT_TOL = 1e-6  # new direction (of a unit column) below which a parameter is not identifiable
LOSSES = ("linear", "huber", "soft_l1")
FRAMES = ("device", "base")  # the device frame is identified, or given equal to the base frame
DEFAULT_ROT_WEIGHT = 0.1  # m/rad: an orientation residual of 1 mrad weighs as 0.1 mm of position
DEFAULT_LOSS_SCALE = 0.5e-3  # m: per-pose residual where a robust loss starts to discount a pose
STRUCTURE_POSES = 200  # random in-limit poses on which the arm's identifiable set is found
_MAX_ITER = 100
_F64 = torch.float64


@dataclass(frozen=True)
class Held:
    """A parameter held at its nominal value, why, and what it moves with (``(name, coefficient)``)."""

    name: str
    reason: str
    partners: tuple[tuple[str, float], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "reason": self.reason, "moves_with": {k: round(c, 6) for k, c in self.partners}}


@dataclass
class FitResult:
    """One identification: the start and the identified geometry, what was free and held, the
    statistics at the solution."""

    start: Geometry
    geometry: Geometry
    free: list[str]
    held: list[Held]
    std: dict[str, float]
    singular_values: list[float]
    condition: float
    iterations: int
    cost_history: list[float]
    sigma: float  # m: residual standard deviation per measured coordinate at the solution
    wall_s: float
    orientation: bool


@dataclass
class Calibration:
    """:func:`calibrate`'s result: the fit on all poses and the held-out validation."""

    fit: FitResult
    validation: dict[str, Any] = field(default_factory=dict)


def _tensors(meas: Measurements) -> tuple[Tensor, Tensor, Tensor | None]:
    q = torch.as_tensor(meas.q, dtype=_F64)
    p = torch.as_tensor(meas.p, dtype=_F64)
    R = None if meas.quat is None else quat_to_matrix(torch.as_tensor(meas.quat, dtype=_F64))
    return q, p, R


def start_geometry(config: Any, meas: Measurements, frame: str = "device") -> Geometry:
    """The nominal geometry, with the device frame registered rigidly to the measurements
    (``frame="device"``) or equal to the base frame (``frame="base"``)."""
    g = Geometry.from_config(config)
    if frame == "base":
        return g
    q, p, R_meas = _tensors(meas)
    if R_meas is not None and meas.n_poses < 3:
        # orientation alone fixes the rotation: average R_meas R_model^T
        _, R_mod = g.predict(q)
        U, _, Vh = torch.linalg.svd((R_meas @ R_mod.transpose(-1, -2)).sum(0))
        R = U @ Vh
        return Geometry(g.dh, g.tool_xyz, g.tool_R, R, (p - g.base_points(q) @ R.T).mean(0), g.convention)
    R, t = rigid_fit(g.base_points(q), p)
    return Geometry(g.dh, g.tool_xyz, g.tool_R, R, t, g.convention)


def _check_frame(frame: str) -> None:
    # every entry point comes through here (fit, select_parameters, structural_parameters,
    # check_pose_count, calibrate): a misspelt frame must not quietly mean the device frame
    if frame not in FRAMES:
        raise ValueError(f"frame must be 'device' or 'base', got {frame!r}")


def _candidates(n: int, frame: str, orientation: bool) -> tuple[list[str], list[Held]]:
    _check_frame(frame)
    names = param_names(n)
    skip: list[Held] = []
    if frame == "base":
        skip += [Held(k, "device frame given (--frame base)") for k in DEVICE_PARAMS]
    if not orientation:
        skip += [Held(k, "tool orientation: a point measurement does not see it") for k in TOOL_ROT_PARAMS]
    out = {h.name for h in skip}
    return [k for k in names if k not in out], skip


def _stack(J: Tensor, orientation: bool, rot_weight: float) -> Tensor:
    """(N, 6, P) -> (N k, P): the rows that are measured, orientation rows weighted (m/rad)."""
    if not orientation:
        return J[:, :3].reshape(-1, J.shape[-1])
    return torch.cat((J[:, :3], rot_weight * J[:, 3:]), 1).reshape(-1, J.shape[-1])


def select_parameters(geom: Geometry, q: Tensor, *, frame: str = "device", orientation: bool = False,
                      rot_weight: float = DEFAULT_ROT_WEIGHT, tol: float = IDENT_TOL) -> tuple[list[str], list[Held]]:
    """Split the parameters into identifiable (free) and held ones at ``geom`` for poses q (N, n).

    Returns ``(free names, held)`` in the order of :func:`param_names`.
    """
    names = param_names(geom.n_joints)
    cand, held = _candidates(geom.n_joints, frame, orientation)
    A = _stack(geom.jacobian(q), orientation, rot_weight)[:, [names.index(k) for k in cand]]
    norms = torch.linalg.vector_norm(A, dim=0)
    big = float(norms.max())
    zero = norms <= 1e-12 * big
    An = A / torch.where(zero, torch.ones_like(norms), norms)
    # |R_jj| of the QR in this column order is the new direction column j adds to those before it
    Az = An[:, ~zero]
    if Az.shape[0] < Az.shape[1]:
        # fewer rows than columns (a few poses, e.g. a validation fold): zero rows change no
        # inner product, and give R a diagonal entry (a new direction, maybe 0) for every column
        Az = torch.cat((Az, Az.new_zeros(Az.shape[1] - Az.shape[0], Az.shape[1])))
    new_dir = torch.linalg.qr(Az, mode="r").R.diagonal().abs()
    kept: list[int] = []
    dependent: list[int] = []
    nz = iter(new_dir.tolist())
    for j, name in enumerate(cand):
        if bool(zero[j]):
            held.append(Held(name, "does not move the measured tool point in these poses"))
        elif next(nz) > tol:
            kept.append(j)
        else:
            dependent.append(j)
    if dependent:
        coef = torch.linalg.lstsq(An[:, kept], An[:, dependent]).solution  # (kept, dependent)
        for c, j in zip(coef.T, dependent):
            top = float(c.abs().max())
            order = torch.argsort(c.abs(), descending=True)[:3]
            partners = tuple((cand[kept[int(i)]], float(c[i])) for i in order if float(c[i].abs()) > 0.05 * top)
            held.append(Held(cand[j], "moves the measurements only as the kept parameters do", partners))
    free = [cand[j] for j in kept]
    order = {k: i for i, k in enumerate(names)}
    held.sort(key=lambda h: order[h.name])
    return free, held


def structural_parameters(config: Any, *, frame: str = "device", orientation: bool = False) -> list[str]:
    """The parameters that a rich pose set identifies for this arm (:data:`STRUCTURE_POSES`
    random in-limit poses, a fixed seed): what any pose set can at best determine."""
    # keyed on what the answer depends on (a config with a calibration mapping is not hashable)
    key = (geometry_hash(config), tuple(config.lower), tuple(config.upper), frame, orientation)
    if key not in _STRUCTURAL:
        gen = torch.Generator().manual_seed(0)
        lo, hi = torch.tensor(config.lower, dtype=_F64), torch.tensor(config.upper, dtype=_F64)
        q = lo + torch.rand((STRUCTURE_POSES, config.n_joints), generator=gen, dtype=_F64) * (hi - lo)
        free, _ = select_parameters(Geometry.from_config(config), q, frame=frame, orientation=orientation)
        _STRUCTURAL[key] = tuple(free)
    return list(_STRUCTURAL[key])


_STRUCTURAL: dict[tuple, tuple[str, ...]] = {}


def check_pose_count(config: Any, meas: Measurements, *, frame: str = "device", held_out: int = 0,
                     remedy: str = "--holdout 0") -> None:
    """Raise :class:`MeasurementError` unless the poses give more measured values (3 per pose, 6
    with orientation) than the arm has identifiable parameters (:func:`structural_parameters`).
    ``held_out``: poses of the file set aside for validation (named in the message)."""
    orientation = meas.quat is not None
    k = 6 if orientation else 3
    n_struct = len(structural_parameters(config, frame=frame, orientation=orientation))
    n = meas.n_poses
    if n * k > n_struct:
        return
    need = n_struct // k + 1
    whose = f"{n} poses" if not held_out else f"{n} poses left after holding out {held_out} for validation"
    hint = "" if not held_out else f" (or use {remedy})"
    raise MeasurementError(
        f"{meas.source}: {whose} give {n * k} values for {n_struct} identifiable parameters of {config.name}: "
        f"measure at least {need + held_out} poses{hint}; {max(3 * need, 30)} or more for a good fit")


def _rho_and_weight(s: Tensor, loss: str, scale: float) -> tuple[Tensor, Tensor]:
    """Per-pose loss and IRLS weight ``rho'(s)/s`` for residual norms s (N,)."""
    if loss == "linear":
        return 0.5 * s * s, torch.ones_like(s)
    u = s / scale
    if loss == "huber":
        rho = torch.where(u <= 1, 0.5 * s * s, scale * (s - 0.5 * scale))
        return rho, torch.where(u <= 1, torch.ones_like(s), 1.0 / u.clamp_min(1e-300))
    if loss == "soft_l1":
        return scale * scale * (torch.sqrt(1 + u * u) - 1), 1.0 / torch.sqrt(1 + u * u)
    raise ValueError(f"unknown loss {loss!r} (choose from {', '.join(LOSSES)})")


def _residual_rows(g: Geometry, q: Tensor, p: Tensor, R: Tensor | None, rot_weight: float) -> Tensor:
    r = g.residuals(q, p, R)
    if R is not None:
        r = torch.cat((r[:, :3], rot_weight * r[:, 3:]), 1)
    return r  # (N, k)


def fit(config: Any, meas: Measurements, *, frame: str = "device", loss: str = "linear",
        loss_scale: float = DEFAULT_LOSS_SCALE, rot_weight: float = DEFAULT_ROT_WEIGHT,
        max_iter: int = _MAX_ITER, check_count: bool = True) -> FitResult:
    """Identify the geometry from measurements (see the module docstring).

    Raises:
        MeasurementError: fewer measured values (poses x 3, or x 6 with orientation) than the
            arm has identifiable parameters (``check_count``).
    """
    _check_frame(frame)
    _rho_and_weight(torch.zeros(1, dtype=_F64), loss, loss_scale)  # rejects an unknown loss early
    t0 = time.perf_counter()
    orientation = meas.quat is not None
    k = 6 if orientation else 3
    if check_count:
        check_pose_count(config, meas, frame=frame)
    q, p, R_meas = _tensors(meas)
    start = start_geometry(config, meas, frame)
    free, held = select_parameters(start, q, frame=frame, orientation=orientation, rot_weight=rot_weight)
    names = param_names(config.n_joints)
    idx = torch.tensor([names.index(n) for n in free])
    P = len(free)

    def full(delta_free: Tensor) -> Tensor:
        d = torch.zeros(len(names), dtype=_F64)
        d[idx] = delta_free
        return d

    def cost_of(g: Geometry) -> tuple[float, Tensor, Tensor]:
        r = _residual_rows(g, q, p, R_meas, rot_weight)
        rho, w = _rho_and_weight(torch.linalg.vector_norm(r, dim=1), loss, loss_scale)
        return float(rho.sum()), r, w

    g = start
    cost, r, w = cost_of(g)
    history = [cost]
    lam = 1e-3
    it = 0
    for it in range(1, max_iter + 1):
        sw = w.sqrt()[:, None]
        A = _stack(g.jacobian(q), orientation, rot_weight)[:, idx] * sw.repeat_interleave(k, 0)
        b = (r * sw).reshape(-1)
        D = torch.linalg.vector_norm(A, dim=0).clamp_min(1e-300)
        As = A / D
        H, grad = As.T @ As, As.T @ b
        improved = False
        while lam < 1e12:
            step = -torch.linalg.solve(H + lam * torch.eye(P, dtype=_F64), grad) / D
            trial = g.apply(full(step))
            c_new, r_new, w_new = cost_of(trial)
            if c_new < cost:
                improved = True
                rel = (cost - c_new) / max(cost, 1e-300)
                g, cost, r, w = trial, c_new, r_new, w_new
                lam = max(lam / 3, 1e-12)
                break
            lam *= 4
        history.append(cost)
        if not improved or rel < 1e-12 or float(torch.linalg.vector_norm(step * D)) < 1e-12:
            break

    # statistics at the solution (weighted, unscaled parameters)
    sw = w.sqrt()[:, None]
    A = _stack(g.jacobian(q), orientation, rot_weight)[:, idx] * sw.repeat_interleave(k, 0)
    D = torch.linalg.vector_norm(A, dim=0).clamp_min(1e-300)
    S = torch.linalg.svdvals(A / D)
    dof = max(A.shape[0] - P, 1)
    s2 = float(((r * sw) ** 2).sum()) / dof
    U, Sv, Vh = torch.linalg.svd(A / D, full_matrices=False)
    cov_scaled = (Vh.T / (Sv * Sv)) @ Vh * s2
    std = torch.sqrt(torch.diagonal(cov_scaled)) / D
    return FitResult(
        start=start, geometry=g, free=free, held=held, std={n: float(s) for n, s in zip(free, std)},
        singular_values=[float(v) for v in S], condition=float(S[0] / S[-1]), iterations=it,
        cost_history=history, sigma=math.sqrt(s2), wall_s=time.perf_counter() - t0, orientation=orientation,
    )


def pose_errors(g: Geometry, meas: Measurements) -> dict[str, Any]:
    """Per-pose tool-point error ``|p_model - p_meas|`` (m) of geometry g, with its RMS and max
    (and the orientation error (rad) when measured)."""
    q, p, R_meas = _tensors(meas)
    r = g.residuals(q, p, R_meas)
    e = torch.linalg.vector_norm(r[:, :3], dim=1)
    out: dict[str, Any] = {"rms_m": float(e.pow(2).mean().sqrt()), "max_m": float(e.max()), "per_pose_m": e.tolist(),
                           "rows": [int(v) for v in meas.rows]}
    if R_meas is not None:
        a = torch.linalg.vector_norm(r[:, 3:], dim=1)
        out.update(rot_rms_rad=float(a.pow(2).mean().sqrt()), rot_max_rad=float(a.max()))
    return out


def _merge_errors(parts: list[tuple[np.ndarray, dict[str, Any]]], n: int) -> dict[str, Any]:
    """:func:`pose_errors` dicts of disjoint pose subsets (index arrays) -> one over all n poses."""
    e = np.empty(n)
    rows = np.empty(n, dtype=np.int64)
    rot = np.empty(n) if all("rot_rms_rad" in d for _, d in parts) else None
    for idx, d in parts:
        e[idx] = d["per_pose_m"]
        rows[idx] = d["rows"]
    out: dict[str, Any] = {"rms_m": float(np.sqrt(np.mean(e ** 2))), "max_m": float(e.max()),
                           "per_pose_m": e.tolist(), "rows": rows.tolist()}
    if rot is not None:  # per-pose orientation errors are not kept per fold: RMS of the folds' RMS, max of max
        out["rot_rms_rad"] = float(np.sqrt(sum(d["rot_rms_rad"] ** 2 * len(i) for i, d in parts) / n))
        out["rot_max_rad"] = float(max(d["rot_max_rad"] for _, d in parts))
    return out


def calibrate(config: Any, meas: Measurements, *, holdout: float = 0.25, seed: int = 0, folds: int = 0,
              **fit_kwargs: Any) -> Calibration:
    """Validate on held-out poses, then fit on all poses.

    With ``folds = K >= 2`` (k-fold cross-validation), the poses are split at random into K
    folds of (nearly) equal size; each fold's errors come from the model fitted on the other
    K - 1 folds, so every pose is predicted once by a model that did not see it. The
    validation's ``before`` / ``after`` cover all poses (in file order), ``per_fold`` each fold.
    Else, with ``0 < holdout < 1``, a random fraction ``holdout`` of the poses is set aside, the
    model is fitted on the rest, and the held-out poses' errors before (nominal, device frame
    registered on the training poses) and after are reported. ``holdout = 0`` (and no folds)
    skips the validation. The returned fit always uses every pose.
    """
    if not 0 <= holdout < 1:
        raise ValueError(f"holdout must be in [0, 1), got {holdout}")
    if folds == 1 or folds < 0 or folds > meas.n_poses:
        raise ValueError(f"folds must be 0 (none) or 2 .. {meas.n_poses} (the number of poses), got {folds}")
    val: dict[str, Any] = {}
    frame = fit_kwargs.get("frame", "device")
    check_pose_count(config, meas, frame=frame)
    perm = np.random.default_rng(seed).permutation(meas.n_poses)
    if folds >= 2:
        parts_before, parts_after, per_fold = [], [], []
        for k, test_idx in enumerate(np.array_split(perm, folds)):
            test_idx = np.sort(test_idx)
            train_idx = np.setdiff1d(np.arange(meas.n_poses), test_idx)
            test, train = meas.subset(test_idx), meas.subset(train_idx)
            check_pose_count(config, train, frame=frame, held_out=len(test_idx), remedy="fewer --folds")
            ft = fit(config, train, check_count=False, **fit_kwargs)
            b, a = pose_errors(ft.start, test), pose_errors(ft.geometry, test)
            parts_before.append((test_idx, b))
            parts_after.append((test_idx, a))
            per_fold.append({"fold": k + 1, "n_train": train.n_poses, "n_test": test.n_poses,
                             "rms_before_m": b["rms_m"], "max_before_m": b["max_m"],
                             "rms_after_m": a["rms_m"], "max_after_m": a["max_m"]})
        val = {
            "folds": folds, "seed": seed, "n_train": int(min(f["n_train"] for f in per_fold)),
            "n_test": meas.n_poses, "before": _merge_errors(parts_before, meas.n_poses),
            "after": _merge_errors(parts_after, meas.n_poses), "per_fold": per_fold,
        }
    elif holdout > 0:
        n_test = max(1, int(round(holdout * meas.n_poses)))
        test, train = meas.subset(np.sort(perm[:n_test])), meas.subset(np.sort(perm[n_test:]))
        check_pose_count(config, train, frame=frame, held_out=n_test)
        ft = fit(config, train, check_count=False, **fit_kwargs)
        val = {
            "holdout": holdout, "seed": seed, "n_train": train.n_poses, "n_test": test.n_poses,
            "before": pose_errors(ft.start, test), "after": pose_errors(ft.geometry, test),
            "train_before": pose_errors(ft.start, train), "train_after": pose_errors(ft.geometry, train),
        }
    return Calibration(fit=fit(config, meas, check_count=False, **fit_kwargs), validation=val)
