"""The whole chain on real generator output: ``colibri-gen render`` -> ``verify`` ->
``colibri-train tep`` / ``pose`` -> ``export`` -> ``eval`` -> the runtime classes the docking
side loads (``TepDetector.from_export``, ``AxisRegressor.from_export``).

Tiny on purpose (8 frames at 160x90, 1 sample, 3 training steps): it checks the seams (files
where the docs say, sizes that are not multiples of 32, the dataset camera carried through to
the crops and the allocentric correction, negatives kept as negatives), not accuracy.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from colibri_core.camera import CameraModel
from colibri_core.dataset import Dataset, read_exr
from colibri_core.rotations import angle_between_axes

pytestmark = pytest.mark.blender

torch.set_num_threads(1)
BIN = Path(sys.executable).parent
W, H, COUNT, SEED = 160, 90, 8, 0


def _gen(*args, timeout: int = 240) -> subprocess.CompletedProcess:
    p = subprocess.run([str(BIN / "colibri-gen"), *map(str, args)], capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, f"colibri-gen {args[0]} exit {p.returncode}: {p.stderr[-2000:]}"
    return p


def _train(*args) -> str:
    """``colibri-train ARGS`` in this process (the console script's Typer app; saves the torch import)."""
    from colibri_train.cli import app

    res = CliRunner().invoke(app, [str(a) for a in args])
    assert res.exit_code == 0, f"colibri-train {' '.join(map(str, args))}: exit {res.exit_code}\n{res.output[-3000:]}" \
        + (f"\n{res.exception!r}" if res.exception else "")
    return res.output


def _config_with_hard_cases(path: Path) -> Path:
    """The bundled generator config with a larger share of hard cases (``tep_visible: false``
    frames), so 8 frames surely hold negatives."""
    import yaml

    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "configs" / "gen" / "default.yaml").read_text())
    if "hard_cases" in cfg:
        cfg["hard_cases"].update(out_of_frame=0.25, occluded_by_instrument=0.25)
    else:  # the earlier schema
        cfg["pose"]["hard_case_fraction"] = 0.5
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.fixture(scope="module")
def chain(module_tmp) -> dict:
    root = module_tmp("chain")
    ds, runs, models = root / "ds", root / "runs", root / "models"
    _gen("render", "--out", ds, "--config", _config_with_hard_cases(root / "gen.yaml"), "--count", COUNT,
         "--seed", SEED, "--width", W, "--height", H, "--samples", 1, "--workers", 1, "--quiet")
    verify = _gen("verify", ds)
    _train("tep", "--data", ds, "--out", runs / "tep", "--steps", 3, "--batch", 2, "--encoder", "resnet18",
           "--input-size", "64x64", "--val-every", 3, "--no-progress")
    _train("pose", "--data", ds, "--out", runs / "pose", "--steps", 3, "--batch", 2, "--input-size", 32,
           "--target", "allocentric", "--val-every", 3, "--no-progress")
    _train("export", "--tep", runs / "tep" / "best.pt", "--pose", runs / "pose" / "best.pt", "--out", models)
    _train("eval", "tep", "--ckpt", runs / "tep" / "best.pt", "--data", ds, "--json", root / "eval_tep.json",
           "--plots", root / "plots")
    _train("eval", "pose", "--ckpt", models, "--data", ds, "--json", root / "eval_pose.json")
    _train("eval", "pipeline", "--tep", runs / "tep" / "best.pt", "--pose", runs / "pose" / "best.pt", "--data", ds,
           "--consecutive", "--json", root / "eval_pipe.json", "--plots", root / "plots")
    return {"root": root, "ds": ds, "runs": runs, "models": models, "verify": verify.stdout}


def _labels(ds: Path) -> list[dict]:
    return [json.loads(ln) for ln in (ds / "labels.jsonl").read_text().splitlines() if ln.strip()]


def test_dataset_is_complete_verified_and_has_a_negative(chain):
    ds = chain["ds"]
    assert "OK" in chain["verify"]
    labels = _labels(ds)
    assert [lab["frame_id"] for lab in labels] == list(range(COUNT))
    for sub in ("images", "heatmaps", "depth", "masks"):
        assert len(list((ds / sub).iterdir())) == COUNT, sub
    meta = json.loads((ds / "dataset.json").read_text())
    assert (meta["camera"]["width"], meta["camera"]["height"]) == (W, H)
    # the checks below need at least one negative (a quarter of the frames are hard cases)
    assert any(not lab["tep_visible"] for lab in labels), "no tep_visible: false frame in the tiny set"
    assert any(lab["tep_visible"] for lab in labels)


