"""Reading the dataset layout of CONVENTIONS.md for training: several folders mixed, a
train/val split by frame id with a fixed seed, image size checks, and the TEP heatmap dataset
(augmentation in the loader, targets from ``tep_px``).

Task-independent pieces (:class:`FrameRecord`, :func:`collect_frames`, :func:`split_frames`,
:func:`read_rgb`) are what the pose task reuses for its crops.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colibri_core.dataset import Dataset, DatasetError, FrameLabel, open_datasets, read_exr
from colibri_core.heatmap import gaussian_heatmap

__all__ = ["DatasetError", "FrameRecord", "collect_frames", "split_frames", "read_rgb", "has_tep_label",
           "has_axis_label", "tep_target_px", "TepHeatmapDataset", "image_to_tensor", "check_label_values",
           "require_visible_tep"]


@dataclass(frozen=True)
class FrameRecord:
    """One frame of one dataset folder."""

    dataset: Dataset
    label: FrameLabel

    @property
    def frame_id(self) -> int:
        return self.label.frame_id

    @property
    def key(self) -> str:
        """Unique across mixed folders: ``<folder>/<frame id>``."""
        return f"{self.dataset.root}/{self.label.frame_id:06d}"

    @property
    def size(self) -> tuple[int, int]:
        """(W, H) of the dataset's camera (what its images must be)."""
        return self.dataset.camera.width, self.dataset.camera.height


def has_tep_label(label: FrameLabel) -> bool:
    """A frame that can train the TEP detector: a visible TEP with pixel coordinates, or an
    explicit negative (``tep_visible`` false: the heatmap is empty)."""
    if label.tep_visible:
        return label.tep_px is not None
    return label.params.get("labelled", True) is not False


def has_axis_label(label: FrameLabel) -> bool:
    """A frame with a trocar-axis label and a visible TEP (what the pose task needs)."""
    return label.tep_visible and label.tep_px is not None and (label.axis_cam is not None
                                                               or label.R_cam_trocar is not None)


def tep_target_px(label: FrameLabel, width: int, height: int) -> np.ndarray | None:
    """The TEP the heatmap is drawn around, or None (occluded / outside the image / negative)."""
    if not label.tep_visible or label.tep_px is None:
        return None
    tep = np.asarray(label.tep_px, dtype=np.float64)
    if not np.all(np.isfinite(tep)):
        return None
    if tep[0] < -0.5 or tep[1] < -0.5 or tep[0] > width - 0.5 or tep[1] > height - 0.5:
        return None
    return tep


def collect_frames(roots: Iterable[str | Path] | Sequence[Dataset], require: str | None = "tep") -> list[FrameRecord]:
    """Frames of several dataset folders (mixed, in folder then frame-id order).

    ``require``: ``"tep"`` (TEP labels or explicit negatives), ``"axis"`` (axis labels) or None.
    Raises :class:`DatasetError` (one line) when no folder or no usable frame is found."""
    items = list(roots)
    datasets = items if items and all(isinstance(d, Dataset) for d in items) else open_datasets(items)
    test = {"tep": has_tep_label, "axis": has_axis_label, None: lambda lab: True}.get(require)
    if test is None:
        raise ValueError(f"require={require!r}: expected 'tep', 'axis' or None")
    out: list[FrameRecord] = []
    for ds in datasets:
        out.extend(FrameRecord(ds, lab) for lab in ds.labels if test(lab) and "image" in lab.files)
    check_label_values(out)
    if not out:
        names = ", ".join(str(d.root) for d in datasets)
        what = {"tep": "TEP labels", "axis": "axis labels", None: "frames"}[require]
        raise DatasetError(f"{names}: no frames with {what} (labels.jsonl empty or unlabelled)")
    return out


def check_label_values(records: Sequence[FrameRecord]) -> None:
    """Refuse (one line naming the folder, frame and field) a frame whose label holds a non-finite
    value or a visible TEP outside the image: training would silently turn it into a negative."""
    from colibri_core.dataset import label_problems

    for r in records:
        problems = label_problems(r.label, r.dataset.camera)
        if problems:
            raise DatasetError(f"{r.dataset.root / 'labels.jsonl'}: frame {r.frame_id}: {problems[0]} "
                               "(fix or remove the line; colibri-gen verify lists every bad frame)")


def require_visible_tep(records: Sequence[FrameRecord]) -> None:
    """Refuse a TEP training set without a single visible TEP (it would train a detector that
    finds nothing, and save it as best.pt)."""
    if records and not any(tep_target_px(r.label, *r.size) is not None for r in records):
        names = ", ".join(sorted({str(r.dataset.root) for r in records}))
        raise DatasetError(f"{names}: no frame with a visible TEP among {len(records)} training frame(s) "
                           "(all negatives); add labelled frames")


