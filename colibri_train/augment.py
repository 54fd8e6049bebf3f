"""Training augmentations for the TEP detector (numpy / OpenCV, in the data loader).

Geometry: one affine warp (scale, small rotation, horizontal flip, crop) applied to the image
and, consistently, to the TEP label (pixel centres at integer coordinates, so a point maps as
``p_out = A p_in + b`` exactly as ``cv2.warpAffine`` samples). Crops either keep the TEP inside
(with a margin) or exclude it (the target becomes an empty heatmap). A fraction of samples is
shrunk by ``coarse_scale`` so that the same network serves the coarse pass of the
coarse-to-fine runtime. Photometric: brightness, contrast, saturation, hue, gamma, Gaussian blur,
Gaussian noise.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from pydantic import Field

from colibri_core.config import StrictModel


class PhotometricConfig(StrictModel):
    """Photometric augmentation (shared by the TEP detector's and the axis regressor's ``augment:``)."""

    brightness: float = Field(0.2, ge=0)           # +- fraction of full scale
    contrast: float = Field(0.25, ge=0)            # x in [1-c, 1+c]
    saturation: float = Field(0.3, ge=0)
    hue_deg: float = Field(8.0, ge=0)
    gamma: float = Field(0.2, ge=0)                # gamma in [1-g, 1+g]
    p_blur: float = Field(0.3, ge=0, le=1)
    blur_sigma_max: float = Field(1.5, ge=0)
    p_noise: float = Field(0.3, ge=0, le=1)
    noise_std_max: float = Field(0.03, ge=0)       # fraction of full scale

    def photometric_only(self) -> AugmentConfig:
        """These photometric settings as an :class:`AugmentConfig` (for :meth:`TepAugment.photometric`)."""
        return AugmentConfig(**{k: getattr(self, k) for k in PhotometricConfig.model_fields})


class AugmentConfig(PhotometricConfig):
    """Augmentation settings (``augment:`` in configs/train/tep.yaml)."""

    enabled: bool = True
    scale_min: float = Field(0.8, gt=0)
    scale_max: float = Field(1.25, gt=0)
    p_coarse: float = Field(0.25, ge=0, le=1)      # samples shrunk by coarse_scale (for the coarse pass)
    coarse_scale: float = Field(0.25, gt=0, le=1)
    rotate_deg: float = Field(10.0, ge=0)
    p_hflip: float = Field(0.5, ge=0, le=1)
    p_exclude: float = Field(0.1, ge=0, le=1)      # crops that leave the TEP out (empty heatmap)
    keep_margin_px: float = Field(8.0, ge=0)       # a kept TEP lies this far inside the crop
    exclude_margin_px: float = Field(16.0, ge=0)   # an excluded TEP lies this far outside


def _crop_origin_range(lo: float, hi: float, out: int) -> tuple[float, float]:
    """Origins o with the crop [o, o + out - 1] inside [lo, hi] (or the centred one)."""
    if hi - lo + 1 >= out:
        return lo, hi - out + 1
    c = (lo + hi - out + 1) / 2.0
    return c, c


class TepAugment:
    """``aug(rgb, tep_px | None, rng, heatmap=None) -> (rgb, tep_px | None, heatmap | None)``.

    ``output_size`` (W, H): the training crop (None: the input frame's size)."""

    def __init__(self, cfg: AugmentConfig | None = None, output_size: tuple[int, int] | None = None) -> None:
        self.cfg = cfg or AugmentConfig()
        self.output_size = output_size

    # -- geometry
    def sample_affine(self, w: int, h: int, tep: np.ndarray | None, rng: np.random.Generator
                      ) -> tuple[np.ndarray, tuple[int, int]]:
        c = self.cfg
        W, H = self.output_size or (w, h)
        if c.enabled:
            s = math.exp(rng.uniform(math.log(c.scale_min), math.log(max(c.scale_min, c.scale_max))))
            if rng.random() < c.p_coarse:
                s *= c.coarse_scale
            ang = math.radians(rng.uniform(-c.rotate_deg, c.rotate_deg))
            flip = rng.random() < c.p_hflip
        else:
            s, ang, flip = 1.0, 0.0, False
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        R = s * np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
        if flip:
            R = R @ np.array([[-1.0, 0.0], [0.0, 1.0]])
        # transformed frame: p' = R (p - c) + c
        corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]]) - [cx, cy]
        tc = corners @ R.T + [cx, cy]
        lo, hi = tc.min(axis=0) + 0.5, tc.max(axis=0) - 0.5
        ox_rng = _crop_origin_range(lo[0], hi[0], W)
        oy_rng = _crop_origin_range(lo[1], hi[1], H)
        t = None if tep is None else R @ (np.asarray(tep, float) - [cx, cy]) + [cx, cy]
        exclude = c.enabled and t is not None and rng.random() < c.p_exclude
        if self.output_size is None and not c.enabled:
            o = np.zeros(2)
        elif t is not None and not exclude:
            m = min(c.keep_margin_px, (W - 1) / 2.0, (H - 1) / 2.0)
            o = np.empty(2)
            for k, (rlo, rhi), size in ((0, ox_rng, W), (1, oy_rng, H)):
                a, b = max(rlo, t[k] - (size - 1 - m)), min(rhi, t[k] - m)
                if a > b:  # TEP near the border of the transformed frame: keep it in anyway
                    a, b = t[k] - (size - 1 - m), t[k] - m
                o[k] = rng.uniform(a, b)
        else:
            o = np.array([rng.uniform(*ox_rng), rng.uniform(*oy_rng)])
            if exclude:
                mx = c.exclude_margin_px
                for _ in range(20):
                    inside = (o[0] - mx <= t[0] <= o[0] + W - 1 + mx) and (o[1] - mx <= t[1] <= o[1] + H - 1 + mx)
                    if not inside:
                        break
                    o = np.array([rng.uniform(*ox_rng), rng.uniform(*oy_rng)])
        o = np.round(o) if s == 1.0 and ang == 0.0 and not flip else o  # pure crops stay pixel-aligned
        M = np.zeros((2, 3))
        M[:, :2] = R
        M[:, 2] = -R @ np.array([cx, cy]) + [cx, cy] - o
        return M, (W, H)

    def __call__(self, rgb: np.ndarray, tep: np.ndarray | None, rng: np.random.Generator,
                 heatmap: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        h, w = rgb.shape[:2]
        M, (W, H) = self.sample_affine(w, h, tep, rng)
        identity = np.allclose(M, [[1, 0, 0], [0, 1, 0]]) and (w, h) == (W, H)
        if identity:
            out = rgb.copy()
        else:
            out = cv2.warpAffine(rgb, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            if heatmap is not None:
                heatmap = cv2.warpAffine(np.asarray(heatmap, np.float32), M, (W, H), flags=cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        new_tep = None
        if tep is not None:
            p = M[:, :2] @ np.asarray(tep, float) + M[:, 2]
            if -0.5 <= p[0] <= W - 0.5 and -0.5 <= p[1] <= H - 0.5:
                new_tep = p
            elif heatmap is not None:
                heatmap = np.zeros_like(heatmap)
        if self.cfg.enabled:
            out = self.photometric(out, rng)
        return out, new_tep, heatmap

    # -- colour, blur, noise
    def photometric(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        c = self.cfg
        img = rgb.astype(np.float32) / 255.0
        if c.saturation > 0 or c.hue_deg > 0:
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # H in degrees [0, 360), S, V in [0, 1]
            hsv[..., 0] = (hsv[..., 0] + rng.uniform(-c.hue_deg, c.hue_deg)) % 360.0
            hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(1 - c.saturation, 1 + c.saturation), 0, 1)
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
        if c.contrast > 0:
            mean = float(img.mean())
            img = (img - mean) * rng.uniform(1 - c.contrast, 1 + c.contrast) + mean
        if c.brightness > 0:
            img = img + rng.uniform(-c.brightness, c.brightness)
        img = np.clip(img, 0.0, 1.0)
        if c.gamma > 0:
            img = img ** rng.uniform(max(0.05, 1 - c.gamma), 1 + c.gamma)
        if c.blur_sigma_max > 0 and rng.random() < c.p_blur:
            img = cv2.GaussianBlur(img, (0, 0), sigmaX=rng.uniform(0.3, max(0.3, c.blur_sigma_max)))
        if c.noise_std_max > 0 and rng.random() < c.p_noise:
            img = img + rng.normal(0.0, rng.uniform(0, c.noise_std_max), img.shape).astype(np.float32)
        return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
