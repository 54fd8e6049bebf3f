"""The pose task on the shared engine (overfit), the CLI, export + runtime, evaluations, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pose_fixtures import make_pose_dataset, tiny_camera
from typer.testing import CliRunner

from colibri_core.dataset import DatasetWriter, FrameLabel
from colibri_core.rotations import angle_between_axes, rot6d_from_matrix, rotation_from_axis
from colibri_infer.axis_regressor import AxisRegressor, PoseSpec
from colibri_infer.crops import view_rotation
from colibri_train.cli import app
from colibri_train.engine import TrainOptions, read_metrics, train
from colibri_train.pose.task import PoseTask, load_pose_config

torch.set_num_threads(1)
TINY = {"crop": {"size_px": 48, "input_size": 32, "reference_width": None},
        "augment": {"shift_frac": 0.0, "log_scale": 0.0, "photometric": False}}


@pytest.fixture(scope="module")
def pose_data(module_tmp):
    root = module_tmp("pose")
    return make_pose_dataset(root / "ds", 8, seed=3)


@pytest.fixture(scope="module")
def trained_run(pose_data, module_tmp):
    """Overfit 8 tiny crops through the shared engine (train and val on the same frames)."""
    out = module_tmp("run") / "run"
    cfg = load_pose_config(overrides={"data": {"train": [str(pose_data)], "val": [str(pose_data)]}, **TINY})
    task = PoseTask(cfg)
    torch.manual_seed(0)
    untrained = task.build_model().eval()
    with torch.no_grad():
        start = task.validate(untrained, torch.utils.data.DataLoader(task.datasets()[1], batch_size=8))
    result = train(task, TrainOptions(out=out, steps=60, batch=8, lr=1e-3, val_every=60, log_every=10,
                                      progress=False))
    return out, {**result, "start_mean_deg": start["val_mean_deg"]}


def test_overfit_a_handful_of_crops_brings_the_axis_error_under_a_few_degrees(trained_run):
    out, result = trained_run
    assert result["start_mean_deg"] > 15.0  # the untrained model is far off
    train_lines = [m for m in read_metrics(out) if m["kind"] == "train"]
    assert train_lines[-1]["angle_deg"] < 1.0  # train mode, last 10 steps
    assert result["val_mean_deg"] < 5.0 and result["val_max_deg"] < 8.0  # eval mode, after 60 steps
    assert (out / "best.pt").is_file() and (out / "last.pt").is_file() and (out / "config.yaml").is_file()


def test_checkpoint_regressor_export_onnx_and_eval(trained_run, pose_data, tmp_path):
    out, _ = trained_run
    from colibri_core.dataset import Dataset
    from colibri_train.pose.export import export_pose

    section = export_pose(out / "best.pt", tmp_path / "export")
    assert section["onnx_max_abs_diff"] < 1e-4
    assert section["crop"]["input_size"] == 32 and section["allocentric"] is False
    assert (tmp_path / "export" / "pose.onnx").is_file() and (tmp_path / "export" / "pose.json").is_file()
    ds = Dataset(pose_data)
    r_torch = AxisRegressor.from_checkpoint(out / "best.pt")
    r_onnx = AxisRegressor.from_export(tmp_path / "export", backend="onnx")
    for lab in ds.labels[:4]:
        rgb, tep = ds.image(lab), np.asarray(lab.tep_px)
        a, b = r_torch(rgb, tep, ds.camera), r_onnx(rgb, tep, ds.camera)
        assert np.degrees(angle_between_axes(a.axis_cam, b.axis_cam)) < 0.01
        assert np.degrees(angle_between_axes(a.axis_cam, lab.axis)) < 8.0
        assert 0.0 < a.confidence <= 1.0 and abs(a.confidence - b.confidence) < 1e-3
        assert np.allclose(a.R_cam_trocar[:, 2], a.axis_cam)
    # eval pose through the CLI: table, JSON, plots
    runner = CliRunner()
    r = runner.invoke(app, ["eval", "pose", "--ckpt", str(out / "best.pt"), "--data", str(pose_data),
                            "--json", str(tmp_path / "m.json"), "--plots", str(tmp_path / "plots")])
    assert r.exit_code == 0, r.output
    assert "< 10 deg %" in r.output
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["summary"]["n"] == 8 and m["summary"]["median_deg"] < 5.0
    assert len(m["frames"]) == 8
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "pose_error_hist.png", "pose_error_vs_tilt_conf.png", "pose_gt_vs_pred.png"]
    # the export folder works as --ckpt too (ONNX backend)
    r = runner.invoke(app, ["eval", "pose", "--ckpt", str(tmp_path / "export"), "--data", str(pose_data)])
    assert r.exit_code == 0, r.output


def test_fine_tune_with_init_and_resume_through_the_cli(trained_run, pose_data, tmp_path):
    out, _ = trained_run
    runner = CliRunner()
    run = tmp_path / "ft"
    args = ["pose", "--data", str(pose_data), "--val", str(pose_data), "--out", str(run), "--init",
            str(out / "best.pt"), "--input-size", "32", "--crop-size", "48", "--batch", "4", "--target",
            "allocentric", "--loss", "cosine", "--val-every", "2", "--ckpt-every", "1", "--lr", "1e-4"]
    r = runner.invoke(app, [*args, "--steps", "2"])
    assert r.exit_code == 0, r.output
    assert "best val mean error" in r.output
    # a second start without --resume is refused, nothing overwritten
    r = runner.invoke(app, [*args, "--steps", "3"])
    assert r.exit_code == 2 and "already holds a training run" in r.output
    r = runner.invoke(app, ["pose", "--out", str(run), "--resume", "--steps", "3", "--val-every", "3"])
    assert r.exit_code == 0, r.output
    from colibri_train.checkpoint import load_checkpoint

    ck = load_checkpoint(run / "last.pt", expected_task="pose")
    assert ck["step"] == 3 and ck["config"]["loss"] == "cosine"
    assert ck["config"]["target"] == {"rotation": "allocentric"}


def test_allocentric_runtime_rotates_back_and_flip_confidence():
    cam = tiny_camera()
    tep = np.array([15.0, 80.0])  # far off-centre
    ray = cam.unproject(tep.reshape(1, 2))[0]
    R_view = view_rotation(cam, tep)
    allo = rotation_from_axis([0.0, 0.0, -1.0])  # "pointing back along the viewing ray"

    def infer(x):
        # the same allocentric estimate for the crop and (mirror-symmetric) for its flip
        return np.repeat(rot6d_from_matrix(allo)[None], len(x), axis=0)

    reg = AxisRegressor(infer, PoseSpec(32, 48.0, None, allocentric=True))
    res = reg(np.zeros((96, 128, 3), np.uint8), tep, cam)
    assert np.allclose(res.axis_cam, -ray, atol=1e-9)
    assert np.allclose(R_view @ allo[:, 2], res.axis_cam, atol=1e-9)
    assert res.confidence == pytest.approx(1.0) and res.flip_disagreement_rad == pytest.approx(0.0, abs=1e-9)
    tilted = rotation_from_axis([np.sin(0.3), 0.0, -np.cos(0.3)])

    def infer_inconsistent(x):  # the mirrored crop gives the same tilt direction: 0.6 rad apart after un-mirroring
        return np.repeat(rot6d_from_matrix(tilted)[None], len(x), axis=0)

    res = AxisRegressor(infer_inconsistent, PoseSpec(32, 48.0, None, allocentric=False))(
        np.zeros((96, 128, 3), np.uint8), tep, cam)
    assert res.flip_disagreement_rad == pytest.approx(0.6, abs=1e-9)
    assert res.confidence == pytest.approx(np.exp(-0.6 / np.deg2rad(10)), rel=1e-6)
    with pytest.raises(ValueError, match="camera is 128x96"):
        reg(np.zeros((90, 160, 3), np.uint8), tep, cam)


class _NoisyOracleDetector:
    """A stand-in for the TEP detector: the true TEP plus noise, sometimes nothing."""

    def __init__(self, labels_by_image_sum, rng):
        self.labels, self.rng = labels_by_image_sum, rng

    def __call__(self, rgb):
        from types import SimpleNamespace

        tep = self.labels[int(rgb.sum())]
        if self.rng.random() < 0.1:
            return SimpleNamespace(tep_px=None, confidence=0.0)
        return SimpleNamespace(tep_px=np.asarray(tep) + self.rng.normal(0, 0.5, 2), confidence=0.9)


def test_two_stage_evaluation_with_filters_on_a_sequence(trained_run, tmp_path):
    from colibri_core.dataset import Dataset
    from colibri_train.pipeline_eval import ROWS, evaluate_pipeline_models, write_pipeline_plots

    out, _ = trained_run
    seq = make_pose_dataset(tmp_path / "seq", 10, seed=5, sequence=True)
    ds = Dataset(seq)
    det = _NoisyOracleDetector({int(ds.image(lab).sum()): lab.tep_px for lab in ds.labels}, np.random.default_rng(0))
    res = evaluate_pipeline_models(det, AxisRegressor.from_checkpoint(out / "best.pt"), [str(seq)])
    assert res["n_sequences"] == 1 and res["n_frames_in_sequences"] == 10
    assert res["tep"]["single"]["median_px"] < 2.0
    for row in ROWS:
        assert res["axis"][row]["n"] + res["axis"][row]["missing"] == 10
    # the filters fill the detector's gaps from the window
    assert res["axis"]["two-stage + TEP filter + Markley"]["missing"] <= res["axis"]["two-stage"]["missing"]
    files = write_pipeline_plots(res, tmp_path / "plots")
    assert all(f.is_file() for f in files)


def test_two_stage_cli_with_a_real_tep_checkpoint(trained_run, tmp_path):
    from colibri_train.checkpoint import save_checkpoint
    from colibri_train.tep.model import build_tep_model

    out, _ = trained_run
    seq = make_pose_dataset(tmp_path / "seq", 3, seed=6, sequence=True)
    cfg = {"model": {"encoder": "resnet34", "decoder_channels": [16, 16, 16, 16, 16]}, "image_size": [128, 96]}
    save_checkpoint(tmp_path / "tep.pt", task_name="tep", model=build_tep_model(cfg), step=0, epoch=0, config=cfg,
                    metrics={})
    runner = CliRunner()
    r = runner.invoke(app, ["eval", "--tep", str(tmp_path / "tep.pt"), "--pose", str(out / "best.pt"),
                            "--data", str(seq), "--json", str(tmp_path / "p.json")])
    assert r.exit_code == 0, r.output
    assert "two-stage on" in r.output and "pose only (GT TEP)" in r.output
    p = json.loads((tmp_path / "p.json").read_text())
    assert p["n_frames"] == 3 and p["axis"]["pose only (GT TEP)"]["n"] == 3
    # the same through `eval pipeline`; and the checkpoints swapped give one clear line
    r = runner.invoke(app, ["eval", "pipeline", "--tep", str(out / "best.pt"), "--pose", str(tmp_path / "tep.pt"),
                            "--data", str(seq)])
    assert r.exit_code == 2 and "expected a 'tep' one" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["eval", "pose", "--ckpt", str(tmp_path / "tep.pt"), "--data", str(seq)])
    assert r.exit_code == 2 and "is a 'tep' checkpoint, expected a 'pose' one" in r.output


def test_bad_inputs_give_one_clear_line(pose_data, tmp_path):
    runner = CliRunner()
    cam = tiny_camera()
    tep_only = tmp_path / "tep_only"
    w = DatasetWriter(tep_only, {"camera": cam.to_dict()})
    w.write_frame(FrameLabel(0, {}, [10.0, 10.0], True), image=np.zeros((96, 128, 3), np.uint8))
    cases = [
        (["pose", "--data", str(tep_only), "--out", str(tmp_path / "r1"), "--steps", "1"],
         "no frames with axis labels"),
        (["pose", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r2")], "dataset folder not found"),
        (["pose", "--data", str(pose_data), "--out", str(tmp_path / "r3"), "--target", "sideways"], "target"),
        (["pose", "--data", str(pose_data), "--out", str(tmp_path / "r4"), "--backbone-weights",
          str(tmp_path / "none.pth")], "backbone weights file not found"),
        (["eval", "pose", "--ckpt", str(tmp_path / "none.pt"), "--data", str(pose_data)], "not found"),
        (["eval", "pose", "--ckpt", str(pose_data / "labels.jsonl"), "--data", str(pose_data)],
         "not a readable checkpoint"),
    ]
    for args, msg in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 2, (args, r.output)  # bad input: a usage error
        assert msg in r.output, (args, r.output)
        assert "Traceback" not in r.output
        assert len([ln for ln in r.output.splitlines() if ln.startswith("error:")]) == 1
    assert not (tmp_path / "r1").exists() or not any((tmp_path / "r1").glob("*.pt"))
