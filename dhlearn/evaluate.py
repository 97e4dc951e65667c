"""Evaluate a reach policy on held-out goals, batched.

The goals are drawn from ``numpy.random.default_rng(EVAL_SEED)``; training envs draw from
per-env Gymnasium streams seeded ``seed + i`` (``i < num_envs``), and
:func:`dhlearn.train.load_train_config` rejects seed ranges that contain ``EVAL_SEED``, so the
evaluation goals are never training goals.

Two numbers per goal:

- ``success``: the env's own episode semantics: the tool point came within the success radius
  (5 mm) at some step of the 100 (the episode ends there when ``terminate_on_success``);
- ``final_distance``: the distance after all 100 steps with no early stop, i.e. whether the
  policy also *holds* the goal; reported as statistics and as ``success_final`` (< 5 mm),
  ``within_1mm_final`` (< 1 mm), < 1 cm and < 5 cm.

Pose tasks (``task_kwargs["pose"]``, :mod:`dhlearn.reach.pose`): ``success`` and ``success_final``
are the pose's (within 5 mm *and* 2 deg), ``within_1mm_0.5deg_final`` the fine figure,
``angle_success_final`` and ``position_success_final`` each criterion alone, ``final_angle_deg``
the angle statistics; the other position keys keep their meaning (distance only).

The goals are the first (N, n) block of draws and random starts the second, so a home-start and
a random-start evaluation with the same seed use the same goals. A stateful actuator
(``task_kwargs["actuator"]``) starts at rest; its sensor noise is drawn from a torch generator
seeded with the goal seed.

:func:`evaluate_onnx` runs the same rollout with an exported policy through ONNX Runtime: the
graph is fed what a deploy host feeds it (measured joints, commanded targets, goal, and the
goal-time inputs from ``PolicyRuntime.goal_inputs``), not the observation.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

__all__ = ["EVAL_SEED", "DEFAULT_GOALS", "evaluate_policy", "evaluate_model", "evaluate_onnx"]

EVAL_SEED = 2_000_000_011  # fixed; no training seed range may contain it
DEFAULT_GOALS = 1000


def evaluate_policy(
    act: Callable[[np.ndarray], np.ndarray],
    task_kwargs: dict[str, Any] | None = None,
    n_goals: int = DEFAULT_GOALS,
    seed: int = EVAL_SEED,
    max_steps: int | None = None,
    *,
    act_on_state: Callable[..., np.ndarray] | None = None,
    solve_goal: Callable[[Any, Any], Any] | None = None,
) -> dict[str, Any]:
    """Roll out a deterministic policy on ``n_goals`` held-out goals at once.

    Args:
        act: maps observations (B, obs_dim) float32 to actions (B, n) in [-1, 1] (unused with
            ``act_on_state``).
        task_kwargs: keyword arguments of :class:`dhlearn.reach.task.ReachTask` (robot, start, ...).
        n_goals: number of goals (one episode each).
        seed: goal seed (default :data:`EVAL_SEED`).
        max_steps: episode length (default 100).
        act_on_state: instead of ``act``, maps the state ``(q_measured (B, n), q_target (B, n),
            goal (B, 3), q_ik (B, n + 1) or None)`` tensors to actions (B, n): a policy that
            builds its own observation (an exported graph).
        solve_goal: instead of the task's own ``lm_ik`` solve, ``(goal (B, 3), q_start (B, n))
            -> q_ik (B, n + 1) or None`` (a deploy host's goal-time solve).

    Returns:
        a JSON-ready dict: success rates, distance statistics (m), episode lengths, timing.
    """
    # lazy: torch; dhlearn.train imports this module (EVAL_SEED) to validate recipes without torch
    import torch

    from dhlearn.reach.pose import FINE_ANGLE, FINE_DISTANCE
    from dhlearn.reach.task import MAX_EPISODE_STEPS, ReachTask

    if n_goals < 1:
        raise ValueError(f"n_goals must be >= 1, got {n_goals}")
    steps = MAX_EPISODE_STEPS if max_steps is None else int(max_steps)
    kwargs = dict(task_kwargs or {})
    task = ReachTask(**kwargs)
    rng = np.random.default_rng(seed)
    u = torch.from_numpy(rng.random((n_goals, task.n)))  # goals first: the same for home and random starts
    if task.n_draw > task.n:
        u = torch.cat((u, torch.from_numpy(rng.random((n_goals, task.n_draw - task.n)))), 1)
    q, qt, goal = task.reset_from_uniform(u)
    if solve_goal is not None:
        q_ik = solve_goal(goal, q)
    else:
        q_ik = task.solve_ik(goal, q, torch.Generator().manual_seed(int(seed) + 1))  # None without lm_ik
    obs = task.observe(q, qt, goal, q_ik)
    q_obs = q  # the joints as measured (the observation's, and an exported graph's input)
    act_state = task.actuator_state(q, qt)
    noise_gen = torch.Generator().manual_seed(int(seed))
    noisy = task.actuator.noise_std > 0
    reached = torch.zeros(n_goals, dtype=torch.bool)
    first = torch.full((n_goals,), steps, dtype=torch.int64)
    min_dist = torch.full((n_goals,), float("inf"), dtype=torch.float64)
    ang = None
    t0 = time.perf_counter()
    with torch.no_grad():
        for t in range(steps):
            raw = act_on_state(q_obs, qt, goal, q_ik) if act_on_state is not None else act(obs.numpy().astype(np.float32))
            a = torch.as_tensor(np.asarray(raw, dtype=np.float32))
            noise = torch.randn(q.shape, generator=noise_gen, dtype=q.dtype) if noisy else None
            res = task.step(q, qt, goal, a.reshape(n_goals, task.n), act_state=act_state, noise=noise,
                            q_ik=q_ik)
            act_state = res.act_state
            q, qt, obs = res.q, res.q_target, res.obs
            q_obs = res.q if res.q_measured is None else res.q_measured
            d = res.distance.double()  # type: ignore[union-attr]
            new = res.success & ~reached  # type: ignore[operator]
            first[new] = t + 1
            reached |= res.success  # type: ignore[arg-type]
            min_dist = torch.minimum(min_dist, d)
            if res.angle is not None:
                ang = res.angle.double()
    wall = time.perf_counter() - t0
    final = d.numpy()
    thr = task.success_threshold

    def stats(x: np.ndarray) -> dict[str, float]:
        return {
            "mean": float(x.mean()), "median": float(np.median(x)), "p90": float(np.quantile(x, 0.9)),
            "p99": float(np.quantile(x, 0.99)), "max": float(x.max()),
        }

    r = reached.numpy()
    pose = {}
    if ang is not None:  # pose tasks: the orientation figures, and success_final is the pose's
        a = ang.numpy()
        pose = {"success_final_rate": float(((final < thr) & (a < task.angle_threshold)).mean()),
                "angle_threshold_deg": float(np.degrees(task.angle_threshold)),
                "within_1mm_0.5deg_final_rate": float(((final < FINE_DISTANCE) & (a < FINE_ANGLE)).mean()),
                "angle_success_final_rate": float((a < task.angle_threshold).mean()),
                "position_success_final_rate": float((final < thr).mean()),
                "final_angle_deg": stats(np.degrees(a))}
    return {
        "n_goals": int(n_goals),
        "goal_seed": int(seed),
        "success_threshold_m": thr,
        "max_steps": steps,
        "success_rate": float(r.mean()),
        "success_final_rate": float((final < thr).mean()),
        "within_1mm_final_rate": float((final < 0.001).mean()),
        "within_1cm_final_rate": float((final < 0.01).mean()),
        "within_5cm_final_rate": float((final < 0.05).mean()),
        "final_distance_m": stats(final),
        "min_distance_m": stats(min_dist.numpy()),
        "steps_to_success": stats(first.numpy()[r].astype(np.float64)) if r.any() else None,
        "task": {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in kwargs.items()},
        "actuator": task.actuator.describe(),
        "rollout_wall_s": wall,
        **pose,
    }


def evaluate_model(model: Any, task_kwargs: dict[str, Any] | None = None, n_goals: int = DEFAULT_GOALS,
                   seed: int = EVAL_SEED) -> dict[str, Any]:
    """:func:`evaluate_policy` for an SB3 model (deterministic actions)."""

    def act(obs: np.ndarray) -> np.ndarray:
        return model.predict(obs, deterministic=True)[0]

    return evaluate_policy(act, task_kwargs, n_goals, seed)


def evaluate_onnx(policy: Any, task_kwargs: dict[str, Any] | None = None, n_goals: int = DEFAULT_GOALS,
                  seed: int = EVAL_SEED) -> dict[str, Any]:
    """:func:`evaluate_policy` for an exported policy (``policy.onnx`` path or a
    :class:`~dhlearn.policy.runtime.PolicyRuntime`) run by ONNX Runtime, batched: each step the
    graph gets the measured joints, the commanded targets and the goal, plus the goal-time inputs
    solved once per goal from the start joints by ``PolicyRuntime.goal_inputs`` (an ``lm_ik``
    policy's ``q_ik``), as a deploy host feeds it. ``task_kwargs``: the run's task (its config)."""
    # lazy: torch (as in evaluate_policy) and ONNX Runtime (heavy, only for exported policies)
    import torch

    from dhlearn.policy.runtime import PolicyRuntime

    rt = policy if isinstance(policy, PolicyRuntime) else PolicyRuntime(policy)
    gi = rt.meta.goal_ik
    fixed: dict[str, np.ndarray] = {}  # the goal-time inputs of every goal, (B, width)

    def solve_goal(goal: Any, q: Any) -> Any:
        fixed.update(rt.goal_inputs(goal.double().numpy(), q.double().numpy()))
        if gi is not None and gi.input in fixed:  # the task observes the same answer (its q_ik slices)
            return torch.as_tensor(fixed[gi.input], dtype=q.dtype)
        return None

    def act_on_state(q: Any, qt: Any, goal: Any, q_ik: Any) -> np.ndarray:
        return rt.run(q=q.numpy(), q_target=qt.numpy(), goal=goal.numpy(), **fixed)["action"]

    return evaluate_policy(None, task_kwargs, n_goals, seed, act_on_state=act_on_state,  # type: ignore[arg-type]
                           solve_goal=solve_goal if rt.goal_input_names else None)
