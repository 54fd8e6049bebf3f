"""Hand-eye correction from the instrument tip seen in the image.

The camera rides on the tool, so the instrument tip (the tool origin) projects to a constant
pixel. Where the calibrated ``T_tool_cam`` puts it and where the image shows it differ by the
calibration's error (or a bent tip, the paper's one failed trial). Docking needs the tip on the
camera->TEP ray, which in the image reads "the TEP's pixel on the tip's pixel": a hand-eye
frame whose tip projects to the *seen* pixel makes the planner's 3D geometry agree with the
image on exactly that ray. :func:`corrected_T_tool_cam` rotates the calibrated camera frame
about its centre by the minimal rotation that does it; :class:`TipCorrector` collects the
sightings and says when (and whether) to use it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.rotations import rotation_between
from colibri_dock.perception.geometry import calibrated_tip_px


def corrected_T_tool_cam(camera: CameraModel, T_tool_cam: np.ndarray, tip_px: np.ndarray) -> np.ndarray:
    """``T_tool_cam`` with its rotation changed by the least angle that makes the tip project to
    ``tip_px`` (the camera centre and the tip's distance from it are kept)."""
    T = np.asarray(T_tool_cam, float)
    R, t = T[:3, :3], T[:3, 3]
    tip_cam = R.T @ -t                                   # the tip in the calibrated camera frame
    seen = camera.unproject(np.asarray(tip_px, float)[None])[0]
    out = T.copy()
    out[:3, :3] = R @ rotation_between(seen, tip_cam)   # new R^T (-t) is along `seen`
    return out


@dataclass
class TipStatus:
    state: str = "waiting"          # waiting | corrected | not_seen | unreliable | too_far (final)
    sightings: int = 0
    correction_px: tuple[float, float] | None = None   # of the estimate in use (or the refused one)
    spread_px: float | None = None
    refused: int = 0                # refinements refused (too scattered) after a correction

    def to_json(self) -> dict:
        return {"state": self.state, "sightings": self.sightings,
                "correction_px": None if self.correction_px is None else [float(x) for x in self.correction_px],
                "spread_px": self.spread_px, "refused": self.refused}


class TipCorrector:
    """Collects tip sightings (pixels) and estimates the corrected ``T_tool_cam``.

    The estimate is the per-axis median of the sightings (robust to the odd misdetection),
    made at ``min_frames`` sightings and again at 2x, 4x, ... up to ``refine_frames``; then it is
    frozen. A set whose robust spread (1.4826 x the median absolute deviation, worse axis)
    exceeds ``max_spread_px`` is not used. ``update`` returns the new transform when the
    estimate changed (the caller re-places its rays), else None."""

    def __init__(self, camera: CameraModel, T_tool_cam: np.ndarray, min_frames: int = 5, refine_frames: int = 40,
                 max_spread_px: float = 3.0, max_correction_px: float = 40.0) -> None:
        self.camera = camera
        self.T_calibrated = np.asarray(T_tool_cam, float)
        self.predicted_px = calibrated_tip_px(camera, T_tool_cam)
        self.min_frames = int(min_frames)
        self.refine_frames = max(int(refine_frames), int(min_frames))
        self.max_spread_px = float(max_spread_px)
        self.max_correction_px = float(max_correction_px)
        self._tips: list[np.ndarray] = []
        self._next = self.min_frames
        self.status = TipStatus()
        self.T_tool_cam = self.T_calibrated.copy()

    @property
    def frozen(self) -> bool:
        return len(self._tips) >= self.refine_frames and self.status.state != "waiting"

    def add(self, tip_px: np.ndarray | None) -> None:
        if tip_px is None or self.frozen:
            return
        px = np.asarray(tip_px, float).reshape(2)
        if np.all(np.isfinite(px)):
            self._tips.append(px)
            self.status.sightings = len(self._tips)

    def update(self) -> np.ndarray | None:
        """Re-estimate when a scheduled count of sightings is reached; the new ``T_tool_cam`` when
        it changed, else None. A correction beyond ``max_correction_px`` sets state ``too_far``
        (the caller aborts: the calibration or the instrument is off by far more than expected)."""
        n = len(self._tips)
        if n < self._next or self.status.state == "too_far":
            return None
        self._next = min(2 * self._next, self.refine_frames) if self._next < self.refine_frames else 10**9
        tips = np.stack(self._tips)
        med = np.median(tips, axis=0)
        spread = float(np.max(1.4826 * np.median(np.abs(tips - med), axis=0)))
        corr = med - self.predicted_px
        if float(np.linalg.norm(corr)) > self.max_correction_px:  # far off: scatter does not make it safe
            self._set(corr, spread, "too_far")
            return None
        if spread > self.max_spread_px:
            if self.status.state == "corrected":  # keep the applied estimate; count the refused one
                self.status.refused += 1
            else:
                self._set(corr, spread, "unreliable")
            return None
        self._set(corr, spread, "corrected")
        self.T_tool_cam = corrected_T_tool_cam(self.camera, self.T_calibrated, med)
        return self.T_tool_cam

    def _set(self, corr: np.ndarray, spread: float, state: str) -> None:
        self.status.state = state
        self.status.correction_px = (float(corr[0]), float(corr[1]))
        self.status.spread_px = spread

    def give_up(self) -> None:
        """No (usable) sightings in time: keep the calibration."""
        if self.status.state == "waiting":
            self.status.state = "not_seen"
