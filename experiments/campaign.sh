#!/usr/bin/env bash
# The open issues' long runs as two lanes, one per core, each an ordered list of resumable steps. A lane runs
# its steps one after another; a finished step leaves a marker and is skipped next time, a step that stopped
# half-way resumes from its own state when run again (every step below does). So after a reboot or a lost
# process, one command per lane continues the whole campaign:
#
#   setsid nohup bash experiments/campaign.sh pointmaze 0 > /dev/null 2>&1 &
#   setsid nohup bash experiments/campaign.sh antmaze 1 > /dev/null 2>&1 &
#   bash experiments/campaign.sh antmaze --list        # the steps: done, run (in progress), todo
#
# One process per lane: a second start exits with status 3 while the first, or a step it started, still runs
# (it holds campaign/LANE.lock), so a lane started twice never trains the same cells from the same state.
#
# Arguments: the lane (pointmaze | antmaze), the core to pin to, and optionally `--after PID` (start once that
# process has ended: a run started by hand before this lane). State lives in $SCOTS_RUNS (default ~/scots-runs),
# outside the checkout: markers and the lane's log in campaign/, the runs where each step's script puts them.
set -uo pipefail
lane=${1:?lane: pointmaze | antmaze}; core=${2:-0}
case $lane in pointmaze | antmaze) ;; *) echo "unknown lane $lane (pointmaze | antmaze)" >&2; exit 2 ;; esac
repo=$(cd "$(dirname "$0")/.." && pwd)
root=${SCOTS_RUNS:-$HOME/scots-runs}
export SCOTS_RUNS=$root
py=$repo/.venv/bin/python
state=$root/campaign/$lane
log=$root/campaign/$lane.log
lock=$root/campaign/$lane.lock  # held by the running lane and, inherited, by the step it runs
mkdir -p "$state"

ls_ds=antmaze-large-stitch-v0
ls_aug=$root/repro-ant-long/$ls_ds/augmented  # the folder experiments/antmaze_long.sh's seed 0 uses
ls_models=$root/budget/$ls_ds/augmented-cpu-s0
scots=$repo/.venv/bin/scots

# each step: a name (its marker) and a command run from the repository root; the scripts pin themselves to a
# core where they take one, the rest are pinned here
steps_pointmaze() {
    step pm-test-per-seed taskset -c "$core" "$py" experiments/reproduce.py --datasets medium large --agents hd \
        --data original scots --seeds 0 1 2 --augment-per-seed --protocol test --threads 1 --workers 1 \
        --out "$root/repro-pm-test" --data-dir "$root/data" --export "$root/repro-pm-test/export-medium-large-test.json"
    # the SCoTS cells of seeds 1-2 on seed 0's augmentation: the spread without the augmentation's variance
    step pm-test-shared bash experiments/shared_cells.sh "$root/repro-pm-test" "$root/repro-pm-test-shared" medium large
    step pm-test-shared-run taskset -c "$core" "$py" experiments/reproduce.py --datasets medium large --agents hd \
        --data original scots --seeds 0 1 2 --protocol test --threads 1 --workers 1 --out "$root/repro-pm-test-shared" \
        --data-dir "$root/data" --export "$root/repro-pm-test-shared/export-medium-large-test-shared.json"
    step pm-test-giant taskset -c "$core" "$py" experiments/reproduce.py --datasets giant --agents hd \
        --data original scots --seeds 0 1 2 --augment-per-seed --protocol test --threads 1 --workers 1 \
        --augment-set stitch.num_train=5000 --augment-set stitch.num_val=500 --out "$root/repro-pm-test-giant" \
        --data-dir "$root/data" --export "$root/repro-pm-test-giant/export-giant-test.json"
}

