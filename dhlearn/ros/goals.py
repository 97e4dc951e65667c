"""Goal handlers: how the bridge turns a Cartesian goal into joint targets. Pluggable.

A handler has two calls:

- ``set_goal(goal, q_now)`` runs in the ROS subscriber's thread (so a slow solve never delays
  the control loop or the MCU watchdog); it raises :class:`RejectedMessage` to refuse the goal;
- ``step(q_now) -> q_target | None`` runs in the control loop every tick while the goal is
  active; ``None`` means "no new target" (hold the last one).

:class:`IkGoalHandler` (the default) solves IK once and streams that joint target (the MCU's
velocity-limited tracking moves the arm there). :class:`PolicyGoalHandler` calls a policy every
tick (closed loop), for exported RL policies; :func:`load_policy` is the hook that loads one.
"""

from __future__ import annotations

import importlib
import inspect
from typing import Callable, Protocol

import numpy as np

from dhlearn.policy import PolicyRuntime
from dhlearn.ros.validate import CartesianGoal, RejectedMessage

__all__ = ["GoalHandler", "IkGoalHandler", "PolicyGoalHandler", "RuntimePolicy", "PolicyFn", "load_policy", "IK_GOAL_TOL"]

IK_GOAL_TOL = 1e-4  # m: an IK solution farther than this from the goal position is refused
IK_ROT_TOL = 1e-3  # rad: same for the orientation of pose goals

#: A policy: ``(q (n,) rad, goal position (3,) m) -> joint targets (n,) rad``.
PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class GoalHandler(Protocol):
    name: str

    def set_goal(self, goal: CartesianGoal, q_now: np.ndarray) -> None: ...

    def step(self, q_now: np.ndarray) -> np.ndarray | None: ...

    def cancel(self) -> None: ...


class IkGoalHandler:
    """Reach goals with the project's Levenberg-Marquardt IK (warm-started at the current joints).

    Args:
        robot: a :class:`dhlearn.robot.Robot` (float64 buffers); its ``ik`` method is used when
            it has one, else :func:`dhlearn.ik.solve_lm`.
        pos_tol, rot_tol: refuse goals the solver cannot reach this closely (m, rad): a goal
            inside the reach sphere can still be outside the workspace (joint limits).
    """

    name = "ik"

    def __init__(self, robot, pos_tol: float = IK_GOAL_TOL, rot_tol: float = IK_ROT_TOL) -> None:  # type: ignore[no-untyped-def]
        self.robot = robot
        self.pos_tol, self.rot_tol = float(pos_tol), float(rot_tol)
        self._target: np.ndarray | None = None
        self.last_result = None

    def _solve(self, target, q0):  # type: ignore[no-untyped-def]
        ik = getattr(self.robot, "ik", None)
        if ik is not None:
            try:
                params = inspect.signature(ik).parameters
                # Robot.ik(target, **kwargs) passes q0 on to the solver: the warm start counts
                takes_q0 = "q0" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())
            except (TypeError, ValueError):
                takes_q0 = False
            return ik(target, q0=q0) if takes_q0 else ik(target)
        # lazy: torch, only for IK goals (the bridge is torch-free otherwise)
        from dhlearn.ik import solve_lm

        return solve_lm(self.robot, target, q0=q0)

    def set_goal(self, goal: CartesianGoal, q_now: np.ndarray) -> None:
        # lazy: torch, only for IK goals (the bridge is torch-free otherwise)
        import torch

        if goal.rotation is None:
            target = torch.as_tensor(goal.position, dtype=torch.float64)
        else:
            target = torch.eye(4, dtype=torch.float64)
            target[:3, :3] = torch.as_tensor(goal.rotation, dtype=torch.float64)
            target[:3, 3] = torch.as_tensor(goal.position, dtype=torch.float64)
        q0 = torch.as_tensor(np.asarray(q_now, dtype=np.float64))
        with torch.no_grad():
            res = self._solve(target, q0)
        self.last_result = res
        pos_err, rot_err = float(res.pos_err), float(res.rot_err)
        q = res.q.detach().cpu().numpy().astype(np.float64).reshape(-1)
        if not (bool(res.converged) or (pos_err <= self.pos_tol and rot_err <= self.rot_tol)) \
                or not np.all(np.isfinite(q)):
            raise RejectedMessage(
                f"goal {np.round(goal.position, 4).tolist()} m is outside the workspace within the joint limits: "
                f"best IK solution misses it by {pos_err * 1000:.1f} mm / {rot_err:.3f} rad"
            )
        self._target = q

    def step(self, q_now: np.ndarray) -> np.ndarray | None:
        t, self._target = self._target, None  # one target per goal; the MCU tracks it
        return t

    def cancel(self) -> None:
        self._target = None


