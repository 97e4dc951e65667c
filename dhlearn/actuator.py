"""The joint actuator model, shared by the reach env and the simulated microcontroller.

Two layers:

- :func:`track_targets` (the default, unchanged): each joint tracks its position target at its
  velocity limit; per control period ``dt`` a joint moves ``clip(q_target - q, -v_max dt, v_max dt)``.
  Because the step is a clipped move toward a fixed target, k sub-steps of ``dt / k`` land exactly
  where one step of ``dt`` does; so the firmware may tick faster than the host's control rate and
  still agree with the env. Works unchanged on NumPy arrays and torch tensors.
- :class:`ActuatorModel` (torch): a motor with state. Options: a transport delay of ``delay_steps``
  control periods on the target, a first-order lag (time constant ``lag_tau``) of the joint
  velocity toward the commanded one, an acceleration limit ``accel_limit`` (with the discrete-time
  braking profile, so the joint stops on its target instead of overshooting it) and Gaussian
  joint-angle measurement noise ``noise_std``. :func:`actuator_step` is the pure batched step over
  an explicit :class:`ActuatorState`; with every option off it *is* :func:`track_targets`
  (bit for bit: it calls it).

One step of :func:`actuator_step` (period ``dt``; B arms, n joints; every option may be a float
or a (B, 1) tensor, for domain randomization; ``delay_steps`` an int or a (B,) int tensor)::

    queue <- [q_target, queue[:-1]]             # queue[:, 0] is the newest command
    u     <- queue[:, delay]                      # the target the motor sees
    e     <- u - q
    ideal (no lag, no acceleration limit):  q <- q + clip(e, -v_max dt, v_max dt)   (track_targets)
    else: v_cmd = clip(e / dt, -v_max, v_max), and with an acceleration limit a also
              |v_cmd| <= a dt m + (|e| - D_m) / ((m + 1) dt),  m = floor(sqrt(1/4 + 2 |e| / (a dt^2)) - 1/2),
              D_m = a dt^2 m (m + 1) / 2                       (it can still stop exactly on the target)
          v <- v + (1 - exp(-dt / lag_tau)) (v_cmd - v)                (lag_tau > 0)
          v <- v_prev + clip(v - v_prev, -a dt, a dt)                  (acceleration limit)
          q <- q + v dt
    q_measured = q + noise_std * N(0, 1)

The clips take an optional ``clip`` function (default ``torch.clamp``), so a trainer that
differentiates through the rollout can pass a straight-through clamp whose forward pass is the
same op (:func:`dhlearn.learn.surrogate.st_clamp`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, NamedTuple, TypeVar

if TYPE_CHECKING:  # pragma: no cover
    from torch import Tensor

__all__ = ["track_targets", "clamp_targets", "ActuatorModel", "ActuatorState", "actuator_step", "IDEAL"]

A = TypeVar("A")


def track_targets(q: A, q_target: A, v_max: A, dt: float) -> tuple[A, A]:
    """Advance joints toward their targets at bounded speed.

    Args:
        q: (..., n) joint positions (rad).
        q_target: (..., n) joint position targets (rad), already inside the limits.
        v_max: (n,) velocity limits (rad/s), > 0.
        dt: time step (s), >= 0.

    Returns:
        ``(q_next, qd)``: (..., n) new positions (rad) and the mean velocity over the step
        (rad/s; zero when ``dt == 0``).
    """
    step = v_max * dt
    delta = (q_target - q).clip(-step, step)  # type: ignore[operator, union-attr]
    q_next = q + delta  # type: ignore[operator]
    qd = delta / dt if dt > 0 else delta * 0.0  # type: ignore[operator]
    return q_next, qd


def clamp_targets(q_target: A, lower: A, upper: A) -> A:
    """Clip joint targets into ``[lower, upper]``: (..., n) -> (..., n)."""
    return q_target.clip(lower, upper)  # type: ignore[union-attr]


Option = Any  # float, or a (B, 1) tensor (one value per arm)


@dataclass(frozen=True)
class ActuatorModel:
    """Options of the stateful motor model (see the module docstring). All off: :func:`track_targets`.

    Attributes:
        delay_steps: transport delay of the target, in control periods (int >= 0).
        lag_tau: first-order lag time constant of the joint velocity (s, >= 0; 0: none).
        accel_limit: acceleration limit (rad/s^2, > 0), or None for none.
        noise_std: standard deviation of the joint-angle measurement noise (rad, >= 0).
    """

    delay_steps: int = 0
    lag_tau: float = 0.0
    accel_limit: float | None = None
    noise_std: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.delay_steps, int) or isinstance(self.delay_steps, bool) or self.delay_steps < 0:
            raise ValueError(f"delay_steps must be an int >= 0, got {self.delay_steps!r}")
        for name in ("lag_tau", "noise_std"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.accel_limit is not None and not (math.isfinite(self.accel_limit) and self.accel_limit > 0):
            raise ValueError(f"accel_limit must be > 0 rad/s^2 or None, got {self.accel_limit!r}")

    @property
    def is_ideal(self) -> bool:
        """True when the model is :func:`track_targets` (no delay, lag, acceleration limit or noise)."""
        return self.delay_steps == 0 and self.lag_tau == 0 and self.accel_limit is None and self.noise_std == 0

    def describe(self) -> str:
        """One line for logs and result tables, e.g. ``delay 1 period, noise 0.1 deg``."""
        if self.is_ideal:
            return "ideal"
        parts = []
        if self.delay_steps:
            parts.append(f"delay {self.delay_steps} period{'s' if self.delay_steps > 1 else ''}")
        if self.lag_tau:
            parts.append(f"lag {self.lag_tau * 1e3:g} ms")
        if self.accel_limit is not None:
            parts.append(f"accel {self.accel_limit:g} rad/s^2")
        if self.noise_std:
            parts.append(f"noise {math.degrees(self.noise_std):.3g} deg")
        return ", ".join(parts)

    def init_state(self, q: "Tensor", q_target: "Tensor | None" = None) -> "ActuatorState":
        """The state of joints at rest at ``q`` (B, n) with the queue full of ``q_target`` (default q)."""
        import torch

        qt = q if q_target is None else q_target
        queue = qt.unsqueeze(1).expand(q.shape[0], self.delay_steps + 1, q.shape[1]).clone()
        return ActuatorState(q.clone(), torch.zeros_like(q), queue)


IDEAL = ActuatorModel()


class ActuatorState(NamedTuple):
    """State of B actuated arms.

    q: (B, n) true joint positions (rad); v: (B, n) joint velocities (rad/s);
    queue: (B, K + 1, n) the last K + 1 targets sent, newest first (K the largest delay).
    """

    q: "Tensor"
    v: "Tensor"
    queue: "Tensor"


def _clamp(x: "Tensor", lo: Any, hi: Any) -> "Tensor":
    return x.clamp(lo, hi)


def actuator_step(
    model: ActuatorModel,
    state: ActuatorState,
    q_target: "Tensor",
    v_max: "Tensor",
    dt: float,
    *,
    noise: "Tensor | None" = None,
    delay_steps: "int | Tensor | None" = None,
    lag_tau: Option = None,
    accel_limit: Option = None,
    noise_std: Option = None,
    clip: Callable[..., "Tensor"] | None = None,
) -> tuple[ActuatorState, "Tensor"]:
    """One control period of B actuated arms (pure; see the module docstring).

    Args:
        model: the options; ``delay_steps``, ``lag_tau``, ``accel_limit`` and ``noise_std`` override
            them per arm ((B,) int / (B, 1) float tensors, for domain randomization; a per-arm delay
            must not exceed the state's queue length - 1).
        state: :class:`ActuatorState` (B arms).
        q_target: (B, n) the target commanded this period (rad), inside the limits.
        v_max: (n,) velocity limits (rad/s). dt: control period (s), > 0.
        noise: (B, n) standard-normal draws for the measurement (required when the noise is on).
        clip: ``clip(x, lo, hi)`` used for every clip (default ``torch.clamp``; a straight-through
            clamp keeps the forward pass and lets gradients through).

    Returns:
        ``(new_state, q_measured (B, n))``.
    """
    import torch

    clip = clip or _clamp
    delay = model.delay_steps if delay_steps is None else delay_steps
    tau = model.lag_tau if lag_tau is None else lag_tau
    acc = model.accel_limit if accel_limit is None else accel_limit
    sigma = model.noise_std if noise_std is None else noise_std
    q, v, queue = state
    if queue.shape[1] == 1:
        queue = q_target.unsqueeze(1)
    else:
        queue = torch.cat((q_target.unsqueeze(1), queue[:, :-1]), 1)
    if isinstance(delay, int):
        if delay >= queue.shape[1]:
            raise ValueError(f"delay_steps {delay} needs a queue of {delay + 1}, the state holds {queue.shape[1]}")
        u = queue[:, delay]
    else:
        B, _, n = queue.shape
        u = queue.gather(1, delay.view(B, 1, 1).expand(B, 1, n)).squeeze(1)
    lag_on = not (isinstance(tau, (int, float)) and tau == 0)
    acc_on = acc is not None
    if not lag_on and not acc_on:
        if clip is _clamp:
            q_next, v_next = track_targets(q, u, v_max, dt)
        else:  # the same formula with the caller's clip
            step = v_max * dt
            delta = clip(u - q, -step, step)
            q_next, v_next = q + delta, delta / dt
    else:
        e = u - q
        v_cmd = clip(e / dt, -v_max, v_max)
        if acc_on:
            a_dt = acc * dt
            # the fastest speed from which the joint still stops exactly on the target at
            # deceleration a: m whole braking periods (distance D_m) plus the rest spread over m + 1
            ea = e.abs()
            m = torch.floor(torch.sqrt(0.25 + ea / (0.5 * a_dt * dt)) - 0.5)
            v_brake = a_dt * m + (ea - 0.5 * a_dt * dt * m * (m + 1)).clamp(min=0.0) / ((m + 1) * dt)
            v_cmd = clip(v_cmd, -v_brake, v_brake)
        v_next = v_cmd
        if lag_on:
            k = (1.0 - torch.exp(-dt / torch.as_tensor(tau, dtype=q.dtype).clamp(min=1e-12)))
            v_next = v + k * (v_next - v)
        if acc_on:
            v_next = v + clip(v_next - v, -a_dt, a_dt)
        q_next = q + v_next * dt
    q_meas = q_next
    sigma_on = not (isinstance(sigma, (int, float)) and sigma == 0)
    if sigma_on:
        if noise is None:
            raise ValueError("the actuator model has measurement noise: pass noise=(B, n) standard-normal draws")
        q_meas = q_next + sigma * noise
    return ActuatorState(q_next, v_next, queue), q_meas
