#!/usr/bin/env bash
# Generate every published antmaze dataset at OGBench's size with the shipped expert, timing each and writing
# its metrics to bench/results/data/generate_<name>.json; the files are kept in runs/data/. Resumable: a dataset
# whose results file exists is skipped. antmaze-medium-stitch is timed on 1 and on 2 workers (same bytes).
#   bash bench/antmaze_datasets.sh [NAME ...]
set -euo pipefail
cd "$(dirname "$0")/.."
names=("$@")
if [ ${#names[@]} -eq 0 ]; then
  names=(antmaze-medium-stitch-v0 antmaze-large-stitch-v0 antmaze-giant-stitch-v0
         antmaze-medium-navigate-v0 antmaze-large-navigate-v0 antmaze-giant-navigate-v0
         antmaze-medium-explore-v0 antmaze-large-explore-v0)
fi
for name in "${names[@]}"; do
  out="bench/results/data/generate_${name}.json"
  if [ -f "$out" ]; then echo "skip $name ($out exists)"; continue; fi
  workers="2"
  if [ "$name" = antmaze-medium-stitch-v0 ]; then workers="1 2"; fi
  # shellcheck disable=SC2086
  .venv/bin/python bench/bench_generate.py --dataset "$name" --workers $workers --keep runs/data --out "$out.tmp"
  mv "$out.tmp" "$out"
done
