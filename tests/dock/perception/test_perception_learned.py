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
def models_dir(module_tmp) -> Path:
    """Untrained TEP (resnet18, thin decoder) + pose (32 px crops) checkpoints, exported to ONNX."""
    from colibri_train.checkpoint import save_checkpoint
    from colibri_train.export import export_tep, write_models_json
    from colibri_train.pose.export import export_pose
    from colibri_train.pose.model import AxisNet
    from colibri_train.tep.model import build_tep_model

    root = module_tmp("models")
    torch.manual_seed(0)
    tep_cfg = {"model": {"encoder": "resnet18", "decoder_channels": [16, 16, 16, 16, 16]}, "image_size": [96, 54]}
    save_checkpoint(root / "tep.pt", task_name="tep", model=build_tep_model(tep_cfg), step=0, epoch=0,
                    config=tep_cfg, metrics={})
    pose_cfg = {"model": {"hidden": 32}, "crop": {"size_px": 48, "input_size": 32, "reference_width": None}}
    save_checkpoint(root / "pose.pt", task_name="pose", model=AxisNet(hidden=32), step=0, epoch=0, config=pose_cfg,
                    metrics={})
    out = root / "export"
    sections = {"tep": export_tep(root / "tep.pt", out, check=False),
                "pose": export_pose(root / "pose.pt", out, check=False)}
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


def test_the_runtime_decides_the_whole_frame_fallback(models_dir, tmp_path):
    """perception.learned.whole_frame_fallback: null keeps the export's choice, true / false override
    it (the rig default is false: a whole 1280x720 pass blocks a CPU loop for seconds)."""
    import json
    import shutil

    camera = CameraModel.from_yaml(default_config_path("camera.yaml"))
    trocar = load_trocar_config().trocar
    on = tmp_path / "fallback_on"
    shutil.copytree(models_dir, on)
    meta = json.loads((on / "models.json").read_text())
    meta["tep"]["coarse_to_fine"] = {**(meta["tep"].get("coarse_to_fine") or {}), "enabled": True, "fallback": True}
    (on / "models.json").write_text(json.dumps(meta))
    for setting, folder, expected in [(None, on, True), (False, on, False), (True, models_dir, True),
                                      (None, models_dir, False)]:
        cfg = DockConfig().perception
        cfg.learned.whole_frame_fallback = setting
        p = make_perception("learned", camera, trocar, cfg, models_dir=str(folder))
        assert p.detector.coarse_fallback is expected, (setting, folder)
    assert DockConfig().perception.learned.whole_frame_fallback is None
    from colibri_dock.config import load_dock_config

    assert load_dock_config().perception.learned.whole_frame_fallback is False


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


