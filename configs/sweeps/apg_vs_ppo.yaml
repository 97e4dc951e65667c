# Algorithms side by side: the APG and the PPO recipes (a list of bases), 3 seeds each.
name: apg_vs_ppo
base: [../train/reach_apg.yaml, ../train/reach_ppo.yaml]
out: runs/sweeps
grid:
  seed: [0, 1, 2]
resources: {cpu: 1}
max_concurrent: 2
