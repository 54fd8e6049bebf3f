"""`colibri-train export`: an atomic folder (a failure anywhere leaves the old one as it was),
models.json with hashes and provenance, the model card, fp16 weight storage measured against fp32,
and `--init` from an export folder."""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np
import pytest
import torch
from export_fixtures import folder_hashes, leftovers, make_tiny_checkpoints, train_cli, write_card_extra

from colibri_core.dataset import Dataset
from colibri_infer.model_files import read_models_json, verify_models_dir
from colibri_train import export as export_mod
from colibri_train.export import ExportOptions, export_models

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny(module_tmp):
    root = module_tmp("export")
    c = make_tiny_checkpoints(root)
    card = write_card_extra(root)
    for name, extra in (("m32", []), ("m16", ["--weights-dtype", "fp16", "--check-data", c["tep_data"]])):
        r = train_cli("export", "--tep", c["tep_ckpt"], "--pose", c["pose_ckpt"], "--out", root / name,
                      "--card-extra", card, *extra)
        assert r.exit_code == 0, r.output
        c[name] = root / name
    return c


def _sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_models_json_records_hashes_sizes_and_provenance(tiny):
    d = tiny["m32"]
    meta = read_models_json(d)
    assert meta["format_version"] == 2 and sorted(meta["files"]) == ["pose.onnx", "tep.onnx"]
    for name, entry in meta["files"].items():
        assert entry["sha256"] == _sha(d / name) and entry["size_bytes"] == (d / name).stat().st_size
    assert meta["total_size_bytes"] == sum(e["size_bytes"] for e in meta["files"].values())
    assert verify_models_dir(d) == {n: e["sha256"] for n, e in meta["files"].items()}
    tep, pose = meta["tep"], meta["pose"]
    assert tep["source_checkpoint_sha256"] == _sha(tiny["tep_ckpt"])
    assert pose["source_checkpoint_sha256"] == _sha(tiny["pose_ckpt"])
    ckpt_cfg = torch.load(tiny["tep_ckpt"], weights_only=True)["config"]
    assert tep["training"]["config"] == json.loads(json.dumps(ckpt_cfg))
    assert tep["training"]["run"]["steps"] == 12 and tep["step"] == 12
    sets = tep["training"]["datasets"]
    assert {(s["path"], s["role"]) for s in sets} == {(str(tiny["tep_data"]), "train"), (str(tiny["tep_data"]), "val")}
    assert all(s["found"] and s["image_size"] == [96, 64] and s["seed"] == 2 for s in sets)
    assert len(meta["git"]["commit"]) == 40 and meta["created"].endswith("+00:00")
    assert tep["weights"]["dtype"] == "fp32" and not (d / "pose.json").exists()
    assert leftovers(d.parent, d.name) == []


def test_model_card_has_every_hash_and_the_supplied_commands_and_tables(tiny):
    d = tiny["m16"]
    card = (d / "MODEL_CARD.md").read_text()
    for name in ("tep.onnx", "pose.onnx", "models.json"):
        assert _sha(d / name) in card
    assert read_models_json(d)["tep"]["source_checkpoint_sha256"] in card
    assert "colibri-gen --config gen.yaml --out data/train" in card and "colibri-train tep --data data/train" in card
    assert "### TEP on held-out renders" in card and "| shipped | 0.61 |" in card and "Measured on 2 cores." in card
    assert "fp16 storage, fp32 compute" in card and "TEP difference max" in card and "axis difference max" in card


