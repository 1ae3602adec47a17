# OGBench's published pointmaze-medium-stitch setup: 5000 x 201 rows + 500 validation episodes (~3 min of one core).
kind: generate
dataset: pointmaze-medium-stitch-v0
seed: 0
chunk_episodes: 500
