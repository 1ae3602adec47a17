# SCoTS with the smoke profile (seconds). Replace DATASET_ID by the id printed by a generate job or an upload:
#   scots-client artifacts upload data/pointmaze-medium-stitch-v0.npz
kind: augment
dataset_id: DATASET_ID
profile: smoke
seed: 0
replay_samples: 1000
