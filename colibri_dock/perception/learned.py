"""Learned perception: the exported networks (issues 4/5), the trocar model fit and temporal filters
(the paper's 7 frames; ``filter_frames`` 1 by default: on a moving camera they lagged by up to 40 px).

detector (``colibri_infer.tep_detector.TepDetector``) -> crop around the TEP -> axis regressor
(``colibri_infer.axis_regressor.AxisRegressor``) -> the trocar model fitted to the frame as captured,
seeded by the network (:mod:`colibri_dock.perception.trocar_fit`: TEP, axis and hub size; the fit
decides where the pixels allow it, else the networks' TEP stands, the axis is the fit's where it was
refused on the tilt's evidence alone (``fit_weak``) or the network's, and the hub's apparent size
comes from :func:`colibri_dock.perception.hub_fit.hub_major_from_image`) -> temporal filters
(``colibri_infer.temporal.TepTemporalFilter``, ``colibri_infer.averaging.make_axis_filter``) ->
the instrument tip's pixel (:class:`colibri_dock.perception.tip.TipDetector`, for the planner's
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

from colibri_core.camera import CameraModel, rescale_px
from colibri_core.schemas import TrocarGeometry
from colibri_dock.perception.base import Estimate, Perception


class LearnedPerception(Perception):
    """The networks, the trocar model fit and the filters on one camera frame at a time.

    ``cfg`` is the ``perception.learned`` section (:class:`colibri_dock.config.LearnedPerceptionConfig`);
    ``detector`` / ``regressor`` the loaded networks, ``tip_detector`` the optional instrument-tip finder;
    ``optics`` the lens (:class:`colibri_core.camera.CameraOptics`, from the camera file): the hub fit
    probes the edges at the depth of field's blur."""

    name = "learned"

    def __init__(self, camera: CameraModel, trocar: TrocarGeometry, detector, regressor, cfg=None,
                 tip_detector=None, optics=None) -> None:
        from colibri_dock.config import LearnedPerceptionConfig
        from colibri_infer.averaging import make_axis_filter
        from colibri_infer.temporal import TepTemporalFilter

        cfg = cfg if cfg is not None else LearnedPerceptionConfig()
        self.cfg = cfg
        self.camera = camera
        self.trocar = trocar
        self.detector = detector
        self.regressor = regressor
        self._tep_filter = TepTemporalFilter(window=cfg.filter_frames)
        self._axis_filter = make_axis_filter("markley" if cfg.axis_average == "markley" else "robust",
                                             window=cfg.filter_frames)
        self.timings: dict[str, float] = {}
        self.tracking = bool(cfg.tracking) and hasattr(detector, "detect_roi")
        self.passes = {"full": 0, "roi": 0}
        self.tip_detector = tip_detector
        self.optics = optics
        self.fit_counts = {"fit": 0, "fit_weak": 0, "net": 0}   # which one gave the axis, per frame with a TEP
        self.reset()

    @classmethod
    def from_config(cls, camera: CameraModel, trocar: TrocarGeometry, config, models_dir: str | None = None,
                    T_tool_cam: np.ndarray | None = None, optics=None):
        from colibri_infer.axis_regressor import AxisRegressor
        from colibri_infer.model_files import resolve_models_dir
        from colibri_infer.tep_detector import TepDetector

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
        fallback = {} if config.whole_frame_fallback is None else {"coarse_fallback": config.whole_frame_fallback}
        detector = TepDetector.from_export(d, backend=backend, coarse_to_fine=config.coarse_to_fine,
                                           return_heatmap=False, coarse_min_peak=config.coarse_min_peak,
                                           coarse_peaks=config.coarse_peaks, **fallback)
        regressor = AxisRegressor.from_export(d, backend=backend, flip_check=config.flip_check,
                                              precision=config.pose_precision)
        tip = None
        if config.measure_tip and T_tool_cam is not None:
            from colibri_core.transforms import invert_T
            from colibri_dock.perception.tip import TipDetector

            # the window, given in the calibrated camera's pixels, as mm at the tip's depth (any frame size)
            tip_depth_mm = float(invert_T(np.asarray(T_tool_cam, float))[2, 3])
            tip = TipDetector(camera, T_tool_cam, search_radius_mm=config.tip_search_px * tip_depth_mm / camera.fx)
        return cls(camera, trocar, detector, regressor, config, tip, optics=optics)

    def reset(self) -> None:
        self._tep_filter.reset()
        self._axis_filter.reset()
        self._track_px: np.ndarray | None = None   # last filtered TEP (detector-image pixels)
        self._since_full = 0
        self._hub_count = 0
        self._tip_count = 0
        self.tip_sightings = 0
        self._tip_wanted = True
        self._fit_lock = None     # the last accepted model fit (seeds the next frame's)
        self._fit_count = 0
        self._fit_age = 1 << 30   # frames since the last accepted fit
        self._hub_refused = ""    # why the hub-size fit refused on this frame ("" when it did not run or measured)
        self._frame_hub = None    # this frame's hub fit, once run (the model fit's seed, then the size)

    def want_tip(self, wanted: bool) -> None:
        self._tip_wanted = bool(wanted)

    def _tip_px(self, rgb: np.ndarray) -> np.ndarray | None:
        """The instrument tip on every ``tip_every``-th frame until it was found ``tip_frames`` times,
        in the calibrated camera's pixels."""
        c = self.cfg
        if (self.tip_detector is None or not self._tip_wanted
                or (c.tip_frames and self.tip_sightings >= c.tip_frames)):
            return None
        self._tip_count += 1
        if (self._tip_count - 1) % c.tip_every:
            return None
        t0 = time.perf_counter()
        obs = self.tip_detector.detect(rgb)
        self.timings["tip_s"] = time.perf_counter() - t0
        if obs is None:
            return None
        self.tip_sightings += 1
        s = np.array([self.camera.width / rgb.shape[1], self.camera.height / rgb.shape[0]])
        return rescale_px(obs.tip_px, s)

    def _detect(self, rgb: np.ndarray):
        """Tracking: the ROI around the last filtered TEP; the whole frame (as exported: naive or
        coarse-to-fine) when nothing is tracked, every ``tracking_full_every`` frames, or when the
        ROI finds nothing confident."""
        c = self.cfg
        if self.tracking and self._track_px is not None and self._since_full < c.tracking_full_every:
            det = self.detector.detect_roi(rgb, self._track_px, c.tracking_roi_px)
            if det.found and det.tep_px is not None and det.confidence >= c.min_confidence:
                self._since_full += 1
                self.passes["roi"] += 1
                return det, "roi"
        self._since_full = 0
        self.passes["full"] += 1
        return self.detector(rgb), "full"

    def process(self, frame=None, truth=None, now: float | None = None) -> Estimate | None:
        if frame is None:
            raise ValueError("learned perception needs a camera frame")
        raw = frame.rgb
        rgb = self._detector_input(raw)
        t0 = time.perf_counter()
        det, mode = self._detect(rgb)
        self.timings = {"detector_s": time.perf_counter() - t0, "detector_" + mode: 1.0}
        if not det.found or det.tep_px is None or det.confidence < self.cfg.min_confidence:
            self._track_px, self._fit_lock, self._fit_age = None, None, 1 << 30
            self._tep_filter.update(None)
            self._axis_filter.update(None)
            miss = Estimate.missing(frame.timestamp, frame.index, reason="not_found", confidence=det.confidence)
            miss.tip_px = self._tip_px(raw)  # at the frame's own resolution (a 2 px wide fine tip)
            return miss
        # the measurement of this frame, in the pixels of the frame as captured
        scale = np.array([raw.shape[1] / rgb.shape[1], raw.shape[0] / rgb.shape[0]])
        cam_raw = self._camera_for(raw)
        self._hub_refused = ""
        self._frame_hub = None
        meas = self._measure(raw, rgb, cam_raw, rescale_px(det.tep_px, scale))
        tep = self._tep_filter.update(meas["tep_px"])
        # a fit held within the filter's window outranks the network: its frames keep the window's fits
        self._fit_age = 0 if meas["source"] == "fit" else self._fit_age + 1
        skip_net = meas["source"] != "fit" and self._fit_age < self.cfg.filter_frames
        axis = self._axis_filter.update(None if skip_net else meas["axis_cam"], meas["axis_conf"])
        tep = meas["tep_px"] if tep is None else np.asarray(tep, float)
        axis = meas["axis_cam"] if axis is None else np.asarray(axis, float)
        self._track_px = rescale_px(tep, scale, inverse=True)
        # report pixels in the calibrated camera's resolution
        s = np.array([self.camera.width / raw.shape[1], self.camera.height / raw.shape[0]])
        hub = None if meas["hub_major_px"] is None else meas["hub_major_px"] * s[0]
        extra = {"timings": dict(self.timings), "axis_source": meas["source"], "hub_refused": self._hub_refused,
                 "detector_tep_px": rescale_px(meas["detector_tep_px"], s),
                 "net_axis_cam": None if meas["net"] is None else np.asarray(meas["net"].axis_cam, float)}
        if meas["fit"] is not None:
            f = meas["fit"]
            extra["fit"] = {"ok": f.ok, "weak": f.weak, "reason": f.reason, "axis_std_deg": f.axis_std_deg,
                            "support": f.support}
        return Estimate(found=True, timestamp=frame.timestamp, tep_px=rescale_px(tep, s),
                        axis_cam=axis / np.linalg.norm(axis), confidence=float(min(det.confidence, meas["axis_conf"])),
                        hub_major_px=hub, frame_index=frame.index, tip_px=self._tip_px(raw), extra=extra)

    # -- the parts of a frame's measurement
    def _detector_input(self, raw: np.ndarray) -> np.ndarray:
        """The frame resampled to the detector's export size (e.g. small simulated renders)."""
        want = getattr(self.detector, "expected_size", None)
        if want is None or (raw.shape[1], raw.shape[0]) == tuple(want):
            return raw
        import cv2

        return cv2.resize(raw, (int(want[0]), int(want[1])), interpolation=cv2.INTER_LINEAR)

    def _camera_for(self, img: np.ndarray) -> CameraModel:
        size = (img.shape[1], img.shape[0])
        return self.camera if (self.camera.width, self.camera.height) == size else self.camera.scaled(*size)

    def _measure(self, raw, rgb, cam_raw: CameraModel, tep_raw: np.ndarray) -> dict:
        """TEP, axis and hub size of one frame (pixels of ``raw``): the network's axis seeds the model
        fit, the fit decides when the pixels allow it (:mod:`colibri_dock.perception.trocar_fit`),
        else the networks' TEP stands, the axis is a weak fit's (source ``fit_weak``) or the network's,
        and the hub fit measures the size."""
        fc = self.cfg.fit
        self._fit_count += 1
        lock = self._fit_lock
        net = None
        if lock is None or not fc.enabled or (self._fit_count - 1) % fc.net_every == 0:
            net = self._net_axis(raw, rgb, tep_raw)
        fit = self._fit(raw, cam_raw, tep_raw, net, lock) if fc.enabled else None
        if fit is not None and fit.ok:
            self._fit_lock = fit
            self.fit_counts["fit"] += 1
            return {"tep_px": np.asarray(fit.tep_px, float), "axis_cam": np.asarray(fit.axis_cam, float),
                    "axis_conf": float(max(fit.confidence, 0.5)), "hub_major_px": self._focused_size(raw, cam_raw, fit),
                    "source": "fit", "fit": fit, "net": net, "detector_tep_px": tep_raw}
        self._fit_lock = None
        if net is None:   # the fit was seeded by the last one and failed: the network after all
            net = self._net_axis(raw, rgb, tep_raw)
        axis = np.asarray(net.axis_cam, float)
        # a weak fit (on the trocar, its tilt not pinned down) still gives a better axis than the network's:
        # the axis only, at the network's confidence; the TEP, the hub size and the next frame's seed stay the network's
        source = "fit_weak" if fit is not None and fit.weak and fc.weak_axis else "net"
        self.fit_counts[source] += 1
        return {"tep_px": tep_raw, "axis_cam": np.asarray(fit.axis_cam, float) if source == "fit_weak" else axis,
                "axis_conf": float(net.confidence), "hub_major_px": self._hub_size(raw, cam_raw, tep_raw, axis),
                "source": source, "fit": fit, "net": net, "detector_tep_px": tep_raw}

    def _net_axis(self, raw, rgb, tep_raw: np.ndarray):
        """The axis regressor on the detector's input (``rgb``), the TEP given in ``raw``'s pixels."""
        t0 = time.perf_counter()
        tep_rgb = rescale_px(tep_raw, (rgb.shape[1] / raw.shape[1], rgb.shape[0] / raw.shape[0]))
        net = self.regressor(rgb, tep_rgb, self._camera_for(rgb))
        self.timings["regressor_s"] = time.perf_counter() - t0
        return net

    def _fit(self, raw, cam_raw: CameraModel, tep_raw: np.ndarray, net, lock):
        """The model fit seeded by the network's axis (or the last fit's) and a distance (the last
        fit's, else the hub-size fit's)."""
        from colibri_dock.perception.geometry import hub_depth
        from colibri_dock.perception.trocar_fit import fit_trocar

        t0 = time.perf_counter()
        axis = np.asarray(net.axis_cam if net is not None else lock.axis_cam, float)
        if lock is not None:
            dist = float(np.linalg.norm(lock.tep_cam_mm))
        else:
            hub = self._frame_hub = self._fit_hub(raw, cam_raw, tep_raw, axis)
            self._hub_refused = hub.reason
            if hub.major_px is None:
                return None
            if hub.axis_cam is not None:   # the given axis, or the axis search's where it fitted better
                axis = np.asarray(hub.axis_cam, float)
            dist = hub_depth(cam_raw, tep_raw, axis, hub.major_px, self.trocar.hub_diameter_mm)
        fit = fit_trocar(raw, cam_raw, tep_raw, axis, dist, trocar=self.trocar, cfg=self.cfg.fit,
                         refine_only=net is None)
        self.timings["fit_s"] = time.perf_counter() - t0
        return fit

    def _focused_size(self, raw, cam_raw: CameraModel, fit) -> float | None:
        """The model fit's hub size x ``hub_scale`` (the same calibration as the hub fit's), None where
        the hub is defocused (its size is biased: the blur at the lumen rim or the optics' at the
        fitted depth above the hub fit's cap)."""
        from colibri_dock.perception.hub_fit import DEFAULT_MAX_BLUR_PX, hub_edge_blur_px

        if fit.hub_major_px is None:
            return None
        tep, axis = np.asarray(fit.tep_cam_mm, float), np.asarray(fit.axis_cam, float)
        blur = hub_edge_blur_px(raw, cam_raw, tep, axis, self.trocar.hub_diameter_mm, self.trocar, optics=self.optics)
        if blur > DEFAULT_MAX_BLUR_PX:
            self._hub_refused = f"defocused (blur disc {blur:.1f} px > {DEFAULT_MAX_BLUR_PX:g} at the model fit)"
            return None
        return fit.hub_major_px * self.cfg.hub_scale

    def _hub_size(self, raw, cam_raw: CameraModel, tep_raw: np.ndarray, axis: np.ndarray) -> float | None:
        """The hub's apparent diameter (pixels of ``raw``) by the hub fit, on every ``hub_every``-th frame."""
        c = self.cfg
        self._hub_count += 1
        if not c.measure_hub or (self._hub_count - 1) % c.hub_every:
            return None
        t0 = time.perf_counter()
        # the model fit's seed already fitted the hub on this frame with the same TEP and axis: the same result
        hub = self._frame_hub if self._frame_hub is not None else self._fit_hub(raw, cam_raw, tep_raw, axis)
        self._hub_refused = hub.reason
        self.timings["hub_s"] = time.perf_counter() - t0
        return None if hub.major_px is None else hub.major_px * c.hub_scale

    def _fit_hub(self, raw, cam_raw: CameraModel, tep_raw: np.ndarray, axis: np.ndarray):
        """The hub-size fit (:func:`colibri_dock.perception.hub_fit.fit_hub`), searching the axis
        around ``axis`` (``hub_axis_search_deg``) unless the instrument's tip is over the hub."""
        search = self.cfg.hub_axis_search_deg
        if search > 0 and self._tip_over_hub(cam_raw, tep_raw):
            search = 0.0
        return _hub_fit(raw, cam_raw, tep_raw, axis, self.trocar, self.optics, axis_search_deg=search)

    def _tip_over_hub(self, cam_raw: CameraModel, tep_raw: np.ndarray) -> bool:
        """The calibrated tip pixel within the hub's radius of the TEP, as large as the hub looks at the
        tip's own depth (the TEP lies beyond the tip): the tip hides part of the edges the hub fit scores."""
        from colibri_core.transforms import invert_T
        from colibri_dock.perception.geometry import calibrated_tip_px

        T = getattr(self.tip_detector, "T_tool_cam", None)   # the calibrated hand-eye (none: no tip known)
        if T is None:
            return False
        tip_depth = float(invert_T(T)[2, 3])
        tip = rescale_px(calibrated_tip_px(self.camera, T),
                         (cam_raw.width / self.camera.width, cam_raw.height / self.camera.height))
        hub_px = cam_raw.fx * 0.5 * self.trocar.hub_diameter_mm / max(tip_depth, 1.0)
        return float(np.linalg.norm(np.asarray(tep_raw, float) - tip)) < hub_px


def _hub_fit(rgb, cam, tep, axis, trocar, optics=None, axis_search_deg: float = 0.0):
    """The hub-size fit's result (``major_px`` None where refused, ``reason`` why, ``distance_mm``
    where it found the hub, ``axis_cam`` the axis it used)."""
    from colibri_dock.perception.hub_fit import fit_hub

    return fit_hub(rgb, cam, tep, axis, trocar.hub_diameter_mm, trocar=trocar, optics=optics,
                   axis_search_deg=axis_search_deg)
