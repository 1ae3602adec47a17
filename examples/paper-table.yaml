# The paper's HD table as one submission: 8 OGBench datasets x {original, SCoTS} x 3 seeds, HD driven by each
# dataset's SCoTS controller (trained on the original data with the cell's seed), cpu profiles, test protocol
# (seed 7000 + s, OGBench's 5 tasks x 50 episodes, and the test held-out suite). Each dataset is one pipeline.
#   scots-client submit examples/paper-table.yaml
#   scots-client results table --metric eval/success --group-by dataset,agent,augmented,eval.suite \
#       --kind evaluate --filter sweep=SWEEP_ID
# The same cells run locally: python experiments/reproduce.py --datasets <the 8 names> --agents hd \
#   --protocol test --export FILE (its export holds the same numbers: tests/test_service_pipeline.py).
kind: sweep
base:
  kind: pipeline
  dataset: pointmaze-medium-stitch-v0
  augment_profile: cpu
  agents: [hd]
  train_profile: cpu
  seeds: [0, 1, 2]
  protocol: test
grid:
  dataset:
    - pointmaze-medium-stitch-v0
    - pointmaze-large-stitch-v0
    - pointmaze-giant-stitch-v0
    - antmaze-medium-stitch-v0
    - antmaze-large-stitch-v0
    - antmaze-giant-stitch-v0
    - antmaze-medium-explore-v0
    - antmaze-large-explore-v0
seeds: [0]
