# A tiny APG smoke recipe for CI: a couple of seconds, checks the pipeline end to end, learns little.
name: smoke_apg
algo: apg
seed: 3
torch_threads: 1
env:
  robot: paper6r
  num_envs: 16
  start: random
  actuator: {delay_steps: 1, noise_std_deg: 0.1}
randomize:
  delay_steps: [0, 1]
  lag_tau: [0.0, 0.02]
  noise_std_deg: [0.0, 0.1]
  dh_length_m: 0.0005
  dh_angle_deg: 0.05
policy:
  net_arch: [16, 16]
apg:
  window: 5
  max_wall_s: 1.5
eval:
  goals: 32
  curve_goals: 8
  curve_every_s: 1
