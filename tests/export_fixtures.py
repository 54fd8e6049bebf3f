"""Tiny trained checkpoints (TEP: resnet18 + thin decoder on 96x64 frames; pose: 32 px crops) and
their exports, for the export / models-folder tests. A few optimizer steps each: the weights are
trained (not the initial ones), the accuracy does not matter."""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch
from pose_fixtures import make_pose_dataset
from train_fixtures import make_tep_dataset
from typer.testing import CliRunner

TEP_SMALL = ["--encoder", "resnet18", "--set", "model.decoder_channels=[32,16,16,16,16]"]
POSE_TINY = {"crop": {"size_px": 48, "input_size": 32, "reference_width": None},
             "augment": {"shift_frac": 0.0, "log_scale": 0.0, "photometric": False}}


def train_cli(*args):
    from colibri_train.cli import app

    return CliRunner().invoke(app, [str(a) for a in args])


def make_tiny_checkpoints(root: Path) -> dict[str, Path]:
    """``{"tep_data", "pose_data", "tep_ckpt", "pose_ckpt"}``; the TEP frames carry axis labels
    too, so they serve as check frames for both models."""
    from colibri_train.engine import TrainOptions, train
    from colibri_train.pose.task import PoseTask, load_pose_config

    torch.manual_seed(0)
    tep_data = make_tep_dataset(root / "tep_ds", n=8, size=(96, 64), seed=2, negatives=2, with_axis=True)
    pose_data = make_pose_dataset(root / "pose_ds", 6, seed=4)
    r = train_cli("tep", "--data", tep_data, "--val", tep_data, "--out", root / "tep_run", "--steps", 12, "--batch", 5,
                  "--lr", 3e-3, "--no-augment", "--val-every", 12, "--no-progress", *TEP_SMALL)
    assert r.exit_code == 0, r.output
    cfg = load_pose_config(overrides={"data": {"train": [str(pose_data)], "val": [str(pose_data)]}, **POSE_TINY})
    train(PoseTask(cfg), TrainOptions(out=root / "pose_run", steps=4, batch=6, lr=1e-3, val_every=4, log_every=2,
                                      progress=False))
    return {"tep_data": tep_data, "pose_data": pose_data, "tep_ckpt": root / "tep_run" / "best.pt",
            "pose_ckpt": root / "pose_run" / "best.pt"}


def write_card_extra(root: Path) -> Path:
    """A JSON ``--card-extra`` file (commands, one accuracy table, notes) under ``root``."""
    import json

    card = root / "results.json"
    card.write_text(json.dumps({"data_command": "colibri-gen --config gen.yaml --out data/train",
                                "train_command": ["colibri-train tep --data data/train --out runs/tep"],
                                "tables": {"TEP on held-out renders": [{"model": "shipped", "median px": 0.61}]},
                                "notes": "Measured on 2 cores."}))
    return card


def folder_hashes(d: Path) -> dict[str, str]:
    """sha256 of every file under ``d`` (relative names), to show a folder did not change."""
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def leftovers(parent: Path, name: str) -> list[str]:
    """Temp folders an export left beside ``parent / name``."""
    return sorted(p.name for p in parent.iterdir() if p.name.startswith(f".{name}."))
