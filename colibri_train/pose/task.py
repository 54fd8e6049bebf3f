"""``colibri-train pose``: the axis regressor as a :class:`colibri_train.engine.Task`.

Items: a crop around the ground-truth TEP (jittered in training: shift and scale; photometric
augmentation from :class:`colibri_train.augment.TepAugment`), the target rotation (plain:
``R_cam_trocar``, the paper's; allocentric: ``R_view_trocar`` relative to the ray through the
actual, jittered crop centre) and ``R_cam_view`` to rotate predictions back for the metrics.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from pydantic import Field, model_validator

from colibri_core.config import StrictModel, config_from_dict, dump_config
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
from colibri_train.augment import PhotometricConfig, TepAugment
from colibri_train.data import DatasetError, FrameRecord, collect_frames, read_rgb, split_frames
from colibri_train.engine import Task
from colibri_train.pose.losses import LOSSES, angle_error_rad, axis_loss, predicted_axis
from colibri_train.pose.model import build_pose_model
from colibri_train.task_config import DataConfig, TrainConfig, load_task_config

TASK_NAME = "pose"


class CropConfig(StrictModel):
    size_px: float = Field(256.0, gt=1)             # source pixels around the TEP at reference_width
    input_size: int = Field(128, ge=16)             # network input (square)
    reference_width: int | None = Field(None, gt=0)  # image width size_px refers to; None: as given
    #                                                 (crops scale by width / reference_width)


class PoseDataConfig(DataConfig):
    cache_images: bool = True


class PoseTargetConfig(StrictModel):
    rotation: Literal["plain", "allocentric"] = "plain"   # plain: R_cam_trocar (the paper's); allocentric:
    #                                                       relative to the ray through the crop centre


class PoseAugmentConfig(PhotometricConfig):
    """``augment:`` of the axis regressor (training only): crop jitter, mirrored crops, photometric."""

    enabled: bool = True                            # false: no augmentation at all
    photometric: bool = True                        # false: jitter and mirroring only
    shift_frac: float = Field(0.1, ge=0, le=0.5)    # crop centre moves up to this fraction of the crop
    log_scale: float = Field(0.15, ge=0, le=1)      # crop side scales by exp(U(-s, s))
    p_hflip: float = Field(0.0, ge=0, le=1)         # mirrored crops, label mirrored in the target frame
    blur_sigma_max: float = Field(1.2, ge=0)


class PoseModelConfig(StrictModel):
    hidden: int = Field(256, ge=8)
    dropout: float = Field(0.0, ge=0, lt=1)
    backbone_weights: str | None = None


class PoseTrainConfig(TrainConfig):
    """``train:`` with the axis regressor's defaults (a partial ``train:`` section keeps them)."""

    batch: int = Field(16, ge=1)
    lr: float = Field(3e-4, gt=0)


class PoseConfig(StrictModel):
    """``configs/train/pose.yaml`` (the shape of ``tep.yaml``: :mod:`colibri_train.task_config`)."""

    model: PoseModelConfig = Field(default_factory=PoseModelConfig)
    data: PoseDataConfig = Field(default_factory=PoseDataConfig)
    crop: CropConfig = Field(default_factory=CropConfig)
    target: PoseTargetConfig = Field(default_factory=PoseTargetConfig)
    loss: Literal["mse", "cosine", "angle"] = "mse"
    augment: PoseAugmentConfig = Field(default_factory=PoseAugmentConfig)
    train: PoseTrainConfig = Field(default_factory=PoseTrainConfig)

    @model_validator(mode="before")
    @classmethod
    def _flat_shape(cls, data: Any) -> Any:
        return pose_config_from_flat(data) if isinstance(data, dict) else data

    @property
    def allocentric(self) -> bool:
        return self.target.rotation == "allocentric"

    @staticmethod
    def from_older_shape(d: dict) -> dict:
        """A file of the flat shape before 2026-12-17 in today's sections (:func:`pose_config_from_flat`)."""
        return pose_config_from_flat(d)


_FLAT_DATA_KEYS = ("val", "val_fraction", "split_seed", "split_block", "cache_images")


