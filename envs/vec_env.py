"""The batched SB3 ``VecEnv`` of the reach task, :class:`dhlearn.reach.vec_env.ReachVecEnv`.

It lives in dhlearn (training uses it, and dhlearn never imports ``envs``); this module keeps the
adapter's name for it, ``envs.vec_env.ReachVecEnv``.
"""

from dhlearn.reach.vec_env import ReachVecEnv

__all__ = ["ReachVecEnv"]