def test_learned_perception_reports_the_tip_in_the_calibrated_cameras_pixels(models_dir):
    """The tip detector runs on the frame as given (here 96x54) on every tip_every-th frame, with or
    without a TEP; its pixel comes back in the 1280x720 camera's pixels (pixel-centre scaling)."""
    from colibri_core.transforms import load_transform_yaml
    from colibri_dock.perception.tip import TipDetector, TipObservation

    camera = CameraModel.from_yaml(default_config_path("camera.yaml"))
    cfg = DockConfig().perception
    cfg.learned.backend, cfg.learned.measure_hub, cfg.learned.tip_every = "onnx", False, 2
    T_tool_cam = load_transform_yaml(default_config_path("hand_eye.yaml"))
    seen_sizes = []

    class FixedTip:
        def detect(self, rgb):
            seen_sizes.append(rgb.shape[:2])
            return TipObservation(tip_px=np.array([47.5, 30.0]), score=2.0, shaft_dir_px=np.array([0.0, 1.0]))

    for min_conf in (0.0, 1.0):  # found / not found (an untrained peak is never fully confident)
        cfg.learned.min_confidence = min_conf
        p = make_perception("learned", camera, load_trocar_config().trocar, cfg, models_dir=str(models_dir),
                            T_tool_cam=T_tool_cam)
        assert isinstance(p.tip_detector, TipDetector)  # built from the calibrated hand-eye
        p.tip_detector = FixedTip()
        ests = [p.process(frame=f, now=f.timestamp) for f in _frames(4)]
        assert all(e.found == (min_conf == 0.0) for e in ests)
        tips = [e.tip_px for e in ests]
        assert tips[1] is None and tips[3] is None  # every 2nd frame
        np.testing.assert_allclose(tips[0], [(47.5 + 0.5) * 1280 / 96 - 0.5, (30.0 + 0.5) * 720 / 54 - 0.5])
        assert ests[0].to_json()["tip_px"] == pytest.approx(list(tips[0]))
    assert seen_sizes == [(54, 96)] * 4
    # it stops looking once it found the tip tip_frames times (the planner's correction is frozen then)
    cfg.learned.tip_every, cfg.learned.tip_frames = 1, 3
    p = make_perception("learned", camera, load_trocar_config().trocar, cfg, models_dir=str(models_dir),
                        T_tool_cam=T_tool_cam)
    p.tip_detector = FixedTip()
    assert [p.process(frame=f, now=f.timestamp).tip_px is not None for f in _frames(5)] == [True] * 3 + [False] * 2
    p.reset()
    assert p.process(frame=_frames(1)[0], now=0.0).tip_px is not None
    # the planner no longer uses sightings (frozen / approaching): the detector is not called at all
    p.want_tip(False)
    calls = len(seen_sizes)
    assert p.process(frame=_frames(1)[0], now=0.1).tip_px is None and len(seen_sizes) == calls
    cfg.learned.measure_tip = False
    assert make_perception("learned", camera, load_trocar_config().trocar, cfg, models_dir=str(models_dir),
                           T_tool_cam=T_tool_cam).tip_detector is None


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


def test_sim_render_closes_the_loop_through_cycles_frames_and_the_exported_models(models_dir, tmp_path, capfd):
    """`colibri-dock sim --perception render`: a few control cycles at 64x36, 1 spp, resampled
    to the detector's 96x54 (success is not expected with untrained models)."""
    from typer.testing import CliRunner

    from colibri_dock.cli import app
    from colibri_dock.logging_jsonl import read_log

    cfg = tmp_path / "dock.yaml"
    # latency 0: an estimate every cycle, however busy the machine (the measured latency: test_dock_render_loop)
    cfg.write_text("sim: {time_limit_s: 0.1, render: {latency_s: 0.0}}\n"
                   "perception: {learned: {min_confidence: 0.0, measure_hub: false}}\n")
    r = CliRunner().invoke(app, ["sim", "--perception", "render", "--trials", "1", "--models", str(models_dir),
                                 "--config", str(cfg), "--render-size", "64x36", "--render-samples", "1",
                                 "--log-dir", str(tmp_path / "logs"), "--json", str(tmp_path / "s.json")])
    assert r.exit_code == 0, r.output
    records = read_log(tmp_path / "logs" / "trial_0000.jsonl")
    header = next(x for x in records if x["type"] == "header")
    assert header["perception"] == "render"
    cycles = [x for x in records if x["type"] == "cycle"]
    assert len(cycles) >= 3
    ests = [c["estimate"] for c in cycles if c["estimate"] is not None]
    frames = [e["frame"] for e in ests]
    assert len(ests) >= 3 and frames == list(range(len(frames)))
    # the learned perception's output (an untrained detector's peak), in full-resolution pixels
    assert any(e["found"] and e["tep_px"] is not None for e in ests)
    assert (tmp_path / "s.json").is_file()
    assert "Saved:" not in capfd.readouterr().out   # Blender's per-render line is silenced


