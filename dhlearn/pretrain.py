"""Behaviour-cloning warm start of a reach policy from a kinematic teacher, before RL.

The teacher is the controller that the observation's closed-form IK feature describes
(:mod:`dhlearn.reach.observation`): ``action = (ik_step, 0, ..., 0)``, i.e. move the targets of joints
1..3 toward the in-limit wrist-centre IK branch the joints reach soonest, as fast as the
action allows, and hold the wrist. It reaches every held-out goal, but it is a fixed rule; the
RL fine-tuning after it optimises the actual reward (precision, smoothness, holding the goal).

Why: PPO alone learns the common goals in a minute, but on the ~1.5 % of goals behind the arm
it settles in a trap (upper arm swung to its limit, base turned toward the goal) that the IK
feature would lead out of; from a random initial policy those states are where it learns to
stay. Cloning the teacher first means PPO starts from a policy that goes round.

Rollouts use DART-style noise (the executed action is the teacher's plus Gaussian noise, the
label is the teacher's clean action), so the student also sees the states its own errors lead
to. They run on an env of their own (the training env's task, no failed-goal curriculum, env
seeds after the training env's), so the RL phase's goal streams and curriculum are untouched.

The critic is fitted to the rollouts' discounted returns, so the first PPO advantages are not
computed against a random value function. Episodes end by the time limit (or the rollout ends)
while the teacher holds its final state; as SB3 bootstraps a truncation with the value of the
last state, the target there is the last reward held forever, ``r_T / (1 - gamma)``; a success
termination ends with 0. The summary reports the fit as the explained variance of the targets.
"""

from __future__ import annotations

import time
import typing
from dataclasses import dataclass
from typing import Any, Callable, Literal

import numpy as np

from dhlearn.schema import spec

__all__ = ["PretrainConfig", "TEACHERS", "ik_teacher", "pretrain_policy"]

Teacher = Literal["none", "ik"]
TEACHERS: tuple[str, ...] = typing.get_args(Teacher)


@dataclass(frozen=True, kw_only=True)
class PretrainConfig:
    """The ``pretrain:`` section of a training recipe (walked by :func:`dhlearn.schema.parse`)."""

    teacher: Teacher = spec("none", doc="none | ik (needs env.ik_feature)")
    steps: int = spec(200, gt=0, doc="vec-env steps of teacher rollouts (x num_envs samples)")
    epochs: int = spec(10, gt=0, doc="passes over the samples")
    batch_size: int = spec(2048, gt=0)
    learning_rate: float = spec(1e-3, gt=0)
    noise: float = spec(0.2, ge=0, doc="std of the Gaussian noise on the executed action (action units)")
    value: bool = spec(True, doc="also fit the critic to the discounted returns")

    @property
    def enabled(self) -> bool:
        return self.teacher != "none"


def ik_teacher(task: Any) -> Callable[[Any], Any]:
    """The IK-feature controller of a task with ``ik_feature``: obs (B, obs_dim) -> action (B, n).

    Raises:
        ValueError: the task's observation has no IK slices.
    """
    # lazy: torch (heavy): dhlearn.train imports this module to validate recipes without it
    import torch

    if not task.ik_feature:
        raise ValueError("the ik teacher needs the observation's IK feature (env.ik_feature)")
    part = next(p for p in task.observation.layout if p["name"] == "ik_step")
    lo, k, n = part["start"], part["size"], task.n

    def act(obs: Any) -> Any:
        obs = torch.as_tensor(obs)
        a = torch.zeros((obs.shape[0], n), dtype=obs.dtype)
        a[:, :k] = obs[:, lo : lo + k]
        return a

    return act


