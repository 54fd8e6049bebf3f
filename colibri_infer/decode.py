"""Heatmap -> TEP pixel decoders (pure numpy + OpenCV, no torch).

Both return ``(tep_px or None, confidence)``; ``confidence`` is the heatmap's peak value (a
sigmoid probability) and a map whose peak is below ``min_peak`` (no trocar in view) gives
``(None, confidence)``: "not found" rather than a guess. Pixel centres are at integer
coordinates (CONVENTIONS.md).

- :func:`decode_paper`: the paper's decoder, the median of the pixel coordinates with
  ``pred >= rel_threshold * max(pred)``. Its output is quantised to whole (or half) pixels.
- :func:`decode_subpixel`: DARK (Zhang et al., CVPR 2020: Gaussian modulation, then a
  second-order Taylor expansion of the log heatmap at the peak, ``offset = -H^-1 grad``), exact
  for a Gaussian target; or a weighted centroid in a window around the peak. DARK falls back to
  the centroid where the log-Hessian is not negative definite or the offset exceeds one pixel.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

DECODERS = ("subpixel", "paper")
DEFAULT_MIN_PEAK = 0.25


@dataclass
class DecoderSettings:
    """Decoder choice and parameters (stored in checkpoints' configs and the export JSON)."""

    decoder: str = "subpixel"            # "subpixel" | "paper"
    method: str = "dark"                 # subpixel: "dark" | "centroid"
    min_peak: float = DEFAULT_MIN_PEAK   # below: not found
    rel_threshold: float = 0.8           # paper decoder
    dark_blur_sigma: float = 1.0         # DARK's Gaussian modulation (0: none)
    centroid_radius: int = 3             # centroid window half size (px)

    def __post_init__(self) -> None:
        if self.decoder not in DECODERS:
            raise ValueError(f"decoder '{self.decoder}': expected one of {', '.join(DECODERS)}")
        if self.method not in ("dark", "centroid"):
            raise ValueError(f"sub-pixel method '{self.method}': expected 'dark' or 'centroid'")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> DecoderSettings:
        d = dict(d or {})
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


def _check(heatmap: np.ndarray) -> np.ndarray:
    hm = np.asarray(heatmap, dtype=np.float64)
    if hm.ndim == 3 and hm.shape[0] == 1:
        hm = hm[0]
    if hm.ndim != 2 or hm.size == 0:
        raise ValueError(f"heatmap must be a non-empty 2-D array, got shape {hm.shape}")
    return hm


def decode_paper(heatmap: np.ndarray, rel_threshold: float = 0.8, min_peak: float = DEFAULT_MIN_PEAK
                 ) -> tuple[np.ndarray | None, float]:
    """The paper's decoder: median (u, v) of the pixels with ``pred >= rel_threshold * max``."""
    hm = _check(heatmap)
    peak = float(np.nanmax(hm)) if np.isfinite(hm).any() else 0.0
    if not peak >= min_peak or peak <= 0:
        return None, max(peak, 0.0)
    vs, us = np.nonzero(hm >= rel_threshold * peak)
    return np.array([np.median(us), np.median(vs)], dtype=np.float64), peak


def _centroid(hm: np.ndarray, u0: int, v0: int, radius: int) -> np.ndarray:
    h, w = hm.shape
    u_lo, u_hi = max(0, u0 - radius), min(w - 1, u0 + radius)
    v_lo, v_hi = max(0, v0 - radius), min(h - 1, v0 + radius)
    patch = np.clip(hm[v_lo:v_hi + 1, u_lo:u_hi + 1], 0.0, None)
    total = patch.sum()
    if total <= 0:
        return np.array([u0, v0], dtype=np.float64)
    uu, vv = np.meshgrid(np.arange(u_lo, u_hi + 1), np.arange(v_lo, v_hi + 1))
    return np.array([(patch * uu).sum() / total, (patch * vv).sum() / total])


def _dark(hm: np.ndarray, u0: int, v0: int, blur_sigma: float) -> np.ndarray | None:
    h, w = hm.shape
    if not (1 <= u0 <= w - 2 and 1 <= v0 <= h - 2):
        return None
    r = 3 + int(np.ceil(3 * blur_sigma))
    u_lo, u_hi = max(0, u0 - r), min(w - 1, u0 + r)
    v_lo, v_hi = max(0, v0 - r), min(h - 1, v0 + r)
    patch = np.clip(hm[v_lo:v_hi + 1, u_lo:u_hi + 1], 0.0, None).astype(np.float64)
    if blur_sigma > 0:
        import cv2

        peak = patch.max()
        patch = cv2.GaussianBlur(patch, (0, 0), sigmaX=blur_sigma, borderType=cv2.BORDER_CONSTANT)
        if patch.max() > 0:
            patch *= peak / patch.max()  # DARK's modulation keeps the original peak value
    L = np.log(np.maximum(patch, 1e-10))
    x, y = u0 - u_lo, v0 - v_lo
    dx = 0.5 * (L[y, x + 1] - L[y, x - 1])
    dy = 0.5 * (L[y + 1, x] - L[y - 1, x])
    dxx = L[y, x + 1] - 2 * L[y, x] + L[y, x - 1]
    dyy = L[y + 1, x] - 2 * L[y, x] + L[y - 1, x]
    dxy = 0.25 * (L[y + 1, x + 1] - L[y + 1, x - 1] - L[y - 1, x + 1] + L[y - 1, x - 1])
    Hm = np.array([[dxx, dxy], [dxy, dyy]])
    det = dxx * dyy - dxy * dxy
    if not (dxx < 0 and det > 1e-12):
        return None
    off = -np.linalg.solve(Hm, np.array([dx, dy]))
    if not np.all(np.isfinite(off)) or np.abs(off).max() > 1.0:
        return None
    return np.array([u0 + off[0], v0 + off[1]])


def decode_subpixel(heatmap: np.ndarray, method: str = "dark", min_peak: float = DEFAULT_MIN_PEAK,
                    dark_blur_sigma: float = 1.0, centroid_radius: int = 3) -> tuple[np.ndarray | None, float]:
    """Sub-pixel TEP at the heatmap's global peak (DARK or weighted centroid)."""
    hm = _check(heatmap)
    hm = np.where(np.isfinite(hm), hm, 0.0)
    idx = int(np.argmax(hm))
    v0, u0 = divmod(idx, hm.shape[1])
    peak = float(hm[v0, u0])
    if not peak >= min_peak or peak <= 0:
        return None, max(peak, 0.0)
    if method == "dark":
        p = _dark(hm, u0, v0, dark_blur_sigma)
        if p is not None:
            return p, peak
    elif method != "centroid":
        raise ValueError(f"sub-pixel method '{method}': expected 'dark' or 'centroid'")
    return _centroid(hm, u0, v0, centroid_radius), peak


def decode(heatmap: np.ndarray, settings: DecoderSettings | None = None) -> tuple[np.ndarray | None, float]:
    """Decode with the configured decoder."""
    s = settings or DecoderSettings()
    if s.decoder == "paper":
        return decode_paper(heatmap, rel_threshold=s.rel_threshold, min_peak=s.min_peak)
    return decode_subpixel(heatmap, method=s.method, min_peak=s.min_peak, dark_blur_sigma=s.dark_blur_sigma,
                           centroid_radius=s.centroid_radius)
