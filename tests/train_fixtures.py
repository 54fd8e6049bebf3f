"""Tiny synthetic datasets for the training tests (TEP and pose), in the dataset layout of
CONVENTIONS.md, written with :class:`colibri_core.dataset.DatasetWriter`.

A trocar-like target is drawn with OpenCV at a known sub-pixel TEP: a bright metallic hub
(an ellipse whose minor axis follows the projected trocar axis, ratio ``|axis_z|``) with a dark
entry opening whose centre is the TEP, on a random textured background. Heatmaps are written
with :func:`colibri_core.heatmap.gaussian_heatmap` (sigma 1, radius 15).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.dataset import DatasetWriter, FrameLabel
from colibri_core.heatmap import gaussian_heatmap
from colibri_core.rotations import rotation_from_axis

SHIFT = 4  # cv2 sub-pixel drawing: coordinates in 1/16 px


def nominal_camera(width: int, height: int) -> CameraModel:
    f = 1.4 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    return CameraModel(K, width, height)


def _fx(x: float) -> int:
    return int(round(x * (1 << SHIFT)))


def draw_trocar(width: int, height: int, tep_px: np.ndarray | None, axis_cam: np.ndarray | None,
                rng: np.random.Generator, radius_px: float = 7.0) -> np.ndarray:
    """RGB uint8 frame with the trocar-like target centred on ``tep_px`` (None: background only)."""
    base = rng.uniform(60, 160, 3)
    img = np.empty((height, width, 3), np.float32)
    img[:] = base
    noise = cv2.GaussianBlur(rng.normal(0, 25, (height, width, 3)).astype(np.float32), (0, 0), 3)
    img = np.clip(img + noise, 0, 255).astype(np.uint8)
    for _ in range(3):  # distractor blobs (not rings)
        c = (int(rng.uniform(0, width)), int(rng.uniform(0, height)))
        cv2.circle(img, c, int(rng.uniform(2, 6)), tuple(float(x) for x in rng.uniform(0, 255, 3)), -1, cv2.LINE_AA)
    if tep_px is None:
        return img
    u, v = float(tep_px[0]), float(tep_px[1])
    a = np.array([0.0, 0.0, 1.0]) if axis_cam is None else np.asarray(axis_cam, float)
    minor = max(0.35, abs(a[2]))
    ang = float(np.degrees(np.arctan2(a[1], a[0]))) if np.hypot(a[0], a[1]) > 1e-6 else 0.0
    r = radius_px
    hub = tuple(float(x) for x in rng.uniform(190, 240, 3))
    cv2.ellipse(img, (_fx(u), _fx(v)), (_fx(r * minor), _fx(r)), ang, 0, 360, hub, -1, cv2.LINE_AA, SHIFT)
    cv2.ellipse(img, (_fx(u), _fx(v)), (_fx(0.45 * r * minor), _fx(0.45 * r)), ang, 0, 360, (15, 15, 20), -1,
                cv2.LINE_AA, SHIFT)
    return img


def make_tep_dataset(root: str | Path, n: int = 8, size: tuple[int, int] = (96, 64), seed: int = 0,
                     negatives: int = 0, with_axis: bool = False, margin: float = 12.0,
                     start_id: int = 0, write_heatmaps: bool = True) -> Path:
    """Write ``n`` labelled frames (+ ``negatives`` frames without a trocar) to ``root``."""
    root = Path(root)
    W, H = size
    cam = nominal_camera(W, H)
    meta = {"generator": "tests/train_fixtures.py", "seed": seed, "camera": cam.to_dict(),
            "config": {"size": [W, H], "n": n, "negatives": negatives}}
    writer = DatasetWriter(root, meta, identity_keys=("seed", "config"), resume=True)
    rng = np.random.default_rng(seed)
    for i in range(n + negatives):
        fid = start_id + i
        positive = i < n
        tep = np.array([rng.uniform(margin, W - 1 - margin), rng.uniform(margin, H - 1 - margin)]) if positive else None
        axis = None
        R = None
        if positive and with_axis:
            tilt = rng.uniform(0, np.radians(60))
            az = rng.uniform(-np.pi, np.pi)
            axis = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])
            R = rotation_from_axis(axis)
        img = draw_trocar(W, H, tep, axis, rng)
        label = FrameLabel(frame_id=fid, files={}, tep_px=None if tep is None else tep.tolist(),
                           tep_visible=tep is not None,
                           R_cam_trocar=None if R is None else np.asarray(R).tolist(),
                           t_cam_trocar_mm=None if R is None else [0.0, 0.0, 45.0],
                           axis_cam=None if axis is None else axis.tolist(), seed=seed * 100003 + fid,
                           params={"eye": False})
        hm = gaussian_heatmap(W, H, tep, sigma=1.0, radius=15.0) if write_heatmaps else None
        writer.write_frame(label, image=img, heatmap=hm)
    return root


# ----------------------------------------------------------------------------- a toy engine task


class ToyTask:
    """A tiny regression task on random tensors for engine tests (fast; exercises set_epoch).

    Defined lazily as a :class:`colibri_train.engine.Task` subclass by :func:`toy_task`."""


def toy_task(n_train: int = 10, n_val: int = 4, delay_s: float = 0.0, name: str = "toy", width: int = 4):
    import time

    import torch

    from colibri_train.engine import Task

    class _Items(torch.utils.data.Dataset):
        def __init__(self, n, seed):
            g = torch.Generator().manual_seed(seed)
            self.x = torch.rand(n, 3, 8, 8, generator=g)
            self.y = self.x.mean(dim=1, keepdim=True) ** 2
            self.epoch = 0

        def set_epoch(self, epoch):
            self.epoch = epoch

        def __len__(self):
            return len(self.x)

        def __getitem__(self, i):
            rng = np.random.default_rng([7, self.epoch, i])          # per-item "augmentation"
            noise = torch.from_numpy(rng.normal(0, 0.01, (3, 8, 8)).astype(np.float32))
            return {"x": self.x[i] + noise, "y": self.y[i]}

    class _Toy(Task):
        def __init__(self):
            self.name = name

        def build_model(self):
            return torch.nn.Sequential(torch.nn.Conv2d(3, width, 3, padding=1), torch.nn.ReLU(),
                                       torch.nn.Dropout(0.1), torch.nn.Conv2d(width, 1, 3, padding=1))

        def datasets(self):
            return _Items(n_train, 0), (_Items(n_val, 1) if n_val else None)

        def compute_loss(self, model, batch):
            if delay_s:
                time.sleep(delay_s)
            loss = torch.nn.functional.mse_loss(model(batch["x"]), batch["y"])
            return loss, {"mse": float(loss.detach())}

        def validate(self, model, loader):
            losses = [float(torch.nn.functional.mse_loss(model(b["x"]), b["y"])) for b in loader]
            return {"val_score": float(np.mean(losses)), "val_mse": float(np.mean(losses))}

        def config(self):
            return {"n_train": n_train, "width": width}

    return _Toy()
