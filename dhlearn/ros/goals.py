"""Goal handlers: how the bridge turns a Cartesian goal into joint targets. Pluggable.

A handler has two calls:

- ``set_goal(goal, q_now)`` runs in the ROS subscriber's thread (so a slow solve never delays
  the control loop or the MCU watchdog); it raises :class:`RejectedMessage` to refuse the goal;
- ``step(q_now) -> q_target | None`` runs in the control loop every tick while the goal is
  active; ``None`` means "no new target" (hold the last one).

:class:`IkGoalHandler` (the default) solves IK once and streams that joint target (the MCU's
velocity-limited tracking moves the arm there). :class:`PolicyGoalHandler` calls a policy every
tick (closed loop), for exported RL policies; :func:`load_policy` is the hook that loads one.

Goal-time inputs. An exported policy may take inputs fixed when its goal is set (an ``lm_ik``
policy's ``q_ik``, the goal's LM IK answer; :mod:`dhlearn.policy.goal_inputs`). :class:`RuntimePolicy`
solves them once per accepted goal in ``set_goal`` (the subscriber's thread, before any motion
toward the goal), from the measured joints, and feeds them on every step; a goal whose IK does not
converge is refused like any bad goal.

Both handlers number goals as they arrive (:class:`ArrivalOrder`): when two goals are solved at
once (two subscribers' threads), an answer is installed only if no later goal has been installed
(or motion stopped) meanwhile, and always together with the goal it was solved for; the result
is that of handling the goals one at a time in arrival order. A solve still running when motion
is stopped belongs to the stopped motion: its answer is dropped.
"""

from __future__ import annotations

import contextlib
import importlib
import inspect
import threading
from typing import Any, Callable, Iterator, Protocol

import numpy as np

from dhlearn.policy import PolicyRuntime
from dhlearn.policy.goal_inputs import ik_valid
from dhlearn.policy.metadata import PolicyError
from dhlearn.ros.validate import CartesianGoal, RejectedMessage

__all__ = ["GoalHandler", "ArrivalOrder", "IkGoalHandler", "PolicyGoalHandler", "RuntimePolicy", "PolicyEpisode", "PolicyFn",
           "load_policy", "IK_GOAL_TOL"]

IK_GOAL_TOL = 1e-4  # m: an IK solution farther than this from the goal position is refused
IK_ROT_TOL = 1e-3  # rad: same for the orientation of pose goals

#: A policy: ``(q (n,) rad, goal position (3,) m) -> joint targets (n,) rad``.
PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class GoalHandler(Protocol):
    name: str

    def set_goal(self, goal: CartesianGoal, q_now: np.ndarray) -> None: ...

    def step(self, q_now: np.ndarray) -> np.ndarray | None: ...

    def cancel(self) -> None: ...


