"""Models folders that cannot lie, and the shipped ones found without a path: the loaders check
every file's sha256 against models.json (one line naming the file on a mismatch, no torch
needed), the one resolver of the shipped folder, and the commands that use it by default."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from export_fixtures import make_tiny_checkpoints, train_cli
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from colibri_core import config as core_config
from colibri_core.config import default_models_dir
from colibri_infer.axis_regressor import AxisRegressor, PoseModelError
from colibri_infer.model_files import ModelFilesError, shipped_models_dir, verify_models_dir
from colibri_infer.tep_detector import DetectorError, TepDetector

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def shipped(module_tmp):
    root = module_tmp("models_dir")
    c = make_tiny_checkpoints(root)
    r = train_cli("export", "--tep", c["tep_ckpt"], "--pose", c["pose_ckpt"], "--out", root / "models",
                  "--weights-dtype", "fp16", "--check-data", c["tep_data"])
    assert r.exit_code == 0, r.output
    c["models"] = root / "models"
    return c


def _tampered(src: Path, dst: Path, name: str) -> Path:
    shutil.copytree(src, dst)
    with open(dst / name, "r+b") as fh:
        fh.seek(2000)
        b = fh.read(1)
        fh.seek(2000)
        fh.write(bytes([b[0] ^ 0xFF]))
    return dst


def test_default_models_dir_env_checkout_and_package_copy(tmp_path, monkeypatch):
    monkeypatch.delenv("COLIBRIDOC_MODELS", raising=False)
    checkout, package = tmp_path / "checkout", tmp_path / "site" / "colibri_core"
    package.mkdir(parents=True)
    monkeypatch.setattr(core_config, "repo_root", lambda: checkout)
    monkeypatch.setattr(core_config, "__file__", str(package / "config.py"))
    assert default_models_dir() == checkout / "models"              # nothing shipped: where it would be
    (package / "models").mkdir()
    (package / "models" / "models.json").write_text("{}")
    assert default_models_dir() == package / "models"               # an installed wheel's copy
    (checkout / "models").mkdir(parents=True)
    (checkout / "models" / "models.json").write_text("{}")
    assert default_models_dir() == checkout / "models"              # a checkout's models/ comes first
    monkeypatch.setenv("COLIBRIDOC_MODELS", str(tmp_path / "elsewhere"))
    assert default_models_dir() == tmp_path / "elsewhere"           # the environment wins


def test_no_shipped_models_is_one_line_everywhere(shipped, tmp_path, monkeypatch):
    from colibri_dock.cli import app as dock_app

    monkeypatch.setenv("COLIBRIDOC_MODELS", str(tmp_path / "empty"))
    with pytest.raises(ModelFilesError, match=r"no shipped models: .*empty/models.json not found"):
        shipped_models_dir()
    runs = [train_cli("eval", "tep", "--data", shipped["tep_data"]),
            train_cli("eval", "pose", "--data", shipped["tep_data"]),
            train_cli("eval", "--data", shipped["tep_data"]),
            train_cli("verify-models"),
            CliRunner().invoke(dock_app, ["sim", "--perception", "render", "--trials", "1"]),
            CliRunner().invoke(dock_app, ["run", "--port", "/dev/null", "--camera", "0", "--assume-enabled",
                                          "--log", str(tmp_path / "x.jsonl")])]
    for r in runs:
        lines = r.output.strip().splitlines()
        assert r.exit_code == 2 and len(lines) == 1 and "no shipped models" in lines[0], r.output
    assert not (tmp_path / "x.jsonl").exists()


def test_a_changed_file_is_refused_with_one_line_naming_it(shipped, tmp_path):
    for name, load, err in (("tep.onnx", TepDetector.from_export, DetectorError),
                            ("pose.onnx", AxisRegressor.from_export, PoseModelError)):
        d = _tampered(shipped["models"], tmp_path / name, name)
        expected = json.loads((d / "models.json").read_text())["files"][name]["sha256"]
        with pytest.raises(err) as info:
            load(d)
        msg = str(info.value)
        assert msg.startswith(f"{d / name}: sha256 mismatch") and expected in msg and "\n" not in msg
        with pytest.raises(ModelFilesError, match=f"{name}: sha256 mismatch"):
            verify_models_dir(d)
        r = train_cli("verify-models", d)
        assert r.exit_code == 1 and f"{name}: sha256 mismatch" in r.output and len(r.output.splitlines()) == 1
    # a missing file, and a models.json edited to name another file
    d = tmp_path / "missing"
    shutil.copytree(shipped["models"], d)
    (d / "pose.onnx").unlink()
    with pytest.raises(PoseModelError, match="pose.onnx: model file missing"):
        AxisRegressor.from_export(d)
    meta = json.loads((d / "models.json").read_text())
    meta["tep"]["file"] = "../tep.onnx"
    (d / "models.json").write_text(json.dumps(meta))
    with pytest.raises(DetectorError, match="'tep.file': expected a file name inside the models folder"):
        TepDetector.from_export(d)


def test_loaders_verify_without_torch(shipped, tmp_path):
    bad = _tampered(shipped["models"], tmp_path / "bad", "tep.onnx")
    code = ("import sys; sys.modules['torch'] = None\n"
            "from colibri_infer.tep_detector import TepDetector, DetectorError\n"
            "from colibri_infer.axis_regressor import AxisRegressor\n"
            f"good = {str(shipped['models'])!r}\n"
            "TepDetector.from_export(good); AxisRegressor.from_export(good)\n"
            "try:\n"
            f"    TepDetector.from_export({str(bad)!r})\n"
            "except DetectorError as exc:\n"
            "    print(exc)\n"
            "assert 'onnx' not in sys.modules\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().startswith(f"{bad / 'tep.onnx'}: sha256 mismatch")


def test_eval_and_the_learned_perception_use_the_shipped_models_without_a_path(shipped, monkeypatch, tmp_path):
    from colibri_core.schemas import load_trocar_config
    from colibri_dock.config import DockConfig
    from colibri_dock.perception import make_perception

    monkeypatch.setenv("COLIBRIDOC_MODELS", str(shipped["models"]))
    r = train_cli("eval", "tep", "--data", shipped["tep_data"], "--json", tmp_path / "tep.json")
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "tep.json").read_text())
    assert res["decoders"]["subpixel"]["n_labelled"] == 8
    r = train_cli("eval", "pose", "--data", shipped["pose_data"], "--json", tmp_path / "pose.json")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "pose.json").read_text())["backend"] == "onnx"
    r = train_cli("eval", "--data", shipped["tep_data"], "--json", tmp_path / "pipe.json")
    assert r.exit_code == 0, r.output
    pipe = json.loads((tmp_path / "pipe.json").read_text())
    assert pipe["tep_checkpoint"] == pipe["pose_checkpoint"] == str(shipped["models"]) and pipe["n_frames"] == 8
    r = train_cli("verify-models")
    assert r.exit_code == 0 and r.output.count("ok  ") == 2
    from colibri_core.dataset import Dataset

    cam = Dataset(shipped["tep_data"]).camera
    cfg = DockConfig()
    assert cfg.perception.learned.models_dir is None
    perception = make_perception("learned", cam, load_trocar_config().trocar, cfg.perception)
    assert perception.name == "learned" and perception.detector.expected_size == (96, 64)


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                                          max_size=3), max_leaves=8)
models_docs = st.fixed_dictionaries({}, optional={
    "format": st.sampled_from(["colibridoc-models", "other"]) | json_values,
    "format_version": st.sampled_from([1, 2, 3, 0, "2", True]) | json_values,
    "files": st.dictionaries(st.sampled_from(["tep.onnx", "pose.onnx", "../x", ""]), st.fixed_dictionaries(
        {}, optional={"sha256": st.text(max_size=64) | json_values})) | json_values,
    "tep": st.fixed_dictionaries({}, optional={"file": st.sampled_from(["tep.onnx", "", "..", "a/b"]) | json_values,
                                              "sha256": json_values, "decoder": json_values}) | json_values,
    "pose": st.fixed_dictionaries({}, optional={"file": st.sampled_from(["pose.onnx", ""]) | json_values,
                                               "crop": json_values, "allocentric": json_values}) | json_values,
})


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(doc=models_docs | json_values)
def test_any_models_json_gives_one_line_errors_and_changes_nothing(doc, tmp_path):
    d = tmp_path / "fuzz"
    d.mkdir(exist_ok=True)
    (d / "tep.onnx").write_bytes(b"not really a model")
    (d / "models.json").write_text(json.dumps(doc))
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    for load in (lambda: TepDetector.from_export(d), lambda: AxisRegressor.from_export(d),
                 lambda: verify_models_dir(d)):
        try:
            load()
        except ValueError as exc:   # DetectorError, PoseModelError, ModelFilesError
            assert str(exc) and "\n" not in str(exc)
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before


def test_mismatch_message_fits_on_one_line_with_both_hashes(tmp_path):
    from colibri_infer.model_files import read_verified

    (tmp_path / "tep.onnx").write_bytes(b"abc")
    meta = {"files": {"tep.onnx": {"sha256": "0" * 64}}}
    with pytest.raises(ModelFilesError) as info:
        read_verified(tmp_path, "tep.onnx", meta)
    found = __import__("hashlib").sha256(b"abc").hexdigest()
    assert str(info.value) == (f"{tmp_path / 'tep.onnx'}: sha256 mismatch: models.json expects {'0' * 64}, "
                               f"the file has {found} (changed after export; restore it or re-export)")
    assert (tmp_path / "tep.onnx").read_bytes() == b"abc"
