"""``dhlearn/Reach-v2`` (and ``-v1``, ``-v0``): move the tool point of a DH arm to a goal position.

Version history (``gym.make`` keyword arguments override any of these defaults):

- ``Reach-v0``: starts at home; the first observation (``4 n + 13`` values, no closed-form slices).
- ``Reach-v1``: starts at home; the closed-form IK slices wherever the arm has them (44 values on
  the paper's arm, ``4 n + 13`` elsewhere).
- ``Reach-v2``: starts at a uniformly random in-limit configuration (goals, as always, the tool
  points of uniformly random in-limit configurations: the whole reachable workspace); no
  closed-form slices on any arm (``4 n + 13`` values), so it is the same task on every DH arm;
  takes ``actuator=dhlearn.actuator.ActuatorModel(...)`` (delay, lag, acceleration limit, sensor
  noise drawn from the env's ``np_random``; the default is the ideal actuator).

The single env is the batch-1 case of :class:`dhlearn.reach.task.ReachTask`, the same kernels that
:class:`dhlearn.reach.vec_env.ReachVecEnv` runs for N arms.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from dhlearn.config import RobotConfig
from dhlearn.robot import Robot
from dhlearn.reach.inputs import check_actions, check_goals
from dhlearn.reach.observation import observation_bounds
from dhlearn.reach.task import REWARD_TERMS, ReachTask

__all__ = ["ReachEnv"]


class ReachEnv(gym.Env):
    """Reach a goal position with the tool point of a DH arm, commanding joint targets.

    Every episode the goal is the tool point of a uniformly random in-limit configuration (so it
    is reachable), and the arm starts at the config's home pose (``start="home"``) or a random
    in-limit pose (``start="random"``). Each step is one control period of the robot config
    (``control.dt``, 50 ms for paper6r): the action moves the joint targets, the joints follow them
    with the velocity-limited actuator model of :mod:`dhlearn.actuator` (the same model the
    simulated microcontroller runs). Registered with ``max_episode_steps=100``.

    ## Action space

    ``Box(-1, 1, (n,), float32)``: normalised joint-target increments. Joint i's target moves by
    ``action[i] * action_scale * velocity_i * dt`` (rad) and is clipped to ``[lower_i, upper_i]``.

    | index | action | unit at 1 (paper6r, action_scale 1) |
    |-------|--------|-------------------------------------|
    | 0..n-1 | target increment of joint i+1 | ``velocity_i * dt`` rad: 0.075 (j1-j3), 0.1 (j4, j5), 0.125 (j6) |

    ## Observation space

    ``Box((4 n + 13,), float32)``, or ``(4 n + 20,)`` with the IK feature (on by default where
    the arm has it: the paper's arm, 44 values), built by
    :class:`dhlearn.reach.observation.ReachObservation` from ``(q, q_target, goal)`` (FK inside;
    exportable with the policy). Without it, for n = 6: 37 values.

    | slice | size | observation | unit |
    |-------|------|-------------|------|
    | 0:n | n | joint positions mapped to [-1, 1] over the limits | - |
    | n:2n | n | ``(q_target - q) / step``, clipped to [-1, 1] | - |
    | 2n:2n+3 | 3 | goal position / reach | - |
    | 2n+3:2n+6 | 3 | ``(goal - tool point) / reach`` | - |
    | 2n+6:2n+9 | 3 | ``clip((goal - tool point) / 1 cm, -1, 1)`` | - |
    | 2n+9:2n+12 | 3 | unit direction to the goal | - |
    | 2n+12 | 1 | ``log10(distance + 0.1 mm) / 4`` | - |
    | 2n+13:3n+13 | n | damped least-squares joint step to the goal / step, max-abs <= 1 | - |
    | 3n+13:4n+13 | n | its direction: scaled so the largest component is +-1 | - |
    | 4n+13:4n+16 | 3 | IK feature: ``clip((q_ik - q_target)[:3] / step, -1, 1)``, q_ik the in-limit closed-form branch for joints 1-3 reached soonest | - |
    | 4n+16:4n+19 | 3 | IK feature: the same at 10x gain, ``clip(... / (0.1 step), -1, 1)`` | - |
    | 4n+19 | 1 | IK feature: 1 if the goal has an in-limit IK branch, else 0 | - |

    (``reach`` is the sum of link lengths, 0.557 m for paper6r.) The ``info`` of ``step`` holds the
    reward terms (``reward_distance``, ``reward_precision``, ``reward_success``,
    ``reward_action``; they sum to the reward),
    ``distance`` (m), ``is_success`` and ``q`` (rad).

    ## Rewards

    See :mod:`dhlearn.reach.task`: ``-10 d - 0.2 log(1 + d / 1 mm) + 1 [d < 5 mm] - 0.01 mean(a^2)``.

    ## Episode end

    Terminated when the tool point is within ``success_threshold`` (5 mm) of the goal (if
    ``terminate_on_success``); truncated after 100 steps by the registered ``TimeLimit``.

    Args:
        robot: robot name, YAML path, :class:`~dhlearn.config.RobotConfig` or :class:`~dhlearn.robot.Robot`.
        render_mode: None or ``"rgb_array"``.
        task_options: keyword arguments of :class:`dhlearn.reach.task.ReachTask` (success_threshold, start,
            action_scale, terminate_on_success, reward, dtype, ik_feature; ``ik_feature=False``
            gives the 37-value observation).

    ``reset(options={"goal": xyz})`` sets the goal (m) instead of sampling it; ``options={"q": q}``
    sets the start configuration (rad, clipped to the limits).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        robot: str | RobotConfig | Robot = "paper6r",
        render_mode: str | None = None,
        **task_options: Any,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.task = ReachTask(robot, **task_options)
        self.metadata = dict(self.metadata, render_fps=int(round(self.task.config.control.rate_hz)))
        n = self.task.n
        self.action_space = spaces.Box(-1.0, 1.0, (n,), dtype=np.float32)
        self.observation_space = self._make_observation_space()
        self._q = self._q_target = self._goal = None  # (1, n), (1, n), (1, 3) tensors
        self._act = None  # the actuator's state (stateful actuator models only)
        self._q_ik: torch.Tensor | None = None  # (1, n + 1) the lm_ik feature's answer (lm_ik only)
        self._obs: torch.Tensor | None = None

    def _make_observation_space(self) -> spaces.Space:
        low, high = observation_bounds(self.task.observation.layout)
        return spaces.Box(low, high, dtype=np.float32)

    # ------------------------------------------------------------------ state helpers
    def _reset_state(self, options: dict[str, Any] | None) -> None:
        u = torch.from_numpy(self.np_random.random((1, self.task.n_draw)))
        q, q_target, goal = self.task.reset_from_uniform(u)
        options = options or {}
        if "goal" in options:
            goal = check_goals(self.task.config, options["goal"], 1, self.task.dtype)
        if "q" in options:
            qs = np.asarray(options["q"], dtype=np.float64).reshape(-1)
            if qs.shape != (self.task.n,) or not np.all(np.isfinite(qs)):
                raise ValueError(f"options['q'] must be {self.task.n} finite numbers (rad), got {options['q']!r}")
            q = self.task.robot.clamp(torch.as_tensor(qs, dtype=self.task.dtype).reshape(1, -1))
            q_target = q.clone()
        self._q, self._q_target, self._goal = q, q_target, goal
        self._act = self.task.actuator_state(q, q_target)  # None for the ideal actuator
        if self.task.lm_ik:  # the goal's LM IK answer, its warm starts from the env's own stream
            gen = torch.Generator().manual_seed(int(self.np_random.integers(0, 2**63 - 1)))
            self._q_ik = self.task.solve_ik(goal, q, gen)

    def _observation(self) -> Any:
        return self._obs[0].numpy().astype(np.float32)  # type: ignore[index]

    def _distance(self) -> float:
        p = self.task.tool_position(self._q)  # type: ignore[arg-type]
        return float((self._goal - p).norm(dim=-1)[0])  # type: ignore[operator]

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[override]
        super().reset(seed=seed)
        self._reset_state(options)
        self._obs = self.task.observe(self._q, self._q_target, self._goal, self._q_ik)  # type: ignore[arg-type]
        d = self._distance()
        return self._observation(), {"distance": d, "is_success": d < self.task.success_threshold}

    def _step_tensors(self, action: Any, action_term: bool):
        if self._q is None:
            raise RuntimeError("call reset() before step()")
        a = check_actions(action, 1, self.task.n)
        noise = None
        if self.task.actuator.noise_std > 0:  # sensor noise from the env's own stream
            noise = torch.from_numpy(self.np_random.standard_normal((1, self.task.n))).to(self.task.dtype)
        res = self.task.step(self._q, self._q_target, self._goal, a, action_term=action_term,  # type: ignore[arg-type]
                             act_state=self._act, noise=noise, q_ik=self._q_ik)
        self._q, self._q_target, self._obs, self._act = res.q, res.q_target, res.obs, res.act_state
        info: dict[str, Any] = {k: float(v[0]) for k, v in res.terms.items()}
        info["distance"] = float(res.distance[0])  # type: ignore[index]
        info["is_success"] = bool(res.success[0])  # type: ignore[index]
        info["q"] = res.q[0].double().numpy()
        terminated = info["is_success"] and self.task.terminate_on_success
        return float(res.reward[0]), terminated, info

    def step(self, action: Any):  # type: ignore[override]
        reward, terminated, info = self._step_tensors(action, action_term=True)
        return self._observation(), reward, terminated, False, info

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        if self.render_mode != "rgb_array":
            return None
        from dhlearn.reach.render import render_arm

        return render_arm(self.task.robot, self._q[0], self._goal[0])  # type: ignore[index]

    @property
    def goal(self) -> np.ndarray:
        """The current goal position (3,) (m)."""
        return self._goal[0].double().numpy()  # type: ignore[index]

    @property
    def reward_terms(self) -> tuple[str, ...]:
        return REWARD_TERMS