steps_antmaze() {
    # large-stitch first (the paper's headline and its ablation): seed 0's augmentation, HD's high-level curve on
    # it (which set `cpu-long`'s high-level budget), seed 0's row, the controller curves of seeds 1-2, the rows, HIQL's ablation.
    # Seed 0's augmentation is `cpu-long`'s (the paper's 5000 + 500 trajectories) stitched with the models of a
    # `cpu` augmentation (1000 + 100), which `cpu-long` shares: the bytes a `cpu-long` augmentation from scratch
    # gives (every stage seeds itself), with the 1000 + 100 file kept beside it. A finished augmentation leaves
    # no resume state, so a second run would redo it: its file skips it.
    step ls-augment-models-s0 unless_file "$ls_models/$ls_ds-augmented.npz" taskset -c "$core" "$scots" augment \
        "$root/data/$ls_ds.npz" --out "$ls_models" --profile cpu --seed 0 --set threads=1
    step ls-augment-s0 unless_file "$ls_aug/$ls_ds-augmented.npz" taskset -c "$core" "$scots" augment \
        "$root/data/$ls_ds.npz" --out "$ls_aug" --profile cpu-long --seed 0 --set threads=1 \
        --phi "$ls_models/checkpoints/phi.pt" --invdyn "$ls_models/checkpoints/invdyn.pt" \
        --stitcher "$ls_models/checkpoints/stitcher.pt"
    step ls-hd-levels-scots-s0 bash experiments/hd_budget.sh "$ls_ds" "$ls_aug/$ls_ds-augmented.npz" scots 0 "$core"
    step ls-rows-s0 bash experiments/antmaze_long.sh "$ls_ds" "0" "$core"
    for seed in 1 2; do
        step "ls-controller-crl-s$seed" bash experiments/controller_budget.sh "$ls_ds" crl "$seed" "$core"
    done
    step ls-rows bash experiments/antmaze_long.sh "$ls_ds" "0 1 2" "$core"
    # the paper's ablation: HIQL on the original data, the SCoTS data and SCoTS without refinement (the same
    # augmentations, one per seed; the unrefined one restitches with their models)
    step ls-hiql-ablation taskset -c "$core" "$py" experiments/reproduce.py --profile cpu-long --augment-profile cpu-long \
        --datasets "$ls_ds" --agents hiql --data original scots scots-norefine --seeds 0 1 2 --augment-per-seed \
        --protocol test --threads 1 --workers 1 --out "$root/repro-ant-long" --data-dir "$root/data" \
        --export "$root/repro-ant-long/export-$ls_ds-hiql-test.json"
    # then the paper's order: giant-stitch, large-explore, medium-explore, medium-stitch; each maze's controller
    # curve (seed 0 first) before its rows, which take their controllers from the curves' 200k snapshots
    local ds ctrl seed
    for ds in antmaze-giant-stitch-v0 antmaze-large-explore-v0 antmaze-medium-explore-v0 antmaze-medium-stitch-v0; do
        ctrl=$("$py" -c "from scots_core.envs import parse_dataset_name as p; from scots_core.hyperparams \
import hd_controller as c; print(c(p('$ds')))")
        for seed in 0 1 2; do
            step "${ds%-v0}-controller-$ctrl-s$seed" bash experiments/controller_budget.sh "$ds" "$ctrl" "$seed" "$core"
        done
        step "${ds%-v0}-rows" bash experiments/antmaze_long.sh "$ds" "0 1 2" "$core"
    done
}

# run the command unless FILE exists
unless_file() { local file=$1; shift; [ -f "$file" ] || "$@"; }

say() { echo "[$(date -u +%FT%TZ)] $*" | tee -a "$log"; }

# run one step unless its marker says it is done; a failed step stops the lane (later steps depend on it)
step() {
    local name=$1; shift
    if [ -n "${listing:-}" ]; then
        if [ -f "$state/$name.done" ]; then
            echo "done  $name  ($(head -1 "$state/$name.done"))"
        elif [ -f "$state/$name.running" ] && lane_held; then
            echo "run   $name  (since $(head -1 "$state/$name.running"))"
        elif [ -f "$state/$name.running" ]; then
            echo "todo  $name  (stopped half-way, started $(head -1 "$state/$name.running"); resumes)"
        else
            echo "todo  $name"
        fi
        return 0
    fi
    [ -f "$state/$name.done" ] && return 0
    say "start $name: $*"
    local t0=$SECONDS
    echo "$(date -u +%FT%TZ), commit $(git -C "$repo" rev-parse --short HEAD)" > "$state/$name.running"
    if (cd "$repo" && renice -n 5 -p "$BASHPID" > /dev/null && "$@") >> "$state/$name.log" 2>&1; then
        printf '%s\n%s\n' "$(date -u +%FT%TZ), $((SECONDS - t0)) s, commit $(git -C "$repo" rev-parse --short HEAD)" "$*" \
            > "$state/$name.done"
        rm -f "$state/$name.running"
        say "done  $name ($((SECONDS - t0)) s)"
    else
        say "FAILED $name (exit $?, log $state/$name.log): the lane stops; run it again once fixed"
        exit 1
    fi
}

# whether a lane process (or a step it started, which inherits the lock) is running now
lane_held() { (exec 8>> "$lock" && ! flock -n 8); }

main() {
    if [ "${2:-}" = "--list" ]; then listing=1; "steps_$lane"; exit 0; fi
    # one process per lane: a second one would train the same cells from the same resume state
    exec 9>> "$lock"
    if ! flock -n 9; then
        echo "lane $lane is already running (lock $lock held; $(cat "$lock.pid" 2>/dev/null || echo '?') started it):" \
            "see $log, or stop that process first" >&2
        exit 3
    fi
    echo "pid $$ at $(date -u +%FT%TZ)" > "$lock.pid"
    if [ "${3:-}" = "--after" ]; then
        while kill -0 "${4:?--after PID}" 2>/dev/null; do sleep 60; done
    fi
    say "lane $lane on core $core, commit $(git -C "$repo" rev-parse --short HEAD)"
    "steps_$lane"
    say "lane $lane: every step done"
}
# one line, read whole before it runs: the lane runs for days, and bash reads a script as it goes, so an edit of
# this file (a checkout, a pull) must not shift what a running lane reads next
main "$@"; exit