def test_a_failed_export_leaves_the_old_folder_intact(tiny, tmp_path, monkeypatch):
    out = tmp_path / "models"
    opts = ExportOptions(out=out, tep=tiny["tep_ckpt"], pose=tiny["pose_ckpt"])
    export_models(opts)
    before = folder_hashes(out)

    def boom(*_a, **_k):
        raise RuntimeError("injected failure")

    import colibri_train.model_card as card_mod
    import colibri_train.pose.export as pose_mod

    real_rename = os.rename
    renames = []

    def second_rename_fails(src, dst):
        renames.append((src, dst))
        if len(renames) == 2:
            raise OSError("injected rename failure")
        real_rename(src, dst)

    tep_only = ExportOptions(out=out, tep=tiny["tep_ckpt"])   # (pose.onnx carried over)
    for target, name, exc, o in ((pose_mod, "export_pose", RuntimeError, opts),         # tep.onnx already written
                                 (card_mod, "write_model_card", RuntimeError, tep_only),  # models.json written
                                 (export_mod.os, "rename", OSError, tep_only)):  # the new folder in place of the old
        with monkeypatch.context() as m:
            m.setattr(target, name, second_rename_fails if name == "rename" else boom)
            with pytest.raises(exc, match="injected"):
                export_models(o)
        assert folder_hashes(out) == before, name
        assert leftovers(tmp_path, "models") == [], name
    with monkeypatch.context() as m:   # Ctrl-C in the middle
        m.setattr(pose_mod, "export_pose", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt()))
        with pytest.raises(KeyboardInterrupt):
            export_models(opts)
    assert folder_hashes(out) == before and leftovers(tmp_path, "models") == []


def test_what_a_killed_export_left_is_cleaned_up_or_put_back(tiny, tmp_path):
    out = tmp_path / "models"
    export_models(ExportOptions(out=out, tep=tiny["tep_ckpt"], pose=tiny["pose_ckpt"]))
    pose_sha = _sha(out / "pose.onnx")
    dead = 2_000_000_000   # above any pid_max (<= 2**22): no such process
    os.rename(out, tmp_path / f".models.replaced-{dead}")         # killed between the two renames
    (tmp_path / f".models.export-{dead + 1}").mkdir()              # killed while writing
    (tmp_path / f".models.export-{dead + 1}" / "tep.onnx").write_bytes(b"half")
    notes = []
    export_models(ExportOptions(out=out, tep=tiny["tep_ckpt"]), say=notes.append)
    assert any("put back" in n for n in notes)
    assert read_models_json(out)["pose"]["sha256"] == pose_sha == _sha(out / "pose.onnx")
    assert leftovers(tmp_path, "models") == []
    verify_models_dir(out)


def test_exporting_one_model_keeps_the_other_and_refuses_a_changed_one(tiny, tmp_path):
    out = tmp_path / "models"
    r = train_cli("export", "--tep", tiny["tep_ckpt"], "--pose", tiny["pose_ckpt"], "--out", out,
                  "--card-extra", tiny["tep_data"].parent / "results.json")
    assert r.exit_code == 0, r.output
    pose_sha = _sha(out / "pose.onnx")
    (out / "README.txt").write_text("lab notes")
    r = train_cli("export", "--tep", tiny["tep_ckpt"], "--out", out, "--coarse-to-fine")
    assert r.exit_code == 0, r.output
    meta = read_models_json(out)
    assert meta["tep"]["coarse_to_fine"]["enabled"] and meta["pose"]["sha256"] == pose_sha == _sha(out / "pose.onnx")
    assert (out / "README.txt").read_text() == "lab notes"
    assert "Measured on 2 cores." in (out / "MODEL_CARD.md").read_text()   # the supplied content is kept
    with open(out / "pose.onnx", "r+b") as fh:   # a changed file is not carried into a new export
        fh.seek(1000)
        fh.write(b"\x00\x01")
    before = folder_hashes(out)
    r = train_cli("export", "--tep", tiny["tep_ckpt"], "--out", out)
    assert r.exit_code == 2 and "pose.onnx: sha256 mismatch" in r.output and len(r.output.strip().splitlines()) == 2
    assert folder_hashes(out) == before


