"""The TEP detector as a :class:`colibri_train.engine.Task`, and its config (configs/train/tep.yaml)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field, field_validator

from colibri_core.config import StrictModel, dump_config
from colibri_core.dataset import DatasetError
from colibri_infer.decode import DEFAULT_MIN_PEAK, DecoderSettings, decode
from colibri_train.augment import AugmentConfig, TepAugment
from colibri_train.data import FrameRecord, TepHeatmapDataset, collect_frames, require_visible_tep, split_frames
from colibri_train.engine import Task
from colibri_train.task_config import DataConfig, TrainConfig
from colibri_train.tep.losses import heatmap_loss
from colibri_train.tep.metrics import tep_metrics
from colibri_train.tep.model import build_tep_model


class TepModelConfig(StrictModel):
    encoder: str = "resnet34"
    decoder_channels: list[int] = Field(default_factory=lambda: [256, 128, 64, 32, 16])
    encoder_weights: str | None = None      # local state dict (no hub access)

    @field_validator("decoder_channels")
    @classmethod
    def _five(cls, v: list[int]) -> list[int]:
        if len(v) != 5 or min(v) < 1:
            raise ValueError("expected 5 positive channel counts")
        return v


class TepDataConfig(DataConfig):
    input_size: list[int] | None = None              # [W, H] training crop; None: whole frames
    val_max_frames: int = Field(50, ge=1)

    @field_validator("input_size")
    @classmethod
    def _wh(cls, v: list[int] | None) -> list[int] | None:
        if v is not None and (len(v) != 2 or min(v) < 8):
            raise ValueError("expected [W, H] with both >= 8")
        return v


class TepTargetConfig(StrictModel):
    sigma: float = Field(1.0, gt=0)          # paper: 1 px
    radius: float = Field(15.0, gt=0)        # paper: 15 px
    source: Literal["regenerate", "stored"] = "regenerate"


class TepDecoderConfig(StrictModel):
    decoder: Literal["subpixel", "paper"] = "subpixel"
    method: Literal["dark", "centroid"] = "dark"
    min_peak: float = Field(DEFAULT_MIN_PEAK, ge=0, le=1)
    rel_threshold: float = Field(0.8, gt=0, le=1)
    dark_blur_sigma: float = Field(1.0, ge=0)
    centroid_radius: int = Field(3, ge=1)


class TepConfig(StrictModel):
    model: TepModelConfig = Field(default_factory=TepModelConfig)
    data: TepDataConfig = Field(default_factory=TepDataConfig)
    target: TepTargetConfig = Field(default_factory=TepTargetConfig)
    loss: Literal["bce", "focal"] = "bce"
    decoder: TepDecoderConfig = Field(default_factory=TepDecoderConfig)
    augment: AugmentConfig = Field(default_factory=AugmentConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)


def decoder_settings(cfg: dict | TepDecoderConfig, **overrides) -> DecoderSettings:
    d = dump_config(cfg) if isinstance(cfg, StrictModel) else dict(cfg or {})
    d.update({k: v for k, v in overrides.items() if v is not None})
    return DecoderSettings.from_dict(d)


def _uniform_size(records: list[FrameRecord], what: str) -> tuple[int, int] | None:
    sizes = {r.size for r in records}
    if len(sizes) == 1:
        return next(iter(sizes))
    by = {}
    for r in records:
        by.setdefault(r.size, str(r.dataset.root))
    listed = ", ".join(f"{root}: {w}x{h}" for (w, h), root in by.items())
    raise DatasetError(f"{what} datasets have different image sizes ({listed}); set --input-size WxH "
                       "to train on crops")


class TepTask(Task):
    """Heatmap regression of the TEP (the paper's stage one)."""

    name = "tep"

    def __init__(self, cfg: TepConfig) -> None:
        self.cfg = cfg
        d = cfg.data
        if not d.train:
            raise DatasetError("no training dataset given (--data DIR)")
        records = collect_frames(d.train, require="tep")
        require_visible_tep(records)
        if d.val:
            self.train_records = records
            self.val_records = collect_frames(d.val, require="tep")
        else:
            self.train_records, self.val_records = split_frames(records, d.val_fraction, d.split_seed, d.split_block)
        if not self.train_records:
            raise DatasetError("the train/val split left no training frames (lower data.val_fraction)")
        self.input_size = tuple(d.input_size) if d.input_size else None
        if self.input_size is None:
            self.image_size = _uniform_size(self.train_records, "training")
        else:
            sizes = {r.size for r in self.train_records}
            self.image_size = next(iter(sizes)) if len(sizes) == 1 else None
        self.val_batch = None
        if self.val_records:
            if len({r.size for r in self.val_records}) > 1:
                self.val_batch = 1
            order = np.random.default_rng(d.split_seed).permutation(len(self.val_records))[:d.val_max_frames]
            self.val_records = [self.val_records[i] for i in sorted(order)]
        self.decoder = decoder_settings(cfg.decoder)

    # --- Task interface
    def build_model(self) -> torch.nn.Module:
        return build_tep_model(dump_config(self.cfg.model))

    def datasets(self):
        c = self.cfg
        aug = TepAugment(c.augment, self.input_size) if (c.augment.enabled or self.input_size) else None
        train = TepHeatmapDataset(self.train_records, sigma=c.target.sigma, radius=c.target.radius, augment=aug,
                                  seed=c.train.seed, target=c.target.source, cache_images=c.data.cache_images)
        val = None
        if self.val_records:
            val = TepHeatmapDataset(self.val_records, sigma=c.target.sigma, radius=c.target.radius, augment=None,
                                    target=c.target.source, cache_images=c.data.cache_images)
        return train, val

    def compute_loss(self, model, batch):
        logits = model(batch["image"])
        loss = heatmap_loss(self.cfg.loss, logits, batch["heatmap"])
        return loss, {}

    def validate(self, model, loader) -> dict[str, float]:
        preds: dict[str, list] = {"subpixel": [], "paper": []}
        gts: list = []
        losses = []
        size = None
        paper = DecoderSettings(decoder="paper", rel_threshold=self.decoder.rel_threshold,
                                min_peak=self.decoder.min_peak)
        for batch in loader:
            dev = next(model.parameters()).device
            logits = model(batch["image"].to(dev)).float()
            losses.append(float(heatmap_loss(self.cfg.loss, logits, batch["heatmap"].to(dev).float())))
            probs = torch.sigmoid(logits).cpu().numpy()[:, 0]
            size = (probs.shape[2], probs.shape[1])
            for hm, gt in zip(probs, batch["tep_px"].numpy(), strict=True):
                gts.append(None if np.isnan(gt).any() else gt.astype(float))
                preds["subpixel"].append(decode(hm, DecoderSettings(**{**self.decoder.to_dict(),
                                                                        "decoder": "subpixel"}))[0])
                preds["paper"].append(decode(hm, paper)[0])
        out: dict[str, float] = {"val_loss": float(np.mean(losses)) if losses else float("nan")}
        for name, p in preds.items():
            m = tep_metrics(p, gts, size or (1, 1))
            tag = "" if name == self.decoder.decoder else f"{name}_"
            for key in ("mean_px", "median_px", "pck_2px", "pck_5px", "failure_rate", "false_positive_rate",
                        "score_px"):
                if m.get(key) is not None:
                    out[f"val_{tag}{key}"] = float(m[key])
        out["val_score"] = out.get("val_score_px", out["val_loss"])
        return out

    def config(self) -> dict:
        d = dump_config(self.cfg)
        d.pop("train", None)
        d["image_size"] = list(self.image_size) if self.image_size else None
        return d


def resolve_paths(cfg: TepConfig) -> TepConfig:
    """Make dataset / weight paths absolute (so a run's saved config works from any directory)."""
    cfg.data.resolve_paths()
    if cfg.model.encoder_weights:
        cfg.model.encoder_weights = str(Path(cfg.model.encoder_weights).expanduser().resolve())
    return cfg
