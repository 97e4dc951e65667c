"""Export a trained reach policy (``runs/<name>/``) to ONNX, with the whole control step inside.

The exported graph is the host's entire control law for one period::

    (q, q_target, goal) --ReachObservation (FK + Jacobian inside)--> obs
        --VecNormalize statistics, if the run has them--> obs_n
        --SB3 actor (deterministic)--> raw action
        --SB3's post-processing: clip to the action space, or tanh-unscale for squashed policies--> action
        --ActionToTargets: clip to [-1, 1], NaN -> 0, * step, + q_target, clip to the joint limits--> q_target_next

The observation and action modules are the env's own (:mod:`dhlearn.reach.observation`, the instances
:class:`dhlearn.reach.task.ReachTask` uses), traced, so no observation code exists twice. SB3's export
guide leaves clipping and unscaling outside the graph; here they are inside, so ONNX Runtime's
``q_target_next`` is exactly what the env would apply. The graph also returns the tool point of
the *input* ``q`` (FK), which the torch-free deploy loop uses for its stop test and the final
error, and the action itself (for logs).

Graph (opset 17, float32 like the env and the wire, batch axis dynamic):

============== ========== =======================================================
input/output   shape      meaning
============== ========== =======================================================
q              (B, n)     measured joint positions (rad)
q_target       (B, n)     the joint targets currently commanded (rad)
goal           (B, 3)     goal position of the tool point, base frame (m)
goal_rot       (B, 9)     only for ``env.pose`` runs (pose reach): the goal orientation, its
                          rotation matrix row-major, base frame (``policy.json`` goal_pose)
q_ik           (B, n + 1) only for ``env.lm_ik`` runs: the goal's LM IK answer (rad) and
                          its valid flag, solved on the host when the goal is set
q_target_next  (B, n)     the next joint targets (rad), inside the joint limits
tool_position  (B, 3)     tool point of ``q`` (m)
action         (B, n)     the policy's action after post-processing, in [-1, 1]
tool_rotation  (B, 9)     only for ``env.pose`` runs: the tool orientation of ``q``, row-major
============== ========== =======================================================

``policy.json`` next to it: see :mod:`dhlearn.policy.metadata`. For ``lm_ik`` runs its
``goal_ik`` section records the solver's parameters (:mod:`dhlearn.reach.goal_ik`'s constants)
and the arm, and :class:`dhlearn.policy.goal_inputs.GoalInputs` solves ``q_ik`` on the host.
The graph's inputs are :data:`~dhlearn.policy.metadata.STEP_INPUTS` then the goal-time ones
(:func:`graph_inputs`), in the order the metadata lists them.
"""

from __future__ import annotations

import hashlib
import json
import math
import pickle
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.distributions import DiagGaussianDistribution, StateDependentNoiseDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

import dhlearn
from dhlearn.calibrate.geometry import geometry_hash
from dhlearn.policy.metadata import (BATCH_DIM, FORMAT, FORMAT_VERSION, GOAL_IK_POSE_SOLVER, GOAL_IK_SOLVER, STEP_INPUTS,
                                     metadata_path_for, parse_metadata)
from dhlearn.reach import goal_ik
from dhlearn.reach.task import ReachTask
from dhlearn.train import load_train_config

__all__ = ["export_policy", "ExportedReachPolicy", "build_exportable", "load_run", "random_states", "graph_inputs", "graph_outputs", "OPSET", "INPUTS", "OUTPUTS", "EXPORT_CHECK_TOL", "CHECK_INVALID_EVERY"]

OPSET = 17
INPUTS = STEP_INPUTS  # every graph's first inputs; graph_inputs() adds the goal-time ones
GOAL_IK_INPUT = "q_ik"
GOAL_ROT_INPUT = "goal_rot"  # pose-reach policies: the goal orientation, given with the goal
TOOL_ROTATION_OUTPUT = "tool_rotation"  # pose-reach policies: the tool orientation of q (B, 9)
CHECK_INVALID_EVERY = 8  # every 8th check state has an lm_ik answer marked not converged (flag 0)
OUTPUTS = ("q_target_next", "tool_position", "action")
EXPORT_CHECK_TOL = 1e-5  # rad: ONNX Runtime vs torch on the exporter's own check states
VECNORMALIZE_FILE = "vecnormalize.pkl"  # SB3's conventional name for VecNormalize statistics


