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
  embed: {steps: 1500}
  invdyn: {steps: 1000}
  stitcher: {steps: 1500}
  stitch: {num_train: 200, num_val: 20, chunk_trajectories: 110}
agents: [gciql, hd]
train_profile: cpu
train_overrides:
  gciql: {steps: 3000, threads: 1}
  hd:
    threads: 1
    high: {steps: 600}
    low: {steps: 600}
    controller: {steps: 3000, threads: 1}
seeds: [0]
eval_episodes: 4
max_steps: 1000
chunk_episodes: 10
