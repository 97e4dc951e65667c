"""Small SB3 reach "runs" for the export and deploy tests (written to tmp_path).

- :func:`make_trained_run`: PPO trained for a few hundred steps (weights that are not special).
- :func:`make_resolved_rate_run`: an SB3 PPO model whose deterministic action is set by hand to
  the observation's damped least-squares slice (``dls``), i.e. a resolved-rate controller in an
  SB3 policy. It reaches goals, saturates its actions far from them, and goes through exactly
  the same export and deploy path as a trained policy.

And the references for a deployed run (``dhlearn deploy --json``), which do not depend on when the
host's samples happened to land in real time (a sample 1 ms late finds a saturated joint two
servo ticks further, so a wall-clock-aligned env rollout is not a reference):

- :func:`replay_mcu`: the MCU's motion given the targets it accepted and when (its own clock),
  replayed tick by tick through :func:`dhlearn.actuator.track_targets`;
- :func:`env_targets`: the env's policy step (``predict`` on the env's own observation) from each
  state the deploy loop measured: the targets the env would have sent.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from dhlearn.actuator import clamp_targets, track_targets


__all__ = ["make_trained_run", "make_resolved_rate_run", "replay_mcu", "env_targets", "SHIPPED_RUNS", "EXPORT_CHECK_STATES",
           "LM_IK_EXPORT_CHECK_STATES"]

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_RUNS = ROOT / "runs"
# states of the export's own ONNX-vs-torch check in the session's shared exports (tests/conftest.py
# shipped_exports); an lm_ik run's states each need its batched LM solve (seconds at 100 on a
# loaded host), so those take fewer: still 4 rows with an answer marked not converged
EXPORT_CHECK_STATES = 100
LM_IK_EXPORT_CHECK_STATES = 32


def _config(run: Path, algo: str, net_arch: list[int], activation: str = "tanh") -> None:
    arch = ", ".join(str(h) for h in net_arch)
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.yaml").write_text(
        f"name: {run.name}\nalgo: {algo}\nseed: 0\ntotal_timesteps: 256\nenv: {{num_envs: 4}}\n"
        f"policy: {{net_arch: [{arch}], activation: {activation}}}\n"
    )


def make_trained_run(run: Path, algo: str = "ppo", steps: int = 256) -> Path:
    """A few hundred SB3 training steps on the batched env; writes config.yaml and model.zip."""
    from stable_baselines3 import PPO, SAC

    from dhlearn.reach.vec_env import ReachVecEnv

    _config(run, algo, [64, 64])
    venv = ReachVecEnv(4, seed=0)
    if algo == "ppo":
        model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, seed=0, device="cpu",
                    policy_kwargs=dict(net_arch=[64, 64], activation_fn=torch.nn.Tanh, log_std_init=-1.5))
    else:
        model = SAC("MlpPolicy", venv, learning_starts=32, batch_size=32, train_freq=4, seed=0, device="cpu",
                    policy_kwargs=dict(net_arch=[64, 64]))
    model.learn(steps)
    model.save(run / "model.zip")
    return run


def make_resolved_rate_run(run: Path, gain: float = 1.0) -> Path:
    """PPO whose deterministic action is ``gain * obs[dls]`` (see the module doc).

    One ReLU layer of 2 n units holds ``relu(x)`` and ``relu(-x)`` of the dls slice, and the
    action layer takes their difference: ``x`` exactly, in float32 too.
    """
    from stable_baselines3 import PPO

    from dhlearn.reach.vec_env import ReachVecEnv

    venv = ReachVecEnv(1, seed=0)
    n = venv.task.n
    _config(run, "ppo", [2 * n], "relu")
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=8, seed=0, device="cpu",
                policy_kwargs=dict(net_arch=[2 * n], activation_fn=torch.nn.ReLU))
    hidden = model.policy.mlp_extractor.policy_net[0]
    out = model.policy.action_net
    assert hidden.in_features == venv.task.obs_dim
    dls = next(p["start"] for p in venv.task.observation.layout if p["name"] == "dls")
    with torch.no_grad():
        for p in (hidden.weight, hidden.bias, out.weight, out.bias):
            p.zero_()
        for i in range(n):
            hidden.weight[i, dls + i] = 1.0
            hidden.weight[n + i, dls + i] = -1.0
            out.weight[i, i] = gain
            out.weight[i, n + i] = -gain
    model.save(run / "model.zip")
    return run


def _ticks(t_us: np.ndarray, t_ref: int, rate_hz: int) -> np.ndarray:
    """Servo tick index (since the MCU's boot) at MCU times ``t_us`` (wrapping at 2**32),
    unwrapped against ``t_ref``, the first sample: the firmware ticks at boot + k / rate."""
    t = t_ref + ((np.asarray(t_us, dtype=np.int64) - t_ref) & 0xFFFFFFFF)
    return (t * rate_hz) // 1_000_000


def replay_mcu(res: dict[str, Any], config: Any) -> np.ndarray:
    """The joint positions the MCU must have reported at each sample of a deployed run: (K + 1, n).

    Starts from the first measured state (the arm holding after ENABLE: its target is where it
    is); each accepted target (float32 on the wire, clamped into the limits as the firmware does)
    is tracked from the servo tick of its acceptance on, at the config's velocity limits.
    ``res``: the ``--json`` of ``dhlearn deploy`` (``q``, ``targets``, ``mcu_t_us``,
    ``accept_t_us``, ``mcu.servo_rate_hz``)."""
    rate = int(res["mcu"]["servo_rate_hz"])
    q_meas = np.asarray(res["q"], dtype=np.float64)
    t_s = np.asarray(res["mcu_t_us"], dtype=np.int64)
    t_a = np.asarray(res["accept_t_us"], dtype=np.int64)
    targets = np.asarray(res["targets"], dtype=np.float64).reshape(len(t_a), -1)
    assert len(t_s) == len(q_meas) == len(t_a) + 1, "a sample time per state, an acceptance time per target"
    s_tick, a_tick = _ticks(t_s, int(t_s[0]), rate), _ticks(t_a, int(t_s[0]), rate)
    assert np.all(s_tick[:-1] <= a_tick) and np.all(a_tick <= s_tick[1:]), "sample, accept, sample, ... in MCU time"
    lo, hi = np.asarray(config.lower, np.float64), np.asarray(config.upper, np.float64)
    v = np.asarray(config.velocity, dtype=np.float64)
    dt = 1.0 / rate
    q = q_meas[0].copy()
    target = q.copy()
    out = [q.copy()]
    for j in range(len(t_a)):
        q, _ = track_targets(q, target, v, float(a_tick[j] - s_tick[j]) * dt)  # the previous target
        target = clamp_targets(targets[j].astype(np.float32).astype(np.float64), lo, hi)
        q, _ = track_targets(q, target, v, float(s_tick[j + 1] - a_tick[j]) * dt)
        out.append(q.copy())
    return np.asarray(out)


def env_targets(run: Path, res: dict[str, Any], **env_kwargs: Any) -> np.ndarray:
    """The targets the env's policy step gives from each measured state of a deployed run:
    (K, n). State j is ``(q[j], targets[j - 1])`` (the env starts with ``q_target = q``, float32
    as deploy does), the observation the env's own, the action the run's deterministic
    ``predict``. ``env_kwargs`` override the run's task settings (e.g. ``actuator=None``)."""
    from dhlearn.policy.export import load_run
    from envs.reach import ReachEnv

    loaded = load_run(run)
    model = loaded["model"]
    q_meas = np.asarray(res["q"], dtype=np.float64)
    sent = np.asarray(res["targets"], dtype=np.float64).reshape(-1, q_meas.shape[1])
    goal = np.asarray(res["goal_m"], dtype=np.float64)
    env = ReachEnv(**{**loaded["task_kwargs"], "terminate_on_success": False, **env_kwargs})
    env.reset(options={"goal": goal, "q": q_meas[0]})
    dtype = env.task.dtype
    prev = q_meas[0].astype(np.float32).astype(np.float64)
    out = []
    for j in range(len(sent)):
        env._q = torch.as_tensor(q_meas[j], dtype=dtype).reshape(1, -1)
        env._q_target = torch.as_tensor(prev, dtype=dtype).reshape(1, -1)
        env._act = env.task.actuator_state(env._q, env._q_target)
        obs = env.task.observe(env._q, env._q_target, env._goal)[0].numpy().astype(np.float32)
        env.step(model.predict(obs, deterministic=True)[0])
        out.append(env._q_target[0].double().numpy())
        prev = sent[j]
    return np.asarray(out)
