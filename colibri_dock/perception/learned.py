"""Learned perception: the exported networks (issues 4/5) with the paper's 7-frame filters.

detector (``colibri_train.runtime_tep.TepDetector``) -> crop around the TEP -> axis regressor
(``colibri_train.pose_runtime.AxisRegressor``) -> temporal filters
(``colibri_train.temporal.TepTemporalFilter``, ``colibri_train.averaging.make_axis_filter``) ->
optionally the hub's apparent size measured in the image (:func:`colibri_dock.depth.hub_major_from_image`)
and the instrument tip's pixel (:class:`colibri_dock.perception.tip.TipDetector`, for the planner's
hand-eye correction; on frames with or without a TEP).
Backends (onnxruntime or torch) are imported when the models are loaded, never at import time.

Note: the filters average in the *camera* frame, as the paper does; while the camera moves
fast they lag. The planner fuses estimates in the robot base frame anyway (latency
compensated), so ``filter_frames: 1`` is a reasonable choice on a fast robot; measure both.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.schemas import TrocarGeometry
from colibri_dock.perception.base import Estimate, Perception


class LearnedPerception(Perception):
    name = "learned"

    def __init__(self, camera: CameraModel, trocar: TrocarGeometry, detector, regressor, filter_frames: int = 7,
                 axis_average: str = "robust", min_confidence: float = 0.3, measure_hub: bool = True,
                 tracking: bool = False, tracking_roi_px: int = 256, tracking_full_every: int = 30,
                 hub_scale: float = 1.0, hub_every: int = 1, tip_detector=None, tip_every: int = 1,
                 tip_frames: int = 0) -> None:
        from colibri_train.averaging import make_axis_filter
        from colibri_train.temporal import TepTemporalFilter

        self.camera = camera
        self.trocar = trocar
        self.detector = detector
        self.regressor = regressor
        self.min_confidence = min_confidence
        self.measure_hub = measure_hub
        self.hub_scale = float(hub_scale)   # calibration of the hub fit (x the measured major axis)
        self.hub_every = max(1, int(hub_every))  # fit the hub on every N-th frame with a TEP (cost)
        self._hub_count = 0
        self.filter_frames = filter_frames
        self._tep_filter = TepTemporalFilter(window=filter_frames)
        self._axis_filter = make_axis_filter("markley" if axis_average == "markley" else "robust", window=filter_frames)
        self.timings: dict[str, float] = {}
        self.tracking = bool(tracking) and hasattr(detector, "detect_roi")
        self.tracking_roi_px = int(tracking_roi_px)
        self.tracking_full_every = int(tracking_full_every)
        self._track_px: np.ndarray | None = None   # last filtered TEP (detector-image pixels)
        self._since_full = 0
        self.passes = {"full": 0, "roi": 0}
        self.tip_detector = tip_detector
        self.tip_every = max(1, int(tip_every))
        self.tip_frames = int(tip_frames)   # stop looking after this many sightings (0: never)
        self._tip_count = 0
        self.tip_sightings = 0
        self._tip_wanted = True

    @classmethod
    def from_config(cls, camera: CameraModel, trocar: TrocarGeometry, config, models_dir: str | None = None,
                    T_tool_cam: np.ndarray | None = None):
        from colibri_train.model_files import resolve_models_dir
        from colibri_train.pose_runtime import AxisRegressor
        from colibri_train.runtime_tep import TepDetector

        d = resolve_models_dir(models_dir or config.models_dir)   # none given: the shipped models (one line if none)
        if d is None:
            raise ValueError("learned perception needs a models folder (--models, colibri-train export output)")
        d = Path(d)
        if not d.is_dir():
            raise FileNotFoundError(f"{d}: models folder not found")
        backend = config.backend
        if backend == "auto":
            try:
                import onnxruntime  # noqa: F401

                backend = "onnx"
            except ImportError:
                backend = "torch"
        # no frame-sized heatmap per call (the perception only uses the TEP and its confidence)
        detector = TepDetector.from_export(d, backend=backend, coarse_to_fine=config.coarse_to_fine,
                                           return_heatmap=False)
        regressor = AxisRegressor.from_export(d, backend=backend, flip_check=config.flip_check)
        tip = None
        if config.measure_tip and T_tool_cam is not None:
            from colibri_core.transforms import invert_T
            from colibri_dock.perception.tip import TipDetector

            # the window, given in the calibrated camera's pixels, as mm at the tip's depth (any frame size)
            tip_depth_mm = float(invert_T(np.asarray(T_tool_cam, float))[2, 3])
            tip = TipDetector(camera, T_tool_cam, search_radius_mm=config.tip_search_px * tip_depth_mm / camera.fx)
        return cls(camera, trocar, detector, regressor, config.filter_frames, config.axis_average,
                   config.min_confidence, config.measure_hub, config.tracking, config.tracking_roi_px,
                   config.tracking_full_every, config.hub_scale, config.hub_every, tip, config.tip_every,
                   config.tip_frames)

    def reset(self) -> None:
        self._tep_filter.reset()
        self._axis_filter.reset()
        self._track_px = None
        self._since_full = 0
        self._hub_count = 0
        self._tip_count = 0
        self.tip_sightings = 0
        self._tip_wanted = True

    def want_tip(self, wanted: bool) -> None:
        self._tip_wanted = bool(wanted)

    def _tip_px(self, rgb: np.ndarray) -> np.ndarray | None:
        """The instrument tip on every ``tip_every``-th frame until it was found ``tip_frames`` times,
        in the calibrated camera's pixels."""
        if (self.tip_detector is None or not self._tip_wanted
                or (self.tip_frames and self.tip_sightings >= self.tip_frames)):
            return None
        self._tip_count += 1
        if (self._tip_count - 1) % self.tip_every:
            return None
        t0 = time.perf_counter()
        obs = self.tip_detector.detect(rgb)
        self.timings["tip_s"] = time.perf_counter() - t0
        if obs is None:
            return None
        self.tip_sightings += 1
        s = np.array([self.camera.width / rgb.shape[1], self.camera.height / rgb.shape[0]])
        return (np.asarray(obs.tip_px, float) + 0.5) * s - 0.5

    def _detect(self, rgb: np.ndarray):
        """Tracking: the ROI around the last filtered TEP; the whole frame (as exported: naive or
        coarse-to-fine) when nothing is tracked, every ``tracking_full_every`` frames, or when the
        ROI finds nothing confident."""
        if self.tracking and self._track_px is not None and self._since_full < self.tracking_full_every:
            det = self.detector.detect_roi(rgb, self._track_px, self.tracking_roi_px)
            if det.found and det.tep_px is not None and det.confidence >= self.min_confidence:
                self._since_full += 1
                self.passes["roi"] += 1
                return det, "roi"
        self._since_full = 0
        self.passes["full"] += 1
        return self.detector(rgb), "full"

    def process(self, frame=None, truth=None, now: float | None = None) -> Estimate | None:
        if frame is None:
            raise ValueError("learned perception needs a camera frame")
        rgb = raw = frame.rgb
        want = getattr(self.detector, "expected_size", None)
        if want is not None and (rgb.shape[1], rgb.shape[0]) != tuple(want):
            # e.g. small simulated renders for a detector exported at the camera size: resample
            import cv2

            rgb = cv2.resize(rgb, (int(want[0]), int(want[1])), interpolation=cv2.INTER_LINEAR)
        cam = self.camera if (self.camera.width, self.camera.height) == (rgb.shape[1], rgb.shape[0]) \
            else self.camera.scaled(rgb.shape[1], rgb.shape[0])
        t0 = time.perf_counter()
        det, mode = self._detect(rgb)
        t1 = time.perf_counter()
        self.timings = {"detector_s": t1 - t0, "detector_" + mode: 1.0}
        if not det.found or det.tep_px is None or det.confidence < self.min_confidence:
            self._track_px = None
            self._tep_filter.update(None)
            self._axis_filter.update(None)
            miss = Estimate.missing(frame.timestamp, frame.index, reason="not_found", confidence=det.confidence)
            miss.tip_px = self._tip_px(raw)  # at the frame's own resolution (a 2 px wide fine tip)
            return miss
        ax = self.regressor(rgb, np.asarray(det.tep_px, float), cam)
        t2 = time.perf_counter()
        self.timings["regressor_s"] = t2 - t1
        tep = self._tep_filter.update(np.asarray(det.tep_px, float))
        axis = self._axis_filter.update(np.asarray(ax.axis_cam, float), float(ax.confidence))
        tep = np.asarray(det.tep_px, float) if tep is None else np.asarray(tep, float)
        axis = np.asarray(ax.axis_cam, float) if axis is None else np.asarray(axis, float)
        self._track_px = tep.copy()
        hub = None
        self._hub_count += 1
        if self.measure_hub and (self._hub_count - 1) % self.hub_every == 0:
            # on the frame as captured (a detector exported for fewer pixels sees a resampled copy)
            cam_raw = self.camera if (self.camera.width, self.camera.height) == (raw.shape[1], raw.shape[0]) \
                else self.camera.scaled(raw.shape[1], raw.shape[0])
            tep_raw = (tep + 0.5) * np.array([raw.shape[1] / rgb.shape[1], raw.shape[0] / rgb.shape[0]]) - 0.5
            major, _score = _hub_major(raw, cam_raw, tep_raw, axis, self.trocar)
            if major is not None:
                hub = major * self.hub_scale * self.camera.width / raw.shape[1]
            self.timings["hub_s"] = time.perf_counter() - t2
        # report pixels in the calibrated camera's resolution
        s = np.array([self.camera.width / rgb.shape[1], self.camera.height / rgb.shape[0]])
        tep_full = (tep + 0.5) * s - 0.5
        tip = self._tip_px(raw)
        return Estimate(found=True, timestamp=frame.timestamp, tep_px=tep_full, axis_cam=axis / np.linalg.norm(axis),
                        confidence=float(min(det.confidence, ax.confidence)), hub_major_px=hub,
                        frame_index=frame.index, tip_px=tip, extra={"timings": dict(self.timings)})


def _hub_major(rgb, cam, tep, axis, trocar):
    from colibri_dock.depth import hub_major_from_image

    return hub_major_from_image(rgb, cam, tep, axis, trocar.hub_diameter_mm, trocar=trocar)