def test_sim_render_with_a_look_draws_each_trial_from_the_generator_config(models_dir, tmp_path):
    """``sim.render.look``: the trials render with a generator config's randomized look (here its
    backgrounds from a folder of photographs); a folder with an unreadable image is one line
    before any trial, not a traceback after one."""
    import cv2
    from typer.testing import CliRunner

    from colibri_dock.cli import app
    from colibri_dock.logging_jsonl import read_log

    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(photos / f"p{i}.png"), rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    look = tmp_path / "look.yaml"
    look.write_text(f"background: {{folder: {photos}, procedural_fraction: 0.0}}\n"
                    "post: {noise_fraction: 1.0, jpeg_fraction: 1.0}\n")
    cfg = tmp_path / "dock.yaml"
    cfg.write_text(f"sim: {{time_limit_s: 0.1, render: {{latency_s: 0.0, look: {look}}}}}\n"
                   "perception: {learned: {min_confidence: 0.0, measure_hub: false}}\n")
    args = ["sim", "--perception", "render", "--trials", "1", "--models", str(models_dir), "--config", str(cfg),
            "--render-size", "64x36", "--render-samples", "1"]
    r = CliRunner().invoke(app, [*args, "--log-dir", str(tmp_path / "logs")])
    assert r.exit_code == 0, r.output
    header = next(x for x in read_log(tmp_path / "logs" / "trial_0000.jsonl") if x["type"] == "header")
    assert header["config"]["sim"]["render"]["look"] == str(look)
    assert len([x for x in read_log(tmp_path / "logs" / "trial_0000.jsonl") if x["type"] == "cycle"]) >= 3
    (photos / "broken.png").write_bytes(b"not an image")
    r = CliRunner().invoke(app, [*args, "--log-dir", str(tmp_path / "logs2")])
    assert r.exit_code == 2 and "broken.png" in r.output and "Traceback" not in r.output, r.output
    assert not (tmp_path / "logs2" / "trial_0000.jsonl").exists()


class _BlobNet:
    """A stand-in network: the 'heatmap' is a Gaussian-blurred red channel (peak on the bright
    red spot), so the detector's window / frame coordinate bookkeeping can be checked exactly."""

    name = "blob"

    def __call__(self, x: np.ndarray) -> np.ndarray:
        import cv2

        r = x[0, 0] * (x[0, 0] > 0.9)
        return cv2.GaussianBlur(r, (0, 0), 2.0)[None, None] / max(float(r.max()), 1e-6) if r.max() > 0 \
            else np.zeros_like(x[:, :1])


def _spot_frame(u: int, v: int, W: int = 320, H: int = 180) -> np.ndarray:
    rgb = np.full((H, W, 3), 40, np.uint8)
    rgb[v - 1:v + 2, u - 1:u + 2] = (255, 40, 40)
    return rgb


def test_detect_roi_reports_full_frame_pixels_and_matches_the_whole_frame_pass():
    from colibri_infer.tep_detector import TepDetector

    det = TepDetector(_BlobNet(), expected_size=(320, 180), coarse_to_fine=False)
    rgb = _spot_frame(201, 67)
    full = det(rgb)
    roi = det.detect_roi(rgb, centre_px=(180.0, 80.0), size=64)
    assert full.found and roi.found
    assert np.allclose(full.tep_px, [201, 67], atol=0.5)
    assert np.allclose(roi.tep_px, full.tep_px, atol=0.05)
    assert roi.heatmap.shape == (180, 320) and roi.heatmap[:, :100].max() == 0.0  # zero outside the window
    # a window clamped at the frame border still reports frame pixels
    edge = det.detect_roi(_spot_frame(5, 5), centre_px=(0.0, 0.0), size=(48, 32))
    assert np.allclose(edge.tep_px, [5, 5], atol=0.5)
    # the spot outside the window: not found there
    assert not det.detect_roi(rgb, centre_px=(40.0, 40.0), size=48).found


