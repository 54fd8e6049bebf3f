"""One config shape for both training tasks (colibri_train/task_config.py): the bundled YAMLs, the
flags on a new run and on --resume, and pose configs of the flat shape before 2026-12-17."""

from __future__ import annotations

import pytest
import torch
import yaml
from pose_fixtures import make_pose_dataset
from typer.testing import CliRunner

from colibri_core.config import default_config_path, dump_config, read_yaml
from colibri_train.cli import app
from colibri_train.pose.task import PoseConfig, load_pose_config, pose_config_from_flat
from colibri_train.task_config import DataConfig, TrainConfig, new_run_config, resumed_run_config
from colibri_train.tep.task import TepConfig

torch.set_num_threads(1)
SECTIONS = {"model", "data", "target", "loss", "augment", "train"}
FLAT_POSE = {   # a pose run's saved task_config before 2026-12-17
    "data": ["/d/a"], "val": ["/d/b"], "val_fraction": 0.2, "split_seed": 3, "split_block": 2,
    "target": "allocentric", "loss": "cosine", "crop": {"size_px": 128.0, "input_size": 64, "reference_width": 1280},
    "jitter": {"shift_frac": 0.05, "log_scale": 0.1},
    "photometric": {"enabled": False, "brightness": 0.1, "contrast": 0.25, "saturation": 0.3, "hue_deg": 8.0,
                    "gamma": 0.2, "p_blur": 0.3, "blur_sigma_max": 1.2, "p_noise": 0.3, "noise_std_max": 0.03},
    "p_hflip": 0.5, "model": {"hidden": 128, "dropout": 0.0, "backbone_weights": None}, "cache_images": False}


@pytest.mark.parametrize("name", ["train/tep.yaml", "train/pose.yaml", "train/shipped/tep.yaml",
                                  "train/shipped/pose.yaml"])
def test_both_tasks_configs_have_one_shape(name):
    raw = read_yaml(default_config_path(name))
    assert set(raw) >= SECTIONS, sorted(SECTIONS - set(raw))
    assert set(DataConfig.model_fields) <= set(raw["data"]) and set(raw["train"]) == set(TrainConfig.model_fields)
    cfg = (PoseConfig if "pose" in name else TepConfig).model_validate(raw)
    assert isinstance(cfg.train, TrainConfig) and isinstance(cfg.data, DataConfig)


def test_pose_defaults_without_the_yaml_are_the_yamls():
    # the bundled YAML is the schema's defaults, but for crop.reference_width (schema: None, as before)
    bundled = PoseConfig.model_validate({"crop": {"reference_width": 1280}})
    assert dump_config(load_pose_config()) == dump_config(bundled)
    partial = PoseConfig.model_validate({"train": {"steps": 5}})   # a partial train section keeps pose's defaults
    assert (partial.train.batch, partial.train.lr, partial.train.steps) == (16, 3e-4, 5)


def test_a_flat_pose_config_maps_to_the_sections():
    cfg = PoseConfig.model_validate(FLAT_POSE)
    assert cfg.data.train == ["/d/a"] and cfg.data.val == ["/d/b"] and cfg.data.val_fraction == 0.2
    assert (cfg.data.split_seed, cfg.data.split_block, cfg.data.cache_images) == (3, 2, False)
    assert cfg.allocentric and cfg.loss == "cosine" and cfg.crop.input_size == 64 and cfg.model.hidden == 128
    a = cfg.augment
    assert a.enabled and not a.photometric and a.brightness == 0.1
    assert (a.shift_frac, a.log_scale, a.p_hflip) == (0.05, 0.1, 0.5)
    # today's shape passes through unchanged
    today = dump_config(cfg)
    assert pose_config_from_flat(today) == today


def test_flags_and_sets_land_in_an_old_flat_config_file(tmp_path):
    old = tmp_path / "old_pose.yaml"
    old.write_text(yaml.safe_dump(FLAT_POSE))
    flags = [("--val", ("data", "val"), ["/d/v"]), ("--p-hflip", ("augment", "p_hflip"), 0.25),
             ("--data", ("data", "train"), None)]
    cfg = new_run_config(PoseConfig, "train/pose.yaml", old, ["augment.p_blur=0.9", "data.val_fraction=0.3"], flags)
    assert cfg.data.train == ["/d/a"] and cfg.data.val == ["/d/v"] and cfg.data.val_fraction == 0.3
    assert cfg.augment.p_hflip == 0.25 and cfg.augment.p_blur == 0.9 and cfg.augment.shift_frac == 0.05