def pretrain_policy(model: Any, venv: Any, cfg: PretrainConfig, gamma: float, seed: int) -> dict[str, Any]:
    """Clone the teacher into ``model.policy`` (an SB3 ``ActorCriticPolicy``) on rollouts of ``venv``.

    Args:
        model: an SB3 PPO/A2C model (its policy is trained in place).
        venv: the :class:`dhlearn.reach.vec_env.ReachVecEnv` to roll the teacher out in: not the training
            env, but one like it without the curriculum (see the module docstring).
        cfg: the pretraining settings (``cfg.enabled``).
        gamma: discount of the critic's return targets (the algorithm's).
        seed: seeds the action noise and the minibatch order.

    Returns:
        a JSON-ready summary: samples, teacher success in the noisy rollouts, final losses, wall time.
    """
    # lazy: torch, SB3 (heavy): dhlearn.train imports this module to validate recipes without it
    import torch
    from stable_baselines3.common.policies import ActorCriticPolicy

    policy = model.policy
    if not isinstance(policy, ActorCriticPolicy):
        raise TypeError(f"pretraining clones into an actor-critic policy (PPO/A2C), not {type(policy).__name__}")
    if cfg.teacher != "ik":
        raise ValueError(f"unknown teacher {cfg.teacher!r} (choose from {', '.join(TEACHERS[1:])})")
    teacher = ik_teacher(venv.task)
    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, 0xBC])  # separate from the env streams
    N = venv.num_envs
    obs = venv.reset()
    O = np.empty((cfg.steps, N, obs.shape[1]), np.float32)
    A = np.empty((cfg.steps, N, venv.task.n), np.float32)
    R = np.empty((cfg.steps, N), np.float32)
    D = np.empty((cfg.steps, N), bool)
    TR = np.zeros((cfg.steps, N), bool)  # episode ended by the time limit
    ends = []
    for t in range(cfg.steps):
        a = teacher(obs).numpy()
        O[t], A[t] = obs, a
        noisy = np.clip(a + cfg.noise * rng.standard_normal(a.shape).astype(np.float32), -1.0, 1.0)
        obs, R[t], D[t], infos = venv.step(noisy)
        for i in np.flatnonzero(D[t]):
            ends.append(bool(infos[i]["is_success"]))
            TR[t, i] = bool(infos[i]["TimeLimit.truncated"])
    # discounted returns; truncations (and the rollout's end) bootstrap with the last reward held
    G = np.empty_like(R)
    held = 1.0 / (1.0 - gamma)
    acc = R[-1] * held
    G[-1] = acc
    for t in range(cfg.steps - 2, -1, -1):
        nxt = np.where(D[t], np.where(TR[t], R[t] * gamma * held, 0.0), gamma * acc)
        acc = (R[t] + nxt).astype(np.float32)
        G[t] = acc
    obs_t = torch.as_tensor(O.reshape(-1, O.shape[-1]))
    act_t = torch.as_tensor(A.reshape(-1, A.shape[-1]))
    ret_t = torch.as_tensor(G.reshape(-1))
    M = obs_t.shape[0]
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.learning_rate)
    gen = torch.Generator().manual_seed(seed)
    policy.set_training_mode(True)
    pi_loss = v_loss = float("nan")
    for _ in range(cfg.epochs):
        perm = torch.randperm(M, generator=gen)
        for s in range(0, M, cfg.batch_size):
            idx = perm[s : s + cfg.batch_size]
            features = policy.extract_features(obs_t[idx])
            latent_pi, latent_vf = policy.mlp_extractor(features)
            mean = policy.action_net(latent_pi)
            loss_pi = (mean - act_t[idx]).square().mean()
            loss = loss_pi
            if cfg.value:
                loss_v = (policy.value_net(latent_vf).squeeze(-1) - ret_t[idx]).square().mean()
                loss = loss + loss_v
                v_loss = float(loss_v.detach())
            opt.zero_grad()
            loss.backward()
            opt.step()
            pi_loss = float(loss_pi.detach())
    policy.set_training_mode(False)
    return {
        "teacher": cfg.teacher, "samples": int(M), "rollout_steps": cfg.steps, "epochs": cfg.epochs,
        "noise": cfg.noise, "teacher_episodes": len(ends),
        "teacher_success_rate": float(np.mean(ends)) if ends else None,
        "final_action_mse": pi_loss,
        "value_explained_variance": (1.0 - v_loss / float(ret_t.var())) if cfg.value else None,
        "wall_s": time.perf_counter() - t0,
    }
