"""Oracle perception: the simulator's true TEP, axis, hub ellipse and instrument tip pixel, or,
with :class:`WrongPerception` injected (``colibri-dock sim --faults tep_bias:3``), a perception
that is wrong but confident."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.schemas import TrocarGeometry
from colibri_dock.perception.base import Estimate, FrameTruth, Perception
from colibri_dock.perception.geometry import hub_major_px


@dataclass
class WrongPerception:
    """Errors a confident perception can make (all off by default), from ``start_s`` of the trial:

    * ``tep_bias_mm``: the TEP reported where a point ``tep_bias_mm`` beside it in the entry plane
      (towards ``direction_rad`` in the trocar frame) is: locked on the collar, a vessel, a
      reflection. Consistent in every view. The hub fit, centred on that point, finds no hub
      (``hub_major_px`` None) unless ``phantom``: then it reports the hub a trocar there would
      have (a wrong target that looks like a trocar in every cue).
    * ``axis_flip``: the axis mirrored about the camera's ray to the TEP (the two poses a circle
      seen obliquely allows; the pose net's classic confusion).
    * ``hub_scale``: the hub's apparent size times this (a depth bias: ``1.1`` reads the trocar
      ~10 % nearer than it is).
    * ``fit_tilt_deg``: the trocar-model fit's axis (frames whose ``axis_source`` is "fit") turned
      this far towards the line of sight whenever the camera views the trocar within
      ``FIT_TILT_VIEW_DEG`` of its axis: a fit converged to a wrong, less tilted pose from the views
      near the axis and right from the others (render trial 2029/6: 18 deg off from 21 deg, exact
      from 29 deg), confident and consistent while the view stays.
    """

    FIT_TILT_VIEW_DEG = 25.0

    tep_bias_mm: float = 0.0
    direction_rad: float = 0.0
    phantom: bool = False
    axis_flip: bool = False
    hub_scale: float = 1.0
    fit_tilt_deg: float = 0.0
    start_s: float = 0.0

    def fit_axis(self, axis_cam: np.ndarray, ray_cam: np.ndarray, t: float) -> np.ndarray:
        """A fitted axis as the ``fit_tilt_deg`` fault reports it, seen along ``ray_cam`` (camera->TEP)."""
        to_cam = -np.asarray(ray_cam, float) / np.linalg.norm(ray_cam)
        view = float(np.arccos(np.clip(axis_cam @ to_cam, -1.0, 1.0)))
        if self.fit_tilt_deg <= 0 or t < self.start_s or view >= np.radians(self.FIT_TILT_VIEW_DEG) or view < 1e-6:
            return axis_cam
        turn = min(np.radians(self.fit_tilt_deg), view)     # towards the line of sight, not past it
        ortho = to_cam - (to_cam @ axis_cam) * axis_cam
        return np.cos(turn) * axis_cam + np.sin(turn) * ortho / np.linalg.norm(ortho)

    def apply(self, est: Estimate, truth: FrameTruth, camera: CameraModel, trocar: TrocarGeometry,
              margin_px: float) -> Estimate:
        if not est.found or truth.timestamp < self.start_s:
            return est
        T = np.asarray(truth.T_cam_trocar, float)
        offset = self.tep_bias_mm * np.array([np.cos(self.direction_rad), np.sin(self.direction_rad), 0.0])
        tep_cam = T[:3, :3] @ offset + T[:3, 3]
        if tep_cam[2] <= 1.0:
            return Estimate.missing(truth.timestamp, truth.frame_index, reason="behind")
        tep_px = camera.project(tep_cam[None])[0]
        if not camera.in_image(tep_px[None], margin_px)[0]:
            return Estimate.missing(truth.timestamp, truth.frame_index, reason="out_of_image")
        axis = est.axis_cam
        if self.axis_flip:
            v = tep_cam / np.linalg.norm(tep_cam)
            axis = 2.0 * (axis @ v) * v - axis
        hub = est.hub_major_px
        if self.tep_bias_mm > 0.5 * trocar.lumen_diameter_mm:
            hub = hub_major_px(camera, tep_cam, axis, trocar.hub_diameter_mm) if self.phantom else None
        if hub is not None:
            hub = hub * self.hub_scale
        return Estimate(found=True, timestamp=est.timestamp, tep_px=tep_px, axis_cam=axis, confidence=est.confidence,
                        hub_major_px=hub, frame_index=est.frame_index, tip_px=est.tip_px,
                        extra={**est.extra, "injected": True})


class OraclePerception(Perception):
    """Ground truth: TEP projected through the camera model (distortion included), the true
    trocar axis, the true hub ellipse size. Not found when the TEP is behind the camera,
    outside the image (``margin_px``) or the frame is marked occluded."""

    name = "oracle"

    def __init__(self, camera: CameraModel, trocar: TrocarGeometry, margin_px: float = 2.0) -> None:
        self.camera = camera
        self.trocar = trocar
        self.margin_px = margin_px
        self.wrong: WrongPerception | None = None

    def inject(self, wrong: WrongPerception | None) -> None:
        """Report these errors from now on (None: the truth again)."""
        self.wrong = wrong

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
        est = Estimate(found=True, timestamp=truth.timestamp, tep_px=tep_px, axis_cam=axis,
                       confidence=1.0, hub_major_px=major, frame_index=truth.frame_index,
                       tip_px=self.tip_px(truth))
        if self.wrong is not None:
            est = self.wrong.apply(est, truth, self.camera, self.trocar, self.margin_px)
        return est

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
