"""The stateful actuator model (dhlearn.actuator.ActuatorModel / actuator_step).

References: :func:`track_targets` itself (the ideal case, bit for bit), a scalar float64 loop
written from the module docstring's formulas, and exact shift/noise identities.
"""

from __future__ import annotations

import math

import pytest
import torch

from dhlearn.actuator import IDEAL, ActuatorModel, actuator_step, track_targets

V_MAX = torch.tensor([1.5, 1.5, 1.5, 2.0, 2.0, 2.5], dtype=torch.float64)
DT = 0.05
REF_TOL = 1e-12  # rad: float64 tensor step vs the scalar float64 reference loop


def _targets(T: int, B: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    # random walks of targets that often lead the joints by more than one velocity step
    steps = (torch.rand((T, B, 6), generator=g, dtype=torch.float64) * 2 - 1) * V_MAX * DT * 3
    return steps.cumsum(0)


def _rollout(model, targets, v_max=V_MAX, **kw):
    state = model.init_state(torch.zeros_like(targets[0]))
    qs = []
    for t in range(targets.shape[0]):
        state, q_meas = actuator_step(model, state, targets[t], v_max, DT, **kw)
        qs.append(q_meas)
    return torch.stack(qs)


def test_ideal_model_is_track_targets_bit_for_bit():
    targets = _targets(40, 64)
    for dtype in (torch.float32, torch.float64):
        tg = targets.to(dtype)
        v = V_MAX.to(dtype)
        got = _rollout(IDEAL, tg, v)
        q = torch.zeros_like(tg[0])
        ref = []
        for t in range(tg.shape[0]):
            q, _ = track_targets(q, tg[t], v, DT)
            ref.append(q)
        assert torch.equal(got, torch.stack(ref))
    assert IDEAL.is_ideal and IDEAL.describe() == "ideal"


@pytest.mark.parametrize("k", [1, 3])
def test_delay_of_k_periods_shifts_the_trajectory_exactly(k):
    targets = _targets(30, 16, seed=1)
    ideal = _rollout(IDEAL, targets)
    delayed = _rollout(ActuatorModel(delay_steps=k), targets)
    assert torch.equal(delayed[:k], torch.zeros_like(delayed[:k]))  # still tracking the initial target
    assert torch.equal(delayed[k:], ideal[:-k])


def _scalar_reference(targets, v_max, dt, tau, acc):
    """The docstring's step for one joint in Python floats."""
    q = v = 0.0
    out = []
    for u in targets:
        e = u - q
        v_cmd = min(max(e / dt, -v_max), v_max)
        if acc is not None:
            a_dt = acc * dt
            m = math.floor(math.sqrt(0.25 + 2 * abs(e) / (acc * dt * dt)) - 0.5)
            vb = a_dt * m + max(abs(e) - acc * dt * dt * m * (m + 1) / 2, 0.0) / ((m + 1) * dt)
            v_cmd = min(max(v_cmd, -vb), vb)
        vn = v_cmd
        if tau > 0:
            vn = v + (1 - math.exp(-dt / tau)) * (vn - v)
        if acc is not None:
            vn = v + min(max(vn - v, -acc * dt), acc * dt)
        v = vn
        q = q + v * dt
        out.append(q)
    return out


@pytest.mark.parametrize("tau, acc", [(0.05, None), (0.0, 8.0), (0.03, 12.0)])
def test_lag_and_acceleration_limit_match_a_scalar_reference(tau, acc):
    targets = _targets(40, 8, seed=2)
    got = _rollout(ActuatorModel(lag_tau=tau, accel_limit=acc), targets)
    for b in range(3):
        for j in (0, 5):
            ref = _scalar_reference(targets[:, b, j].tolist(), float(V_MAX[j]), DT, tau, acc)
            assert max(abs(x - y) for x, y in zip(got[:, b, j].tolist(), ref)) < REF_TOL


def test_acceleration_limited_step_response_stops_on_target_without_overshoot():
    a = 6.0
    target = torch.full((1, 6), 1.0, dtype=torch.float64)
    model = ActuatorModel(accel_limit=a)
    state = model.init_state(torch.zeros(1, 6, dtype=torch.float64))
    qs, vs = [], [state.v]
    for _ in range(80):
        state, _ = actuator_step(model, state, target, V_MAX, DT)
        qs.append(state.q)
        vs.append(state.v)
    q, v = torch.cat(qs), torch.cat(vs)
    assert (q <= 1.0 + 1e-12).all()  # never past the target
    assert ((v[1:] - v[:-1]).abs() <= a * DT + 1e-12).all()
    assert (v.abs() <= V_MAX + 1e-12).all()
    assert (q[-1] - 1.0).abs().max() < 1e-6
    # slower than the ideal model at first (it has to accelerate)
    assert (q[0] < (V_MAX * DT)).all()


def test_noise_is_on_the_measurement_only():
    targets = _targets(10, 4, seed=3)
    g = torch.Generator().manual_seed(0)
    noise = torch.randn((10, 4, 6), generator=g, dtype=torch.float64)
    model = ActuatorModel(noise_std=math.radians(0.1))
    state = model.init_state(torch.zeros(4, 6, dtype=torch.float64))
    ideal = IDEAL.init_state(torch.zeros(4, 6, dtype=torch.float64))
    for t in range(10):
        state, meas = actuator_step(model, state, targets[t], V_MAX, DT, noise=noise[t])
        ideal, _ = actuator_step(IDEAL, ideal, targets[t], V_MAX, DT)
        assert torch.equal(state.q, ideal.q)  # the joints do not feel the sensor noise
        assert torch.equal(meas, state.q + model.noise_std * noise[t])
    with pytest.raises(ValueError, match="noise"):
        actuator_step(model, state, targets[0], V_MAX, DT)


def test_per_arm_options_equal_one_model_per_arm():
    targets = _targets(25, 3, seed=4)
    taus = [0.0, 0.02, 0.08]
    delays = [0, 2, 1]
    model = ActuatorModel(delay_steps=max(delays), lag_tau=0.01)  # lag on: per-arm tau overrides it
    batched = _rollout(model, targets, lag_tau=torch.tensor(taus, dtype=torch.float64).unsqueeze(-1),
                       delay_steps=torch.tensor(delays))
    for b, (tau, k) in enumerate(zip(taus, delays)):
        one = _rollout(ActuatorModel(delay_steps=k, lag_tau=tau), targets[:, b:b + 1])
        assert (batched[:, b] - one[:, 0]).abs().max() < REF_TOL


@pytest.mark.parametrize("kw, name", [({"delay_steps": -1}, "delay_steps"), ({"delay_steps": 1.5}, "delay_steps"),
                                      ({"lag_tau": -0.1}, "lag_tau"), ({"accel_limit": 0.0}, "accel_limit"),
                                      ({"noise_std": float("nan")}, "noise_std")])
def test_bad_options_name_the_field(kw, name):
    with pytest.raises(ValueError, match=name):
        ActuatorModel(**kw)


def test_gradients_flow_through_the_model_and_a_custom_clip_keeps_the_forward_pass():
    from dhlearn.learn.surrogate import st_clamp

    targets = _targets(12, 5, seed=5).requires_grad_(True)
    model = ActuatorModel(delay_steps=1, lag_tau=0.03, accel_limit=10.0)
    real = _rollout(model, targets)
    sur = _rollout(model, targets, clip=st_clamp)
    assert torch.equal(real, sur)
    g, = torch.autograd.grad(sur[-1].sum(), targets)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