def test_run_folders_and_export_files_are_where_the_docs_say(chain):
    runs, models = chain["runs"], chain["models"]
    for run in ("tep", "pose"):
        for name in ("config.yaml", "metrics.jsonl", "last.pt", "best.pt"):
            assert (runs / run / name).is_file(), f"{run}/{name}"
        ck = torch.load(runs / run / "best.pt", weights_only=True)
        assert ck["format"] == "colibridoc-checkpoint" and ck["task"] == run
    meta = json.loads((models / "models.json").read_text())
    assert meta["format"] == "colibridoc-models"
    assert (models / meta["tep"]["file"]).is_file() and (models / meta["pose"]["file"]).is_file()
    assert meta["tep"]["input_size_policy"]["expected_image_size"] == [W, H]
    assert meta["tep"]["onnx_vs_torch_max_abs_diff"] < 1e-2 and meta["pose"]["onnx_max_abs_diff"] < 1e-2
    import hashlib

    for sec in ("tep", "pose"):  # both models carry their file's hash (the runtime can check what it loads)
        assert meta[sec]["sha256"] == hashlib.sha256((models / meta[sec]["file"]).read_bytes()).hexdigest()
    assert meta["pose"]["allocentric"] is True
    for name in ("tep_offsets_subpixel.png", "tep_error_hist_subpixel.png", "pipeline_axis_error_hist.png",
                 "pipeline_tep_error_hist.png"):
        assert (chain["root"] / "plots" / name).is_file(), name
    # the saved configs name the dataset by an absolute path (a --resume works from any directory)
    import yaml

    for run in ("tep", "pose"):   # one config shape: data.train
        paths = yaml.safe_load((runs / run / "config.yaml").read_text())["task_config"]["data"]["train"]
        assert paths and all(Path(p).is_absolute() and Path(p) == chain["ds"].resolve() for p in paths), paths


def test_exported_runtimes_run_on_a_dataset_frame_at_the_dataset_resolution(chain):
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_infer.tep_detector import DetectorError, TepDetector

    ds = Dataset(chain["ds"])
    lab = next(lab for lab in ds.labels if lab.tep_visible)
    rgb = ds.image(lab)
    assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
    det = TepDetector.from_export(chain["models"])
    res = det(rgb)
    assert res.heatmap.shape == (H, W) and np.all(np.isfinite(res.heatmap))
    assert res.heatmap.min() >= 0.0 and res.heatmap.max() <= 1.0 and 0.0 <= res.confidence <= 1.0
    if res.found:
        assert res.tep_px.shape == (2,) and -0.5 <= res.tep_px[0] <= W - 0.5 and -0.5 <= res.tep_px[1] <= H - 0.5
    with pytest.raises(DetectorError):  # another size is refused with one line, not silently mis-detected
        det(np.zeros((H + 6, W, 3), np.uint8))
    # ONNX export vs its checkpoint on a real frame
    ref = TepDetector.from_checkpoint(chain["runs"] / "tep" / "best.pt")(rgb)
    assert np.max(np.abs(ref.heatmap - res.heatmap)) < 1e-3

    reg = AxisRegressor.from_export(chain["models"])
    out = reg(rgb, np.asarray(lab.tep_px), ds.camera)
    assert out.axis_cam.shape == (3,) and abs(np.linalg.norm(out.axis_cam) - 1) < 1e-9
    assert np.allclose(out.R_cam_trocar.T @ out.R_cam_trocar, np.eye(3), atol=1e-9)
    assert np.allclose(out.R_cam_trocar[:, 2], out.axis_cam, atol=1e-9) and 0.0 <= out.confidence <= 1.0
    torch_reg = AxisRegressor.from_checkpoint(chain["runs"] / "pose" / "best.pt")
    assert np.degrees(angle_between_axes(torch_reg(rgb, np.asarray(lab.tep_px), ds.camera).axis_cam,
                                         out.axis_cam)) < 0.05


