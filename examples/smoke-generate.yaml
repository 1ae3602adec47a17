# A tiny OGBench-protocol dataset (seconds): 12 training + 1 validation episodes of pointmaze-medium-stitch.
kind: generate
dataset: pointmaze-medium-stitch-v0
episodes: 12
seed: 0
chunk_episodes: 4
