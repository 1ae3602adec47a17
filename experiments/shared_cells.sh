#!/usr/bin/env bash
# Prepare an --out for the SCoTS cells of seeds 1-2 on seed 0's augmentation (the seed spread without the
# augmentation's variance), beside a run made with --augment-per-seed: the original-data cells, seed 0's
# augmentation and seed 0's SCoTS cell are shared with that run by symlinks, so reproduce.py on the new --out
# (without --augment-per-seed) trains only the SCoTS cells of seeds 1-2.
#
#   bash experiments/shared_cells.sh RUNS/repro-pm-test RUNS/repro-pm-test-shared medium large
#
# Arguments: the per-seed run's --out, the new --out, the dataset keys. Idempotent: links already there are kept.
set -euo pipefail
src=$1; dst=$2; shift 2
for key in "$@"; do
    [ -d "$src/$key/original" ] && [ -d "$src/$key/augmented" ] || { echo "$src/$key: no original or augmented folder yet" >&2; exit 1; }
    mkdir -p "$dst/$key/scots"
    for d in original augmented; do
        [ -e "$dst/$key/$d" ] || ln -s "$src/$key/$d" "$dst/$key/$d"
    done
    for cell in "$src/$key"/scots/*-s0; do
        [ -e "$cell" ] && { [ -e "$dst/$key/scots/$(basename "$cell")" ] || ln -s "$cell" "$dst/$key/scots/$(basename "$cell")"; }
    done
done
echo "shared cells in $dst: $*"
