# A tiny smoke recipe for CI: a few seconds, checks the pipeline end to end, learns nothing useful.
name: smoke
algo: ppo
seed: 1
total_timesteps: 1024
torch_threads: 1
learning_rate: 3.0e-4
lr_schedule: linear
env:
  num_envs: 16
policy:
  net_arch: [16, 16]
pretrain:          # a few teacher steps: exercises the behaviour-cloning warm start
  teacher: ik
  steps: 8
  epochs: 1
algo_kwargs:
  n_steps: 32
  batch_size: 256
  n_epochs: 1
eval:
  goals: 64
  curve_goals: 16
  curve_every_s: 1
