"""``dhlearn/ReachGoal-v0``: the goal-conditioned reach env (Dict observation, for HER)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces

from dhlearn.config import RobotConfig
from dhlearn.robot import Robot
from envs.reach import ReachEnv, observation_bounds
from dhlearn.reach.task import sum_terms

__all__ = ["ReachGoalEnv"]


class ReachGoalEnv(ReachEnv):
    """:class:`envs.reach.ReachEnv` with a goal-conditioned Dict observation.

    ## Observation space

    ``Dict`` with float32 entries:

    | key | shape | content |
    |-----|-------|---------|
    | ``observation`` | (2 n + 3,) | ``q_norm``, ``lag`` (as in Reach-v0) and tool point / reach |
    | ``achieved_goal`` | (3,) | tool point (m) |
    | ``desired_goal`` | (3,) | goal (m) |

    ``observation`` holds nothing about the goal, so HER may relabel ``desired_goal`` freely.

    ## Action space

    As Reach-v0: ``Box(-1, 1, (n,), float32)`` normalised joint-target increments.

    ## Rewards

    ``compute_reward(achieved_goal, desired_goal, info)`` is vectorised over any leading shape and
    equals the step reward: Reach-v0's terms without the action term (HER needs the reward to be a
    function of the goals). ``terminate_on_success`` defaults to False here (relabelled goals
    would otherwise disagree with the stored terminations).
    """

    def __init__(
        self,
        robot: str | RobotConfig | Robot = "paper6r",
        render_mode: str | None = None,
        **task_options: Any,
    ) -> None:
        # its own defaults: no end on success (see above), and no IK slices (its observation keeps
        # only the first 2 n values of the task's)
        super().__init__(robot, render_mode, **{"terminate_on_success": False, "ik_feature": False, **task_options})

    def _make_observation_space(self) -> spaces.Space:
        n = self.task.n
        low, high = observation_bounds(self.task.observation.layout)
        reach = self.task.observation.reach
        obs_low = np.concatenate([low[: 2 * n], -np.ones(3, np.float32)])
        goal_box = spaces.Box(-reach, reach, (3,), dtype=np.float32)
        return spaces.Dict(
            {
                "observation": spaces.Box(obs_low, -obs_low, dtype=np.float32),
                "achieved_goal": goal_box,
                "desired_goal": goal_box,
            }
        )

    def _observation(self) -> dict[str, np.ndarray]:
        n = self.task.n
        p = self.task.tool_position(self._q)  # type: ignore[arg-type]
        obs = self._obs[0, : 2 * n]  # type: ignore[index]
        return {
            "observation": torch.cat([obs, p[0] / self.task.observation.reach]).numpy().astype(np.float32),
            "achieved_goal": p[0].numpy().astype(np.float32),
            "desired_goal": self._goal[0].numpy().astype(np.float32),  # type: ignore[index]
        }

    def step(self, action: Any):  # type: ignore[override]
        _, terminated, info = self._step_tensors(action, action_term=False)
        obs = self._observation()
        # As in Gymnasium-Robotics, the reward is compute_reward() of the returned (float32) goals,
        # so that HER's relabelled rewards and the env's own agree bit for bit; the terms in info
        # are recomputed from the same goals so that they still sum to it.
        terms = self._terms(obs["achieved_goal"], obs["desired_goal"])
        info.update({k: float(v) for k, v in terms.items()})
        return obs, float(sum_terms(terms).numpy().astype(np.float32)), terminated, False, info

    def _terms(self, achieved_goal: Any, desired_goal: Any) -> dict[str, torch.Tensor]:
        a = torch.as_tensor(np.asarray(achieved_goal), dtype=torch.float64)
        d = torch.as_tensor(np.asarray(desired_goal), dtype=torch.float64)
        dist = (a - d).square().sum(-1).sqrt()
        return self.task.reward_terms(dist, None)

    def compute_reward(self, achieved_goal: Any, desired_goal: Any, info: Any) -> np.ndarray:
        """Vectorised reward: achieved_goal, desired_goal (..., 3) m -> (...,) float32."""
        return sum_terms(self._terms(achieved_goal, desired_goal)).numpy().astype(np.float32)
