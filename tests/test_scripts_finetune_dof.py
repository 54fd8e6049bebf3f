"""``scripts/finetune_dof.sh`` (the shipped models' second stage) end to end at a tiny size: 6 fine-tune
frames through the camera's optics, 2 steps of the TEP detector's training from an export folder (the
shipped models without their int8 file, as stage 1 leaves them), the export into a copy of that folder
(the axis regressor kept) and the int8 regressor made for it; then a rerun, which resumes (renders
skipped, the training from its ``last.pt``, the int8 file kept).

It checks the recipe's seams (the render config, the flags each command takes, what the folder keeps),
not accuracy.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.blender

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _stage1_export(dst: Path) -> dict:
    """The shipped models as stage 1 exports them: tep + pose, no int8 file."""
    shutil.copytree(ROOT / "models", dst)
    meta = json.loads((dst / "models.json").read_text())
    (dst / meta.pop("pose_int8")["file"]).unlink()
    meta["files"].pop("pose_int8.onnx")
    meta["total_size_bytes"] = sum(f["size_bytes"] for f in meta["files"].values())
    (dst / "models.json").write_text(json.dumps(meta, indent=1))
    return meta


def _run(tmp: Path, models: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", DATA=str(tmp / "data"),
               RUNS=str(tmp / "runs"), INIT=str(tmp / "stage1"), MODELS=str(models or tmp / "models"), FRAMES="6",
               CALIB_FRAMES="8", TEP_STEPS="2", BUDGET_S="900", OMP_NUM_THREADS="1")
    return subprocess.run(["bash", str(ROOT / "scripts" / "finetune_dof.sh")], capture_output=True, text=True,
                          env=env, timeout=1200)


def test_finetune_dof_script_exports_the_detector_keeps_the_regressor_and_resumes(tmp_path):
    stage1 = _stage1_export(tmp_path / "stage1")
    first = _run(tmp_path)
    assert first.returncode == 0, f"exit {first.returncode}\n{first.stdout[-3000:]}\n{first.stderr[-3000:]}"
    models = tmp_path / "models"
    meta = json.loads((models / "models.json").read_text())
    assert set(meta["files"]) == {"tep.onnx", "pose.onnx", "pose_int8.onnx"}
    for name, rec in meta["files"].items():   # the loader's check: each file's recorded sha256
        assert hashlib.sha256((models / name).read_bytes()).hexdigest() == rec["sha256"], name
    assert meta["tep"]["step"] == 2
    trained_on = [d["path"] for d in meta["tep"]["training"]["datasets"] if d["role"] == "train"]
    assert trained_on == [str(tmp_path / "data" / "dof720")]
    assert meta["tep"]["sha256"] != stage1["tep"]["sha256"]
    assert meta["pose"]["sha256"] == stage1["pose"]["sha256"]          # the axis regressor kept as it was
    assert meta["pose_int8"]["quantized_from"]["sha256"] == meta["pose"]["sha256"]
    assert len((tmp_path / "data" / "dof720" / "labels.jsonl").read_text().splitlines()) == 6

    again = _run(tmp_path)
    assert again.returncode == 0, f"rerun exit {again.returncode}\n{again.stderr[-3000:]}"
    assert "0 frame(s) written, 6 already present" in again.stdout
    assert "made from this pose.onnx already (kept)" in again.stdout
    # exit 0 again: the training was resumed (a run folder without --resume is refused), at its last step
    assert json.loads((models / "models.json").read_text())["tep"]["step"] == 2


def test_finetune_dof_script_refuses_to_replace_a_folder_that_is_not_an_export(tmp_path):
    not_models = tmp_path / "mine"
    not_models.mkdir()
    (not_models / "notes.txt").write_text("keep me")
    res = _run(tmp_path, models=not_models)
    assert res.returncode == 2
    assert "not an export" in res.stderr and str(not_models) in res.stderr
    assert (not_models / "notes.txt").read_text() == "keep me"
    assert not (tmp_path / "data").exists() and not (tmp_path / "runs").exists()   # nothing done
