# The shipped reach policy for the paper's arm: a 1.5 s behaviour-cloning warm start, then PPO on
# 256 batched arms, 4-5 minutes on a shared 2-core CPU. `dhlearn train configs/train/reach_ppo.yaml`
# writes runs/reach_ppo/. Measured: 100.0% within 5 mm on the 1,000 held-out goals for seeds 0, 1, 2
# (benchmarks/results/reach_training.md).
#
# What makes it work (a plain PPO baseline on joint-target increments reached ~50% at 5 mm):
#  - the observation carries the closed-form IK answer (env.ik_feature): the joint-target change
#    toward the wrist-centre IK branch the joints reach soonest. Without it the policy stalled at
#    98.8%, its failures all goals behind the arm (7 of the 12 with joint 1 pinned at its limit);
#  - the warm start (pretrain:) clones the controller that feature describes. PPO from scratch
#    with the feature reached only 98-99% (reach_ppo_no_warmstart.yaml): it learns to park the
#    upper arm at its limit on goals behind the arm;
#  - the observation (envs/observation.py) amplifies millimetre errors (clipped 100x error, unit
#    direction, log distance) and carries the damped least-squares joint step toward the goal,
#    computed from the differentiable Jacobian: the policy still outputs joint targets, but the
#    linear part of the answer is in its input;
#  - a log-distance precision term in the reward;
#  - episodes do NOT end on success: the policy must hold the goal (ending on first touch trained
#    faster, 98.2%, but the arm then drifted off: final distance median 6 mm);
#  - a curriculum: 30% of resets replay a goal that an episode recently failed (the rare goals
#    that need a large base rotation or a detour around a joint limit);
#  - low initial action noise (std 0.22) and a learning rate decaying linearly to 0.
name: reach_ppo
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
  ik_feature: true           # the arm has the closed form (the pretrain teacher needs it)
  reward: {distance: 10.0, precision: 0.2, precision_eps: 0.001, success: 1.0, action: 0.01}
policy:
  net_arch: [64, 64]
  activation: tanh
  log_std_init: -1.5
pretrain:                    # behaviour cloning of the IK-feature controller before PPO (dhlearn/pretrain.py)
  teacher: ik
  steps: 200                 # x 256 envs = 51k samples
  epochs: 10
  noise: 0.2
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