def pose_config_from_flat(d: dict) -> dict:
    """A pose config of the flat shape before 2026-12-17 (``data: [dirs]``, ``target: plain``,
    ``jitter:``, ``photometric:``, ``p_hflip``: run folders and checkpoints of that time) in
    today's sections; a config of today's shape is returned as it is."""
    if not (isinstance(d.get("data"), list) or isinstance(d.get("target"), str)
            or any(k in d for k in (*_FLAT_DATA_KEYS, "jitter", "photometric", "p_hflip"))):
        return d
    out = {k: v for k, v in d.items() if k not in (*_FLAT_DATA_KEYS, "jitter", "photometric", "p_hflip")}
    # a key given in today's sections (the CLI flags and --set land there) wins over its flat form
    data = d.get("data")
    flat_data = {k: d[k] for k in _FLAT_DATA_KEYS if k in d}
    out["data"] = {"train": data, **flat_data} if isinstance(data, list) else {**flat_data, **(data or {})}
    if isinstance(d.get("target"), str):
        out["target"] = {"rotation": d["target"]}
    photometric = dict(d.get("photometric") or {})
    augment = {"photometric": photometric.pop("enabled")} if "enabled" in photometric else {}
    augment.update(photometric)
    augment.update(d.get("jitter") or {})
    if "p_hflip" in d:
        augment["p_hflip"] = d["p_hflip"]
    augment.update(d.get("augment") or {})
    if augment:
        out["augment"] = augment
    return out


def load_pose_config(path: str | Path | None = None, overrides: dict | None = None) -> PoseConfig:
    """The bundled ``configs/train/pose.yaml`` (or ``path``) with overrides."""
    from colibri_core.config import default_config_path

    if path is None:
        try:
            path = default_config_path("train/pose.yaml")
        except Exception:
            return config_from_dict(overrides or {}, PoseConfig, "<pose defaults>")
    return load_task_config(PoseConfig, Path(path), overrides)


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
        a = cfg.augment
        self.augment = train and a.enabled
        self.jitter = CropJitter(a.shift_frac, a.log_scale)
        self.photometric = TepAugment(a.photometric_only()) if (self.augment and a.photometric) else None
        self._cache: dict[int, np.ndarray] | None = {} if cfg.data.cache_images else None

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
        rng = np.random.default_rng([self.seed, self.epoch, i]) if self.augment else None
        if rng is not None:
            offset, size = self.jitter.sample(rng, spec)
            centre = tep + offset
        crop = extract_crop(img, centre, size, spec.input_size)
        R_cam = frame_rotation(rec)
        R_cam_view = view_rotation(cam, centre)
        R_target = allocentric_from_egocentric(R_cam, R_cam_view) if self.cfg.allocentric else R_cam
        if rng is not None:
            if self.photometric is not None:
                crop = self.photometric.photometric(crop, rng)
            if self.cfg.augment.p_hflip > 0 and rng.random() < self.cfg.augment.p_hflip:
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

    def __init__(self, cfg: PoseConfig) -> None:
        if cfg.loss not in LOSSES:
            raise ValueError(f"unknown loss {cfg.loss}")
        self.cfg = cfg
        self.seed = cfg.train.seed
        self._datasets: tuple | None = None

    def config(self) -> dict:
        d = dump_config(self.cfg)
        d.pop("train", None)   # the run's train settings are saved as the engine's options
        return d

    def saved_config(self, saved: dict) -> dict:
        d = dump_config(config_from_dict(saved, PoseConfig, "<saved pose config>"))
        d.pop("train", None)
        return d

    def build_model(self) -> torch.nn.Module:
        m = self.cfg.model
        return build_pose_model(hidden=m.hidden, dropout=m.dropout, backbone_weights=m.backbone_weights)

    def records(self) -> tuple[list[FrameRecord], list[FrameRecord]]:
        d = self.cfg.data
        if not d.train:
            raise DatasetError("no training data: pass --data DIR (or set data.train in the config)")
        recs = collect_frames(d.train, require="axis")
        if d.val:
            return recs, collect_frames(d.val, require="axis")
        return split_frames(recs, d.val_fraction, d.split_seed, d.split_block)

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
            if self.cfg.allocentric:
                axis = (batch["R_cam_view"] @ axis[..., None])[..., 0]
            gt = batch["axis_cam"]
            errs.append(torch.atan2(torch.linalg.cross(axis, gt).norm(dim=-1), (axis * gt).sum(-1)))
        e = np.degrees(torch.cat(errs).numpy()) if errs else np.zeros(0)
        s = angle_summary_deg(e)
        return {"val_score": s.get("mean_deg", float("inf")),
                **{f"val_{k}": v for k, v in s.items() if k != "n"}}
