# The CPU reproduction of SCoTS on pointmaze-medium-stitch (about 15 minutes on 2 cores).
kind: augment
dataset_id: DATASET_ID   # the dataset_id in the result of pointmaze-medium-stitch.generate.yaml
profile: cpu
seed: 0
replay_samples: 20000