class PolicyGoalHandler:
    """Reach goals in closed loop with a policy called every control tick.

    The goal is checked by the bridge (finite, within reach); the policy's output is checked by
    the bridge's control loop (finite, clamped) before it is sent.
    """

    name = "policy"

    def __init__(self, policy: PolicyFn) -> None:
        self.policy = policy
        self._goal: np.ndarray | None = None

    def set_goal(self, goal: CartesianGoal, q_now: np.ndarray) -> None:
        if goal.rotation is not None:
            raise RejectedMessage("the policy goal mode takes position goals (PointStamped); use --goal-mode ik for poses")
        reset = getattr(self.policy, "reset", None)
        if reset is not None:
            reset(np.asarray(q_now, dtype=np.float64))
        self._goal = goal.position.copy()

    def step(self, q_now: np.ndarray) -> np.ndarray | None:
        if self._goal is None:
            return None
        return np.asarray(self.policy(np.asarray(q_now, dtype=np.float64), self._goal), dtype=np.float64).reshape(-1)

    def cancel(self) -> None:
        self._goal = None


class RuntimePolicy:
    """An exported policy (``dhlearn.policy.PolicyRuntime``) as a :data:`PolicyFn`.

    The exported graph also takes the targets currently commanded; this wrapper keeps them:
    :meth:`reset` (called on every new goal) starts from the measured joints, and each call feeds
    back the previous output.
    """

    def __init__(self, runtime) -> None:  # type: ignore[no-untyped-def]
        self.runtime = runtime
        self._q_target: np.ndarray | None = None

    def reset(self, q_now: np.ndarray) -> None:
        self._q_target = np.asarray(q_now, dtype=np.float64).copy()

    def __call__(self, q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        if self._q_target is None:
            self.reset(q)
        out = self.runtime.step(q, self._q_target, goal).q_target_next
        self._q_target = np.asarray(out, dtype=np.float64)
        return self._q_target


def load_policy(spec: str, config=None) -> PolicyFn:  # type: ignore[no-untyped-def]
    """Load a policy for :class:`PolicyGoalHandler`.

    Args:
        spec: ``module:factory`` (a Python callable; ``factory()`` returns a :data:`PolicyFn`,
            or is one if it takes two arguments), or an exported ``policy.onnx`` (with its
            ``policy.json``), run by ``dhlearn.policy.PolicyRuntime``.
        config: the bridge's :class:`~dhlearn.config.RobotConfig`; an exported policy must have
            been trained on the same joints and limits (``limits_hash``).
    Raises:
        RuntimeError / ValueError: the policy cannot be loaded or belongs to another robot.
    """
    if ":" in spec and not spec.endswith((".onnx", ".json")):
        mod_name, _, attr = spec.partition(":")
        obj = getattr(importlib.import_module(mod_name), attr)
        try:
            n_params = len(inspect.signature(obj).parameters)
        except (TypeError, ValueError):
            n_params = 2
        return obj if n_params == 2 else obj()
    rt = PolicyRuntime(spec)
    if rt.goal_input_names:  # RuntimePolicy feeds (q, q_target, goal) only
        raise ValueError(f"policy {spec!r} takes goal-time inputs {rt.goal_input_names} (the goal's LM IK answer); "
                         "the bridge does not solve them: deploy it with dhlearn deploy (host mode)")
    if config is not None:
        meta = rt.meta
        if meta.n_joints != config.n_joints or meta.limits_hash() != config.limits_hash():
            raise ValueError(
                f"policy {spec!r} was exported for robot {meta.name!r} ({meta.n_joints} joints, limits hash "
                f"0x{meta.limits_hash():08x}), the bridge drives {config.name!r} ({config.n_joints} joints, "
                f"0x{config.limits_hash():08x})"
            )
    return RuntimePolicy(rt)
