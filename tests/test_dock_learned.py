"""Learned perception end to end (exported ONNX models, untrained: mechanics, not accuracy) and
the `render` closed loop (Cycles frames from the robot's pose -> learned perception -> planner)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.schemas import load_trocar_config
from colibri_dock.cameras.base import Frame
from colibri_dock.config import DockConfig
from colibri_dock.perception import make_perception

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory) -> Path:
    """Untrained TEP (resnet18, thin decoder) + pose (32 px crops) checkpoints, exported to ONNX."""
    from colibri_train.checkpoint import save_checkpoint
    from colibri_train.export import export_tep, write_models_json
    from colibri_train.pose_export import export_pose
    from colibri_train.pose_model import AxisNet
    from colibri_train.tep_model import build_tep_model

    root = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    tep_cfg = {"model": {"encoder": "resnet18", "decoder_channels": [16, 16, 16, 16, 16]}, "image_size": [96, 54]}
    save_checkpoint(root / "tep.pt", task_name="tep", model=build_tep_model(tep_cfg), step=0, epoch=0,
                    config=tep_cfg, metrics={})
    pose_cfg = {"model": {"hidden": 32}, "crop": {"size_px": 48, "input_size": 32, "reference_width": None}}
    save_checkpoint(root / "pose.pt", task_name="pose", model=AxisNet(hidden=32), step=0, epoch=0, config=pose_cfg,
                    metrics={})
    out = root / "export"
    sections = {"tep": export_tep(root / "tep.pt", out), "pose": export_pose(root / "pose.pt", out)}
    write_models_json(out, sections)
    return out


def _frames(n: int = 3, size=(96, 54)):
    rng = np.random.default_rng(0)
    W, H = size
    out = []
    for i in range(n):
        rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        rgb[H // 3:H // 2, W // 3:W // 2] = 250  # a bright blob, so the heatmap has a peak somewhere
        out.append(Frame(rgb=rgb, timestamp=0.1 * i, index=i))
    return out


def test_learned_perception_onnx_returns_well_formed_estimates(models_dir):
    camera = CameraModel.from_yaml(default_config_path("camera.yaml"))
    trocar = load_trocar_config().trocar
    cfg = DockConfig().perception
    cfg.learned.backend = "onnx"
    cfg.learned.min_confidence = 0.0   # untrained: accept whatever peak it finds
    cfg.learned.measure_hub = False
    p = make_perception("learned", camera, trocar, cfg, models_dir=str(models_dir))
    ests = [p.process(frame=f, now=f.timestamp) for f in _frames()]
    assert [e.frame_index for e in ests] == [0, 1, 2]
    assert [e.timestamp for e in ests] == pytest.approx([0.0, 0.1, 0.2])
    found = [e for e in ests if e.found]
    assert found, "with min_confidence 0 the detector's peak must be reported"
    for e in found:
        tep = np.asarray(e.tep_px)
        assert tep.shape == (2,) and np.all(np.isfinite(tep))
        # pixels of the calibrated 1280x720 camera, not of the 96x54 frame
        assert -0.5 <= tep[0] <= camera.width - 0.5 and -0.5 <= tep[1] <= camera.height - 0.5
        assert np.linalg.norm(e.axis_cam) == pytest.approx(1.0, abs=1e-6)
        assert 0.0 <= e.confidence <= 1.0
        json.dumps(e.to_json())


def test_onnx_backend_does_not_import_torch(models_dir):
    code = f"""
import sys
import numpy as np
from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.schemas import load_trocar_config
from colibri_dock.cameras.base import Frame
from colibri_dock.config import DockConfig
from colibri_dock.perception import make_perception
cfg = DockConfig().perception
cfg.learned.backend = "onnx"
cfg.learned.min_confidence = 0.0
p = make_perception("learned", CameraModel.from_yaml(default_config_path("camera.yaml")),
                    load_trocar_config().trocar, cfg, models_dir={str(models_dir)!r})
e = p.process(frame=Frame(np.full((54, 96, 3), 128, np.uint8), 0.0, 0), now=0.0)
print("TORCH" if "torch" in sys.modules else "NO_TORCH", e.found)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "NO_TORCH" in r.stdout, r.stdout


def test_sim_render_closes_the_loop_through_cycles_frames_and_the_exported_models(models_dir, tmp_path):
    """`colibri-dock sim --perception render`: a few control cycles at 96x54, 1 spp (success is
    not expected with untrained models)."""
    from typer.testing import CliRunner

    from colibri_dock.cli import app
    from colibri_dock.logging_jsonl import read_log

    cfg = tmp_path / "dock.yaml"
    cfg.write_text("sim: {time_limit_s: 0.1}\nperception: {learned: {min_confidence: 0.0, measure_hub: false}}\n")
    r = CliRunner().invoke(app, ["sim", "--perception", "render", "--trials", "1", "--models", str(models_dir),
                                 "--config", str(cfg), "--render-size", "96x54", "--render-samples", "1",
                                 "--log-dir", str(tmp_path / "logs"), "--json", str(tmp_path / "s.json")])
    assert r.exit_code == 0, r.output
    records = read_log(tmp_path / "logs" / "trial_0000.jsonl")
    header = next(x for x in records if x["type"] == "header")
    assert header["perception"] == "render"
    cycles = [x for x in records if x["type"] == "cycle"]
    assert len(cycles) >= 3
    ests = [c["estimate"] for c in cycles if c["estimate"] is not None]
    assert len(ests) >= 3 and [e["frame"] for e in ests] == list(range(len(ests)))
    # the learned perception's output (an untrained detector's peak), in full-resolution pixels
    assert any(e["found"] and e["tep_px"] is not None for e in ests)
    assert (tmp_path / "s.json").is_file()
