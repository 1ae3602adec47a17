#!/usr/bin/env bash
# The GPU path in one prepared run (issue 15 §4): on a machine with one GPU, the `paper` profile on
# pointmaze-medium-stitch — SCoTS augmentation, then HD's controller (GCIQL) and HD on the augmented data, then
# MuJoCo evaluation — with the time of every stage, written to bench/results/speed/gpu_<tag>.json.
#
#   bash bench/gpu_check.sh                                   # paper profile on CUDA (the real check)
#   PROFILE=smoke DEVICE=cpu EPISODES=40 TAG=smoke_cpu bash bench/gpu_check.sh   # the same script, seconds, on CPU
#
# Settings (environment): PROFILE (paper), DEVICE (cuda), EPISODES (OGBench's 5000 training episodes when
# empty), EVAL_EPISODES per task (10), WORKERS for generation and evaluation (CPU count), OUT (runs/gpu_check),
# TAG (the results file's suffix; default PROFILE_DEVICE), AUG_SET and TRAIN_SET (space-separated `--set`
# overrides, e.g. TRAIN_SET="high.steps=20000 low.steps=20000 controller.steps=20000" to fit a device budget;
# recorded in the results). Stages whose outputs exist are skipped (rerun to resume); their times are kept.
set -euo pipefail
cd "$(dirname "$0")/.."
PROFILE=${PROFILE:-paper}
DEVICE=${DEVICE:-cuda}
EPISODES=${EPISODES:-}
EVAL_EPISODES=${EVAL_EPISODES:-10}
WORKERS=${WORKERS:-$(nproc)}
OUT=${OUT:-runs/gpu_check}
TAG=${TAG:-${PROFILE}_${DEVICE}}
AUG_SET=${AUG_SET:-}
TRAIN_SET=${TRAIN_SET:-}
BIN=.venv/bin
NAME=pointmaze-medium-stitch-v0
ENV_ID=pointmaze-medium-v0
mkdir -p "$OUT"
TIMES="$OUT/times.txt"
touch "$TIMES"

sets() { for s in "$@"; do printf -- '--set %s ' "$s"; done; }
stage() {  # stage NAME COMMAND...: run it unless its time is already recorded, append "NAME SECONDS"
    local name=$1; shift
    if grep -q "^$name " "$TIMES"; then echo "== $name: done before"; return; fi
    echo "== $name: $*"
    local t0; t0=$(date +%s.%N)
    "$@"
    awk -v a="$t0" -v b="$(date +%s.%N)" -v n="$name" 'BEGIN { printf "%s %.1f\n", n, b - a }' >> "$TIMES"
}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader > "$OUT/gpu.txt" 2>/dev/null \
    || echo "no nvidia-smi" > "$OUT/gpu.txt"
gen_args=(--out "$OUT/data" --workers "$WORKERS")
[ -n "$EPISODES" ] && gen_args+=(--episodes "$EPISODES")
stage generate "$BIN/scots" generate "$NAME" "${gen_args[@]}"
# shellcheck disable=SC2046
stage augment "$BIN/scots" augment "$OUT/data/$NAME.npz" --out "$OUT/aug" --profile "$PROFILE" --device "$DEVICE" \
    $(sets $AUG_SET)
AUG="$OUT/aug/$NAME-augmented.npz"
# shellcheck disable=SC2046
stage train_controller "$BIN/scots" train gciql --dataset "$OUT/data/$NAME.npz" --out "$OUT/gciql" \
    --profile "$PROFILE" --device "$DEVICE" $(sets $(printf '%s\n' $TRAIN_SET | sed -n 's/^controller\.//p'))
# shellcheck disable=SC2046
stage train_hd "$BIN/scots" train hd --dataset "$AUG" --out "$OUT/hd" --controller "$OUT/gciql" \
    --profile "$PROFILE" --device "$DEVICE" $(sets $TRAIN_SET)
stage evaluate "$BIN/scots" evaluate "$OUT/hd" --env "$ENV_ID" --episodes "$EVAL_EPISODES" --max-steps 1000 \
    --workers "$WORKERS" --device "$DEVICE"

OUT="$OUT" TAG="$TAG" PROFILE="$PROFILE" DEVICE="$DEVICE" AUG_SET="$AUG_SET" TRAIN_SET="$TRAIN_SET" \
    "$BIN/python" - <<'EOF'
import json, os, sys
from pathlib import Path

sys.path.insert(0, "bench")
from benchio import save

out = Path(os.environ["OUT"])
times = dict(line.split() for line in (out / "times.txt").read_text().splitlines() if line.strip())
manifest = json.loads((out / "aug" / "manifest.json").read_text())
evaluation = json.loads((out / "hd" / "eval-pointmaze-medium-v0.json").read_text())
result = {
    "gpu": (out / "gpu.txt").read_text().strip(),
    "profile": os.environ["PROFILE"],
    "device": os.environ["DEVICE"],
    "aug_set": os.environ["AUG_SET"].split(),
    "train_set": os.environ["TRAIN_SET"].split(),
    "stage_seconds": {k: float(v) for k, v in times.items()},
    "augment_stage_seconds": manifest["timings_s"],
    "train_seconds": {
        name: json.loads((out / name / "config.json").read_text())["train_seconds"] for name in ("gciql", "hd")
    },
    "hd_success": evaluation["success"],
    "hd_success_per_task": {t: v["success"] for t, v in evaluation["tasks"].items()},
    "augmented_metrics": manifest["metrics"],
}
save(Path("bench/results/speed") / f"gpu_{os.environ['TAG']}.json", result)
print(json.dumps({k: result[k] for k in ("stage_seconds", "augment_stage_seconds", "hd_success")}, indent=2))
EOF
