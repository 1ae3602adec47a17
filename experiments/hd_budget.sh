#!/usr/bin/env bash
# HD's high level against its training steps (the antmaze issue's second budget curve): train the `cpu`
# profile's high level for 200k steps on one core, with snapshots at 20k (the profile's budget) / 50k / 100k,
# and judge the subgoal plans of each (experiments/hd_levels.py: 16 plans per OGBench task from start to goal,
# subgoals and their polyline in walls, wall-free plans of 80), on the validation seed.
#
#   setsid nohup bash experiments/hd_budget.sh antmaze-large-stitch-v0 DATA.npz original 0 1 > LOG 2>&1 &
#
# Arguments: dataset name, its npz (the original data, or an augmented file), a label for it (original|scots),
# training seed, the core to pin to. State lives in $SCOTS_RUNS (default ~/scots-runs), outside the checkout.
# Resumable: run it again with the same arguments; the training resumes from its loop state (written every 5
# minutes), snapshots and finished models are kept.
set -euo pipefail
# the body as one group, read whole before it runs: an edit of this file while it runs for hours must not shift
# what bash reads next
{
ds=$1; data=$2; label=$3; seed=$4; core=${5:-1}
repo=$(cd "$(dirname "$0")/.." && pwd)
root=${SCOTS_RUNS:-$HOME/scots-runs}
env=${ds%-*-v0}-v0
work=$root/budget/$ds/hd-levels-$label-s$seed
mkdir -p "$work"
taskset -c "$core" "$repo/.venv/bin/python" "$repo/experiments/hd_levels.py" "$data" --env "$env" \
    --variant long=steps=200000 --snapshots 20000 50000 100000 --plans 16 --seed "$seed" --threads 1 \
    --work "$work" --out "$root/budget/$ds/hd-levels-$label-s$seed.json"
echo "done: $work"
exit
}
