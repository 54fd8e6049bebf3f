"""The config shape both training tasks share (``configs/train/tep.yaml``, ``pose.yaml``).

Sections: ``model``, ``data`` (:class:`DataConfig` and the task's own keys), the task's target and
``loss``, ``augment`` and ``train`` (:class:`TrainConfig`, the engine's run settings). A run's
config is the YAML file with ``--set KEY=VALUE`` and the CLI flags on top
(:func:`new_run_config`); ``--resume`` takes the run's saved config, where only ``--steps``,
``--epochs`` and ``--workers`` may change (:func:`resumed_run_config`). Torch-free.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import Field

from colibri_core.config import (
    StrictModel,
    config_from_dict,
    default_config_path,
    load_config,
    parse_sets,
    read_yaml,
    set_key,
)

M = TypeVar("M", bound=StrictModel)

#: ``(flag name, key path, value)``: a CLI flag as a config override (value None: not given).
Flag = tuple[str, tuple[str, ...], Any]

RESUME_FLAGS = ("--steps", "--epochs", "--workers")   # the flags --resume still takes


class DataConfig(StrictModel):
    """``data:``: the dataset folders and the train / validation split."""

    train: list[str] = Field(default_factory=list)   # dataset folders, mixed
    val: list[str] = Field(default_factory=list)     # empty: split val_fraction off the training folders
    val_fraction: float = Field(0.1, ge=0, lt=1)
    split_seed: int = 0
    split_block: int = Field(1, ge=1)                # >1: whole blocks of consecutive frame ids per side
    cache_images: bool = False                       # keep decoded images in memory (per loader worker)

    def resolve_paths(self) -> None:
        """Absolute folders, so a run's saved config (and ``--resume``) works from any directory."""
        self.train = [str(Path(p).expanduser().resolve()) for p in self.train]
        self.val = [str(Path(p).expanduser().resolve()) for p in self.val]


class TrainConfig(StrictModel):
    """``train:``: the engine's run settings (:class:`colibri_train.engine.TrainOptions`)."""

    steps: int | None = Field(None, ge=1)            # total optimizer steps (wins over epochs)
    epochs: int | None = Field(None, ge=1)           # default 1 epoch when both are None
    batch: int = Field(8, ge=1)
    lr: float = Field(1e-3, gt=0)
    lr_schedule: Literal["constant", "cosine"] = "cosine"
    warmup_steps: int = Field(0, ge=0)
    grad_clip: float | None = Field(None, gt=0)
    val_every: int = Field(500, ge=1)
    ckpt_every: int = Field(100, ge=1)
    log_every: int = Field(10, ge=1)
    workers: int = Field(0, ge=0)
    seed: int = 0
    amp: bool = False


def run_config(schema: type[M], default_yaml: str, out: Path, resume: bool, config: Path | None,
               sets: list[str] | None, flags: list[Flag]) -> M:
    """The config of ``colibri-train TASK --out RUN ...``: the run's own on ``--resume`` (a note on
    stderr names the flags it ignores), else :func:`new_run_config`."""
    cfg_file = Path(out) / "config.yaml"
    if not (resume and cfg_file.is_file()):
        return new_run_config(schema, default_yaml, config, sets, flags)
    cfg, ignored = resumed_run_config(schema, cfg_file, flags)
    ignored = (["--config"] if config else []) + (["--set"] if sets else []) + ignored
    if ignored:
        print(f"note: --resume uses {cfg_file}; ignoring {', '.join(ignored)}", file=sys.stderr)
    return cfg


def new_run_config(schema: type[M], default_yaml: str, config: Path | None, sets: Iterable[str] | None,
                   flags: Iterable[Flag]) -> M:
    """A new run's config: ``config`` (default ``configs/<default_yaml>``), ``--set`` on top, the
    flags (``(name, key path, value)``, None values left out) on top of that."""
    overrides = parse_sets(sets or [])
    for _, path, value in flags:
        if value is not None:
            set_key(overrides, path, value)
    return load_task_config(schema, config or default_config_path(default_yaml), overrides)


def load_task_config(schema: type[M], path: Path, overrides: dict | None = None) -> M:
    """``path`` into ``schema``, ``overrides`` on top; a file of an older shape is brought to today's
    first (the schema's ``from_older_shape``), so that the overrides land in today's sections."""
    return load_config(path, schema, overrides, upgrade=getattr(schema, "from_older_shape", None))


def resumed_run_config(schema: type[M], cfg_file: Path, flags: Iterable[Flag]) -> tuple[M, list[str]]:
    """``--resume``: the run's saved task config and train section, with the given ``--steps`` /
    ``--epochs`` / ``--workers``; also the names of the other given flags (ignored)."""
    saved = read_yaml(cfg_file) or {}
    task_cfg = dict(saved.get("task_config") or {})
    task_cfg.pop("image_size", None)
    run = saved.get("train") or {}
    task_cfg["train"] = {k: run[k] for k in TrainConfig.model_fields if k in run}
    given = [(name, path, value) for name, path, value in flags if value is not None]
    for name, path, value in given:
        if name in RESUME_FLAGS:
            set_key(task_cfg, path, value)
    if any(name == "--epochs" for name, _, _ in given):   # --epochs alone replaces the run's steps
        task_cfg["train"]["steps"] = next((v for name, _, v in given if name == "--steps"), None)
    ignored = [name for name, _, _ in given if name not in RESUME_FLAGS]
    return config_from_dict(task_cfg, schema, source=str(cfg_file)), ignored
