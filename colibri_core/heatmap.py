"""The TEP heatmap target: a truncated Gaussian centred on the sub-pixel TEP.

Paper: sigma 1 px, truncated 15 px from the centre. Pixel (u, v) has its centre at integer
coordinates (CONVENTIONS.md), so a TEP at (10.0, 20.0) peaks exactly on pixel column 10, row 20.
"""

from __future__ import annotations

import numpy as np


def gaussian_heatmap(width: int, height: int, tep_px: np.ndarray | None,
                     sigma: float = 1.0, radius: float = 15.0) -> np.ndarray:
    """float32 (H, W) heatmap, ``exp(-d^2 / 2 sigma^2)`` for ``d <= radius``, else 0.

    ``tep_px=None`` (no visible TEP) gives an all-zero map.
    """
    if sigma <= 0 or radius <= 0:
        raise ValueError("heatmap sigma and radius must be > 0")
    hm = np.zeros((height, width), dtype=np.float32)
    if tep_px is None:
        return hm
    u0, v0 = float(tep_px[0]), float(tep_px[1])
    if not (np.isfinite(u0) and np.isfinite(v0)):
        return hm
    r = int(np.ceil(radius))
    u_lo, u_hi = max(0, int(np.floor(u0)) - r), min(width - 1, int(np.ceil(u0)) + r)
    v_lo, v_hi = max(0, int(np.floor(v0)) - r), min(height - 1, int(np.ceil(v0)) + r)
    if u_lo > u_hi or v_lo > v_hi:
        return hm
    uu, vv = np.meshgrid(np.arange(u_lo, u_hi + 1), np.arange(v_lo, v_hi + 1))
    d2 = (uu - u0) ** 2 + (vv - v0) ** 2
    patch = np.exp(-d2 / (2.0 * sigma * sigma))
    patch[d2 > radius * radius] = 0.0
    hm[v_lo:v_hi + 1, u_lo:u_hi + 1] = patch.astype(np.float32)
    return hm
