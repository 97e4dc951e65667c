# configs/train/reach_ppo_random.yaml with the overrides of benchmarks/bench_apg_vs_ppo.py: {"name": "reach_ppo_random", "max_wall_s": 600.0, "eval": {"curve_every_s": 20.0, "curve_goals": 1000, "goals": 1000}, "env": {}}
name: reach_ppo_random
algo: ppo
seed: 0
total_timesteps: 100000000
max_wall_s: 600.0
torch_threads: 1
learning_rate: 0.0003
lr_schedule: linear
env:
  robot: paper6r
  num_envs: 256
  start: random
  action_scale: 1.0
  success_threshold: 0.005
  terminate_on_success: false
  hard_goal_fraction: 0.3
  ik_feature: false
  lm_ik: true
  actuator:
    delay_steps: 1
    noise_std_deg: 0.1
  reward:
    distance: 10.0
    precision: 0.2
    precision_eps: 0.001
    success: 1.0
    action: 0.01
policy:
  net_arch:
  - 64
  - 64
  activation: tanh
  log_std_init: -1.5
algo_kwargs:
  n_steps: 32
  batch_size: 2048
  n_epochs: 5
  gamma: 0.98
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.0
eval:
  goals: 1000
  curve_goals: 1000
  curve_every_s: 20.0
