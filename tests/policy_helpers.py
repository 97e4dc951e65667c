"""Small SB3 reach "runs" for the export and deploy tests (written to tmp_path).

- :func:`make_trained_run`: PPO trained for a few hundred steps (weights that are not special).
- :func:`make_resolved_rate_run`: an SB3 PPO model whose deterministic action is set by hand to
  the observation's damped least-squares slice (``dls``), i.e. a resolved-rate controller in an
  SB3 policy. It reaches goals, saturates its actions far from them, and goes through exactly
  the same export and deploy path as a trained policy.
"""

from __future__ import annotations

from pathlib import Path

import torch


__all__ = ["make_trained_run", "make_resolved_rate_run", "SHIPPED_RUNS"]

ROOT = Path(__file__).resolve().parent.parent
SHIPPED_RUNS = ROOT / "runs"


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
