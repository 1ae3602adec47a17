# The CPU reproduction of SCoTS on antmaze-medium-stitch as one pipeline job: OGBench's full dataset (5000 x 201,
# walked by the shipped ant expert, ~5 min on 2 cores) generated locally -> SCoTS with the cpu profile (its antmaze
# switches: unit torso quaternion, posture support check) -> HD, HIQL, GCIQL and CRL trained (cpu profile) on the
# original data and on the augmented data, 3 seeds each -> 10 episodes on each of OGBench's 5 evaluation tasks.
# HD plans in xy and is driven by the original-data CRL of the same seed (the SCoTS release's controller on antmaze
# stitch), with the SCoTS code's 1000-step budget. Many hours on 2 cores; the result (and
# GET /v1/results/table?group_by=agent,augmented&metric=eval/success&kind=evaluate&filter=pipeline=<id>) is the
# success table. The same experiment without the service, resumable cell by cell:
#   python experiments/reproduce.py --datasets antmaze-medium-stitch-v0 --out runs/repro-ant
kind: pipeline
dataset: antmaze-medium-stitch-v0
seed: 0
augment_profile: cpu
agents: [hd, hiql, gciql, crl]
train_profile: cpu
seeds: [0, 1, 2]
eval_episodes: 10
max_steps: 1000