class ArrivalOrder:
    """Goals numbered as they arrive, for a handler whose ``set_goal`` may run in several threads.

    ``number = order.arrive()`` when ``set_goal`` is entered; the answer is then installed inside
    ``with order.install(number, position):``, which refuses it (:class:`RejectedMessage`) if a
    later goal was installed, or motion stopped (:meth:`cancel`), since it arrived. The handler's
    ``step`` and ``cancel`` take :attr:`lock` too, so an install is never half seen.
    """

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self._arrived = 0  # goals numbered as set_goal is entered
        self._installed = 0  # the newest number installed, or cancelled (stale answers are dropped)

    def arrive(self) -> int:
        with self.lock:
            self._arrived += 1
            return self._arrived

    @contextlib.contextmanager
    def install(self, number: int, position: np.ndarray) -> Iterator[None]:
        with self.lock:
            if number <= self._installed:
                raise RejectedMessage(f"goal {np.round(position, 4).tolist()} m was superseded while it was being "
                                      "prepared (a later goal was accepted, or motion was stopped); dropped")
            self._installed = number
            yield

    def cancel(self) -> None:
        """Every goal that has arrived is done with: a solve still running belongs to a stopped
        motion. Call with :attr:`lock` held."""
        self._installed = self._arrived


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
        self._order = ArrivalOrder()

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
        number = self._order.arrive()
        q0 = torch.as_tensor(np.asarray(q_now, dtype=np.float64))
        with torch.no_grad():
            res = self._solve(target, q0)  # outside the lock: a slow solve never blocks the loop's step
        pos_err, rot_err = float(res.pos_err), float(res.rot_err)
        q = res.q.detach().cpu().numpy().astype(np.float64).reshape(-1)
        if not (bool(res.converged) or (pos_err <= self.pos_tol and rot_err <= self.rot_tol)) \
                or not np.all(np.isfinite(q)):
            raise RejectedMessage(
                f"goal {np.round(goal.position, 4).tolist()} m is outside the workspace within the joint limits: "
                f"best IK solution misses it by {pos_err * 1000:.1f} mm / {rot_err:.3f} rad"
            )
        with self._order.install(number, goal.position):
            self.last_result = res
            self._target = q

    def step(self, q_now: np.ndarray) -> np.ndarray | None:
        with self._order.lock:
            t, self._target = self._target, None  # one target per goal; the MCU tracks it
        return t

    def cancel(self) -> None:
        with self._order.lock:
            self._order.cancel()
            self._target = None


class PolicyGoalHandler:
    """Reach goals in closed loop with a policy called every control tick.

    The goal is checked by the bridge (finite, within reach); the policy's output is checked by
    the bridge's control loop (finite, clamped) before it is sent. A policy with a ``start(goal,
    q_now) -> PolicyEpisode`` method (:class:`RuntimePolicy`) does its per-goal work there, in
    :meth:`set_goal`; a plain :data:`PolicyFn` is called with the goal (and its ``reset(q_now)``,
    if any, when the goal is installed).
    """

    name = "policy"

    def __init__(self, policy: PolicyFn | RuntimePolicy) -> None:
        self.policy = policy
        self._order = ArrivalOrder()
        self._episode: Callable[[np.ndarray], np.ndarray] | None = None

    @property
    def episode(self) -> Callable[[np.ndarray], np.ndarray] | None:
        """What :meth:`step` calls for the active goal (a :class:`PolicyEpisode` for a runtime
        policy), None when there is none."""
        return self._episode

    def set_goal(self, goal: CartesianGoal, q_now: np.ndarray) -> None:
        if goal.rotation is not None:
            raise RejectedMessage("the policy goal mode takes position goals (PointStamped); use --goal-mode ik for poses")
        number = self._order.arrive()
        position, q0 = goal.position.copy(), np.asarray(q_now, dtype=np.float64).copy()
        policy = self.policy
        start = getattr(policy, "start", None)
        episode: Callable[[np.ndarray], np.ndarray]
        if start is not None:
            episode = start(position, q0)  # the goal-time solve, outside the lock; RejectedMessage refuses
        else:
            def episode(q: np.ndarray) -> np.ndarray:
                return policy(q, position)
        with self._order.install(number, position):
            reset = getattr(policy, "reset", None) if start is None else None
            if reset is not None:
                reset(q0)
            self._episode = episode

    def step(self, q_now: np.ndarray) -> np.ndarray | None:
        episode = self._episode  # one read: the goal and its answers are installed together
        if episode is None:
            return None
        return np.asarray(episode(np.asarray(q_now, dtype=np.float64)), dtype=np.float64).reshape(-1)

    def cancel(self) -> None:
        with self._order.lock:
            self._order.cancel()
            self._episode = None


