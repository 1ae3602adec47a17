#!/usr/bin/env bash
# One HD controller's budget curve (the antmaze issue's first measurement): generate the dataset with OGBench's
# protocol, train its HD controller (CRL on stitch, GCIQL on explore: scots_core.hyperparams.hd_controller) on
# the original data for 300k steps on one core, with snapshots at 22k / 50k / 100k / 200k steps, then follow
# the maze's shortest path with each snapshot (experiments/hd_ceiling.py --controllers, validation protocol).
#
#   setsid nohup bash experiments/controller_budget.sh antmaze-large-stitch-v0 crl 0 1 > LOG 2>&1 &
#
# Arguments: dataset, controller agent, training seed, the core to pin to. State lives in $SCOTS_RUNS (default
# ~/scots-runs), outside the checkout. Resumable: run it again with the same arguments; the generation is skipped
# when its files exist, the training resumes from OUT/resume (written every 5 minutes), the ceilings --out already holds are kept.
set -euo pipefail
# the body as one group, read whole before it runs: an edit of this file while it runs for hours must not shift
# what bash reads next
{
ds=$1; agent=$2; seed=$3; core=${4:-1}
repo=$(cd "$(dirname "$0")/.." && pwd)
root=${SCOTS_RUNS:-$HOME/scots-runs}
data=$root/data
out=$root/budget/$ds/original/$agent-s$seed-300k
env=${ds%-*-v0}-v0
mkdir -p "$data" "$(dirname "$out")"
run() { taskset -c "$core" "$@"; }
if [ ! -f "$data/$ds.npz" ]; then
    run "$repo/.venv/bin/scots" generate "$ds" --out "$data" --workers 1
fi
if [ ! -f "$out/agent.pt" ]; then
    run "$repo/.venv/bin/scots" train "$agent" --dataset "$data/$ds.npz" --out "$out" --profile cpu \
        --seed "$seed" --set steps=300000 --set threads=1 --snapshot-steps 22000,50000,100000,200000 \
        --checkpoint-every 300
fi
run "$repo/.venv/bin/python" "$repo/experiments/hd_ceiling.py" --controllers "$out"/step-22000 "$out"/step-50000 \
    "$out"/step-100000 "$out"/step-200000 "$out" --env "$env" --episodes 10 --threads 1 \
    --out "$root/budget/$ds/ceiling-$agent-s$seed.json"
echo "done: $out"
exit
}
