#!/usr/bin/env bash
# Retrain the models shipped in models/ from scratch on a 2-core CPU machine (no GPU, no
# pretrained weights), in two stages: (1) render the sharp training set, train the TEP detector and
# the axis regressor side by side (one thread each) from random init, export both (fp16 weights, fp32
# compute) into $RUNS/models_sharp; (2) scripts/finetune_dof.sh: fine-tune the TEP detector on renders
# through the rig camera's optics (depth of field, as the docking loop sees the trocar), write $MODELS
# (stage 1's axis regressor kept) and add the int8 axis regressor the runtime runs (colibri-train quantize).
#
#   scripts/train_shipped.sh            # stage 1 ~2 h 45 min (2026-12-16), stage 2 ~1 h (2026-12-25)
#   DATA=/big/disk MODELS=out/models scripts/train_shipped.sh
#
# Resumable: run it again after an interruption (Ctrl-C, a reboot): the renders continue with
# --resume, each training continues from its last.pt, the exports and the quantization are redone.
# Needs `make install` (or the venv's bin on PATH). What it ran and measured: models/MODEL_CARD.md, BENCHMARKS.md.
set -euo pipefail
cd "$(dirname "$0")/.."

DATA=${DATA:-data}
RUNS=${RUNS:-runs/shipped}
MODELS=${MODELS:-models}
FRAMES=${FRAMES:-1000}
TEP_STEPS=${TEP_STEPS:-1100}
POSE_STEPS=${POSE_STEPS:-650}
BUDGET_S=${BUDGET_S:-8400}          # each training stops here at the latest (2 h 20 min)
TRAIN="$DATA/train720"

for cmd in colibri-gen colibri-train; do
    command -v "$cmd" >/dev/null || { echo "train_shipped: '$cmd' not on PATH (source .venv/bin/activate)" >&2; exit 2; }
done
t0=$(date +%s)
step() { printf '\n==> [%5ds] %s\n' "$(( $(date +%s) - t0 ))" "$*"; }
resume_flag() { if [[ -f "$1/last.pt" ]]; then echo --resume; fi; }
mkdir -p "$RUNS"

step "1/4 render $FRAMES training frames, 1280x720, Cycles 2 spp (seed 101) -> $TRAIN"
colibri-gen render --out "$TRAIN" --count "$FRAMES" --seed 101 --width 1280 --height 720 --samples 2 \
    --workers 2 --resume --quiet

step "2/4 train the TEP detector and the axis regressor side by side (one CPU thread each)"
# shellcheck disable=SC2046
OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 colibri-train tep --config configs/train/shipped/tep.yaml \
    --data "$TRAIN" --out "$RUNS/tep" $(resume_flag "$RUNS/tep") --steps "$TEP_STEPS" \
    --time-budget "$BUDGET_S" --no-progress >> "$RUNS/tep.log" 2>&1 &
tep_pid=$!
# shellcheck disable=SC2046
OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 colibri-train pose --config configs/train/shipped/pose.yaml \
    --data "$TRAIN" --out "$RUNS/pose" $(resume_flag "$RUNS/pose") --steps "$POSE_STEPS" \
    --time-budget "$BUDGET_S" --no-progress >> "$RUNS/pose.log" 2>&1 &
pose_pid=$!
# both trainings save last.pt on SIGTERM (a background job may have SIGINT ignored: forward TERM)
trap 'kill -TERM $tep_pid $pose_pid 2>/dev/null; wait; echo "interrupted: rerun to continue" >&2; exit 130' INT TERM
rc=0
wait $tep_pid || rc=$?
wait $pose_pid || rc=$?
trap - INT TERM
if [[ $rc -ne 0 ]]; then
    echo "train_shipped: a training failed (exit $rc); see $RUNS/tep.log, $RUNS/pose.log; rerun to continue" >&2
    exit "$rc"
fi

step "3/4 export both (coarse-to-fine, fp16 weights) -> $RUNS/models_sharp (stage 2 starts from them)"
colibri-train export --tep "$RUNS/tep/best.pt" --pose "$RUNS/pose/best.pt" --out "$RUNS/models_sharp" \
    --coarse-to-fine --crop 128x128 --coarse-fallback --min-peak 0.45 --weights-dtype fp16 --check-data "$TRAIN" \
    --card-extra configs/train/shipped/card.md

step "4/4 stage 2: fine-tune the TEP detector through the camera's optics -> $MODELS (scripts/finetune_dof.sh)"
# (stage 1's FRAMES / TEP_STEPS / POSE_STEPS / BUDGET_S are not stage 2's: run finetune_dof.sh alone to set those)
env -u FRAMES -u TEP_STEPS -u POSE_STEPS -u BUDGET_S \
    DATA="$DATA" RUNS="$RUNS/dof" INIT="$RUNS/models_sharp" MODELS="$MODELS" scripts/finetune_dof.sh

step "done in $(( $(date +%s) - t0 )) s: $MODELS (colibri-dock, colibri-train eval use it without a path)"