def _unit_hash(seed: int, value: int) -> float:
    h = hashlib.blake2b(f"{seed}:{value}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") / 2**64


def split_frames(records: Sequence[FrameRecord], val_fraction: float = 0.1, seed: int = 0,
                 block: int = 1) -> tuple[list[FrameRecord], list[FrameRecord]]:
    """Train / val split by frame id with a fixed seed.

    A frame goes to val when ``hash(seed, frame_id // block) < val_fraction``: stable when a
    dataset grows (a resumed generator) and independent of the folder order; ``block > 1`` keeps
    runs of consecutive frames (video sequences) on one side. At least one frame stays on each
    side when there are two or more frames and ``0 < val_fraction < 1``."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    block = max(1, int(block))
    scores = [_unit_hash(seed, r.frame_id // block) for r in records]
    val = [r for r, s in zip(records, scores, strict=True) if s < val_fraction]
    tr = [r for r, s in zip(records, scores, strict=True) if s >= val_fraction]
    if val_fraction > 0 and len(records) >= 2:
        if not val:
            i = int(np.argmin(scores))
            val, tr = [records[i]], [r for j, r in enumerate(records) if j != i]
        elif not tr:
            i = int(np.argmax(scores))
            tr, val = [records[i]], [r for j, r in enumerate(records) if j != i]
    return tr, val


def read_rgb(record: FrameRecord, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """The frame's RGB uint8 image; one-line :class:`DatasetError` when it is not the size of
    the dataset's camera (or ``expected_size`` (W, H))."""
    img = record.dataset.image(record.label)
    want = expected_size or record.size
    if (img.shape[1], img.shape[0]) != tuple(want):
        raise DatasetError(f"{record.dataset.path(record.label, 'image')}: image is {img.shape[1]}x{img.shape[0]}, "
                           f"expected {want[0]}x{want[1]} (the dataset's camera size)")
    return img


def image_to_tensor(rgb: np.ndarray):
    """uint8 (H, W, 3) -> float32 torch (3, H, W) in [0, 1] (normalisation is inside the model)."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float().div_(255.0)


class TepHeatmapDataset:
    """Frames -> ``{"image": (3,H,W) float [0,1], "heatmap": (1,H,W), "tep_px": (2,), "has_tep": ()}``.

    ``tep_px`` is NaN for frames without a visible TEP. With an :class:`~colibri_train.augment.TepAugment`
    each item is augmented with an RNG seeded by ``(seed, epoch, index)`` (deterministic and
    resumable); targets are drawn with :func:`gaussian_heatmap` around the moved TEP
    (``target="regenerate"``) or the stored EXR is warped with the image (``target="stored"``).
    """

    def __init__(self, records: Sequence[FrameRecord], sigma: float = 1.0, radius: float = 15.0,
                 augment=None, seed: int = 0, target: str = "regenerate", cache_images: bool = False) -> None:
        if target not in ("regenerate", "stored"):
            raise ValueError(f"target={target!r}: expected 'regenerate' or 'stored'")
        self.records = list(records)
        self.sigma, self.radius = float(sigma), float(radius)
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        self.target = target
        self._cache: dict[int, np.ndarray] | None = {} if cache_images else None

    def __len__(self) -> int:
        return len(self.records)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _image(self, index: int) -> np.ndarray:
        if self._cache is not None and index in self._cache:
            return self._cache[index]
        img = read_rgb(self.records[index])
        if self._cache is not None:
            self._cache[index] = img
        return img

    def raw(self, index: int) -> tuple[np.ndarray, np.ndarray | None]:
        """(rgb, tep_px or None) without augmentation."""
        rec = self.records[index]
        img = self._image(index)
        return img, tep_target_px(rec.label, img.shape[1], img.shape[0])

    def __getitem__(self, index: int) -> dict:
        import torch

        rec = self.records[index]
        img, tep = self.raw(index)
        stored = None
        if self.target == "stored":
            if "heatmap" not in rec.label.files:
                raise DatasetError(f"{rec.dataset.root}: frame {rec.frame_id} has no stored heatmap "
                                   "(use target: regenerate)")
            stored = read_exr(rec.dataset.path(rec.label, "heatmap"))
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            img, tep, stored = self.augment(img, tep, rng, heatmap=stored)
        h, w = img.shape[:2]
        if stored is not None:
            heat = np.asarray(stored, dtype=np.float32)
        else:
            heat = gaussian_heatmap(w, h, tep, sigma=self.sigma, radius=self.radius)
        tep_arr = np.full(2, np.nan, dtype=np.float32) if tep is None else np.asarray(tep, dtype=np.float32)
        return {
            "image": image_to_tensor(img),
            "heatmap": torch.from_numpy(heat[None]),
            "tep_px": torch.from_numpy(tep_arr),
            "has_tep": torch.tensor(tep is not None),
        }
