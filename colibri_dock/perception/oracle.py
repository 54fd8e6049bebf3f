"""Oracle perception: the simulator's true TEP, axis, hub ellipse and instrument tip pixel."""

from __future__ import annotations

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.schemas import TrocarGeometry
from colibri_dock.depth import hub_major_px
from colibri_dock.perception.base import Estimate, FrameTruth, Perception


class OraclePerception(Perception):
    """Ground truth: TEP projected through the camera model (distortion included), the true
    trocar axis, the true hub ellipse size. Not found when the TEP is behind the camera,
    outside the image (``margin_px``) or the frame is marked occluded."""

    name = "oracle"

    def __init__(self, camera: CameraModel, trocar: TrocarGeometry, margin_px: float = 2.0) -> None:
        self.camera = camera
        self.trocar = trocar
        self.margin_px = margin_px

    def truth_estimate(self, truth: FrameTruth) -> Estimate:
        T = np.asarray(truth.T_cam_trocar, float)
        tep_cam = T[:3, 3]
        if truth.occluded or tep_cam[2] <= 1.0:
            reason = "occluded" if truth.occluded else "behind"
            return Estimate.missing(truth.timestamp, truth.frame_index, reason=reason)
        tep_px = self.camera.project(tep_cam[None])[0]
        if not self.camera.in_image(tep_px[None], self.margin_px)[0]:
            return Estimate.missing(truth.timestamp, truth.frame_index, reason="out_of_image")
        axis = T[:3, 2] / np.linalg.norm(T[:3, 2])
        major = hub_major_px(self.camera, tep_cam, axis, self.trocar.hub_diameter_mm)
        return Estimate(found=True, timestamp=truth.timestamp, tep_px=tep_px, axis_cam=axis,
                        confidence=1.0, hub_major_px=major, frame_index=truth.frame_index,
                        tip_px=self.tip_px(truth))

    def tip_px(self, truth: FrameTruth) -> np.ndarray | None:
        """The true tip pixel (the tool origin seen with the true hand-eye), None when unknown
        or outside the image."""
        if truth.T_cam_tool is None:
            return None
        tip_cam = np.asarray(truth.T_cam_tool, float)[:3, 3]
        if tip_cam[2] <= 1.0:
            return None
        px = self.camera.project(tip_cam[None])[0]
        return px if self.camera.in_image(px[None], self.margin_px)[0] else None

    def process(self, frame=None, truth: FrameTruth | None = None, now: float | None = None) -> Estimate | None:
        if truth is None:
            raise ValueError("oracle perception needs the simulator's FrameTruth")
        return self.truth_estimate(truth)
