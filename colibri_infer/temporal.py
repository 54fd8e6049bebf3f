"""The paper's 7-frame TEP filter as a streaming component (pure numpy).

For the last ``window`` frames: the component-wise median of the detections, the Euclidean
distance of each detection to it, and the spread ``std = sqrt(mean |p_i - mean(p)|^2)`` of the
detections; detections farther than ``k_std * std`` from the median are outliers, the rest are
averaged. If none is within (possible when the spread is tiny), the detection nearest the
median is kept. Frames with no detection (``None``) occupy their slot in the window, so stale
detections age out; the output is ``None`` until ``min_valid`` detections are in the window.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable

import numpy as np


def robust_tep_mean(points: np.ndarray, k_std: float = 0.25) -> np.ndarray:
    """The paper's combination of several TEP estimates (N, 2) -> (2,)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        raise ValueError("robust_tep_mean needs at least one point")
    if len(pts) == 1:
        return pts[0].copy()
    med = np.median(pts, axis=0)
    dist = np.linalg.norm(pts - med, axis=1)
    spread = float(np.sqrt(np.mean(np.sum((pts - pts.mean(axis=0)) ** 2, axis=1))))
    keep = dist <= k_std * spread
    if not keep.any():
        keep = dist <= dist.min()
    return pts[keep].mean(axis=0)


class TepTemporalFilter:
    """``update(tep_px or None) -> filtered tep_px or None`` over the last ``window`` frames."""

    def __init__(self, window: int = 7, k_std: float = 0.25, min_valid: int = 1) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if not 1 <= min_valid <= window:
            raise ValueError(f"min_valid must be in [1, window], got {min_valid}")
        self.window, self.k_std, self.min_valid = int(window), float(k_std), int(min_valid)
        self._buf: deque[np.ndarray | None] = deque(maxlen=self.window)

    def reset(self) -> None:
        self._buf.clear()

    @property
    def n_valid(self) -> int:
        return sum(p is not None for p in self._buf)

    def update(self, tep_px: np.ndarray | None) -> np.ndarray | None:
        if tep_px is None:
            self._buf.append(None)
        else:
            p = np.asarray(tep_px, dtype=np.float64).reshape(2)
            self._buf.append(p if np.all(np.isfinite(p)) else None)
        valid = [p for p in self._buf if p is not None]
        if len(valid) < self.min_valid:
            return None
        return robust_tep_mean(np.stack(valid), self.k_std)

    def filter_sequence(self, teps: Iterable[np.ndarray | None]) -> list[np.ndarray | None]:
        """Run the filter over a whole sequence (after :meth:`reset`)."""
        self.reset()
        return [self.update(p) for p in teps]