def test_tracking_uses_the_roi_then_falls_back_to_the_whole_frame(models_dir):
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.learned import LearnedPerception
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_infer.tep_detector import TepDetector

    camera = CameraModel.from_yaml(default_config_path("camera.yaml"))
    det = TepDetector(_BlobNet(), expected_size=(320, 180), coarse_to_fine=False)
    reg = AxisRegressor.from_export(models_dir, backend="onnx", flip_check=False)
    cfg = LearnedPerceptionConfig(filter_frames=1, min_confidence=0.3, measure_hub=False, tracking=True,
                                  tracking_roi_px=64, tracking_full_every=4, fit={"enabled": False})
    p = LearnedPerception(camera, load_trocar_config().trocar, det, reg, cfg)
    tep = []
    for i in range(6):  # the spot drifts 2 px per frame: the ROI follows it
        e = p.process(frame=Frame(_spot_frame(150 + 2 * i, 90), i / 30, i), now=i / 30)
        tep.append(e.tep_px)
        assert e.found
    assert p.passes == {"full": 2, "roi": 4}  # frame 0 (nothing tracked) and frame 5 (every 4)
    s = camera.width / 320
    assert np.allclose(tep[3], [(156 + 0.5) * s - 0.5, (90 + 0.5) * s - 0.5], atol=0.5 * s)
    # the spot jumps out of the ROI: the ROI finds nothing, the whole frame does (same frame)
    e = p.process(frame=Frame(_spot_frame(40, 30), 6 / 30, 6), now=6 / 30)
    assert e.found and p.passes == {"full": 3, "roi": 4}
    assert np.allclose(e.tep_px, [(40 + 0.5) * s - 0.5, (30 + 0.5) * s - 0.5], atol=0.5 * s)


def test_hub_fit_runs_on_every_nth_frame_and_is_scaled(models_dir, monkeypatch):
    import colibri_dock.perception.learned as learned_mod
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.hub_fit import _HubFit
    from colibri_dock.perception.learned import LearnedPerception
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_infer.tep_detector import TepDetector

    calls = []

    def fake_fit(rgb, cam, tep, axis, trocar, optics=None, axis_search_deg=0.0):
        calls.append(rgb.shape)
        return _HubFit(40.0, 0.9, "")   # major axis in the pixels of the (320-wide) frame, quality, no refusal

    monkeypatch.setattr(learned_mod, "_hub_fit", fake_fit)
    camera = CameraModel.from_yaml(default_config_path("camera.yaml"))
    det = TepDetector(_BlobNet(), expected_size=(320, 180), coarse_to_fine=False)
    reg = AxisRegressor.from_export(models_dir, backend="onnx", flip_check=False)
    cfg = LearnedPerceptionConfig(filter_frames=1, min_confidence=0.3, measure_hub=True, tracking=False,
                                  hub_every=2, hub_scale=0.985, fit={"enabled": False})
    p = LearnedPerception(camera, load_trocar_config().trocar, det, reg, cfg)
    ests = [p.process(frame=Frame(_spot_frame(150, 90), i / 30, i), now=i / 30) for i in range(5)]
    assert len(calls) == 3                                   # frames 0, 2, 4
    hubs = [e.hub_major_px for e in ests]
    assert hubs[1] is None and hubs[3] is None
    assert hubs[0] == pytest.approx(40.0 * 0.985 * camera.width / 320)   # calibrated, full-resolution pixels
    # a frame larger than the detector's input: the fit runs on the frame as captured, with the TEP
    # and the camera in its pixels, and the result is scaled from there
    calls.clear()
    seen = []
    monkeypatch.setattr(learned_mod, "_hub_fit", lambda rgb, cam, tep, axis, trocar, optics=None, axis_search_deg=0.0: (
        seen.append((rgb.shape, cam.width, np.asarray(tep).copy())) or _HubFit(80.0, 0.9, "")))
    p.reset()
    big = np.full((360, 640, 3), 40, np.uint8)
    big[178:184, 298:304] = (255, 40, 40)   # the 320x180 spot at (150, 90) at twice the size
    e = p.process(frame=Frame(big, 0.0, 0), now=0.0)
    (shape, cam_w, tep_raw), = seen
    assert shape == (360, 640, 3) and cam_w == 640
    np.testing.assert_allclose(tep_raw, [300.5, 180.5], atol=1.5)
    assert e.hub_major_px == pytest.approx(80.0 * 0.985 * camera.width / 640)