def test_export_refuses_other_folders_oversize_and_bad_card_extra_in_one_line(tiny, tmp_path, monkeypatch):
    other = tmp_path / "notes"
    other.mkdir()
    (other / "thesis.tex").write_text("x")
    r = train_cli("export", "--tep", tiny["tep_ckpt"], "--out", other)
    assert r.exit_code == 2 and "not an export folder" in r.output and (other / "thesis.tex").read_text() == "x"
    r = train_cli("export", "--tep", tiny["tep_ckpt"], "--out", tmp_path / "m", "--max-total-mb", 1)
    assert r.exit_code == 2 and "over the 1 MB limit" in r.output and not (tmp_path / "m").exists()
    monkeypatch.setenv("COLIBRIDOC_MODELS", str(tmp_path / "shipped"))   # the shipped folder: 120 MB by default
    monkeypatch.setattr(export_mod, "SHIPPED_LIMIT_MB", 10.0)
    r = train_cli("export", "--tep", tiny["tep_ckpt"], "--out", tmp_path / "shipped")
    assert r.exit_code == 2 and "limit for the shipped models; export with --weights-dtype fp16" in r.output
    bad = tmp_path / "card.json"
    bad.write_text(json.dumps({"tabels": {}}))
    r = train_cli("export", "--tep", tiny["tep_ckpt"], "--out", tmp_path / "m", "--card-extra", bad)
    assert r.exit_code == 2 and "unknown key 'tabels'" in r.output and not (tmp_path / "m").exists()
    r = train_cli("export", "--tep", tiny["tep_ckpt"], "--out", tmp_path / "m", "--weights-dtype", "fp16")
    assert r.exit_code == 2 and "needs --check-data" in r.output
    r = train_cli("export", "--tep", tiny["tep_ckpt"], "--out", tmp_path / "m", "--weights-dtype", "int4")
    assert r.exit_code == 2 and "--weights-dtype 'int4'" in r.output
    assert "Traceback" not in r.output


def test_fp16_weights_halve_the_files_and_stay_within_tolerance_of_fp32(tiny):
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_infer.tep_detector import TepDetector

    m32, m16 = read_models_json(tiny["m32"]), read_models_json(tiny["m16"])
    for name in ("tep.onnx", "pose.onnx"):
        assert m16["files"][name]["size_bytes"] < 0.52 * m32["files"][name]["size_bytes"]
    tep_cmp, pose_cmp = m16["tep"]["weights"]["fp16_vs_fp32"], m16["pose"]["weights"]["fp16_vs_fp32"]
    assert tep_cmp["frames"] == 8 and tep_cmp["found_flips"] == 0
    assert tep_cmp["max_abs_heatmap_diff"] < 5e-3 and tep_cmp["tep_px_diff_max"] < 0.02
    assert pose_cmp["frames"] == 8 and pose_cmp["axis_deg_diff_max"] < 0.05
    # independently, through the loaders the runtime uses
    d32, d16 = TepDetector.from_export(tiny["m32"]), TepDetector.from_export(tiny["m16"])
    r32, r16 = AxisRegressor.from_export(tiny["m32"]), AxisRegressor.from_export(tiny["m16"])
    ds = Dataset(tiny["tep_data"])
    for lab in ds.labels:
        img = ds.image(lab)
        a, b = d32(img), d16(img)
        assert a.found == b.found and np.abs(a.heatmap - b.heatmap).max() < 5e-3
        if a.found:
            assert np.linalg.norm(a.tep_px - b.tep_px) < 0.02
        if lab.tep_px is not None:
            x, y = r32(img, np.array(lab.tep_px), ds.camera), r16(img, np.array(lab.tep_px), ds.camera)
            assert np.degrees(np.arccos(min(1.0, float(x.axis_cam @ y.axis_cam)))) < 0.05


def test_onnx_runtime_folds_the_fp16_casts_into_fp32_weights(tiny, tmp_path):
    import onnx
    import onnxruntime as ort

    for name in ("tep.onnx", "pose.onnx"):
        stored = onnx.load(str(tiny["m16"] / name))
        assert sum(t.data_type == onnx.TensorProto.FLOAT16 for t in stored.graph.initializer) > 10
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        opts.optimized_model_filepath = str(tmp_path / f"opt_{name}")
        ort.InferenceSession(str(tiny["m16"] / name), opts, providers=["CPUExecutionProvider"])
        opt = onnx.load(opts.optimized_model_filepath)
        assert not any(n.op_type == "Cast" and n.input[0].endswith("__fp16") for n in opt.graph.node)
        assert not any(t.data_type == onnx.TensorProto.FLOAT16 for t in opt.graph.initializer)
        assert not any(n.op_type == "BatchNormalization" for n in opt.graph.node)   # fused into the convs


