# make demo, step 1: a 1000-episode pointmaze-medium-stitch dataset (OGBench protocol), 4 chunks.
kind: generate
dataset: pointmaze-medium-stitch-v0
episodes: 1000
seed: 0
chunk_episodes: 250
