"""``dhlearn/ReachPose-v0``: move the tool of a DH arm to a goal *pose* (position and orientation)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from dhlearn.config import RobotConfig
from dhlearn.reach.inputs import check_goals
from dhlearn.reach.pose import POSE_REWARD_TERMS, goal_from_xyz_rpy
from dhlearn.reach.task import REWARD_TERMS
from dhlearn.robot import Robot
from envs.reach import ReachEnv

__all__ = ["ReachPoseEnv"]


class ReachPoseEnv(ReachEnv):
    """Bring the tool of a DH arm to a goal pose, commanding joint targets.

    Every episode the goal is the tool pose (position and orientation) of a uniformly random
    in-limit configuration, so it is reachable, anywhere in the workspace; the arm starts at a
    uniformly random in-limit configuration (``start="random"``; ``"home"`` for the config's home
    pose). The kernels are :class:`dhlearn.reach.task.ReachTask` with ``pose=True``
    (:mod:`dhlearn.reach.pose`), the same that train, evaluate and export the ``runs/pose_apg``
    policy. Each step is one control period (``control.dt``, 50 ms for paper6r). Registered with
    ``max_episode_steps=100``; ``reset(seed=...)`` seeds the goals, the starts, the LM warm starts
    and the sensor noise.

    ## Action space

    ``Box(-1, 1, (n,), float32)``: normalised joint-target increments, as in ``Reach-v2``.

    | index | action | unit at 1 (paper6r, action_scale 1) |
    |-------|--------|-------------------------------------|
    | 0..n-1 | target increment of joint i+1 | ``velocity_i * dt`` rad: 0.075 (j1-j3), 0.1 (j4, j5), 0.125 (j6) |

    ## Observation space

    ``Box((6 n + 27,), float32)`` (63 values for n = 6) with the default ``lm_ik=True``,
    ``(4 n + 26,)`` without it; built by :class:`dhlearn.reach.observation.ReachObservation`
    from ``(q, q_target, goal pose)`` and the goal's LM IK answer (solved at reset). All
    dimensionless; ``reach`` is the sum of the link lengths (0.557 m for paper6r).

    | slice | size | observation |
    |-------|------|-------------|
    | 0:n | n | joint positions mapped to [-1, 1] over the limits |
    | n:2n | n | ``(q_target - q) / step``, clipped to [-1, 1] |
    | 2n:2n+3 | 3 | goal position / reach |
    | 2n+3:2n+6 | 3 | ``(goal - tool point) / reach`` |
    | 2n+6:2n+9 | 3 | ``clip((goal - tool point) / 1 cm, -1, 1)`` |
    | 2n+9:2n+12 | 3 | unit direction to the goal position |
    | 2n+12 | 1 | ``log10(distance + 0.1 mm) / 4`` |
    | 2n+13:3n+13 | n | damped least-squares joint step toward the goal position / step, max-abs <= 1 |
    | 3n+13:4n+13 | n | its direction: scaled so the largest component is +-1 |
    | 4n+13:4n+19 | 6 | the goal rotation's x and y axes (base frame) |
    | 4n+19:4n+22 | 3 | rotation vector of ``R_goal R^T`` / pi |
    | 4n+22:4n+25 | 3 | ``clip(rotation vector / 4 deg, -1, 1)`` |
    | 4n+25 | 1 | ``log10(angle + 1e-4 rad) / 4`` |
    | 4n+26:5n+26 | n | ``lm_ik``: ``clip((q_ik - q_target) / step, -1, 1)``, q_ik the full-pose LM IK answer nearest in travel time |
    | 5n+26:6n+26 | n | ``lm_ik``: the same at 10x gain |
    | 6n+26 | 1 | ``lm_ik``: 1 if LM converged for the goal, else 0 |

    Every element is float32; the bounds are the table's (``log_angle`` and ``log_distance`` unbounded).

    ## Rewards

    :mod:`dhlearn.reach.task` and :mod:`dhlearn.reach.pose`: ``-10 d - 0.2 log(1 + d / 1 mm)
    - theta - 0.2 log(1 + theta / 0.1 deg) + 1 [d < 5 mm and theta < 2 deg] - 0.01 mean(a^2)``,
    theta the angle of ``R_goal R^T`` (rad). ``info`` of ``step`` holds the terms
    (``reward_distance``, ``reward_precision``, ``reward_success``, ``reward_action``,
    ``reward_angle``, ``reward_angle_precision``; they sum to the reward), ``distance`` (m),
    ``angle`` (rad), ``is_success`` and ``q`` (rad).

    ## Episode end

    Terminated when the tool is within 5 mm and 2 deg of the goal pose (if
    ``terminate_on_success``); truncated after 100 steps by the registered ``TimeLimit``.

    Args:
        robot: robot name, YAML path, :class:`~dhlearn.config.RobotConfig` or :class:`~dhlearn.robot.Robot`.
        render_mode: None or ``"rgb_array"``.
        task_options: keyword arguments of :class:`dhlearn.reach.task.ReachTask` (start, lm_ik,
            actuator, angle_threshold, ...; ``pose`` is always True).

    ``reset(options={"goal": xyz, "rpy": rpy})`` sets the goal pose (m; roll-pitch-yaw in rad,
    ``R = Rz(yaw) Ry(pitch) Rx(roll)`` as ``dhlearn ik --rpy``) instead of sampling it;
    ``options={"q": q}`` sets the start configuration (rad, clipped to the limits).
    """

    def __init__(self, robot: str | RobotConfig | Robot = "paper6r", render_mode: str | None = None,
                 **task_options: Any) -> None:
        if not task_options.pop("pose", True):
            raise ValueError("ReachPose is the pose task: pose=False is dhlearn/Reach-v2")
        task_options.setdefault("start", "random")
        task_options.setdefault("ik_feature", False)
        task_options.setdefault("lm_ik", True)
        super().__init__(robot, render_mode, pose=True, **task_options)

    def _reset_state(self, options: dict[str, Any] | None) -> None:
        options = dict(options or {})
        goal = None
        if "goal" in options or "rpy" in options:
            if "goal" not in options or "rpy" not in options:
                raise ValueError("a pose goal needs both options['goal'] (xyz, m) and options['rpy'] (roll pitch yaw, rad)")
            xyz = check_goals(self.task.config, options.pop("goal"), 1, torch.float64)[0]
            goal = goal_from_xyz_rpy(xyz.numpy(), options.pop("rpy"), self.task.dtype)
        super()._reset_state(options)
        if goal is not None:
            self._goal = goal
            if self.task.lm_ik:  # solve again for the given goal
                gen = torch.Generator().manual_seed(int(self.np_random.integers(0, 2**63 - 1)))
                self._q_ik = self.task.solve_ik(goal, self._q, gen)  # type: ignore[arg-type]

    def _errors(self) -> tuple[float, float]:
        d, a = self.task.pose_error(self._q, self._goal)  # type: ignore[arg-type]
        return float(d[0]), float(a[0])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):  # type: ignore[override]
        obs, _ = super().reset(seed=seed, options=options)
        d, a = self._errors()
        return obs, {"distance": d, "angle": a,
                     "is_success": d < self.task.success_threshold and a < self.task.angle_threshold}

    def _step_tensors(self, action: Any, action_term: bool):
        reward, terminated, info = super()._step_tensors(action, action_term)
        info["angle"] = self._errors()[1]
        return reward, terminated, info

    def _distance(self) -> float:
        return self._errors()[0]

    def render(self) -> np.ndarray | None:  # type: ignore[override]
        if self.render_mode != "rgb_array":
            return None
        from dhlearn.reach.render import render_arm  # lazy: matplotlib-free, but only when rendering

        return render_arm(self.task.robot, self._q[0], self._goal[0, :3])  # type: ignore[index]

    @property
    def goal(self) -> np.ndarray:
        """The current goal position (3,) (m)."""
        return self._goal[0, :3].double().numpy()  # type: ignore[index]

    @property
    def goal_pose(self) -> np.ndarray:
        """The current goal pose (4, 4) (m)."""
        g = self._goal[0].double().numpy()  # type: ignore[index]
        T = np.eye(4)
        T[:3, :3] = g[3:].reshape(3, 3)
        T[:3, 3] = g[:3]
        return T

    @property
    def reward_terms(self) -> tuple[str, ...]:
        return REWARD_TERMS + POSE_REWARD_TERMS
