"""The reach task as batched torch kernels: sampling, one control step, reward.

Shared by the single Gymnasium env (:mod:`envs.reach`, batch 1) and the batched
:class:`dhlearn.reach.vec_env.ReachVecEnv` (batch N), so the two cannot drift: both call
:meth:`ReachTask.reset_from_uniform` with uniform draws from their ``np_random`` streams and
:meth:`ReachTask.step` with the actions.

One control step (period ``config.control.dt``):

1. ``q_target <- clip(q_target + clip(a, -1, 1) * step, lower, upper)``
   (:class:`dhlearn.reach.observation.ActionToTargets`; ``step = action_scale * v_max * dt``);
2. joints follow with :func:`dhlearn.actuator.track_targets` (the simulated microcontroller's
   actuator model: velocity-limited tracking), or, with ``actuator=ActuatorModel(...)``, with
   :func:`dhlearn.actuator.actuator_step` (delay, lag, acceleration limit, noise; its state is
   passed in and returned, ``StepResult.act_state``); the policy observes the measured joints;
3. distance ``d = |goal - p(q)|`` (m), reward terms, success ``d < success_threshold``.

Reward terms (``info`` keys; all <= 0 per step except the success bonus, so that ending an episode early on
success is never worse than lingering):

- ``reward_distance  = -w_distance * d`` (d in m);
- ``reward_precision = -w_precision * log(1 + d / precision_eps)``: steep near zero, so the last
  millimetres still pay;
- ``reward_success   = w_success * [d < threshold]``;
- ``reward_action    = -w_action * mean(a^2)`` (smoothness; 0 in the goal-conditioned env, whose reward
  must be a function of the goals alone for HER).

With ``pose=True`` (pose reach, :mod:`dhlearn.reach.pose`) the goal is a tool pose ``(B, 12)``,
success needs the angle of ``R_goal R^T`` below ``angle_threshold`` (2 deg) too, and the terms
``reward_angle`` and ``reward_angle_precision`` are added (``POSE_REWARD_TERMS``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

from dhlearn.actuator import ActuatorModel, ActuatorState, actuator_step, track_targets
from dhlearn.config import RobotConfig, load_robot_config
from dhlearn.reach.goal_ik import solve_goal_ik
from dhlearn.reach.observation import ActionToTargets, ReachObservation, obs_dim
from dhlearn.reach.pose import (ANGLE_THRESHOLD, GOAL_DIM, POSE_REWARD_TERMS, PoseRewardWeights, geodesic_angle, pack_goal,
                                pose_reward_terms)
from dhlearn.robot import Robot

__all__ = ["sum_terms", "RewardWeights", "ReachTask", "StepResult", "REWARD_TERMS", "MAX_EPISODE_STEPS", "SUCCESS_THRESHOLD"]

MAX_EPISODE_STEPS = 100  # control periods (5 s at 20 Hz)
SUCCESS_THRESHOLD = 0.005  # m
REWARD_TERMS = ("reward_distance", "reward_precision", "reward_success", "reward_action")


def sum_terms(terms: dict[str, Tensor]) -> Tensor:
    """The reward: the sum of the terms named in ``REWARD_TERMS``."""
    return terms[REWARD_TERMS[0]] + terms[REWARD_TERMS[1]] + terms[REWARD_TERMS[2]] + terms[REWARD_TERMS[3]]


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward terms (see the module docstring)."""

    distance: float = 10.0  # 1/m
    precision: float = 0.2
    precision_eps: float = 0.001  # m
    success: float = 1.0
    action: float = 0.01


@dataclass
class StepResult:
    """One batched step. Shapes: B envs, n joints."""

    q: Tensor  # (B, n) rad
    q_target: Tensor  # (B, n) rad
    obs: Tensor  # (B, obs_dim)
    reward: Tensor  # (B,)
    terms: dict[str, Tensor] = field(default_factory=dict)  # name -> (B,)
    distance: Tensor | None = None  # (B,) m
    success: Tensor | None = None  # (B,) bool
    act_state: ActuatorState | None = None  # the actuator's state (stateful actuator models only)
    q_measured: Tensor | None = None  # (B, n) rad: the joints as observed (q plus the sensor noise)
    angle: Tensor | None = None  # (B,) rad: orientation error (pose tasks only)


def _as_robot(robot: str | RobotConfig | Robot) -> Robot:
    if isinstance(robot, Robot):
        return copy.deepcopy(robot)  # the task casts its robot's dtype: never the caller's module
    if isinstance(robot, RobotConfig):
        return Robot(robot)
    return Robot(load_robot_config(robot))


