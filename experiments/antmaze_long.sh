#!/usr/bin/env bash
# HD on one antmaze dataset at the `cpu-long` budgets (the antmaze issue's rows): the original data and the SCoTS
# data (the `cpu-long` augmentation: `cpu`'s models, the paper's 5000 + 500 trajectories; one per seed), on the
# test protocol, with the paper's controller per seed.
#
#   setsid nohup bash experiments/antmaze_long.sh antmaze-large-stitch-v0 "0 1 2" 1 > LOG 2>&1 &
#
# Arguments: dataset, the seeds (one word, space-separated), the core to pin to. State lives in $SCOTS_RUNS
# (default ~/scots-runs), outside the checkout: the cells in repro-ant-long/, the export beside them.
#
# The controller of seed s is the 200k-step snapshot of that seed's budget curve (experiments/controller_budget.sh)
# where it exists: a snapshot is the checkpoint a 200k-step training writes, and `cpu-long` resolves to its config
# (reproduce.py checks that, threads aside, and refuses a cell trained with another config). Without one,
# reproduce.py trains the controller itself.
#
# Resumable: run it again with the same arguments; finished cells are kept, a training resumes from its state.
set -euo pipefail
# the body as one group, read whole before it runs: an edit of this file while it runs for hours must not shift
# what bash reads next
{
ds=$1; seeds=$2; core=${3:-1}
repo=$(cd "$(dirname "$0")/.." && pwd)
root=${SCOTS_RUNS:-$HOME/scots-runs}
out=$root/repro-ant-long
ctrl=$("$repo/.venv/bin/python" -c "from scots_core.envs import parse_dataset_name as p; from scots_core.hyperparams \
import hd_controller as c; print(c(p('$ds')))")
for seed in $seeds; do
    snapshot=$root/budget/$ds/original/$ctrl-s$seed-300k/step-200000
    cell=$out/$ds/original/$ctrl-s$seed
    if [ -f "$snapshot/agent.pt" ] && [ ! -e "$cell" ]; then
        mkdir -p "$(dirname "$cell")"
        cp -r "$snapshot" "$cell.tmp" && mv "$cell.tmp" "$cell"
        echo "controller $cell: the 200k snapshot of $snapshot"
    fi
done
# shellcheck disable=SC2086  # the seeds are words
taskset -c "$core" "$repo/.venv/bin/python" "$repo/experiments/reproduce.py" --profile cpu-long --augment-profile cpu-long \
    --datasets "$ds" --agents hd --data original scots --seeds $seeds --augment-per-seed --protocol test \
    --threads 1 --workers 1 --out "$out" --data-dir "$root/data" --export "$out/export-$ds-test.json"
echo "done: $out/$ds"
exit
}