def test_dataset_camera_is_the_one_training_and_eval_use(chain):
    """The pose crops and the allocentric correction use dataset.json's camera (scaled, distorted),
    not configs/camera.yaml; a changed camera in dataset.json changes them."""
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_infer.crops import view_rotation
    from colibri_train.data import collect_frames
    from colibri_train.pose.task import PoseCropDataset, load_pose_config

    ds_path = chain["ds"]
    meta = json.loads((ds_path / "dataset.json").read_text())
    cam = CameraModel.from_dict(meta["camera"])
    rig = CameraModel.from_yaml(Path(__file__).resolve().parents[1] / "configs" / "camera.yaml")
    assert (rig.width, rig.height) != (W, H)  # the dataset camera is the rig camera rescaled to the render size
    assert np.allclose(cam.K, rig.scaled(W, H).K) and np.allclose(cam.dist, rig.dist)
    lab = next(lab for lab in Dataset(ds_path).labels if lab.tep_visible)
    t = np.asarray(lab.t_cam_trocar_mm)
    assert np.allclose(cam.project(t[None])[0], lab.tep_px, atol=1e-3)

    # a copy whose dataset.json carries another camera (principal point moved by 8 px)
    moved = chain["root"] / "ds_moved"
    shutil.copytree(ds_path, moved)
    meta2 = json.loads((moved / "dataset.json").read_text())
    meta2["camera"]["K"][0][2] += 8.0
    (moved / "dataset.json").write_text(json.dumps(meta2))
    cfg = load_pose_config(overrides={"data": {"train": [str(ds_path)]}, "target": {"rotation": "allocentric"},
                                      "crop": {"input_size": 32}})
    for root, want in ((ds_path, cam), (moved, CameraModel.from_dict(meta2["camera"]))):
        recs = collect_frames([root], require="axis")
        item = PoseCropDataset(recs, cfg, train=False)[0]
        tep = np.asarray(recs[0].label.tep_px)
        assert np.allclose(item["R_cam_view"].numpy(), view_rotation(want, tep), atol=1e-6)
        R_cam = np.asarray(recs[0].label.R_cam_trocar)
        assert np.allclose(item["R_cam_view"].numpy().astype(float) @ item["R_target"].numpy(), R_cam, atol=1e-5)
    a = PoseCropDataset(collect_frames([ds_path], require="axis"), cfg, train=False)[0]["R_cam_view"].numpy()
    b = PoseCropDataset(collect_frames([moved], require="axis"), cfg, train=False)[0]["R_cam_view"].numpy()
    assert np.degrees(angle_between_axes(a[:, 2], b[:, 2])) > 0.5  # 8 px at f ~ 226 px is ~2 deg

    # eval pose ran the exported (allocentric) regressor with the dataset camera
    ev = json.loads((chain["root"] / "eval_pose.json").read_text())
    reg = AxisRegressor.from_export(chain["models"])
    ds = Dataset(ds_path)
    by_id = {lab.frame_id: lab for lab in ds.labels}
    for f in ev["frames"]:
        lab = by_id[f["frame_id"]]
        pred = reg(ds.image(lab), np.asarray(lab.tep_px), cam).axis_cam
        assert np.degrees(angle_between_axes(pred, np.asarray(f["axis_pred"]))) < 1e-3
    assert ev["allocentric"] is True


def test_negative_frames_are_negatives_not_positives(chain):
    from colibri_train.data import TepHeatmapDataset, collect_frames

    ds = chain["ds"]
    labels = _labels(ds)
    neg_ids = {lab["frame_id"] for lab in labels if not lab["tep_visible"]}
    pos_ids = {lab["frame_id"] for lab in labels if lab["tep_visible"]}
    # the generator: an all-zero stored heatmap for an invisible TEP
    for i in neg_ids:
        assert float(read_exr(ds / f"heatmaps/{i:06d}.exr").max()) == 0.0
    # TEP training data: kept, as a negative (empty target, no TEP)
    recs = collect_frames([ds], require="tep")
    assert {r.frame_id for r in recs} == neg_ids | pos_ids
    items = TepHeatmapDataset(recs)
    for k, r in enumerate(recs):
        it = items[k]
        if r.frame_id in neg_ids:
            assert not bool(it["has_tep"]) and float(it["heatmap"].max()) == 0.0 and torch.isnan(it["tep_px"]).all()
        else:
            assert bool(it["has_tep"]) and float(it["heatmap"].max()) > 0.5
    # pose training / eval: only frames with a visible TEP
    assert {r.frame_id for r in collect_frames([ds], require="axis")} == pos_ids
    ev_pose = json.loads((chain["root"] / "eval_pose.json").read_text())
    assert {f["frame_id"] for f in ev_pose["frames"]} == pos_ids
    # eval tep: negatives have no ground truth; they count in the false-positive rate, not the error
    ev_tep = json.loads((chain["root"] / "eval_tep.json").read_text())
    gt = {f["frame_id"]: f["gt_px"] for f in ev_tep["frames"]}
    assert set(gt) == neg_ids | pos_ids and all(gt[i] is None for i in neg_ids)
    assert all(gt[i] is not None for i in pos_ids)
    sub = ev_tep["decoders"]["subpixel"]
    assert sub["n_labelled"] == len(pos_ids) and sub["n_negative"] == len(neg_ids)
    # the two-stage evaluation: visible frames only, each with a ground-truth TEP
    ev_pipe = json.loads((chain["root"] / "eval_pipe.json").read_text())
    assert {f["frame_id"] for f in ev_pipe["frames"]} == pos_ids


def test_epochs_never_end_in_a_single_sample_batch():
    """5 positives with --batch 2 crashed pose training (BatchNorm on one sample); the sampler
    now pads such an epoch with one repeated frame, deterministically."""
    from colibri_train.engine import EpochSampler

    for n, batch, world in ((5, 2, 1), (9, 4, 1), (1, 2, 1), (7, 3, 2), (4, 2, 1)):
        for rank in range(world):
            s = EpochSampler(n, seed=1, rank=rank, world=world, batch=batch)
            idx = s.indices()
            assert len(idx) % batch != 1 and set(idx) <= set(range(n)), (n, batch, world, idx)
            assert set().union(*(EpochSampler(n, seed=1, rank=r, world=world, batch=batch).indices()
                                 for r in range(world))) == set(range(n))
            assert idx == EpochSampler(n, seed=1, rank=rank, world=world, batch=batch).indices()
    assert EpochSampler(4, batch=2).per_rank() == 4 and EpochSampler(6, batch=1).per_rank() == 6