def graph_inputs(task: Any) -> tuple[str, ...]:
    """The exported graph's input names for ``task``: ``(q, q_target, goal)``, then ``goal_rot`` for a
    pose task (``env.pose``), then ``q_ik`` with ``lm_ik``."""
    return (INPUTS + ((GOAL_ROT_INPUT,) if getattr(task, "pose", False) else ())
            + ((GOAL_IK_INPUT,) if getattr(task, "lm_ik", False) else ()))


def graph_outputs(task: Any) -> tuple[str, ...]:
    """The exported graph's output names: :data:`OUTPUTS`, then ``tool_rotation`` for a pose task."""
    return OUTPUTS + ((TOOL_ROTATION_OUTPUT,) if getattr(task, "pose", False) else ())


def build_exportable(policy: Any, task: Any, obs_norm: dict[str, Any] | None = None) -> "ExportedReachPolicy":
    """The traceable module ``(q, q_target, goal[, q_ik]) -> (q_target_next, tool_position, action)``.

    Args:
        policy: an SB3 ``ActorCriticPolicy`` (PPO/A2C) or ``SACPolicy``.
        task: the :class:`dhlearn.reach.task.ReachTask` the policy was trained on.
        obs_norm: ``{"mean": (obs_dim,), "var": (obs_dim,), "epsilon": float, "clip": float}``
            from VecNormalize, or None.
    """
    return ExportedReachPolicy(policy, task, obs_norm)


def _policy_kind(policy: Any) -> str:
    """``"sac"`` or ``"actor_critic"`` (PPO, A2C); TypeError for what cannot be exported."""
    if isinstance(policy, SACPolicy):
        return "sac"
    if isinstance(policy, ActorCriticPolicy):
        if not isinstance(policy.action_dist, (DiagGaussianDistribution, StateDependentNoiseDistribution)):
            raise TypeError(f"cannot export an actor with distribution {type(policy.action_dist).__name__} "
                            "(continuous Gaussian policies only)")
        return "actor_critic"
    raise TypeError(f"cannot export SB3 policy type {type(policy).__name__} (PPO/A2C or SAC MlpPolicy only)")


