# examples/paper-table.yaml at smoke size (seconds of work per child job): two datasets of 12 generated episodes,
# GCIQL and HD (driven by the GCIQL cell) on original and SCoTS data, one seed, one episode per task, 50 steps.
kind: sweep
base:
  kind: pipeline
  dataset: pointmaze-medium-stitch-v0
  episodes: 12
  augment_profile: smoke
  agents: [gciql, hd]
  train_profile: smoke
  seeds: [0]
  eval_episodes: 1
  max_steps: 50
  hd_max_steps: 50
grid:
  dataset: [pointmaze-medium-stitch-v0, pointmaze-large-stitch-v0]
seeds: [0]
