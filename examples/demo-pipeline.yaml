# make demo: the paper's experiment, shrunk to minutes on 2 cores (numbers are a smoke signal, not results:
# the reproduction is experiments/reproduce.py). 1000 episodes of pointmaze-medium-stitch -> SCoTS (cpu
# profile, shortened) -> GCIQL and HD trained on the original data and on the augmented data (one thread
# each, so two train jobs share the 2 cores) -> 4 episodes on each of OGBench's 5 evaluation tasks.
kind: pipeline
dataset: pointmaze-medium-stitch-v0
episodes: 1000
seed: 0
augment_profile: cpu
augment_overrides:
  embed: {steps: 1000}
  invdyn: {steps: 500}
  stitcher: {steps: 1000, sample_steps: 10}
  refine: {resample_invalid: 1}
  stitch: {num_train: 100, num_val: 10, chunk_trajectories: 55}
agents: [gciql, hd]
train_profile: cpu
train_overrides:
  gciql: {steps: 2000, threads: 1}
  hd:
    threads: 1
    high: {d_model: 64, depth: 2, steps: 500}
    low: {d_model: 64, depth: 2, steps: 500}
    controller: {steps: 2000, threads: 1}
seeds: [0]
eval_episodes: 4
max_steps: 1000
chunk_episodes: 10