class ExportedReachPolicy(nn.Module):
    """``(q, q_target, goal[, q_ik]) -> (q_target_next, tool_position, action)``; see the module docstring.

    Forward:
        q: (B, n) rad; q_target: (B, n) rad; goal: (B, 3) m; q_ik: (B, n + 1), only with the
        task's ``lm_ik`` (the answer of :func:`dhlearn.reach.goal_ik.solve_goal_ik`) (all float32)
        -> q_target_next (B, n) rad, tool_position (B, 3) m, action (B, n) in [-1, 1].
    """

    def __init__(self, policy: Any, task: Any, obs_norm: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.kind = _policy_kind(policy)
        self.policy = policy
        self.observation = task.observation
        self.action_map = task.action_map
        self.robot = task.robot
        self.goal_time = graph_inputs(task)[len(INPUTS):]
        dt = task.dtype
        space = policy.action_space
        low = torch.as_tensor(space.low, dtype=dt)
        high = torch.as_tensor(space.high, dtype=dt)
        if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
            raise ValueError("the policy's action space must be bounded")
        self.register_buffer("act_low", low)
        self.register_buffer("act_high", high)
        self.squash = bool(self.kind == "sac" or getattr(policy, "squash_output", False))
        self.normalize = obs_norm is not None
        if obs_norm is not None:
            mean = torch.as_tensor(obs_norm["mean"], dtype=torch.float64)
            std = torch.sqrt(torch.as_tensor(obs_norm["var"], dtype=torch.float64) + float(obs_norm["epsilon"]))
            self.register_buffer("obs_mean", mean.to(dt))
            self.register_buffer("obs_inv_std", (1.0 / std).to(dt))
            self.obs_clip = float(obs_norm["clip"])

    def actor(self, obs: torch.Tensor) -> torch.Tensor:
        """Deterministic action of the SB3 policy, post-processed as ``predict`` does:
        (B, obs_dim) -> (B, n)."""
        p = self.policy
        if self.kind == "sac":
            a = p.actor
            latent = a.latent_pi(a.features_extractor(obs))
            raw = torch.tanh(a.mu(latent))
        else:
            latent = p.mlp_extractor.forward_actor(p.pi_features_extractor(obs))
            raw = p.action_net(latent)
            if self.squash:
                raw = torch.tanh(raw)
        if self.squash:  # BasePolicy.unscale_action
            return self.act_low + 0.5 * (raw + 1.0) * (self.act_high - self.act_low)
        return torch.minimum(torch.maximum(raw, self.act_low), self.act_high)  # predict()'s np.clip

    def forward(self, q: torch.Tensor, q_target: torch.Tensor, goal: torch.Tensor, *goal_time: torch.Tensor):
        # the goal-time inputs in graph_inputs() order: goal_rot (B, 9) for a pose task, then q_ik
        extra = dict(zip(self.goal_time, goal_time))
        if GOAL_ROT_INPUT in extra:  # the pose task's goal: position then the rotation row-major
            goal = torch.cat((goal, extra[GOAL_ROT_INPUT].to(goal.dtype)), -1)
        obs = self.observation(q, q_target, goal, q_ik=extra.get(GOAL_IK_INPUT))
        if self.normalize:
            obs = ((obs - self.obs_mean) * self.obs_inv_std).clamp(-self.obs_clip, self.obs_clip)
        action = self.actor(obs)
        # the action as the env applies it (ActionToTargets: NaN -> 0, clipped to [-1, 1]), cleaned once
        applied = self.action_map.clean(action.to(q_target.dtype))
        q_next = self.action_map.apply(q_target, applied)
        T = self.robot.fk(q)
        if GOAL_ROT_INPUT in extra:  # a pose policy also outputs the tool's orientation (deploy's angle)
            return q_next, T[:, :3, 3], applied, T[:, :3, :3].reshape(-1, 9)
        return q_next, T[:, :3, 3], applied


# ----------------------------------------------------------------------------- runs


def _load_vecnormalize(path: Path) -> dict[str, Any] | None:
    if not path.exists():
        return None

    with path.open("rb") as f:
        vn = pickle.load(f)  # a VecNormalize saved with .save(): its state without the venv
    if not getattr(vn, "norm_obs", True):
        return None
    rms = vn.obs_rms
    return {"mean": np.asarray(rms.mean, dtype=np.float64), "var": np.asarray(rms.var, dtype=np.float64),
            "epsilon": float(vn.epsilon), "clip": float(vn.clip_obs)}


def load_run(run_dir: str | Path) -> dict[str, Any]:
    """Load a training run: ``{"cfg", "model", "task", "task_kwargs", "obs_norm", "eval"}``.

    Raises ``FileNotFoundError`` with a clear message when the run or its model is missing.
    """
    run = Path(run_dir)
    if not run.is_dir():
        raise FileNotFoundError(f"no training run at {run} (expected a folder runs/<name>/ with model.zip and config.yaml)")
    for f in ("model.zip", "config.yaml"):
        if not (run / f).exists():
            raise FileNotFoundError(f"{run} has no {f}: not a finished training run (dhlearn train writes it)")
    cfg = load_train_config(run / "config.yaml")
    # an APG run saves its actor as an SB3 PPO model (dhlearn.learn.apg)
    Algo = PPO if cfg.algo in ("ppo", "apg") else SAC
    model = Algo.load(run / "model.zip", device="cpu")
    task_kwargs = cfg.env.task_kwargs()
    task = ReachTask(**task_kwargs)
    got = model.observation_space.shape
    if got != (task.obs_dim,):
        raise ValueError(f"{run}: the model takes observations of shape {got}, but its config builds {task.obs_dim} "
                         f"values (env.ik_feature {task.ik_feature}): set env.ik_feature in {run / 'config.yaml'} "
                         "to what the run was trained with")
    ev = None
    if (run / "eval.json").exists():
        ev = json.loads((run / "eval.json").read_text())
    return {"cfg": cfg, "model": model, "task": task, "task_kwargs": task_kwargs,
            "obs_norm": _load_vecnormalize(run / VECNORMALIZE_FILE), "eval": ev}


def random_states(task: Any, n: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """``n`` random states for checks: q uniform in the limits, q_target within 1.5 steps of q
    (clipped), goals the tool points of other random configurations. -> (q, q_target, goal)
    float32 tensors (n, n_joints), (n, n_joints), (n, 3), then with ``task.lm_ik`` q_ik
    (n, n_joints + 1): the goal's IK answer from q (:func:`dhlearn.reach.goal_ik.solve_goal_ik`),
    every :data:`CHECK_INVALID_EVERY`-th row marked not converged (flag 0, angles q) as LM leaves
    a goal it cannot solve, so the check sees both cases: the order of :func:`graph_inputs`."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = task.lower, task.upper
    dt = task.dtype
    q = lo + torch.rand((n, task.n), generator=g, dtype=dt) * (hi - lo)
    step = task.action_map.step.to(dt)
    qt = (q + (torch.rand((n, task.n), generator=g, dtype=dt) * 3.0 - 1.5) * step).clamp(lo, hi)
    goal = task.goals_from_uniform(torch.rand((n, task.n), generator=g, dtype=torch.float64)).to(dt)
    out = (q, qt, goal[:, :3])
    if getattr(task, "pose", False):  # the goal pose's rotation, row-major: the goal_rot input
        out += (goal[:, 3:],)
    if not getattr(task, "lm_ik", False):
        return out
    q_ik = task.solve_ik(goal, q, g)  # the full pose for a pose task
    q_ik[::CHECK_INVALID_EVERY] = torch.cat((q[::CHECK_INVALID_EVERY], torch.zeros_like(q[::CHECK_INVALID_EVERY, :1])), -1)
    return out + (q_ik,)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def export_policy(run_dir: str | Path, out_dir: str | Path | None = None, *, check_states: int = 1000,
                  seed: int = 0) -> tuple[Path, Path]:
    """Export ``run_dir``'s model to ``<out_dir>/policy.onnx`` and ``<out_dir>/policy.json``.

    Args:
        run_dir: a training run (``runs/<name>/`` with ``model.zip`` and ``config.yaml``).
        out_dir: destination folder (default: ``run_dir``); created if needed.
        check_states: random states on which ONNX Runtime is compared with torch after export;
            the export fails (``RuntimeError``) if they differ by more than
            :data:`EXPORT_CHECK_TOL`. The result is recorded in the metadata.
        seed: seed of those states.

    Returns:
        ``(onnx_path, meta_path)``.
    """
    # lazy: ONNX Runtime (heavy) only for the export's check
    import onnxruntime as ort

    run = Path(run_dir)
    loaded = load_run(run)
    cfg, model, task = loaded["cfg"], loaded["model"], loaded["task"]
    out = Path(out_dir) if out_dir is not None else run
    out.mkdir(parents=True, exist_ok=True)
    onnx_path = out / "policy.onnx"
    meta_path = metadata_path_for(onnx_path)

    module = ExportedReachPolicy(model.policy, task, loaded["obs_norm"]).eval()
    n = task.n
    names = graph_inputs(task)
    outs = graph_outputs(task)
    dyn = {k: {0: BATCH_DIM} for k in names + outs}
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # TorchScript exporter deprecation and tracer notes
        torch.onnx.export(module, random_states(task, 4, seed), str(onnx_path), dynamo=False, opset_version=OPSET,
                          input_names=list(names), output_names=list(outs), dynamic_axes=dyn)

    # check: ONNX Runtime against the torch module on random states (q_ik too: valid and not)
    states = random_states(task, check_states, seed + 1)
    with torch.no_grad():
        ref = [t.numpy() for t in module(*states)]
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = sess.run(list(outs), {k: v.numpy() for k, v in zip(names, states)})
    diffs = {name: float(np.max(np.abs(r - g))) for name, r, g in zip(outs, ref, got)}
    if not all(np.all(np.isfinite(g)) for g in got) or diffs["q_target_next"] > EXPORT_CHECK_TOL:
        raise RuntimeError(f"ONNX Runtime disagrees with torch after export: max differences {diffs}")

    rc = task.config
    step = task.action_map.step.double().numpy()
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "dhlearn_version": dhlearn.__version__,
        "run": {
            "name": cfg.name, "dir": str(run), "algo": cfg.algo, "seed": cfg.seed,
            "timesteps": int(getattr(model, "num_timesteps", 0)),
            "config_sha256": _sha256(run / "config.yaml"), "model_sha256": _sha256(run / "model.zip"),
            "eval_success_rate": (loaded["eval"] or {}).get("success_rate"),
        },
        "robot": {
            "name": rc.name, "source": str(rc.source), "config_hash": rc.config_hash(),
            "geometry_hash": geometry_hash(rc),  # DH table + tool the policy was trained on (deploy compares)
            "limits_hash": int(rc.limits_hash()), "limits_hash_hex": f"0x{rc.limits_hash():08x}",
            "n_joints": rc.n_joints, "joint_names": list(rc.joint_names),
            "lower": list(rc.lower), "upper": list(rc.upper), "velocity": list(rc.velocity),
            "home": list(rc.home), "reach_m": float(task.observation.reach),
        },
        "control": {"rate_hz": float(rc.control.rate_hz), "dt_s": float(rc.control.dt)},
        "task": {
            "success_threshold_m": task.success_threshold, "start": task.start,
            "action_scale": task.action_scale, "dtype": str(task.dtype).removeprefix("torch."),
        },
        "inputs": [
            {"name": "q", "shape": [BATCH_DIM, n], "dtype": "float32", "unit": "rad", "meaning": "measured joint positions"},
            {"name": "q_target", "shape": [BATCH_DIM, n], "dtype": "float32", "unit": "rad",
             "meaning": "joint targets currently commanded (at start: q)"},
            {"name": "goal", "shape": [BATCH_DIM, 3], "dtype": "float32", "unit": "m",
             "meaning": "goal position of the tool point in the base frame"},
        ] + ([{"name": GOAL_ROT_INPUT, "shape": [BATCH_DIM, 9], "dtype": "float32", "unit": "1",
               "meaning": "goal orientation of the tool in the base frame: its rotation matrix, row-major; fixed for the "
                          "goal (see goal_pose)"}] if task.pose else [])
          + ([{"name": GOAL_IK_INPUT, "shape": [BATCH_DIM, n + 1], "dtype": "float32", "unit": "rad, then 1",
               "meaning": "the goal's LM IK answer from the joints when the goal was set, then its valid flag "
                          "(1 converged, 0 not); fixed for the goal (see goal_ik)"}] if task.lm_ik else []),
        "outputs": [
            {"name": "q_target_next", "shape": [BATCH_DIM, n], "dtype": "float32", "unit": "rad",
             "meaning": "next joint targets, clipped to the joint limits"},
            {"name": "tool_position", "shape": [BATCH_DIM, 3], "dtype": "float32", "unit": "m",
             "meaning": "tool point of the input q (forward kinematics)"},
            {"name": "action", "shape": [BATCH_DIM, n], "dtype": "float32", "unit": "1",
             "meaning": "the policy's action as applied, in [-1, 1]"},
        ] + ([{"name": TOOL_ROTATION_OUTPUT, "shape": [BATCH_DIM, 9], "dtype": "float32", "unit": "1",
               "meaning": "tool orientation of the input q (rotation matrix, row-major, base frame)"}] if task.pose else []),
        "observation": {
            "dim": int(task.obs_dim),
            "layout": task.observation.layout,
            "built_in_graph": True,
            "normalization": ({"kind": "vecnormalize", "clip": loaded["obs_norm"]["clip"],
                               "epsilon": loaded["obs_norm"]["epsilon"]} if loaded["obs_norm"] else
                              {"kind": "none", "note": "the observation is dimensionless by construction"}),
        },
        "action": {
            "dim": n,
            "policy": {"kind": module.kind, "squashed": module.squash, "deterministic": True,
                       "space_low": model.action_space.low.tolist(), "space_high": model.action_space.high.tolist()},
            "clip": [-1.0, 1.0],
            "step_rad": step.tolist(),
            "formula": "q_target_next = clip(q_target + clip(action, -1, 1) * step_rad, lower, upper); NaN action -> 0",
            "targets_clipped_to_limits": True,
        },
        "onnx": {"file": onnx_path.name, "opset": OPSET, "sha256": _sha256(onnx_path),
                 "exporter": f"torch {torch.__version__} (TorchScript)"},
        "check": {"states": int(check_states), "seed": int(seed + 1), "max_abs_diff": diffs,
                  "onnxruntime": ort.__version__},
    }
    if task.lm_ik:  # the host solves q_ik at goal time exactly as the training task did (no key otherwise)
        meta["goal_ik"] = {"input": GOAL_IK_INPUT, "solver": GOAL_IK_SOLVER,
                           "seeds": goal_ik.GOAL_IK_SEEDS, "reseeds": goal_ik.GOAL_IK_RESEEDS, "tol_m": goal_ik.GOAL_IK_TOL,
                           "rng_seed": goal_ik.GOAL_IK_RNG_SEED, "invalid_goal": "refuse", "robot_config": rc.to_dict()}
        if task.pose:  # the full goal pose (dhlearn.reach.goal_ik_pose)
            from dhlearn.reach import goal_ik_pose  # lazy: only pose policies record its tolerance

            meta["goal_ik"].update(target="pose", solver=GOAL_IK_POSE_SOLVER, rot_tol_rad=goal_ik_pose.GOAL_IK_ROT_TOL)
    if task.pose:  # the orientation is given with the goal (deploy --rpy) and fed as goal_rot (no key otherwise)
        meta["goal_pose"] = {"input": GOAL_ROT_INPUT, "layout": "rotation matrix, row-major, base frame",
                             "rpy": "R = Rz(yaw) Ry(pitch) Rx(roll), rad (dhlearn.rotations.rpy_to_matrix)",
                             "angle_tol_deg": math.degrees(task.angle_threshold)}
    parse_metadata(meta, str(meta_path))  # what is written is what load_metadata reads
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    return onnx_path, meta_path