def test_a_set_into_a_value_is_a_usage_error(tmp_path):
    with pytest.raises(ValueError, match="is set to a value, not a section"):
        new_run_config(PoseConfig, "train/pose.yaml", None, ["train=3"], [("--steps", ("train", "steps"), 2)])
    r = CliRunner().invoke(app, ["pose", "--out", str(tmp_path / "r"), "--data", str(tmp_path), "--set", "train=3",
                                 "--steps", "2"])
    assert r.exit_code == 2 and "not a section" in r.output and "Traceback" not in r.output


def test_resume_keeps_the_runs_settings_and_names_the_ignored_flags(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    saved = {"task": "pose", "task_config": FLAT_POSE, "train": {"steps": 6, "batch": 3, "lr": 1e-3, "log_every": 1,
                                                                 "device": "cpu", "out": str(run)}}
    (run / "config.yaml").write_text(yaml.safe_dump(saved))
    flags = [("--steps", ("train", "steps"), 9), ("--batch", ("train", "batch"), 16),
             ("--data", ("data", "train"), ["/x"]), ("--epochs", ("train", "epochs"), None)]
    cfg, ignored = resumed_run_config(PoseConfig, run / "config.yaml", flags)
    assert cfg.train.steps == 9 and cfg.train.batch == 3 and cfg.train.lr == 1e-3 and cfg.train.log_every == 1
    assert cfg.data.train == ["/d/a"] and ignored == ["--batch", "--data"]
    cfg, _ = resumed_run_config(PoseConfig, run / "config.yaml", [("--epochs", ("train", "epochs"), 2)])
    assert cfg.train.epochs == 2 and cfg.train.steps is None   # --epochs alone replaces the run's steps


def test_pose_resume_through_the_cli_keeps_batch_and_resumes_an_old_shape_run(tmp_path):
    data = make_pose_dataset(tmp_path / "ds", 6, seed=5)
    run = tmp_path / "run"
    runner = CliRunner()
    args = ["pose", "--data", str(data), "--out", str(run), "--input-size", "32", "--crop-size", "48", "--batch", "3",
            "--log-every", "1", "--val-every", "2", "--ckpt-every", "2", "--no-progress"]
    r = runner.invoke(app, [*args, "--steps", "2", "--set", "augment.photometric=false"])
    assert r.exit_code == 0, r.output
    first = read_yaml(run / "config.yaml")
    assert first["train"]["batch"] == 3 and first["task_config"]["augment"]["photometric"] is False
    # the run folder as the code before 2026-12-17 wrote it (flat task config): it still resumes
    flat = first["task_config"]
    old = {**{k: v for k, v in flat.items() if k not in ("data", "target", "augment")},
           "data": flat["data"]["train"], "val": flat["data"]["val"], "val_fraction": flat["data"]["val_fraction"],
           "split_seed": 0, "split_block": 1, "cache_images": True, "target": flat["target"]["rotation"],
           "p_hflip": flat["augment"]["p_hflip"],
           "jitter": {k: flat["augment"][k] for k in ("shift_frac", "log_scale")},
           "photometric": {"enabled": False, **{k: flat["augment"][k] for k in ("brightness", "contrast", "saturation",
                                                 "hue_deg", "gamma", "p_blur", "blur_sigma_max", "p_noise",
                                                 "noise_std_max")}}}
    (run / "config.yaml").write_text(yaml.safe_dump({**first, "task_config": old}))
    r = runner.invoke(app, ["pose", "--out", str(run), "--resume", "--steps", "4", "--batch", "16", "--no-progress"])
    assert r.exit_code == 0, r.output
    assert "ignoring --batch" in r.output
    after = read_yaml(run / "config.yaml")
    assert after["train"]["batch"] == 3 and after["train"]["steps"] == 4
    lines = [yaml.safe_load(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines if m["kind"] == "train"] == [1, 2, 3, 4]   # log_every 1 kept
