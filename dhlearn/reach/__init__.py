"""The reach task as batched torch kernels: the policy's contract.

- :mod:`dhlearn.reach.observation`: the observation and the action map (exportable modules,
  traced into the ONNX graph) and the observation layout as data;
- :mod:`dhlearn.reach.task`: sampling, one control step, the reward terms;
- :mod:`dhlearn.reach.vec_env`: the batched SB3 ``VecEnv`` over the task (N arms at once);
- :mod:`dhlearn.reach.pose`: pose reach (goal poses, orientation error, its reward terms);
  :mod:`dhlearn.reach.goal_ik_pose`: the full-pose ``lm_ik`` answer;
- :mod:`dhlearn.reach.render`: an ``rgb_array`` stick figure of the arm.

The Gymnasium envs (``dhlearn/Reach-v*``, ``dhlearn/ReachGoal-v*``) are a thin adapter over these
kernels in the top-level ``envs`` package, which imports dhlearn; dhlearn never imports ``envs``.
Nothing heavy is imported until a name is used.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dhlearn._lazy import lazy_getattr

__all__ = ["ReachTask", "RewardWeights", "StepResult", "ReachObservation", "ActionToTargets", "ReachVecEnv",
           "observation_layout", "observation_bounds", "obs_dim", "MAX_EPISODE_STEPS", "SUCCESS_THRESHOLD",
           "REWARD_TERMS"]

_LAZY = {
    "ReachTask": "dhlearn.reach.task",
    "RewardWeights": "dhlearn.reach.task",
    "StepResult": "dhlearn.reach.task",
    "MAX_EPISODE_STEPS": "dhlearn.reach.task",
    "SUCCESS_THRESHOLD": "dhlearn.reach.task",
    "REWARD_TERMS": "dhlearn.reach.task",
    "ReachObservation": "dhlearn.reach.observation",
    "ActionToTargets": "dhlearn.reach.observation",
    "observation_layout": "dhlearn.reach.observation",
    "observation_bounds": "dhlearn.reach.observation",
    "obs_dim": "dhlearn.reach.observation",
    "ReachVecEnv": "dhlearn.reach.vec_env",
}

if TYPE_CHECKING:  # pragma: no cover
    from dhlearn.reach.observation import ActionToTargets, ReachObservation, obs_dim, observation_bounds, observation_layout
    from dhlearn.reach.task import MAX_EPISODE_STEPS, REWARD_TERMS, SUCCESS_THRESHOLD, ReachTask, RewardWeights, StepResult
    from dhlearn.reach.vec_env import ReachVecEnv

__getattr__ = lazy_getattr(__name__, _LAZY)
