# The paper's novelty-weight ablation (β ∈ {0, 1, 2, 4, 8}) x 3 seeds, cpu profile: 15 augment jobs.
# Table: scots-client results table --metric data/horizon_max_reach_median --group-by augment.stitch.beta --kind augment
kind: sweep
base:
  kind: augment
  dataset_id: DATASET_ID
  profile: cpu
grid:
  overrides.stitch.beta: [0, 1, 2, 4, 8]
seeds: [0, 1, 2]
