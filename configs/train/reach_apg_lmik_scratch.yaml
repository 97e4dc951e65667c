# APG reach with the lm_ik feature, learned FROM A RANDOMLY INITIALISED ACTOR (no fixed controller in the init, no
# teacher): the task of reach_apg_lmik.yaml and of reach_ppo_random.yaml (paper6r, random starts, lm_ik slices,
# one period of delay + 0.1 deg noise). What makes it fast from scratch is the number of updates, not their size:
# short windows (3 periods: the shortest that still sees a delayed action land, with a margin) on few arms (32)
# give about 10x the Adam steps per second of the lm_ik recipe's 10 x 256, and a larger, constant step (3e-3;
# 1e-2 diverged). Short runs on this 2-core machine (load 6-15, 60 s each, 200 curve goals, < 5 mm):
#   window 10, 256 arms, lr 3e-3:  3.5 % at 52 s      window 5, 64 arms: 28.5 % at 20 s
#   window 3, 64 arms:            27 % at 10 s        window 3, 32 arms: 56.5 % at 10 s, 81.5 % at 60 s
# Measured against PPO (same process, and its saved curve): benchmarks/bench_apg_scratch.py -> benchmarks/results/apg_scratch.md.
name: reach_apg_lmik_scratch
algo: apg
seed: 0
torch_threads: 1
env:
  robot: paper6r
  num_envs: 32
  start: random
  ik_feature: false
  lm_ik: true             # the goal's LM IK answer (solved at reset, any DH arm) as observation slices
  actuator: {delay_steps: 1, noise_std_deg: 0.1}
randomize:                 # per arm, at every reset (as reach_apg_lmik)
  delay_steps: [0, 1]
  lag_tau: [0.0, 0.02]     # s
  noise_std_deg: [0.0, 0.15]
  dh_length_m: 0.0
  dh_angle_deg: 0.0
policy:
  net_arch: [64, 64]
  activation: relu
apg:
  window: 3                # control periods per backpropagated window (0.15 s)
  episode_steps: 100
  learning_rate: 3.0e-3
  lr_schedule: constant
  grad_clip: 1.0
  max_wall_s: 60           # a tenth of PPO's 600 s budget on the same task
  init: random             # SB3's orthogonal init; nothing of the IK-following controller
loss:
  distance: 10.0
  precision: 1.0
  precision_eps: 1.0e-5
  action: 0.01
  saturation: 1.0
eval:
  goals: 1000
  curve_goals: 1000
  curve_every_s: 2
