#!/usr/bin/env bash
# The slim rig install, as on a rig PC: a wheel built from this checkout, installed with [dock]
# (no torch, no bpy) into a fresh venv, runs colibri-dock sim-robot, sim, run (tiny untrained
# models exported by the dev venv) and calibrate from a folder outside the checkout.
#   .ci/wheel_smoke.sh PYTHON DEV_PYTHON      (make wheel-smoke; part of make test)
set -euo pipefail
PYTHON=${1:-python3.11}
DEV=${2:-.venv/bin/python}
DEV_PYTHON="$(cd "$(dirname "$DEV")" && pwd)/$(basename "$DEV")"   # absolute, links kept (a venv's python)
ROOT=$(cd "$(dirname "$0")/.." && pwd)
TMP=$(mktemp -d "${TMPDIR:-/tmp}/colibri-wheel.XXXXXX")
SIM_PID=""
cleanup() { [[ -n "$SIM_PID" ]] && kill "$SIM_PID" 2>/dev/null || true; rm -rf "$TMP"; }
trap cleanup EXIT
step() { printf '[wheel-smoke %3ds] %s\n' "$SECONDS" "$*"; }

step "wheel from the checkout (tracked and new files, no build leftovers)"
mkdir -p "$TMP/src"
if git -C "$ROOT" rev-parse --is-inside-work-tree >/dev/null 2>&1; then
  (cd "$ROOT" && git ls-files -z --cached --others --exclude-standard | tar --null -T - -cf -) | tar -xf - -C "$TMP/src"
else  # an exported tree: everything but the environment and outputs
  tar -C "$ROOT" --exclude=./.venv --exclude=./out --exclude=./runs --exclude=./data --exclude=./build \
      --exclude='*.egg-info' --exclude=__pycache__ -cf - . | tar -xf - -C "$TMP/src"
fi
"$DEV_PYTHON" -m pip wheel --quiet --no-deps --no-build-isolation -w "$TMP/dist" "$TMP/src" 2>&1 | grep -v -i warning || true
WHEEL=$(ls "$TMP"/dist/colibridoc-*.whl)
"$DEV_PYTHON" - "$WHEEL" "$ROOT/configs" <<'EOF'
import sys, zipfile
from pathlib import Path
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
want = {"colibri_core/configs/" + p.relative_to(sys.argv[2]).as_posix() for p in Path(sys.argv[2]).rglob("*.yaml")}
missing = sorted(want - names)
assert not missing, f"bundled configs missing from the wheel: {missing}"
print(f"  {Path(sys.argv[1]).name}: {len(names)} files, {len(want)} bundled configs")
EOF

step "fresh venv + pip install '<wheel>[dock]'"
"$PYTHON" -m venv "$TMP/venv"
VBIN="$TMP/venv/bin"
"$VBIN/python" -m pip install --quiet --disable-pip-version-check "$WHEEL[dock]" 2>&1 | grep -v -i warning || true
"$VBIN/python" - <<'EOF'
import importlib.util, importlib.metadata as md
heavy = [m for m in ("torch", "torchvision", "bpy", "segmentation_models_pytorch") if importlib.util.find_spec(m)]
assert not heavy, f"the slim install pulled {heavy}"
print(f"  {len(list(md.distributions()))} distributions, no torch, no bpy")
EOF

step "tiny exported models (dev venv, torch)"
(cd "$ROOT" && OMP_NUM_THREADS=1 "$DEV_PYTHON" .ci/tiny_models.py "$TMP/models" >/dev/null)

mkdir -p "$TMP/work"
cd "$TMP/work"   # no checkout here: everything comes from the installed package
export OMP_NUM_THREADS=1

step "colibri-dock sim-robot (TCP)"
"$VBIN/colibri-dock" sim-robot --tcp 127.0.0.1:0 --max-seconds 300 >sim_robot.out 2>sim_robot.err &
SIM_PID=$!
for _ in $(seq 100); do [[ -s sim_robot.out ]] && break; sleep 0.2; done
URL=$(head -n 1 sim_robot.out)
[[ "$URL" == socket://* ]] || { cat sim_robot.err; echo "sim-robot printed no address"; exit 1; }

step "colibri-dock sim (2 trials)"
"$VBIN/colibri-dock" sim --trials 2 --seed 0 --json sim.json >/dev/null
"$VBIN/python" -c "import json; r = json.load(open('sim.json')); assert r, r"

step "colibri-dock run (replayed frames, the tiny models, the sim-robot)"
"$VBIN/python" -c "
import os, numpy as np, cv2
os.makedirs('frames')
rng = np.random.default_rng(0)
for i in range(3):
    cv2.imwrite(f'frames/{i:06d}.png', rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8))"
set +e
"$VBIN/colibri-dock" run --port "$URL" --camera frames --models "$TMP/models" --assume-enabled --home \
    --max-time 20 --log run.jsonl
code=$?
set -e
[[ $code -le 1 ]] || { echo "run exited $code"; exit 1; }
"$VBIN/python" -c "
import json
recs = [json.loads(x) for x in open('run.jsonl')]
end = recs[-1]
assert recs[0]['type'] == 'header' and recs[0]['perception'] == 'learned', recs[0]
assert end['type'] == 'end' and end['drives_off'] and end['cycles'] >= 1, end"

step "colibri-dock calibrate synth + camera"
"$VBIN/colibri-dock" calibrate synth --out synth --width 320 --height 180 --poses-count 10 >/dev/null
"$VBIN/colibri-dock" calibrate camera --images synth --out camera.yaml >/dev/null
"$VBIN/python" -c "
from colibri_core.camera import CameraModel
cam = CameraModel.from_yaml('camera.yaml')
assert cam.size == (320, 180), cam.size"

kill "$SIM_PID" 2>/dev/null || true
wait "$SIM_PID" 2>/dev/null || true
SIM_PID=""
step "OK"
