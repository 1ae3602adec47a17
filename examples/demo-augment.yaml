# make demo, step 2: SCoTS on the demo dataset with the cpu profile, shortened to a few minutes on 2 cores.
kind: augment
dataset_id: DATASET_ID
profile: cpu
seed: 0
replay_samples: 5000
overrides:
  embed: {steps: 1500}
  invdyn: {steps: 1000}
  stitcher: {steps: 1500}
  stitch: {num_train: 200, num_val: 20, chunk_trajectories: 110}
