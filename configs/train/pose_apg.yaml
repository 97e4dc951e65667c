# APG pose reach on the paper's arm: the goal is a tool pose (position and orientation, the FK of a uniform in-limit
# configuration), the start uniform in the limits. The lm_ik feature solves the goal's full pose by batched LM
# (dhlearn.reach.goal_ik_pose, any DH arm, no closed form) once at reset; the actor starts as exactly "follow the
# lm_ik_step slice", and APG refines it through the differentiable rollout under the randomized actuator (delay,
# lag, noise) with the position and orientation losses. Success: within 5 mm and 2 deg. Figures: runs/pose_apg/eval.json.
name: pose_apg
algo: apg
seed: 0
torch_threads: 1
env:
  robot: paper6r
  num_envs: 256
  start: random
  ik_feature: false
  lm_ik: true               # the goal pose's LM IK answer (solved at reset) as observation slices
  pose: true                # pose reach: success within 5 mm and angle_threshold_deg
  angle_threshold_deg: 2.0
  actuator: {delay_steps: 1, noise_std_deg: 0.1}
randomize:                  # per arm, at every reset
  delay_steps: [0, 1]
  lag_tau: [0.0, 0.02]      # s
  noise_std_deg: [0.0, 0.15]
  dh_length_m: 0.0          # no DH randomization: the IK answer is the nominal arm's (as reach_apg_lmik)
  dh_angle_deg: 0.0
policy:
  net_arch: [64, 64]
  activation: relu          # init: lm_ik passes the IK slice through ReLU units exactly
apg:
  window: 10                # control periods per backpropagated window (0.5 s)
  episode_steps: 100
  learning_rate: 3.0e-4
  lr_schedule: linear
  grad_clip: 1.0
  max_wall_s: 180           # training wall time (the issue's budget: 10 minutes)
  init: lm_ik
loss:
  distance: 10.0
  precision: 1.0
  precision_eps: 1.0e-5     # log(1 + d / 10 um)
  action: 0.01
  saturation: 1.0
  angle: 1.0                # 1/rad: 2 deg costs about what 3.5 mm does
  angle_precision: 1.0
  angle_eps: 1.0e-4         # rad: log(1 + angle / 0.006 deg)
eval:
  goals: 1000
  curve_goals: 200
  curve_every_s: 20
