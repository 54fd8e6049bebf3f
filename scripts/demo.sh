#!/usr/bin/env bash
# The main job on embedded defaults (what `make demo` runs, with the venv's bin on PATH):
#   A. the shipped models (models/, trained on this 2-core machine: models/MODEL_CARD.md): their
#      sha256 checked, the learned perception measured on a few fresh 1280x720 renders, then
#      docking from rendered frames through it (colibri-dock sim --perception render);
#   B. a chain check: generator -> verify -> short CPU training of both networks -> ONNX export ->
#      evaluation -> closed-loop docking simulation with the noisy perception.
# Everything goes under $OUT (default out/demo).
#
# Re-running continues: the dataset is rendered with --resume, each training run resumes its
# own folder for another time budget (until its --steps are done), export / eval / sim outputs
# are rewritten. The training is deliberately short (about a minute per network on small
# inputs, CPU): it shows the chain end to end, not the paper's accuracy (see docs/training_*.md).
#
# Wall time: about 10 min on a shared 2-core machine (load ~8), mostly rendering and CPU inference.
# Knobs (environment): OUT, DEMO_TEP_BUDGET_S, DEMO_POSE_BUDGET_S, DEMO_TEP_STEPS, DEMO_POSE_STEPS,
# DEMO_TRIALS, DEMO_DEVICE, DEMO_RENDER_TRIALS, DEMO_RENDER_SIZE, DEMO_CHAIN (0: skip part B).
set -euo pipefail

OUT=${OUT:-out/demo}
TEP_BUDGET=${DEMO_TEP_BUDGET_S:-50}
POSE_BUDGET=${DEMO_POSE_BUDGET_S:-35}
TEP_STEPS=${DEMO_TEP_STEPS:-300}
POSE_STEPS=${DEMO_POSE_STEPS:-300}
TRIALS=${DEMO_TRIALS:-20}
DEVICE=${DEMO_DEVICE:-cpu}
RENDER_TRIALS=${DEMO_RENDER_TRIALS:-3}
RENDER_SIZE=${DEMO_RENDER_SIZE:-1280x720}
CHAIN=${DEMO_CHAIN:-1}
HELDOUT="$OUT/heldout720"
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

echo "A. the shipped models"
step "A1/4 check the shipped models (every file's sha256 against models.json)"
colibri-train verify-models

step "A2/4 render 6 fresh 1280x720 frames (seed 4242: no training saw them) -> $HELDOUT"
colibri-gen render --out "$HELDOUT" --count 6 --seed 4242 --width 1280 --height 720 --samples 2 --resume --quiet

step "A3/4 the learned perception with the shipped models on them (runtime code path, per frame)"
python "$(dirname "$0")/../benchmarks/perception_accuracy.py" --data "$HELDOUT" --json "$EVAL/shipped_heldout.json" \
    --label "6 fresh renders"
echo "(6 frames show it works; the measured accuracy on 200 + 200 held-out frames: BENCHMARKS.md)"

step "A4/4 dock from rendered $RENDER_SIZE frames through the shipped models: $RENDER_TRIALS trials -> $OUT/sim_render.json"
colibri-dock sim --perception render --trials "$RENDER_TRIALS" --seed 2026 --render-size "$RENDER_SIZE" \
    --json "$OUT/sim_render.json"
python - "$OUT/sim_render.json" <<'PY'
import json, sys
for t in json.load(open(sys.argv[1]))["trials"]:
    print(f"  trial {t['index']}: {t['outcome']} ({t['reason'] or 'docked'}); safety violations {len(t['violations'])}")
PY
echo "(each estimate reaches the planner 0.1 s after its frame, the tracking rate alone: sim.render.latency_s;"
echo " depth of field, motion blur, eye motion and the instrument are in the frames. 80 such trials docked"
echo " 80/80 with no safety violation (two seeds, 25 min per 40 on 2 cores; with this config's newer settings seed 2026"
echo " again 40/40; with the 2026-12-25 detector 12/12). That is one neutral look: on the generator's randomized"
echo " looks (sim.render.look) the shipped perception docks far less often (28 of 40 on the training look, 8 of 20"
echo " on the shifted look; the rest stopped with no violation): BENCHMARKS.md, Docking from rendered frames, (m)-(r))"
t_shipped=$(( $(date +%s) - t_start ))
echo "(part A took ${t_shipped} s)"
if [[ "$CHAIN" == 0 ]]; then exit 0; fi

echo
echo "B. chain check: render -> train -> export -> evaluate -> dock (NOT the shipped models)"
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

==> demo finished in ${elapsed} s (part A, the shipped models: ${t_shipped} s). Outputs under $OUT:
  shipped      $EVAL/shipped_heldout.json (perception on $HELDOUT), $OUT/sim_render.json (render docking)
  dataset      $DATA  (dataset.json, labels.jsonl, images/ heatmaps/ depth/ masks/)
  preview      $OUT/preview.png
  training     $RUNS/tep, $RUNS/pose  (config.yaml, metrics.jsonl, best.pt, last.pt)
  models       $MODELS  (models.json, tep.onnx, pose.onnx: what colibri-dock --models loads)
  evaluation   $EVAL/tep.json, $EVAL/pose.json, $EVAL/pipeline.json, plots in $EVAL/plots
  simulation   $OUT/sim.json  (summary + every trial)
Re-run to continue (the dataset resumes, each training run gets another budget). Start over: rm -rf $OUT
EOF
