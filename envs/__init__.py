"""Gymnasium reach environments for dhlearn arms, and the batched torch ``VecEnv``.

``import envs`` registers (needs gymnasium only; torch is loaded when an env is made):

- ``dhlearn/Reach-v2``: :class:`envs.reach.ReachEnv` from random in-limit starts, no closed-form
  slices on any arm (``4 n + 13`` values), optional ``actuator=ActuatorModel(...)``,
- ``dhlearn/Reach-v1``: :class:`envs.reach.ReachEnv` (Box observation; the closed-form IK slices
  wherever the arm has them, 44 values on the paper's arm),
- ``dhlearn/Reach-v0``: the same env with its first observation (no IK slices, 37 values on a 6-joint
  arm), kept so that code and runs written against it keep their observation,
- ``dhlearn/ReachGoal-v0``: :class:`envs.reach_goal.ReachGoalEnv` (Dict observation, for HER),
- ``dhlearn/ReachPose-v0``: :class:`envs.reach_pose.ReachPoseEnv`, pose reach (position and
  orientation; success within 5 mm and 2 deg) from random starts, the full-pose ``lm_ik``
  slices (63 values on a 6-joint arm),

all with ``max_episode_steps=100``. The version history is in :class:`envs.reach.ReachEnv`'s docstring. Keyword arguments of ``gym.make`` go to the env, e.g.
``gym.make("dhlearn/Reach-v1", robot="configs/robots/my_arm.yaml", start="random")``.
Without importing this package first, ``gym.make("envs:dhlearn/Reach-v1")`` imports it.

This package is the Gymnasium adapter over :mod:`dhlearn.reach` (the task kernels, the batched
``VecEnv``); it imports dhlearn, and dhlearn never imports it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dhlearn._lazy import lazy_getattr

import gymnasium as gym

__all__ = ["ReachEnv", "ReachGoalEnv", "ReachPoseEnv", "ReachVecEnv", "ReachTask", "RewardWeights", "ReachObservation",
           "ActionToTargets", "REACH_ID", "REACH_V0_ID", "REACH_V2_ID", "REACH_GOAL_ID", "REACH_POSE_ID",
           "MAX_EPISODE_STEPS"]

REACH_ID = "dhlearn/Reach-v1"  # the home-start Reach version the shipped PPO policy was trained on
REACH_V2_ID = "dhlearn/Reach-v2"  # random starts, no closed form: the latest version
REACH_V0_ID = "dhlearn/Reach-v0"
REACH_GOAL_ID = "dhlearn/ReachGoal-v0"
REACH_POSE_ID = "dhlearn/ReachPose-v0"
MAX_EPISODE_STEPS = 100  # = dhlearn.reach.task.MAX_EPISODE_STEPS (kept here so registration needs no torch)

_REGISTRY: tuple[tuple[str, str, dict[str, object]], ...] = (
    (REACH_V0_ID, "envs.reach:ReachEnv", {"ik_feature": False}),
    (REACH_ID, "envs.reach:ReachEnv", {}),
    (REACH_V2_ID, "envs.reach:ReachEnv", {"start": "random", "ik_feature": False}),
    (REACH_GOAL_ID, "envs.reach_goal:ReachGoalEnv", {}),
    (REACH_POSE_ID, "envs.reach_pose:ReachPoseEnv", {}),
)
for _id, _entry, _kwargs in _REGISTRY:
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=_entry, max_episode_steps=MAX_EPISODE_STEPS, kwargs=_kwargs)

_LAZY = {
    "ReachEnv": "envs.reach",
    "ReachGoalEnv": "envs.reach_goal",
    "ReachPoseEnv": "envs.reach_pose",
    "ReachVecEnv": "dhlearn.reach.vec_env",
    "ReachTask": "dhlearn.reach.task",
    "RewardWeights": "dhlearn.reach.task",
    "ReachObservation": "dhlearn.reach.observation",
    "ActionToTargets": "dhlearn.reach.observation",
}

if TYPE_CHECKING:  # pragma: no cover
    from dhlearn.reach.observation import ActionToTargets, ReachObservation
    from envs.reach import ReachEnv
    from envs.reach_goal import ReachGoalEnv
    from envs.reach_pose import ReachPoseEnv
    from dhlearn.reach.task import ReachTask, RewardWeights
    from dhlearn.reach.vec_env import ReachVecEnv


__getattr__ = lazy_getattr(__name__, _LAZY)
