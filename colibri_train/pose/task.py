"""``colibri-train pose``: the axis regressor as a :class:`colibri_train.engine.Task`.

Items: a crop around the ground-truth TEP (jittered in training: shift and scale; photometric
augmentation from :class:`colibri_train.augment.TepAugment`), the target rotation (plain:
``R_cam_trocar``, the paper's; allocentric: ``R_view_trocar`` relative to the ray through the
actual, jittered crop centre) and ``R_cam_view`` to rotate predictions back for the metrics.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field

from colibri_core.config import StrictModel, config_from_dict, dump_config, load_config
from colibri_core.rotations import rotation_from_axis
from colibri_infer.crops import (
    CropJitter,
    CropSpec,
    allocentric_from_egocentric,
    crop_to_input,
    extract_crop,
    mirror_rotation,
    view_rotation,
)
from colibri_train.augment import AugmentConfig, TepAugment
from colibri_train.data import DatasetError, FrameRecord, collect_frames, read_rgb, split_frames
from colibri_train.engine import Task
from colibri_train.pose.losses import LOSSES, angle_error_rad, axis_loss, predicted_axis
from colibri_train.pose.model import build_pose_model

TASK_NAME = "pose"


class CropConfig(StrictModel):
    size_px: float = Field(256.0, gt=1)             # source pixels around the TEP at reference_width
    input_size: int = Field(128, ge=16)             # network input (square)
    reference_width: int | None = Field(None, gt=0)  # image width size_px refers to; None: as given
    #                                                 (crops scale by width / reference_width)


class JitterConfig(StrictModel):
    shift_frac: float = Field(0.1, ge=0, le=0.5)    # centre moves up to this fraction of the crop
    log_scale: float = Field(0.15, ge=0, le=1)      # size scales by exp(U(-s, s))


class PhotometricConfig(StrictModel):
    enabled: bool = True
    brightness: float = Field(0.2, ge=0)
    contrast: float = Field(0.25, ge=0)
    saturation: float = Field(0.3, ge=0)
    hue_deg: float = Field(8.0, ge=0)
    gamma: float = Field(0.2, ge=0)
    p_blur: float = Field(0.3, ge=0, le=1)
    blur_sigma_max: float = Field(1.2, ge=0)
    p_noise: float = Field(0.3, ge=0, le=1)
    noise_std_max: float = Field(0.03, ge=0)


class PoseModelConfig(StrictModel):
    hidden: int = Field(256, ge=8)
    dropout: float = Field(0.0, ge=0, lt=1)
    backbone_weights: str | None = None


class PoseConfig(StrictModel):
    """``configs/train/pose.yaml``."""

    data: list[str] = Field(default_factory=list)
    val: list[str] = Field(default_factory=list)     # explicit val folders; else split off data
    val_fraction: float = Field(0.1, ge=0, lt=1)
    split_seed: int = 0
    split_block: int = Field(1, ge=1)                # keep runs of frame ids together (videos)
    target: Literal["plain", "allocentric"] = "plain"
    loss: Literal["mse", "cosine", "angle"] = "mse"
    crop: CropConfig = Field(default_factory=CropConfig)
    jitter: JitterConfig = Field(default_factory=JitterConfig)
    photometric: PhotometricConfig = Field(default_factory=PhotometricConfig)
    p_hflip: float = Field(0.0, ge=0, le=1)          # mirrored crops, label mirrored in the target frame
    model: PoseModelConfig = Field(default_factory=PoseModelConfig)
    cache_images: bool = True


def load_pose_config(path: str | Path | None = None, overrides: dict | None = None) -> PoseConfig:
    """The bundled ``configs/train/pose.yaml`` (or ``path``) with overrides."""
    from colibri_core.config import default_config_path

    if path is None:
        try:
            path = default_config_path("train/pose.yaml")
        except Exception:
            return config_from_dict(overrides or {}, PoseConfig, "<pose defaults>")
    return load_config(path, PoseConfig, overrides)


def crop_size_for(cfg_crop: CropConfig | dict, image_width: int) -> float:
    """Crop size in source pixels for an image ``image_width`` wide."""
    c = cfg_crop if isinstance(cfg_crop, dict) else cfg_crop.model_dump()
    ref = c.get("reference_width")
    return float(c["size_px"]) * (image_width / ref if ref else 1.0)


def frame_rotation(record: FrameRecord) -> np.ndarray:
    """``R_cam_trocar`` of a frame (canonical roll when only ``axis_cam`` is labelled)."""
    lab = record.label
    if lab.R_cam_trocar is not None:
        return np.asarray(lab.R_cam_trocar, dtype=float)
    return rotation_from_axis(np.asarray(lab.axis_cam, dtype=float))


class PoseCropDataset:
    """Frames -> ``{"image": (3,N,N) [0,1], "R_target": (3,3), "R_cam_view": (3,3),
    "axis_cam": (3,)}``; per-item RNG seeded by ``(seed, epoch, index)`` (resumable)."""

    def __init__(self, records: list[FrameRecord], cfg: PoseConfig, train: bool, seed: int = 0) -> None:
        self.records = list(records)
        self.cfg = cfg
        self.train = train
        self.seed = int(seed)
        self.epoch = 0
        self.jitter = CropJitter(cfg.jitter.shift_frac, cfg.jitter.log_scale)
        p = cfg.photometric
        self.photometric = TepAugment(AugmentConfig(
            brightness=p.brightness, contrast=p.contrast, saturation=p.saturation, hue_deg=p.hue_deg, gamma=p.gamma,
            p_blur=p.p_blur, blur_sigma_max=p.blur_sigma_max, p_noise=p.p_noise, noise_std_max=p.noise_std_max)) \
            if (train and p.enabled) else None
        self._cache: dict[int, np.ndarray] | None = {} if cfg.cache_images else None

    def __len__(self) -> int:
        return len(self.records)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _image(self, i: int) -> np.ndarray:
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        img = read_rgb(self.records[i])
        if self._cache is not None:
            self._cache[i] = img
        return img

    def __getitem__(self, i: int) -> dict:
        rec = self.records[i]
        cam = rec.dataset.camera
        img = self._image(i)
        tep = np.asarray(rec.label.tep_px, dtype=float)
        size = crop_size_for(self.cfg.crop, cam.width)
        spec = CropSpec(size, self.cfg.crop.input_size)
        centre = tep
        rng = np.random.default_rng([self.seed, self.epoch, i]) if self.train else None
        if rng is not None:
            offset, size = self.jitter.sample(rng, spec)
            centre = tep + offset
        crop = extract_crop(img, centre, size, spec.input_size)
        R_cam = frame_rotation(rec)
        R_cam_view = view_rotation(cam, centre)
        R_target = allocentric_from_egocentric(R_cam, R_cam_view) if self.cfg.target == "allocentric" else R_cam
        if rng is not None:
            if self.photometric is not None:
                crop = self.photometric.photometric(crop, rng)
            if self.cfg.p_hflip > 0 and rng.random() < self.cfg.p_hflip:
                crop = np.ascontiguousarray(crop[:, ::-1])
                R_target = mirror_rotation(R_target)
        return {
            "image": torch.from_numpy(crop_to_input(crop)),
            "R_target": torch.from_numpy(R_target.astype(np.float32)),
            "R_cam_view": torch.from_numpy(R_cam_view.astype(np.float32)),
            "axis_cam": torch.from_numpy(R_cam[:, 2].astype(np.float32)),
        }


def angle_summary_deg(err_deg: np.ndarray) -> dict[str, float]:
    """Median / mean / p90 of angle errors (deg) and the share under 5 / 10 / 15 deg (%)."""
    e = np.asarray(err_deg, dtype=float)
    if e.size == 0:
        return {"n": 0}
    return {"n": int(e.size), "median_deg": float(np.median(e)), "mean_deg": float(np.mean(e)),
            "p90_deg": float(np.percentile(e, 90)), "max_deg": float(np.max(e)),
            "pct_under_5": float(100 * np.mean(e < 5)), "pct_under_10": float(100 * np.mean(e < 10)),
            "pct_under_15": float(100 * np.mean(e < 15))}


class PoseTask(Task):
    """The axis regressor on the shared engine."""

    name = TASK_NAME

    def __init__(self, cfg: PoseConfig, seed: int = 0) -> None:
        if cfg.loss not in LOSSES:
            raise ValueError(f"unknown loss {cfg.loss}")
        self.cfg = cfg
        self.seed = int(seed)
        self._datasets: tuple | None = None

    def config(self) -> dict:
        return dump_config(self.cfg)

    def build_model(self) -> torch.nn.Module:
        m = self.cfg.model
        return build_pose_model(hidden=m.hidden, dropout=m.dropout, backbone_weights=m.backbone_weights)

    def records(self) -> tuple[list[FrameRecord], list[FrameRecord]]:
        if not self.cfg.data:
            raise DatasetError("no training data: pass --data DIR (or set 'data' in the config)")
        recs = collect_frames(self.cfg.data, require="axis")
        if self.cfg.val:
            return recs, collect_frames(self.cfg.val, require="axis")
        return split_frames(recs, self.cfg.val_fraction, self.cfg.split_seed, self.cfg.split_block)

    def datasets(self):
        if self._datasets is None:
            tr, va = self.records()
            self._datasets = (PoseCropDataset(tr, self.cfg, train=True, seed=self.seed),
                              PoseCropDataset(va, self.cfg, train=False) if va else None)
        return self._datasets

    def compute_loss(self, model, batch):
        raw = model(batch["image"])
        loss = axis_loss(self.cfg.loss, raw.float(), batch["R_target"])
        with torch.no_grad():
            err = angle_error_rad(raw.float(), batch["R_target"])
        return loss, {"angle_deg": float(torch.rad2deg(err).mean())}

    def validate(self, model, loader) -> dict[str, float]:
        errs = []
        for batch in loader:
            dev = next(model.parameters()).device
            raw = model(batch["image"].to(dev)).float().cpu()
            axis = predicted_axis(raw)
            if self.cfg.target == "allocentric":
                axis = (batch["R_cam_view"] @ axis[..., None])[..., 0]
            gt = batch["axis_cam"]
            errs.append(torch.atan2(torch.linalg.cross(axis, gt).norm(dim=-1), (axis * gt).sum(-1)))
        e = np.degrees(torch.cat(errs).numpy()) if errs else np.zeros(0)
        s = angle_summary_deg(e)
        return {"val_score": s.get("mean_deg", float("inf")),
                **{f"val_{k}": v for k, v in s.items() if k != "n"}}