def test_the_hub_axis_search_runs_off_the_tip_and_seeds_the_model_fit(models_dir, monkeypatch):
    """``hub_axis_search_deg``: the hub fit searches the axis around the network's unless the
    calibrated tip lies over the hub (it hides the edges the search scores); the model fit is seeded
    with the axis it found, and the size of the same frame is that one hub fit (not a second)."""
    from types import SimpleNamespace

    import colibri_dock.perception.learned as learned_mod
    import colibri_dock.perception.trocar_fit as trocar_fit_mod
    from colibri_core.transforms import invert_T
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.hub_fit import _HubFit
    from colibri_dock.perception.learned import LearnedPerception
    from colibri_dock.perception.trocar_fit import TrocarFitResult
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_infer.tep_detector import TepDetector

    found = np.array([0.1, 0.3, -0.95]) / np.linalg.norm([0.1, 0.3, -0.95])
    searches, seeds = [], []
    monkeypatch.setattr(learned_mod, "_hub_fit", lambda rgb, cam, tep, axis, trocar, optics=None, axis_search_deg=0.0: (
        searches.append(axis_search_deg)
        or _HubFit(40.0, 0.9, "", distance_mm=45.0, axis_cam=found, searched=axis_search_deg > 0)))
    monkeypatch.setattr(trocar_fit_mod, "fit_trocar", lambda rgb, cam, tep, axis, dist, **kw: (
        seeds.append(np.asarray(axis, float)) or TrocarFitResult(False, "weak edge support")))
    camera = CameraModel.from_yaml(default_config_path("camera.yaml"))
    det = TepDetector(_BlobNet(), expected_size=(320, 180), coarse_to_fine=False)
    reg = AxisRegressor.from_export(models_dir, backend="onnx", flip_check=False)
    cfg = LearnedPerceptionConfig(filter_frames=1, min_confidence=0.3, measure_hub=True, tracking=False,
                                  hub_every=1, hub_axis_search_deg=24.0, measure_tip=False)
    p = LearnedPerception(camera, load_trocar_config().trocar, det, reg, cfg)

    def tip_at(px) -> SimpleNamespace:   # a tip detector whose calibrated hand-eye puts the tip at ``px``
        T_cam_tool = np.eye(4)
        T_cam_tool[:3, 3] = camera.unproject(np.asarray(px, float)[None])[0] * 38.0
        return SimpleNamespace(T_tool_cam=invert_T(T_cam_tool), detect=lambda rgb: None)

    tep_full = np.array([(150 + 0.5) * 4 - 0.5, (90 + 0.5) * 4 - 0.5])   # the spot's pixel at 1280x720
    for tip_px, want in ((tep_full + [300.0, 0.0], 24.0), (tep_full + [20.0, -10.0], 0.0), (None, 24.0)):
        p.tip_detector = None if tip_px is None else tip_at(tip_px)
        searches.clear(), seeds.clear()
        p.reset()
        e = p.process(frame=Frame(_spot_frame(150, 90), 0.0, 0), now=0.0)
        assert e.found and searches == [want]                     # one hub fit on the frame: seed and size
        np.testing.assert_allclose(seeds[0], found)               # the model fit starts from the hub's axis
        assert e.hub_major_px == pytest.approx(40.0 * camera.width / 320)


@pytest.mark.parametrize("blur_px, expected", [(2.0, 50.0 * 0.99), (9.0, None)])
def test_the_model_fits_hub_size_gets_the_same_calibration_and_is_refused_when_defocused(monkeypatch, blur_px,
                                                                                       expected):
    """hub_scale calibrates every hub size the planner gets: the hub fit's and the trocar-model fit's."""
    from types import SimpleNamespace

    import colibri_dock.perception.hub_fit as hub_fit_mod
    from colibri_dock.config import LearnedPerceptionConfig
    from colibri_dock.perception.learned import LearnedPerception

    monkeypatch.setattr(hub_fit_mod, "hub_edge_blur_px", lambda *a, **k: blur_px)
    stub = SimpleNamespace(cfg=LearnedPerceptionConfig(hub_scale=0.99), trocar=load_trocar_config().trocar,
                           optics=None, _hub_refused="")
    fit = SimpleNamespace(hub_major_px=50.0, tep_cam_mm=[0.0, 0.0, 40.0], axis_cam=[0.0, 0.3, -1.0])
    size = LearnedPerception._focused_size(stub, np.zeros((8, 8, 3), np.uint8), None, fit)
    assert size == (None if expected is None else pytest.approx(expected))
    assert ("defocused" in stub._hub_refused) == (expected is None)
