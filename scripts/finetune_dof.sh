#!/usr/bin/env bash
# Fine-tune the shipped models on renders through the rig camera's optics (depth of field), on a 2-core CPU
# machine: the second stage of the shipped models after scripts/train_shipped.sh (whose training set is
# sharp, while the docking loop's frames at 43-52 mm are 4-15 px out of focus: the acquisition's misses on
# randomized looks). Renders the fine-tune set, fine-tunes the TEP detector from the export folder $INIT,
# and writes $MODELS: a copy of $INIT with the new detector exported into it (the axis regressor kept as
# it is), then the int8 axis regressor where the folder has none.
# FINETUNE_POSE=1 fine-tunes the axis regressor too, side by side (one thread each), and exports both:
# measured 2026-12-25, its axis turned more with the view in the docking loop (BENCHMARKS.md): off.
#
#   scripts/finetune_dof.sh             # ~60 min on the 2-core development machine (quiet)
#   INIT=models MODELS=out/models_dof scripts/finetune_dof.sh
#
# Resumable: run it again after an interruption: the renders continue with --resume, each training
# continues from its last.pt (its --init is not applied again), the export is redone into $MODELS.
set -euo pipefail
cd "$(dirname "$0")/.."

DATA=${DATA:-data}
RUNS=${RUNS:-runs/dof}
INIT=${INIT:-models}                # the export folder to start from (and to copy the axis regressor from)
MODELS=${MODELS:-out/models_dof}
FINETUNE_POSE=${FINETUNE_POSE:-0}
FRAMES=${FRAMES:-420}
CALIB_FRAMES=${CALIB_FRAMES:-48}
TEP_STEPS=${TEP_STEPS:-2000}
POSE_STEPS=${POSE_STEPS:-1500}
BUDGET_S=${BUDGET_S:-3300}          # each training stops here at the latest (55 min)
TRAIN="$DATA/dof720"
GEN=configs/gen/dof_finetune.yaml

for cmd in colibri-gen colibri-train; do
    command -v "$cmd" >/dev/null || { echo "finetune_dof: '$cmd' not on PATH (source .venv/bin/activate)" >&2; exit 2; }
done
if [[ -d "$MODELS" && ! -f "$MODELS/models.json" && -n "$(ls -A "$MODELS")" ]]; then
    echo "finetune_dof: MODELS=$MODELS is a folder but not an export (no models.json); refusing to replace it (nothing done)" >&2
    exit 2
fi
t0=$(date +%s)
step() { printf '\n==> [%5ds] %s\n' "$(( $(date +%s) - t0 ))" "$*"; }
resume_or_init() { if [[ -f "$1/last.pt" ]]; then echo --resume; else echo --init "$INIT"; fi; }
mkdir -p "$RUNS"

step "1/4 render $FRAMES fine-tune frames through the camera's optics, 1280x720, Cycles 2 spp (seed 131) -> $TRAIN"
colibri-gen render --config "$GEN" --out "$TRAIN" --count "$FRAMES" --seed 131 --width 1280 --height 720 \
    --samples 2 --workers 2 --resume --quiet

step "2/4 fine-tune the TEP detector$([[ $FINETUNE_POSE == 1 ]] && echo " and the axis regressor side by side (one CPU thread each)") from $INIT"
# The TEP detector: half its crops at the coarse pass's scale (the acquisition is the coarse pass's), lr 3e-4.
# shellcheck disable=SC2046
OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 colibri-train tep --config configs/train/shipped/tep.yaml \
    --data "$TRAIN" --out "$RUNS/tep" $(resume_or_init "$RUNS/tep") --steps "$TEP_STEPS" --lr 3e-4 \
    --set augment.p_coarse=0.5 --val-every 500 --time-budget "$BUDGET_S" --no-progress >> "$RUNS/tep.log" 2>&1 &
pids=($!)
pose_export=()
if [[ $FINETUNE_POSE == 1 ]]; then
    # shellcheck disable=SC2046
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 colibri-train pose --config configs/train/shipped/pose.yaml \
        --data "$TRAIN" --out "$RUNS/pose" $(resume_or_init "$RUNS/pose") --steps "$POSE_STEPS" --lr 3e-4 \
        --val-every 500 --time-budget "$BUDGET_S" --no-progress >> "$RUNS/pose.log" 2>&1 &
    pids+=($!)
    pose_export=(--pose "$RUNS/pose/best.pt")
fi
trap 'kill -TERM "${pids[@]}" 2>/dev/null; wait; echo "interrupted: rerun to continue" >&2; exit 130' INT TERM
rc=0
for pid in "${pids[@]}"; do wait "$pid" || rc=$?; done
trap - INT TERM
if [[ $rc -ne 0 ]]; then
    echo "finetune_dof: a training failed (exit $rc); see $RUNS/tep.log, $RUNS/pose.log; rerun to continue" >&2
    exit "$rc"
fi

step "3/4 $MODELS: a copy of $INIT, the fine-tuned model(s) exported into it (coarse-to-fine, fp16 weights)"
# $MODELS is made from $INIT when it is not already a folder holding $INIT's axis regressor (a rerun keeps
# it, its int8 file included; INIT=MODELS exports in place). A folder that is not an export was refused above.
pose_sha() { colibri-train verify-models "$1" 2>/dev/null | awk '$2 ~ /\/pose\.onnx$/ {print $3}' || true; }
if [[ ! -f "$MODELS/models.json" || "$(pose_sha "$MODELS")" != "$(pose_sha "$INIT")" ]]; then
    rm -rf "$MODELS.copy" && cp -r "$INIT" "$MODELS.copy" && rm -rf "$MODELS" && mv "$MODELS.copy" "$MODELS"
fi
colibri-train export --tep "$RUNS/tep/best.pt" "${pose_export[@]}" --out "$MODELS" \
    --coarse-to-fine --crop 128x128 --coarse-fallback --min-peak 0.45 --weights-dtype fp16 --check-data "$TRAIN" \
    --card-extra configs/train/shipped/card.md

step "4/4 the int8 axis regressor (calibrated on $CALIB_FRAMES other renders through the optics, seed 909) -> $MODELS"
if [[ -f "$MODELS/pose_int8.onnx" ]]; then   # an export of a new pose.onnx drops the int8 file made from the old
    echo "$MODELS/pose_int8.onnx: made from this pose.onnx already (kept)"
else
    colibri-gen render --config "$GEN" --out "$DATA/calib720_dof" --count "$CALIB_FRAMES" --seed 909 \
        --width 1280 --height 720 --samples 2 --workers 2 --resume --quiet
    colibri-train quantize "$MODELS" --data "$DATA/calib720_dof" --check-data "$TRAIN" --max-total-mb 120
fi

step "done in $(( $(date +%s) - t0 )) s: $MODELS (colibri-train eval --models $MODELS; copy into models/ to ship)"