class ReachTask:
    """Batched reach kernels for one arm.

    Args:
        robot: robot name (``"paper6r"``), YAML path, :class:`RobotConfig` or :class:`Robot`.
        success_threshold: success distance (m).
        start: ``"home"`` (every episode starts at the config's home pose) or ``"random"``
            (uniform in the limits).
        action_scale: joint-target increment at action 1, as a fraction of ``v_max * dt``.
        terminate_on_success: end the episode when the goal is reached.
        reward: reward weights.
        dtype: torch dtype of the state and the observation kernels (float32 is 2x faster than
            float64 and far finer than the 5 mm success radius).
        ik_feature: add the closed-form IK slices to the observation
            (:mod:`dhlearn.reach.observation`); None (default): wherever the arm has them (the paper's arm).
        actuator: the motor model (:class:`dhlearn.actuator.ActuatorModel`); None: the ideal
            :func:`dhlearn.actuator.track_targets`.
        obs_slices: compute and observe only these slices (names of
            :func:`dhlearn.reach.observation.observation_layout`); None: all.
        lm_ik: add the LM IK slices (any DH arm; :mod:`dhlearn.reach.goal_ik`): the caller solves
            :meth:`solve_ik` when it sets a goal and passes its answer as ``q_ik`` to
            :meth:`observe` and :meth:`step`.
        pose: pose reach (:mod:`dhlearn.reach.pose`): goals are tool poses ``(B, 12)``, the
            observation has the orientation slices, ``lm_ik`` solves the full pose.
        angle_threshold: pose success angle (rad; pose tasks).
        pose_reward: weights of the orientation reward terms (pose tasks).
    """

    def __init__(
        self,
        robot: str | RobotConfig | Robot = "paper6r",
        *,
        success_threshold: float = SUCCESS_THRESHOLD,
        start: Literal["home", "random"] = "home",
        action_scale: float = 1.0,
        terminate_on_success: bool = True,
        reward: RewardWeights = RewardWeights(),
        dtype: torch.dtype = torch.float32,
        ik_feature: bool | None = None,
        actuator: ActuatorModel | None = None,
        obs_slices: tuple[str, ...] | list[str] | None = None,
        lm_ik: bool = False,
        pose: bool = False,
        angle_threshold: float = ANGLE_THRESHOLD,
        pose_reward: PoseRewardWeights = PoseRewardWeights(),
    ) -> None:
        if start not in ("home", "random"):
            raise ValueError(f"start must be 'home' or 'random', got {start!r}")
        if not success_threshold > 0:
            raise ValueError(f"success_threshold must be > 0 m, got {success_threshold}")
        if not action_scale > 0:
            raise ValueError(f"action_scale must be > 0, got {action_scale}")
        self.robot = _as_robot(robot).to(dtype)
        self.config = self.robot.config
        self.n = self.config.n_joints
        self.dt = self.config.control.dt
        self.dtype = dtype
        self.success_threshold = float(success_threshold)
        self.start = start
        self.action_scale = float(action_scale)
        self.terminate_on_success = bool(terminate_on_success)
        self.weights = reward
        self.actuator = actuator if actuator is not None else ActuatorModel()
        self.lower = self.robot.lower.to(dtype)
        self.upper = self.robot.upper.to(dtype)
        self.v_max = self.robot.velocity_limit.to(dtype)
        self.home = self.robot.home.to(dtype)
        step = self.robot.velocity_limit * self.dt * self.action_scale
        if not angle_threshold > 0:
            raise ValueError(f"angle_threshold must be > 0 rad, got {angle_threshold}")
        self.pose = bool(pose)
        self.angle_threshold = float(angle_threshold)
        self.pose_weights = pose_reward
        self.goal_dim = GOAL_DIM if self.pose else 3
        self.observation = ReachObservation(self.robot, step, ik_feature, obs_slices, lm_ik, self.pose)
        self.ik_feature = self.observation.ik_feature
        self.lm_ik = self.observation.lm_ik
        self.action_map = ActionToTargets(self.robot.lower, self.robot.upper, step)
        self.obs_dim = obs_dim(self.n, self.ik_feature, self.observation.slices, self.lm_ik, self.pose)
        err = next((p for p in self.observation.layout if p["name"] == "error"), None)
        self._error_slice = None if err is None else slice(err["start"], err["start"] + err["size"])
        # uniform draws per reset: n for the goal configuration (+ n for a random start)
        self.n_draw = self.n * (2 if start == "random" else 1)

    # ------------------------------------------------------------------ sampling
    def goals_from_uniform(self, u: Tensor) -> Tensor:
        """Reachable goals: FK of in-limit configurations. u: (B, n) in [0, 1) -> (B, 3) m
        (pose tasks: the tool pose, (B, 12))."""
        q = self.lower + u.to(self.dtype) * (self.upper - self.lower)
        if self.pose:
            T = self.robot.fk(q)
            return pack_goal(T[:, :3, 3], T[:, :3, :3])  # type: ignore[index]
        return self.tool_position(q)

    def reset_from_uniform(self, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Initial state from uniform draws u: (B, n_draw) -> (q, q_target (B, n) rad, goal (B, goal_dim))."""
        u = u.to(self.dtype)
        goal = self.goals_from_uniform(u[:, : self.n])
        if self.start == "random":
            q = self.lower + u[:, self.n :] * (self.upper - self.lower)
        else:
            q = self.home.expand(u.shape[0], self.n).clone()
        return q, q.clone(), goal

    # ------------------------------------------------------------------ kernels
    def tool_position(self, q: Tensor) -> Tensor:
        """q: (B, n) rad -> (B, 3) tool point (m)."""
        return self.robot.fk(q)[:, :3, 3]  # type: ignore[index]

    def observe(self, q: Tensor, q_target: Tensor, goal: Tensor, q_ik: Tensor | None = None) -> Tensor:
        """(B, n), (B, n), (B, 3) [, (B, n + 1) with ``lm_ik``] -> (B, obs_dim)."""
        return self.observation(q, q_target, goal, q_ik=q_ik)

    def solve_ik(self, goal: Tensor, q_start: Tensor, generator: torch.Generator | None = None) -> Tensor | None:
        """The ``lm_ik`` feature's answer for new goals: (B, 3) m (pose tasks: (B, 12), the full pose), (B, n) rad
        -> (B, n + 1); None without ``lm_ik``."""
        if not self.lm_ik:
            return None
        if self.pose:
            from dhlearn.reach.goal_ik_pose import solve_goal_ik_pose  # lazy: only pose tasks solve the full pose

            return solve_goal_ik_pose(self.robot, goal, q_start, generator)
        return solve_goal_ik(self.robot, goal, q_start, generator)

    def reward_terms(self, distance: Tensor, action: Tensor | None = None) -> dict[str, Tensor]:
        """Reward terms from the distance (B,) m and the action (B, n) (None: no action term)."""
        w = self.weights
        success = (distance < self.success_threshold).to(distance.dtype)
        terms = {
            "reward_distance": -w.distance * distance,
            "reward_precision": -w.precision * torch.log1p(distance / w.precision_eps),
            "reward_success": w.success * success,
        }
        if action is not None:
            terms["reward_action"] = -w.action * action.square().mean(-1)
        else:
            terms["reward_action"] = torch.zeros_like(distance)
        return terms

    def actuator_state(self, q: Tensor, q_target: Tensor | None = None) -> ActuatorState | None:
        """The actuator's initial state at rest at q (B, n); None for the ideal actuator (stateless)."""
        return None if self.actuator.is_ideal else self.actuator.init_state(q, q_target)

    def step(self, q: Tensor, q_target: Tensor, goal: Tensor, action: Tensor, action_term: bool = True,
             act_state: ActuatorState | None = None, noise: Tensor | None = None,
             q_ik: Tensor | None = None) -> StepResult:
        """One control period for B arms. action: (B, n) in [-1, 1] (clipped; NaN holds).

        With a stateful actuator, ``act_state`` is its state (:meth:`actuator_state` at reset; q
        is then ignored in favour of ``act_state.q``) and ``noise`` (B, n) standard-normal draws
        when it has sensor noise; the reward and distance use the true joints, the observation the
        measured ones.
        """
        clean = self.action_map.clean(action.to(self.dtype))
        q_target = self.action_map.apply(q_target, clean)
        if act_state is None and self.actuator.is_ideal:
            q, _ = track_targets(q, q_target, self.v_max, self.dt)
            q_meas = q
        else:
            if act_state is None:
                raise ValueError(f"actuator {self.actuator.describe()!r} has state: pass act_state=task.actuator_state(q)")
            act_state, q_meas = actuator_step(self.actuator, act_state, q_target, self.v_max, self.dt, noise=noise)
            q = act_state.q
        obs = self.observe(q_meas, q_target, goal, q_ik)
        if self.pose:
            return self._pose_result(q, q_target, goal, obs, clean if action_term else None, act_state, q_meas)
        if q_meas is q and self._error_slice is not None:
            # the observation's error slice is (goal - p) / reach: reuse it, no second FK
            e = obs[:, self._error_slice] * self.observation.reach
        else:
            e = goal - self.robot.fk_position(q)
        distance = e.square().sum(-1).sqrt()
        terms = self.reward_terms(distance, clean if action_term else None)
        reward = sum_terms(terms)
        return StepResult(q, q_target, obs, reward, terms, distance, distance < self.success_threshold,
                          act_state, q_meas)

    def pose_error(self, q: Tensor, goal: Tensor) -> tuple[Tensor, Tensor]:
        """Pose tasks: ``(distance (B,) m, angle (B,) rad)`` of the tool at q (B, n) from the goal (B, 12)."""
        T = self.robot.fk(q)
        distance = (goal[:, :3] - T[:, :3, 3]).square().sum(-1).sqrt()  # type: ignore[index]
        return distance, geodesic_angle(goal[:, 3:].reshape(-1, 3, 3), T[:, :3, :3])  # type: ignore[index]

    def _pose_result(self, q: Tensor, q_target: Tensor, goal: Tensor, obs: Tensor, action: Tensor | None,
                     act_state: ActuatorState | None, q_meas: Tensor) -> StepResult:
        distance, angle = self.pose_error(q, goal)
        success = (distance < self.success_threshold) & (angle < self.angle_threshold)
        terms = self.reward_terms(distance, action)
        terms["reward_success"] = self.weights.success * success.to(distance.dtype)  # the pose's success
        terms.update(pose_reward_terms(angle, self.pose_weights))
        reward = sum_terms(terms) + terms[POSE_REWARD_TERMS[0]] + terms[POSE_REWARD_TERMS[1]]
        return StepResult(q, q_target, obs, reward, terms, distance, success, act_state, q_meas, angle)
