"""``ReachVecEnv``: an SB3 ``VecEnv`` stepping N arms at once with the torch kernels.

It runs :class:`dhlearn.reach.task.ReachTask` on a batch of N, exactly as :class:`envs.reach.ReachEnv`
runs it on a batch of 1. Env i draws its resets from its own Gymnasium ``np_random`` stream,
seeded ``seed + i`` like SB3's ``DummyVecEnv``; the uniform draws are taken in blocks per env
(NumPy's generators yield the same numbers in one block as in many small calls), so env i's
trajectory equals that of a ``ReachEnv`` reset with ``seed + i`` and given the same actions.

A stateful actuator (``actuator=ActuatorModel(...)``: delay, lag, acceleration limit, sensor
noise) keeps its :class:`dhlearn.actuator.ActuatorState` per env in ``act_state`` (each env's row
reset at rest with its episode); its sensor noise comes from one generator of its own
(``default_rng([seed, 0x5E45])``), so the env streams, and with a noiseless actuator the equality
with single envs, are kept (a single env draws its noise from its own stream: with noise on,
the two agree in distribution, not draw for draw).

SB3 conventions: done envs are reset automatically, their last observation is in
``infos[i]["terminal_observation"]``, ``infos[i]["TimeLimit.truncated"]`` is True when the
episode ended by the 100-step limit rather than by success, and ``infos[i]["is_success"]`` is
set on the last step of every episode (SB3 logs it as ``rollout/success_rate``). Wrap it in
``VecMonitor`` for episode returns.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from dhlearn.config import RobotConfig
from dhlearn.reach.inputs import check_actions
from dhlearn.reach.observation import observation_bounds
from dhlearn.reach.render import render_arm
from dhlearn.reach.task import MAX_EPISODE_STEPS, ReachTask
from dhlearn.robot import Robot

__all__ = ["ReachVecEnv"]

_BLOCK = 32  # resets drawn ahead per env


class ReachVecEnv(VecEnv):
    """N reach envs in one batch (Box observation, as ``dhlearn/Reach-v0``).

    Args:
        num_envs: N.
        robot, task_options: the arm and the keyword arguments of :class:`dhlearn.reach.task.ReachTask`
            (success_threshold, start, action_scale, terminate_on_success, reward, dtype, ik_feature,
            actuator, obs_slices, lm_ik).
        max_episode_steps: truncation limit (100, as the registered single env).
        seed: seeds env i with ``seed + i`` at the first reset (or call :meth:`seed`).
        render_mode: None or ``"rgb_array"`` (renders env 0).
        hard_goal_fraction: a training curriculum, off by default: this fraction of resets
            replays a goal from a ring buffer of recently failed episodes (episode ended without
            the tool within the success radius) instead of a fresh goal. Its draws come from a
            separate generator, so env streams (and the equality with single envs at 0) are kept.
        hard_goal_buffer: capacity of that ring buffer.

    The state is public as tensors: ``q``, ``q_target`` (N, n) rad, ``goal`` (N, 3) m (pose tasks: (N, 12),
    :mod:`dhlearn.reach.pose`), ``elapsed`` (N,) steps, and with a stateful actuator ``act_state`` (its ``q`` is ``q``).
    """

    def __init__(
        self,
        num_envs: int,
        robot: str | RobotConfig | Robot = "paper6r",
        *,
        max_episode_steps: int = MAX_EPISODE_STEPS,
        seed: int | None = None,
        render_mode: str | None = None,
        hard_goal_fraction: float = 0.0,
        hard_goal_buffer: int = 4096,
        **task_options: Any,
    ) -> None:
        if not 0.0 <= hard_goal_fraction < 1.0:
            raise ValueError(f"hard_goal_fraction must be in [0, 1), got {hard_goal_fraction}")
        if hard_goal_buffer < 1:
            raise ValueError(f"hard_goal_buffer must be >= 1, got {hard_goal_buffer}")
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task = ReachTask(robot, **task_options)
        n, dtype = self.task.n, self.task.dtype
        low, high = observation_bounds(self.task.observation.layout)
        self.render_mode = render_mode
        super().__init__(
            num_envs,
            spaces.Box(low, high, dtype=np.float32),
            spaces.Box(-1.0, 1.0, (n,), dtype=np.float32),
        )
        self.max_episode_steps = int(max_episode_steps)
        self.q = torch.zeros((num_envs, n), dtype=dtype)
        self.q_target = torch.zeros((num_envs, n), dtype=dtype)
        self.goal = torch.zeros((num_envs, self.task.goal_dim), dtype=dtype)
        # the lm_ik feature's answer per env, solved when its goal is set (None without lm_ik)
        self.q_ik = torch.zeros((num_envs, n + 1), dtype=dtype) if self.task.lm_ik else None
        self.elapsed = torch.zeros(num_envs, dtype=torch.int64)
        # a stateful actuator's state, all envs (None for the ideal one: track_targets is stateless)
        self.act_state = self.task.actuator_state(self.q, self.q_target)
        self._noise_rng = np.random.default_rng(None if seed is None else [seed, 0x5E45])
        self._obs = torch.zeros((num_envs, self.task.obs_dim), dtype=dtype)
        self._actions: np.ndarray | None = None
        self._rngs: list[np.random.Generator] = []
        self._draws = np.zeros((num_envs, _BLOCK, self.task.n_draw))
        self._next = np.zeros(num_envs, dtype=np.int64)
        self.hard_goal_fraction = float(hard_goal_fraction)
        self._hard = torch.zeros((int(hard_goal_buffer), self.task.goal_dim), dtype=dtype)
        self._hard_count = 0  # goals ever stored (the ring holds the last len(_hard))
        self._hard_rng = np.random.default_rng(None if seed is None else [seed, 0x4A2D])
        if seed is not None:
            self.seed(seed)

    # ------------------------------------------------------------------ random streams
    def _seed_streams(self) -> None:
        """(Re)create the per-env generators from ``self._seeds`` (None: fresh entropy)."""
        if not self._rngs:
            self._rngs = [seeding.np_random(s)[0] for s in self._seeds]
            self._refill(range(self.num_envs))
        else:
            idx = [i for i, s in enumerate(self._seeds) if s is not None]
            for i in idx:
                self._rngs[i] = seeding.np_random(self._seeds[i])[0]
            self._refill(idx)

    def _refill(self, idx: Iterable[int]) -> None:
        for i in idx:
            self._draws[i] = self._rngs[i].random((_BLOCK, self.task.n_draw))
            self._next[i] = 0

    def _take(self, idx: np.ndarray) -> torch.Tensor:
        """Next uniform draw of each env in idx: -> (len(idx), n_draw)."""
        empty = idx[self._next[idx] >= _BLOCK]
        if empty.size:
            self._refill(empty.tolist())
        u = self._draws[idx, self._next[idx]]
        self._next[idx] += 1
        return torch.from_numpy(u)

    def _store_failed(self, goals: torch.Tensor) -> None:
        k, cap = goals.shape[0], self._hard.shape[0]
        pos = (self._hard_count + torch.arange(k)) % cap
        self._hard[pos] = goals[-cap:] if k > cap else goals
        self._hard_count += k

    def _reset_envs(self, idx: np.ndarray) -> None:
        q, qt, g = self.task.reset_from_uniform(self._take(idx))
        if self.hard_goal_fraction > 0 and self._hard_count > 0:
            pick = self._hard_rng.random(idx.size) < self.hard_goal_fraction
            if pick.any():
                held = min(self._hard_count, self._hard.shape[0])
                src = torch.from_numpy(self._hard_rng.integers(0, held, int(pick.sum())))
                g[torch.from_numpy(pick)] = self._hard[src]
        t = torch.from_numpy(idx)
        self.q[t], self.q_target[t], self.goal[t] = q, qt, g
        self.elapsed[t] = 0
        if self.act_state is not None:  # at rest at the start, the delay queue full of its targets
            fresh = self.task.actuator.init_state(q, qt)
            self.act_state = type(self.act_state)(*(_put_rows(old, t, new) for old, new in zip(self.act_state, fresh)))
        q_ik = self.task.solve_ik(g, q)
        if q_ik is not None:
            self.q_ik[t] = q_ik
        self._obs[t] = self.task.observe(q, qt, g, q_ik)

    # ------------------------------------------------------------------ VecEnv API
    def reset(self) -> np.ndarray:
        self._seed_streams()
        self._reset_seeds()
        self._reset_options()
        self._reset_envs(np.arange(self.num_envs))
        return self._obs.numpy().astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_async() must be called before step_wait()")
        if not self._rngs:
            raise RuntimeError("call reset() before step()")
        a = check_actions(self._actions, self.num_envs, self.task.n)
        self._actions = None
        noise = None
        if self.task.actuator.noise_std > 0:
            noise = torch.from_numpy(self._noise_rng.standard_normal((self.num_envs, self.task.n))).to(self.task.dtype)
        res = self.task.step(self.q, self.q_target, self.goal, a, q_ik=self.q_ik, act_state=self.act_state, noise=noise)
        self.q, self.q_target, self._obs, self.act_state = res.q, res.q_target, res.obs, res.act_state
        self.elapsed += 1
        success = res.success
        terminated = success if self.task.terminate_on_success else torch.zeros_like(success)
        truncated = (self.elapsed >= self.max_episode_steps) & ~terminated
        done = terminated | truncated
        obs = self._obs.numpy().astype(np.float32, copy=True)
        rewards = res.reward.numpy().astype(np.float32)
        dones = done.numpy()
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if dones.any():
            idx = np.flatnonzero(dones)
            succ = success.numpy()
            trunc = truncated.numpy()
            dist = res.distance.numpy()  # type: ignore[union-attr]
            if self.hard_goal_fraction > 0:
                failed = torch.from_numpy(idx[~succ[idx]])
                if failed.numel():
                    self._store_failed(self.goal[failed].clone())
            for i in idx.tolist():
                infos[i] = {
                    "terminal_observation": obs[i].copy(),
                    "TimeLimit.truncated": bool(trunc[i]),
                    "is_success": bool(succ[i]),
                    "distance": float(dist[i]),
                }
                if res.angle is not None:
                    infos[i]["angle"] = float(res.angle[i])
            self._reset_envs(idx)
            obs[idx] = self._obs[torch.from_numpy(idx)].numpy()
        return obs, rewards, dones, infos

    def close(self) -> None:
        pass

    def get_images(self) -> Sequence[np.ndarray | None]:
        if self.render_mode != "rgb_array":
            return [None] * self.num_envs

        return [render_arm(self.task.robot, self.q[i], self.goal[i, :3]) for i in range(self.num_envs)]

    def render(self, mode: str | None = None) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None

        return render_arm(self.task.robot, self.q[0], self.goal[0, :3])

    # attribute plumbing: there are no sub-envs; attributes live on this object
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any) -> list[Any]:
        fn = getattr(self, method_name)
        return [fn(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


def _put_rows(old: torch.Tensor, idx: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """``old`` with rows idx replaced by ``new`` (out of place: the step's result tensors are not mutated)."""
    out = old.clone()
    out[idx] = new
    return out