class PolicyEpisode:
    """One goal of a :class:`RuntimePolicy`: the goal, its goal-time inputs and the targets
    commanded so far, together. Called with the measured joints (n,) rad -> targets (n,) rad.

    Attributes:
        goal: (3,) m. goal_inputs: ``{name: (width,)}`` solved for that goal from ``q_start``.
    """

    def __init__(self, runtime: Any, goal: np.ndarray, goal_inputs: dict[str, np.ndarray], q_start: np.ndarray) -> None:
        self.runtime, self.goal, self.goal_inputs = runtime, goal, goal_inputs
        self.q_start = q_start
        self._q_target = q_start.copy()  # the exported graph takes the targets commanded: at start, the joints

    def __call__(self, q: np.ndarray) -> np.ndarray:
        out = self.runtime.step(q, self._q_target, self.goal, **self.goal_inputs).q_target_next
        self._q_target = np.asarray(out, dtype=np.float64)
        return self._q_target


class RuntimePolicy:
    """An exported policy (``dhlearn.policy.PolicyRuntime``) for :class:`PolicyGoalHandler`.

    :meth:`start` (once per goal, in the subscriber's thread) solves the goal-time inputs from
    the measured joints (``PolicyRuntime.goal_inputs``: the LM IK answer of an ``lm_ik`` policy,
    nothing for others) and returns the goal's :class:`PolicyEpisode`; a goal whose IK does not
    converge is refused. What the solve needs (torch, the arm) is loaded here, at start-up, so
    the first goal costs only the solve.
    """

    def __init__(self, runtime) -> None:  # type: ignore[no-untyped-def]
        self.runtime = runtime
        runtime.prepare_goal_inputs()

    def start(self, goal: np.ndarray, q_now: np.ndarray) -> PolicyEpisode:
        goal = np.asarray(goal, dtype=np.float64).reshape(3).copy()
        q0 = np.asarray(q_now, dtype=np.float64).reshape(-1).copy()
        try:
            fixed = self.runtime.goal_inputs(goal, q0)
        except PolicyError as e:
            raise RejectedMessage(f"goal {np.round(goal, 4).tolist()} m: {e}") from None
        valid = ik_valid(self.runtime.meta, fixed)
        if valid is not None and not bool(valid):
            gi = self.runtime.meta.goal_ik
            raise RejectedMessage(
                f"goal {np.round(goal, 4).tolist()} m has no in-limit IK answer: LM ({gi.seeds} warm starts from the "
                f"measured joints, {gi.reseeds} re-seeds, tolerance {gi.tol_m:g} m) did not converge, and the policy "
                "needs that answer (policy.json goal_ik): is it reachable?")
        return PolicyEpisode(self.runtime, goal, {k: np.asarray(v, dtype=np.float64) for k, v in fixed.items()}, q0)


def load_policy(spec: str, config=None) -> PolicyFn | RuntimePolicy:  # type: ignore[no-untyped-def]
    """Load a policy for :class:`PolicyGoalHandler`.

    Args:
        spec: ``module:factory`` (a Python callable; ``factory()`` returns a :data:`PolicyFn`,
            or is one if it takes two arguments), or an exported ``policy.onnx`` (with its
            ``policy.json``), run by ``dhlearn.policy.PolicyRuntime`` as a :class:`RuntimePolicy`
            (goal-time inputs, such as an ``lm_ik`` policy's ``q_ik``, solved once per goal).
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
    if rt.meta.goal_pose is not None:  # the policy goal mode takes PointStamped: no orientation to feed
        raise ValueError(f"policy {spec!r} is a pose-reach policy (its graph takes the goal orientation "
                         f"{rt.meta.goal_pose.input!r}); the bridge's policy goal mode takes position goals only: "
                         "use `dhlearn deploy --goal X Y Z --rpy R P Y`, or --goal-mode ik for poses")
    if config is not None:
        meta = rt.meta
        if meta.n_joints != config.n_joints or meta.limits_hash() != config.limits_hash():
            raise ValueError(
                f"policy {spec!r} was exported for robot {meta.name!r} ({meta.n_joints} joints, limits hash "
                f"0x{meta.limits_hash():08x}), the bridge drives {config.name!r} ({config.n_joints} joints, "
                f"0x{config.limits_hash():08x})"
            )
    return RuntimePolicy(rt)
