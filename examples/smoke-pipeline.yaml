# The paper's experiment in one job, smoke-sized (seconds of work per child job):
# generate 12 episodes -> SCoTS (smoke) -> train GCIQL and HD on original and on augmented data -> evaluate.
kind: pipeline
dataset: pointmaze-medium-stitch-v0
episodes: 12
seed: 0
augment_profile: smoke
agents: [gciql, hd]
train_profile: smoke
seeds: [0]
eval_episodes: 1
eval_tasks: [1, 3]
max_steps: 50
hd_max_steps: 50