def test_fp16_export_is_refused_when_it_moves_the_results(tiny, tmp_path, monkeypatch):
    import colibri_train.onnx_weights as ow

    real = ow.store_fp16

    def lossy(model, min_elements=ow.FP16_MIN_ELEMENTS):   # a conversion that damages the weights
        from onnx import numpy_helper

        stats = real(model, min_elements)
        for i, t in enumerate(model.graph.initializer):
            if t.name.endswith(ow.FP16_SUFFIX):
                a = numpy_helper.to_array(t)
                model.graph.initializer[i].CopyFrom(numpy_helper.from_array((a * 1.3).astype(np.float16), t.name))
        return stats

    monkeypatch.setattr(ow, "store_fp16", lossy)
    r = train_cli("export", "--pose", tiny["pose_ckpt"], "--out", tmp_path / "m", "--weights-dtype", "fp16",
                  "--check-data", tiny["tep_data"])
    assert r.exit_code == 2 and "pose: fp16 weights move the axis by up to" in r.output
    assert not (tmp_path / "m").exists() and leftovers(tmp_path, "m") == []


def test_init_from_an_export_folder_gives_back_the_checkpoint_weights(tiny):
    from colibri_train.checkpoint import checkpoint_from_export, load_checkpoint

    for task, ckpt in (("tep", tiny["tep_ckpt"]), ("pose", tiny["pose_ckpt"])):
        ref = torch.load(ckpt, weights_only=True)["model"]
        exact = load_checkpoint(tiny["m32"], expected_task=task)
        half = checkpoint_from_export(tiny["m16"], task)
        assert set(exact["model"]) == set(ref) == set(half["model"])
        assert exact["config"] == json.loads(json.dumps(torch.load(ckpt, weights_only=True)["config"]))
        for k, v in ref.items():
            if not v.is_floating_point():
                continue
            assert torch.equal(exact["model"][k], v), k
            assert torch.allclose(half["model"][k], v, rtol=1e-3, atol=1e-3 * float(v.abs().max()) + 1e-7), k


def test_tep_and_pose_init_shipped_start_from_the_shipped_weights(tiny, tmp_path, monkeypatch):
    monkeypatch.setenv("COLIBRIDOC_MODELS", str(tiny["m16"]))
    shipped = {t: load_ckpt["model"] for t, load_ckpt in
               (("tep", _init("tep", tiny)), ("pose", _init("pose", tiny)))}
    from export_fixtures import TEP_SMALL

    r = train_cli("tep", "--data", tiny["tep_data"], "--out", tmp_path / "ft_tep", "--init", "shipped", "--steps", 1,
                  "--batch", 2, "--lr", 1e-12, "--no-augment", "--no-progress", *TEP_SMALL)
    assert r.exit_code == 0, r.output
    r = train_cli("pose", "--data", tiny["pose_data"], "--out", tmp_path / "ft_pose", "--init", "shipped",
                  "--steps", 1, "--batch", 2, "--lr", 1e-12, "--input-size", 32, "--crop-size", 48, "--no-progress")
    assert r.exit_code == 0, r.output
    for task, key in (("tep", "unet.encoder.conv1.weight"), ("pose", "backbone.layer1.0.conv1.weight")):
        tuned = torch.load(tmp_path / f"ft_{task}" / "last.pt", weights_only=True)["model"][key]
        source = torch.load(tiny[f"{task}_ckpt"], weights_only=True)["model"][key]
        assert not torch.equal(shipped[task][key], source)      # the shipped weights are fp16-rounded ...
        assert torch.allclose(tuned, shipped[task][key], rtol=0, atol=1e-9), task   # ... and the run began there
    monkeypatch.setenv("COLIBRIDOC_MODELS", str(tmp_path / "none"))
    r = train_cli("tep", "--data", tiny["tep_data"], "--out", tmp_path / "ft2", "--init", "shipped", "--steps", 1)
    assert r.exit_code == 2 and "no shipped models" in r.output and len(r.output.strip().splitlines()) == 1


def _init(task, tiny):
    from colibri_train.checkpoint import checkpoint_from_export

    return checkpoint_from_export(tiny["m16"], task)
