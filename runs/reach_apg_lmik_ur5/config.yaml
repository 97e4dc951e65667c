# APG reach with the lm_ik feature: the goal's batched LM IK answer (dhlearn.reach.goal_ik, any DH arm, no closed
# form), solved once at reset, observed as clip((q_ik - q_target) / step) slices for every joint; the actor starts as
# "follow those slices" and APG refines it under the randomized actuator and DH table. `dhlearn export` gives the graph
# a q_ik input that the host solves at goal time (host-mode deploy only). Figures: eval.json, benchmarks/results/learning.md.
name: reach_apg_lmik_ur5
algo: apg
seed: 0
torch_threads: 1
env:
  robot: ur5
  num_envs: 256
  start: random
  ik_feature: false
  lm_ik: true             # the goal's LM IK answer (solved at reset, any DH arm) as observation slices
  actuator: {delay_steps: 1, noise_std_deg: 0.1}
randomize:                 # per arm, at every reset
  delay_steps: [0, 1]
  lag_tau: [0.0, 0.02]     # s
  noise_std_deg: [0.0, 0.15]
  dh_length_m: 0.0          # no DH randomization: the IK answer is the nominal arm's, wrong by the randomized error on a
  dh_angle_deg: 0.0         # randomized arm; with +-0.5 mm / 0.05 deg, 90 s of APG cost precision on the nominal arm
                            # (held-out, delay + noise, within 1 mm: UR5 92.5 %, paper6r 97.4 %; measured 2026-12-15)
policy:
  net_arch: [64, 64]
  activation: relu         # init: lm_ik passes the IK slice through ReLU units exactly
apg:
  window: 10               # control periods per backpropagated window (0.5 s)
  episode_steps: 100
  learning_rate: 3.0e-4
  lr_schedule: linear
  grad_clip: 1.0
  max_wall_s: 90           # training wall time (the policy starts as the IK-following controller)
  init: lm_ik              # the actor starts as exactly "follow the lm_ik_step slice" (delay-immune: it sets
                           # targets from the commanded ones); APG refines it under the randomized actuator and DH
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
