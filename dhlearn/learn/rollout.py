"""The reach task as a differentiable batched rollout, for analytic policy gradients.

B arms step in torch with gradients from the loss back to the policy's parameters: the
observation (FK and position Jacobian, :class:`dhlearn.reach.observation.ReachObservation`), the
action map, the actuator (:func:`dhlearn.actuator.actuator_step`) and the tool point
(:func:`dhlearn.kinematics.fk_position`) are all torch ops. The forward pass is the env's:
:meth:`DiffReach.step` runs exactly the ops of :meth:`dhlearn.reach.task.ReachTask.step`, and with
``straight_through`` its clips are :func:`dhlearn.learn.surrogate.st_clamp` (same forward, bit for
bit; tested), so a saturated action or a binding velocity limit does not zero the gradient (the
joint-limit clip of the targets keeps its true gradient).

Per arm, at every reset: a goal (the tool point of a uniform in-limit configuration of *that*
arm), a start (home or uniform in the limits), and, with a :class:`RandomizeConfig`, its
actuator options (delay, lag, noise) and its DH parameters (nominal +- the stated uncertainty).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import torch
from torch import Tensor

from dhlearn.actuator import ActuatorModel, ActuatorState, actuator_step
from dhlearn.ik.lm import solve_lm
from dhlearn.kinematics.dh import fk_chain, fk_position
from dhlearn.learn.surrogate import st_clamp
from dhlearn.reach.pose import chordal_angle, pack_goal

__all__ = ["DiffReach", "StepOut"]


@dataclass
class StepOut:
    obs: Tensor  # (B, obs_dim) the observation the action was computed from
    action: Tensor  # (B, n) raw policy output
    distance: Tensor  # (B,) m, true tool point to goal after the step
    angle: Tensor | None = None  # (B,) rad, pose tasks: chordal orientation error 2 sin(theta / 2) after the step


class DiffReach:
    """B arms of a :class:`dhlearn.reach.task.ReachTask`, differentiable end to end.

    Args:
        task: the task (robot, limits, action map, observation, ``task.actuator`` the nominal model).
        num_envs: B.
        randomize: a :class:`dhlearn.learn.config.RandomizeConfig` or None.
        generator: torch generator for every draw (resets, noise, randomization).
        straight_through: clips as straight-through clamps.
    """

    def __init__(self, task: Any, num_envs: int, randomize: Any = None, generator: torch.Generator | None = None,
                 straight_through: bool = True, ik_guidance: bool = False) -> None:
        self.task = task
        self.B = int(num_envs)
        self.n = task.n
        self.dtype = task.dtype
        self.gen = generator if generator is not None else torch.Generator().manual_seed(0)
        self.rand = randomize
        self.clip: Callable[..., Tensor] = st_clamp if straight_through else (lambda x, lo, hi: x.clamp(lo, hi))
        base = task.actuator
        k_max = base.delay_steps
        if randomize is not None and randomize.delay_steps is not None:
            k_max = max(k_max, randomize.delay_steps[1])
        # the rollout's model: the nominal options, a queue long enough for the largest delay
        self.model = ActuatorModel(k_max, base.lag_tau, base.accel_limit, base.noise_std)
        self.lag_on = base.lag_tau > 0 or bool(randomize is not None and randomize.lag_tau and randomize.lag_tau[1] > 0)
        self.noise_on = base.noise_std > 0 or bool(randomize is not None and randomize.noise_std_deg
                                                  and randomize.noise_std_deg[1] > 0)
        r = task.robot
        self.dh_nominal = tuple(t.to(self.dtype) for t in (r.alpha, r.a, r.d, r.theta_offset))
        self.randomize_dh = randomize is not None and (randomize.dh_length_m > 0 or randomize.dh_angle_deg > 0)
        B, n, dt = self.B, self.n, self.dtype
        self.q_target = torch.zeros((B, n), dtype=dt)
        self.q_meas = torch.zeros((B, n), dtype=dt)
        self.goal = torch.zeros((B, task.goal_dim), dtype=dt)
        self.elapsed = torch.zeros(B, dtype=torch.int64)
        self.state = self.model.init_state(torch.zeros((B, n), dtype=dt))
        self.delay = torch.full((B,), base.delay_steps, dtype=torch.int64)
        self.tau = torch.full((B, 1), base.lag_tau, dtype=dt)
        self.sigma = torch.full((B, 1), base.noise_std, dtype=dt)
        self.dh = tuple(t.unsqueeze(0).expand(B, n).clone() for t in self.dh_nominal)
        self.ik_guidance = bool(ik_guidance)
        self.q_ik = torch.zeros((B, n), dtype=dt)  # in-limit IK solution of each goal (with ik_guidance)
        self.lm_q_ik = torch.zeros((B, n + 1), dtype=dt) if task.lm_ik else None  # the lm_ik feature's answer
        self.reset(torch.ones(B, dtype=torch.bool))

    # ------------------------------------------------------------------ resets
    def _uniform(self, shape: tuple[int, ...]) -> Tensor:
        return torch.rand(shape, generator=self.gen, dtype=self.dtype)

    def reset(self, mask: Tensor) -> None:
        """Reset the arms where ``mask`` (B,) is true (goal, start, randomized options); detaches nothing."""
        idx = mask.nonzero().squeeze(-1)
        k = int(idx.numel())
        if k == 0:
            return
        t, n = self.task, self.n
        rnd = self.rand
        if self.randomize_dh:
            L, A = rnd.dh_length_m, math.radians(rnd.dh_angle_deg)
            scale = (A, L, L, A)
            for dst, nom, s in zip(self.dh, self.dh_nominal, scale):
                dst[idx] = nom + (self._uniform((k, n)) * 2 - 1) * s
        if rnd is not None:
            if rnd.delay_steps is not None:
                lo, hi = rnd.delay_steps
                self.delay[idx] = torch.randint(lo, hi + 1, (k,), generator=self.gen)
            if rnd.lag_tau is not None:
                lo, hi = rnd.lag_tau
                self.tau[idx] = lo + self._uniform((k, 1)) * (hi - lo)
            if rnd.noise_std_deg is not None:
                lo, hi = (math.radians(v) for v in rnd.noise_std_deg)
                self.sigma[idx] = lo + self._uniform((k, 1)) * (hi - lo)
        q_goal = t.lower + self._uniform((k, n)) * (t.upper - t.lower)
        dh = tuple(d[idx] for d in self.dh) if self.randomize_dh else self.dh_nominal
        if t.pose:  # the goal pose of that arm
            T = fk_chain(q_goal, *dh, t.robot.convention, t.robot._tool())
            goal = pack_goal(T[:, :3, 3], T[:, :3, :3])  # type: ignore[index]
        else:
            goal = fk_position(q_goal, *dh, t.robot.convention, t.robot._tool())
        if t.start == "random":
            q = t.lower + self._uniform((k, n)) * (t.upper - t.lower)
        else:
            q = t.home.expand(k, n).clone()
        if self.ik_guidance:
            self.q_ik = _put(self.q_ik, idx, self._solve_ik(goal, q))
        if t.lm_ik:  # the observation's LM IK answer, of the nominal arm
            self.lm_q_ik = _put(self.lm_q_ik, idx, t.solve_ik(goal, q, self.gen))
        st = self.model.init_state(q)
        self.state = ActuatorState(*(_put(old, idx, new) for old, new in zip(self.state, st)))
        self.q_target = _put(self.q_target, idx, q)
        self.q_meas = _put(self.q_meas, idx, q)
        self.goal = _put(self.goal, idx, goal)
        self.elapsed[idx] = 0

    def _solve_ik(self, goal: Tensor, q_start: Tensor) -> Tensor:  # noqa: D401
        """An in-limit IK solution of each goal (nominal arm), LM warm-started from the start: the
        solution the start leads to where that one is in the limits, another in-limit one where
        it is not (a straight joint-space line to it stays in the limits). (k, 3), (k, n) -> (k, n)."""
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=self.gen))
        with torch.no_grad():
            target = goal.double()
            if self.task.pose:  # the full goal pose
                from dhlearn.reach.goal_ik_pose import goal_pose_matrix  # lazy: pose tasks only

                target = goal_pose_matrix(goal)
            res = solve_lm(self.task.robot, target, q0=q_start.double(), max_seeds=16, seed=seed)
        return res.q.to(self.dtype)

    def detach(self) -> None:
        """Cut the graph at the window boundary (the state's values stay)."""
        self.state = ActuatorState(*(s.detach() for s in self.state))
        self.q_target = self.q_target.detach()
        self.q_meas = self.q_meas.detach()

    # ------------------------------------------------------------------ one period
    def observe(self) -> Tensor:
        dh = self.dh if self.randomize_dh else None
        return self.task.observation(self.q_meas, self.q_target, self.goal, dh, q_ik=self.lm_q_ik)

    def step(self, policy: Callable[[Tensor], Tensor], noise: Tensor | None = None) -> StepOut:
        """Observe, act, advance every arm one control period (as ``ReachTask.step``, differentiable).

        ``noise``: (B, n) standard-normal sensor draws (default: from the generator, when noise is on)."""
        t = self.task
        obs = self.observe()
        a = policy(obs)
        clean = self.clip(torch.nan_to_num(a.to(self.dtype), nan=0.0), -1.0, 1.0)  # ActionToTargets.clean
        am = t.action_map
        # ActionToTargets.apply; the joint-limit clip keeps its true (zero) gradient: a straight-through
        # one would tell the policy that pushing a target past its limit moves the joint
        self.q_target = (self.q_target + clean * am.step.to(self.q_target)).clip(am.lower.to(self.q_target),
                                                                                  am.upper.to(self.q_target))
        if noise is None and self.noise_on:
            noise = torch.randn((self.B, self.n), generator=self.gen, dtype=self.dtype)
        self.state, self.q_meas = actuator_step(
            self.model, self.state, self.q_target, t.v_max, t.dt, noise=noise,
            delay_steps=self.delay if self.model.delay_steps else 0,
            lag_tau=self.tau if self.lag_on else None,
            noise_std=self.sigma if self.noise_on else None, clip=self.clip)
        dh = self.dh if self.randomize_dh else self.dh_nominal
        angle = None
        if t.pose:
            T = fk_chain(self.state.q, *dh, t.robot.convention, t.robot._tool())
            p = T[:, :3, 3]  # type: ignore[index]
            angle = chordal_angle(self.goal[:, 3:].reshape(self.B, 3, 3), T[:, :3, :3])  # type: ignore[index]
        else:
            p = fk_position(self.state.q, *dh, t.robot.convention, t.robot._tool())
        e = self.goal[:, :3] - p
        distance = (e.square().sum(-1) + 1e-18).sqrt()  # finite gradient at 0
        self.elapsed += 1
        return StepOut(obs, a, distance, angle)


def _put(old: Tensor, idx: Tensor, new: Tensor) -> Tensor:
    """``old`` with rows idx replaced (out of place: earlier graph nodes keep their values)."""
    out = old.detach().clone()
    out[idx] = new
    return out
