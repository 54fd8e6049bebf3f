"""Streaming axis filters for the runtime: the paper's 7-frame Markley average and a robust
axis mean with outlier rejection, built on :mod:`colibri_core.rotations`.

Both keep the last ``window`` frames (a frame without an estimate counts as a gap, so the
window always spans the last ``window`` camera frames) and return the averaged axis, or None
while fewer than ``min_valid`` estimates are in the window. The roll about the axis is never
used: :func:`colibri_core.rotations.markley_mean_axis` turns each axis into its canonical
roll-free rotation about the window's mean direction first, so an arbitrary, unsupervised roll
in the network's output cannot bias the mean.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from colibri_core.rotations import markley_mean_axis, robust_axis_mean


class _AxisWindow:
    def __init__(self, window: int, min_valid: int) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if not 1 <= min_valid <= window:
            raise ValueError(f"min_valid must be in 1..{window}, got {min_valid}")
        self.window, self.min_valid = int(window), int(min_valid)
        self._axes: deque[np.ndarray | None] = deque(maxlen=self.window)
        self._weights: deque[float] = deque(maxlen=self.window)
        self.last: np.ndarray | None = None

    def reset(self) -> None:
        self._axes.clear()
        self._weights.clear()
        self.last = None

    def _push(self, axis: np.ndarray | None, weight: float) -> tuple[np.ndarray, np.ndarray] | None:
        a = None
        if axis is not None:
            v = np.asarray(axis, dtype=float).reshape(3)
            n = np.linalg.norm(v)
            if np.isfinite(n) and n > 1e-9 and np.isfinite(weight) and weight > 0:
                a = v / n
        self._axes.append(a)
        self._weights.append(float(weight) if a is not None else 0.0)
        valid = [(x, w) for x, w in zip(self._axes, self._weights, strict=True) if x is not None]
        if len(valid) < self.min_valid:
            self.last = None
            return None
        return np.stack([x for x, _ in valid]), np.array([w for _, w in valid])

    @property
    def count(self) -> int:
        """Valid estimates now in the window."""
        return sum(a is not None for a in self._axes)


class MarkleyAxisFilter(_AxisWindow):
    """The paper's post-processing: Markley's quaternion average of the last ``window`` (7)
    estimates, with the roll canonicalised first. ``update(axis_or_None, weight=1.0)``."""

    def __init__(self, window: int = 7, min_valid: int = 1) -> None:
        super().__init__(window, min_valid)

    def update(self, axis: np.ndarray | None, weight: float = 1.0) -> np.ndarray | None:
        got = self._push(axis, weight)
        if got is None:
            return None
        axes, w = got
        mean = markley_mean_axis(axes, w)
        self.last = mean
        return mean


class RobustAxisFilter(_AxisWindow):
    """Axis mean with outlier rejection over the last ``window`` estimates
    (:func:`colibri_core.rotations.robust_axis_mean`: medoid start, then inliers within
    ``min(max_angle, median + mad_factor * 1.4826 MAD)``). ``last_inliers`` is the inlier
    count of the latest update. ``update(axis_or_None, weight=1.0)`` (weights unused: the
    rejection is by angle)."""

    def __init__(self, window: int = 7, min_valid: int = 1, max_angle: float = np.deg2rad(10.0),
                 mad_factor: float = 3.0) -> None:
        super().__init__(window, min_valid)
        if not max_angle > 0:
            raise ValueError("max_angle must be > 0 (rad)")
        self.max_angle, self.mad_factor = float(max_angle), float(mad_factor)
        self.last_inliers = 0

    def update(self, axis: np.ndarray | None, weight: float = 1.0) -> np.ndarray | None:
        got = self._push(axis, weight)
        if got is None:
            self.last_inliers = 0
            return None
        axes, _ = got
        mean, inliers = robust_axis_mean(axes, max_angle=self.max_angle, mad_factor=self.mad_factor)
        self.last_inliers = int(inliers.sum())
        self.last = mean
        return mean


FILTERS = {"markley": MarkleyAxisFilter, "robust": RobustAxisFilter}


def make_axis_filter(kind: str, window: int = 7, **kwargs) -> MarkleyAxisFilter | RobustAxisFilter:
    """``kind``: ``markley`` (the paper's) or ``robust``."""
    if kind not in FILTERS:
        raise ValueError(f"unknown axis filter '{kind}' (expected one of {', '.join(FILTERS)})")
    return FILTERS[kind](window=window, **kwargs)


def filter_sequence(axes: list[np.ndarray | None], kind: str = "markley", window: int = 7,
                    **kwargs) -> list[np.ndarray | None]:
    """Run a fresh streaming filter over a sequence (causal: output i uses frames i-window+1..i)."""
    f = make_axis_filter(kind, window, **kwargs)
    return [f.update(a) for a in axes]
