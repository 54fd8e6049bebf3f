"""`colibri-train quantize`: an int8 axis regressor beside the export's reference, measured against
it, refused (nothing written) beyond the tolerance or the size limit, loaded by the runtime where
``pose_precision`` allows, dropped when the pose model is re-exported."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from export_fixtures import folder_hashes, make_tiny_checkpoints, train_cli

from colibri_core.dataset import Dataset
from colibri_core.rotations import angle_between_axes
from colibri_infer.axis_regressor import AxisRegressor, PoseModelError
from colibri_infer.model_files import read_models_json, verify_models_dir

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny(module_tmp):
    root = module_tmp("quantize")
    c = make_tiny_checkpoints(root)
    r = train_cli("export", "--tep", c["tep_ckpt"], "--pose", c["pose_ckpt"], "--out", root / "ref")
    assert r.exit_code == 0, r.output
    c["ref"] = root / "ref"
    q = root / "q"
    shutil.copytree(c["ref"], q)
    r = train_cli("quantize", q, "--data", c["pose_data"], "--check-data", c["tep_data"])
    assert r.exit_code == 0, r.output
    c["q"], c["q_output"] = q, r.output
    return c


def test_the_int8_file_is_listed_hashed_measured_and_the_reference_kept(tiny):
    meta = read_models_json(tiny["q"])
    sec = meta["pose_int8"]
    assert sec["file"] == "pose_int8.onnx" and (tiny["q"] / "pose_int8.onnx").is_file()
    assert sec["quantized_from"]["sha256"] == meta["files"]["pose.onnx"]["sha256"]
    assert (tiny["q"] / "pose.onnx").read_bytes() == (tiny["ref"] / "pose.onnx").read_bytes()
    m = sec["weights"]["int8_vs_reference"]
    assert m["frames"] >= 4 and 0.0 <= m["axis_deg_diff_median"] <= m["axis_deg_diff_max"] <= 1.0
    assert sec["weights"]["fp32_nodes"] and any("Gemm" in n for n in sec["weights"]["fp32_nodes"])
    assert set(verify_models_dir(tiny["q"])) >= {"pose.onnx", "pose_int8.onnx", "tep.onnx"}
    card = (tiny["q"] / "MODEL_CARD.md").read_text()
    assert "int8 runtime file (`pose_int8.onnx`)" in card and sec["quantized_from"]["sha256"] in card
    assert "wrote" in tiny["q_output"] and "pose_int8.onnx" in tiny["q_output"]


def test_the_runtime_loads_int8_where_allowed_and_it_stays_near_the_reference(tiny):
    auto = AxisRegressor.from_export(tiny["q"], flip_check=False)
    fp = AxisRegressor.from_export(tiny["q"], flip_check=False, precision="fp")
    assert auto.model_file == "pose_int8.onnx" and fp.model_file == "pose.onnx" and auto.backend == "onnx"
    assert AxisRegressor.from_export(tiny["ref"], flip_check=False).model_file == "pose.onnx"   # none: the reference
    ds = Dataset(tiny["tep_data"])
    worst = read_models_json(tiny["q"])["pose_int8"]["weights"]["int8_vs_reference"]["axis_deg_diff_max"]
    for lab in ds.labels:
        if not lab.tep_visible:
            continue
        rgb = ds.image(lab)
        a = auto(rgb, np.asarray(lab.tep_px), ds.camera).axis_cam
        b = fp(rgb, np.asarray(lab.tep_px), ds.camera).axis_cam
        assert np.degrees(angle_between_axes(a, b)) <= worst + 1e-6   # the check crops are these frames


def test_precision_int8_without_a_matching_int8_file_is_one_line(tiny, tmp_path):
    with pytest.raises(PoseModelError, match="precision 'int8' needs an int8 axis regressor"):
        AxisRegressor.from_export(tiny["ref"], precision="int8")
    with pytest.raises(PoseModelError, match="precision 'fast'"):
        AxisRegressor.from_export(tiny["q"], precision="fast")
    # a stale int8 section (made from another pose.onnx) is not loaded: auto falls back, int8 refuses
    stale = tmp_path / "stale"
    shutil.copytree(tiny["q"], stale)
    meta = json.loads((stale / "models.json").read_text())
    meta["pose_int8"]["quantized_from"]["sha256"] = "0" * 64
    (stale / "models.json").write_text(json.dumps(meta))
    assert AxisRegressor.from_export(stale, flip_check=False).model_file == "pose.onnx"
    with pytest.raises(PoseModelError, match="made from another pose.onnx"):
        AxisRegressor.from_export(stale, precision="int8")


def test_refused_beyond_the_tolerance_or_the_size_limit_and_nothing_written(tiny, tmp_path):
    d = tmp_path / "m"
    shutil.copytree(tiny["ref"], d)
    before = folder_hashes(d)
    for extra, msg in ((["--max-axis-diff-deg", "0"], "int8 weights move the axis"),
                       (["--max-total-mb", "0.01"], "--max-total-mb")):
        r = train_cli("quantize", d, "--data", tiny["pose_data"], "--check-data", tiny["tep_data"], *extra)
        assert r.exit_code == 2 and msg in r.output and "Traceback" not in r.output, r.output
        assert r.output.count("\n") == 1
        assert folder_hashes(d) == before
    r = train_cli("quantize", d, "--data", tiny["pose_data"], "--check-data", tmp_path / "nowhere")
    assert r.exit_code == 2 and "Traceback" not in r.output and r.output.count("\n") == 1, r.output
    assert folder_hashes(d) == before


def test_re_exporting_the_pose_model_drops_its_int8_file(tiny, tmp_path):
    d = tmp_path / "m"
    shutil.copytree(tiny["q"], d)
    r = train_cli("export", "--pose", tiny["pose_ckpt"], "--out", d)
    assert r.exit_code == 0, r.output
    meta = read_models_json(d)
    assert "pose_int8" not in meta and not (d / "pose_int8.onnx").exists() and "tep" in meta
