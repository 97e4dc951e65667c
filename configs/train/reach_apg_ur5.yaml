# The APG reach recipe (reach_apg.yaml) on the UR5 DH table, unchanged but for the robot: analytic policy gradients through the batched
# differentiable rollout (dhlearn/learn/), random in-limit starts, goals over the whole reachable
# workspace, under a realistic actuator: one control period of transport delay and 0.1 deg joint
# noise (env.actuator, what eval and deploy assume), with the delay, a velocity lag, the noise and
# the DH table randomized per arm in training. No closed-form IK feature: the observation and the
# initial policy (exactly the damped least-squares step controller) come from the differentiable Jacobian, so
# the same recipe trains any DH arm (this file). Measured figures: runs/reach_apg_ur5/eval.json
# and benchmarks/results/learning.md.
name: reach_apg_ur5
algo: apg
seed: 0
torch_threads: 1
env:
  robot: ur5
  num_envs: 256
  start: random
  ik_feature: false
  actuator: {delay_steps: 1, noise_std_deg: 0.1}
randomize:                 # per arm, at every reset
  delay_steps: [0, 1]
  lag_tau: [0.0, 0.02]     # s
  noise_std_deg: [0.0, 0.15]
  dh_length_m: 0.0005      # +- 0.5 mm on a and d
  dh_angle_deg: 0.05       # +- 0.05 deg on alpha and theta_offset
policy:
  net_arch: [64, 64]
  activation: relu         # init: dls passes the DLS step through ReLU units exactly
apg:
  window: 10               # control periods per backpropagated window (0.5 s)
  episode_steps: 100
  learning_rate: 3.0e-4
  lr_schedule: linear
  grad_clip: 1.0
  max_wall_s: 270          # training wall time (the issue's budget: 5 minutes)
  init: dls                # the actor starts as exactly the damped least-squares step controller
                           # (a teacher from the differentiable Jacobian, no closed form); APG adds to it
loss:
  distance: 10.0
  precision: 1.0
  precision_eps: 1.0e-5    # log(1 + d / 10 um): the gradient keeps pulling below a millimetre
  action: 0.01
  saturation: 1.0
eval:
  goals: 1000
  curve_goals: 200
  curve_every_s: 20
