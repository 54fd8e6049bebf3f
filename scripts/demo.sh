#!/usr/bin/env bash
# The main job on embedded defaults (what `make demo` runs, with the venv's bin on PATH):
# generator -> verify -> short CPU training of both networks -> ONNX export -> evaluation ->
# closed-loop docking simulation. Everything goes under $OUT (default out/demo).
#
# Re-running continues: the dataset is rendered with --resume, each training run resumes its
# own folder for another time budget (until its --steps are done), export / eval / sim outputs
# are rewritten. The training is deliberately short (about a minute per network on small
# inputs, CPU): it shows the chain end to end, not the paper's accuracy (see docs/training_*.md).
#
# Wall time: about 10 min on a shared 2-core machine (load ~8), mostly rendering and CPU inference.
# Knobs (environment): OUT, DEMO_TEP_BUDGET_S, DEMO_POSE_BUDGET_S, DEMO_TEP_STEPS, DEMO_POSE_STEPS,
# DEMO_TRIALS, DEMO_DEVICE.
set -euo pipefail

OUT=${OUT:-out/demo}
TEP_BUDGET=${DEMO_TEP_BUDGET_S:-50}
POSE_BUDGET=${DEMO_POSE_BUDGET_S:-35}
TEP_STEPS=${DEMO_TEP_STEPS:-300}
POSE_STEPS=${DEMO_POSE_STEPS:-300}
TRIALS=${DEMO_TRIALS:-20}
DEVICE=${DEMO_DEVICE:-cpu}
DATA="$OUT/dataset"
RUNS="$OUT/runs"
MODELS="$OUT/models"
EVAL="$OUT/eval"

for cmd in colibri-gen colibri-train colibri-dock; do
    command -v "$cmd" >/dev/null || { echo "demo: '$cmd' not on PATH (run through 'make demo' or activate .venv)" >&2; exit 2; }
done

t_start=$(date +%s)
step() { printf '\n==> [%4ds] %s\n' "$(( $(date +%s) - t_start ))" "$*"; }

# a run folder that already holds a run is continued (a finished one is only re-validated)
resume_flag() { if [[ -f "$1/last.pt" ]]; then echo --resume; fi; }

mkdir -p "$OUT" "$RUNS" "$EVAL"

step "1/8 render the default small dataset (24 frames, 640x360, Cycles) -> $DATA"
colibri-gen render --out "$DATA" --resume || {
    rc=$?
    [[ $rc -eq 2 ]] && echo "demo: $DATA was rendered by another generator config/version; start over with: rm -rf $OUT" >&2
    exit "$rc"
}

step "2/8 contact sheet -> $OUT/preview.png"
colibri-gen preview "$DATA" --out "$OUT/preview.png"

step "3/8 verify every label and file"
colibri-gen verify "$DATA"

echo
echo "NOTE: the next two trainings get about a minute of CPU each, on small inputs. They show the"
echo "      chain generator -> training -> export -> runtime; the resulting accuracy is NOT"
echo "      meaningful (the paper trains for hours on thousands of frames, on a GPU)."

step "4/8 train the TEP detector (U-Net, ResNet34 encoder) on 96x96 crops for ${TEP_BUDGET} s -> $RUNS/tep"
# shellcheck disable=SC2046
colibri-train tep --data "$DATA" --out "$RUNS/tep" $(resume_flag "$RUNS/tep") --steps "$TEP_STEPS" \
    --time-budget "$TEP_BUDGET" --batch 4 --input-size 96x96 --val-every "$TEP_STEPS" --ckpt-every 20 \
    --device "$DEVICE" --no-progress

step "5/8 train the axis regressor (ResNet34, 6D rotation) on 64x64 crops for ${POSE_BUDGET} s -> $RUNS/pose"
# shellcheck disable=SC2046
colibri-train pose --data "$DATA" --out "$RUNS/pose" $(resume_flag "$RUNS/pose") --steps "$POSE_STEPS" \
    --time-budget "$POSE_BUDGET" --batch 8 --input-size 64 --val-every "$POSE_STEPS" --ckpt-every 20 \
    --log-every 10 --device "$DEVICE" --no-progress

step "6/8 export both to ONNX -> $MODELS"
colibri-train export --tep "$RUNS/tep/best.pt" --pose "$RUNS/pose/best.pt" --out "$MODELS"

step "7/8 evaluate: TEP detector, axis regressor (the ONNX export), two-stage pipeline"
colibri-train eval tep --ckpt "$RUNS/tep/best.pt" --data "$DATA" --max-frames 12 --json "$EVAL/tep.json" \
    --plots "$EVAL/plots"
colibri-train eval pose --ckpt "$MODELS" --data "$DATA" --json "$EVAL/pose.json" --plots "$EVAL/plots"
colibri-train eval pipeline --tep "$RUNS/tep/best.pt" --pose "$RUNS/pose/best.pt" --data "$DATA" --consecutive \
    --json "$EVAL/pipeline.json" --plots "$EVAL/plots"
echo "(evaluated on the training frames themselves: a smoke test of the chain, not a benchmark)"

step "8/8 closed-loop docking simulation: $TRIALS trials, noisy perception -> $OUT/sim.json"
colibri-dock sim --trials "$TRIALS" --perception noisy --json "$OUT/sim.json"

elapsed=$(( $(date +%s) - t_start ))
cat <<EOF

==> demo finished in ${elapsed} s. Outputs under $OUT:
  dataset      $DATA  (dataset.json, labels.jsonl, images/ heatmaps/ depth/ masks/)
  preview      $OUT/preview.png
  training     $RUNS/tep, $RUNS/pose  (config.yaml, metrics.jsonl, best.pt, last.pt)
  models       $MODELS  (models.json, tep.onnx, pose.onnx: what colibri-dock --models loads)
  evaluation   $EVAL/tep.json, $EVAL/pose.json, $EVAL/pipeline.json, plots in $EVAL/plots
  simulation   $OUT/sim.json  (summary + every trial)
Re-run to continue (the dataset resumes, each training run gets another budget). Start over: rm -rf $OUT
EOF
