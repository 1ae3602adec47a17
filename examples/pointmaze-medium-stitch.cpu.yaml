# The CPU reproduction of SCoTS on pointmaze-medium-stitch as one pipeline job: OGBench's full dataset
# (5000 x 201) generated locally -> SCoTS with the cpu profile (~11 min on 2 cores) -> HD, HIQL, GCIQL and CRL
# trained (cpu profile) on the original data and on the augmented data, 3 seeds each -> 10 episodes on each
# of OGBench's 5 evaluation tasks. HD's controller is the original-data GCIQL of the same seed.
# A few hours on 2 cores; the result (and GET /v1/results/table?group_by=agent,augmented&metric=eval/success
# &kind=evaluate&filter=pipeline=<id>) is the success table. The same experiment without the service:
# experiments/reproduce.py.
kind: pipeline
dataset: pointmaze-medium-stitch-v0
seed: 0
augment_profile: cpu
agents: [hd, hiql, gciql, crl]
train_profile: cpu
seeds: [0, 1, 2]
eval_episodes: 10
max_steps: 1000
