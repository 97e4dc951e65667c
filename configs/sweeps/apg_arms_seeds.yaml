# Seeds x arms of the APG reach recipe, with a small random search over the learning rate and
# the window. 2 x 2 grid points x 2 samples = 8 trials; on a laptop: --num-cpus 2 (about 20 min);
# on a cluster: --address auto (README, "Sweeps on a Ray cluster").
name: apg_arms_seeds
base: ../train/reach_apg.yaml
out: runs/sweeps
grid:
  seed: [0, 1]
  env.robot: [paper6r, ur5]
search:
  num_samples: 2
  space:
    apg.learning_rate: {loguniform: [3.0e-4, 3.0e-3]}
    apg.window: {choice: [5, 10, 20]}
resources: {cpu: 1}
max_concurrent: 2
