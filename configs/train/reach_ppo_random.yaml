# PPO on the APG recipes' task (reach_apg_lmik.yaml), for the side-by-side training-time benchmark
# (benchmarks/bench_apg_vs_ppo.py -> benchmarks/results/apg_vs_ppo.md): uniform random in-limit
# starts, goals over the whole reachable workspace, the same observation (no closed-form feature;
# the lm_ik slices: the goal's batched LM IK answer, solved at reset, any DH arm) and the same
# actuator (one period of transport delay + 0.1 deg joint noise, trained on exactly that model:
# ReachVecEnv has no per-arm randomization). The PPO settings are the shipped recipe's
# (reach_ppo.yaml) less its behaviour-cloning warm start, whose teacher is the closed form.
# Exported with a q_ik input (env.lm_ik; host-mode deploy). `dhlearn train configs/train/reach_ppo_random.yaml` writes runs/reach_ppo_random/.
name: reach_ppo_random
algo: ppo
seed: 0
total_timesteps: 100000000
max_wall_s: 600            # training wall time (curve evaluations not counted)
torch_threads: 1
learning_rate: 3.0e-4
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
  actuator: {delay_steps: 1, noise_std_deg: 0.1}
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
