# Ablation of the shipped recipe (reach_ppo.yaml) without the behaviour-cloning warm start: PPO
# from a random policy, same observation (IK feature on), same budget. Measured here: 99.3 % and
# 98.1 % within 5 mm on the held-out goals (seed 0, two kernel versions); the failures are goals
# behind the arm (benchmarks/results/reach_training.md). `dhlearn train` this file to reproduce.
name: reach_ppo_no_warmstart
algo: ppo
seed: 0
total_timesteps: 10000000
max_wall_s: 570            # hard stop under 10 minutes of training wall time
torch_threads: 1           # the env and the small MLP are faster on one thread of a shared 2-core box
learning_rate: 3.0e-4
lr_schedule: linear
env:
  robot: paper6r
  num_envs: 256
  start: home
  action_scale: 1.0
  success_threshold: 0.005
  terminate_on_success: false
  hard_goal_fraction: 0.3
  ik_feature: true           # false as well gives round 1's recipe (98.8%)
  reward: {distance: 10.0, precision: 0.2, precision_eps: 0.001, success: 1.0, action: 0.01}
policy:
  net_arch: [64, 64]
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
  curve_goals: 200
  curve_every_s: 20
