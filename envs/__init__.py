"""Gymnasium reach environments for dhlearn arms, and the batched torch ``VecEnv``.

``import envs`` registers (needs gymnasium only; torch is loaded when an env is made):

- ``dhlearn/Reach-v0``: :class:`envs.reach.ReachEnv` (Box observation),
- ``dhlearn/ReachGoal-v0``: :class:`envs.reach_goal.ReachGoalEnv` (Dict observation, for HER),

both with ``max_episode_steps=100``. Keyword arguments of ``gym.make`` go to the env, e.g.
``gym.make("dhlearn/Reach-v0", robot="configs/robots/my_arm.yaml", start="random")``.
Without importing this package first, ``gym.make("envs:dhlearn/Reach-v0")`` imports it.

``dhlearn`` itself stays free of gymnasium and torch at import; the env code is here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dhlearn._lazy import lazy_getattr

import gymnasium as gym

__all__ = ["ReachEnv", "ReachGoalEnv", "ReachVecEnv", "ReachTask", "RewardWeights", "ReachObservation",
           "ActionToTargets", "REACH_ID", "REACH_GOAL_ID", "MAX_EPISODE_STEPS"]

REACH_ID = "dhlearn/Reach-v0"
REACH_GOAL_ID = "dhlearn/ReachGoal-v0"
MAX_EPISODE_STEPS = 100  # = envs.task.MAX_EPISODE_STEPS (kept here so registration needs no torch)

for _id, _entry in ((REACH_ID, "envs.reach:ReachEnv"), (REACH_GOAL_ID, "envs.reach_goal:ReachGoalEnv")):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, max_episode_steps=MAX_EPISODE_STEPS)

_LAZY = {
    "ReachEnv": "envs.reach",
    "ReachGoalEnv": "envs.reach_goal",
    "ReachVecEnv": "envs.vec_env",
    "ReachTask": "envs.task",
    "RewardWeights": "envs.task",
    "ReachObservation": "envs.observation",
    "ActionToTargets": "envs.observation",
}

if TYPE_CHECKING:  # pragma: no cover
    from envs.observation import ActionToTargets, ReachObservation
    from envs.reach import ReachEnv
    from envs.reach_goal import ReachGoalEnv
    from envs.task import ReachTask, RewardWeights
    from envs.vec_env import ReachVecEnv


__getattr__ = lazy_getattr(__name__, _LAZY)
