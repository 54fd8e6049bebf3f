"""Noisy perception: the oracle plus an error model of a real detector.

Per frame: Gaussian TEP noise (``tep_sigma_px``) with occasional outliers, axis noise (a
random rotation of ``axis_sigma_rad`` per component) with occasional axis outliers, noise on
the hub ellipse size (pixels, relative, and a per-trial relative bias), single-frame dropouts,
longer occlusions (Poisson starts, uniform durations), the instrument tip hiding the TEP near
the end of the alignment (``instrument_hides_px``) and a latency with jitter: an estimate of
the frame captured at ``t`` becomes available at ``t + latency``. Set the parameters from measured detector errors
(``colibri-train eval``): ``tep_sigma_px`` from the robust std of the pixel error,
``outlier_prob`` from the failure rate (> 20 px), ``axis_sigma_rad`` from the median angle error
(median of a 2D Rayleigh ~ 1.18 sigma), ``axis_bias_sigma_rad`` from the part of it that is
systematic per view (a fixed rotation per trial, which no averaging removes); with ``fit_axis_prob``
a share of the found frames carries the trocar-model fit's axis instead (``axis_source`` "fit",
``fit_axis_sigma_rad`` per frame, ``fit_axis_bias_sigma_rad`` per trial; the others "net"), ``rate_hz`` from
the perception's measured rate (the camera frames in between give no estimate). The instrument
tip pixel is seen with probability ``tip_detect_prob`` per frame, with Gaussian noise,
occasional outliers and a per-trial bias (``tip_bias_sigma_px`` per image axis: what the tip
detector's error leaves after averaging).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.rotations import perpendicular_basis
from colibri_core.schemas import TrocarGeometry
from colibri_dock.perception.base import Estimate, FrameTruth, Perception
from colibri_dock.perception.oracle import OraclePerception


def perturb_axis(axis: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Rotate a unit axis by a small random rotation perpendicular to it (``sigma`` rad per
    tangent component)."""
    a = np.asarray(axis, float)
    t1, t2 = perpendicular_basis(a)
    d = rng.normal(0.0, sigma, 2)
    v = a + np.tan(d[0]) * t1 + np.tan(d[1]) * t2
    return v / np.linalg.norm(v)


def _rotated(axis: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    """``axis`` turned by the rotation vector ``rotvec`` (camera frame)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rotvec).apply(np.asarray(axis, float))


class NoisyPerception(Perception):
    name = "noisy"

    def __init__(self, camera: CameraModel, trocar: TrocarGeometry, config, seed: int = 0) -> None:
        self.camera = camera
        self.config = config
        self.oracle = OraclePerception(camera, trocar)
        self.seed = seed
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self._queue: deque[tuple[float, Estimate]] = deque()
        self._occluded_until = -np.inf
        self._last_t: float | None = None
        self._last_ready = -np.inf
        # a per-trial bias of the hub measurement (what is left after its calibration: a mean over
        # trials and a spread), drawn from a stream of its own so the other noise sequences do not depend on it
        bias_sigma = float(getattr(self.config, "hub_bias_rel_sigma", 0.0))
        bias_mean = float(getattr(self.config, "hub_bias_rel_mean", 0.0))
        self.hub_bias_rel = bias_mean + (float(np.random.default_rng([self.seed, 7]).normal(0.0, bias_sigma))
                                         if bias_sigma else 0.0)
        tip_bias = float(getattr(self.config, "tip_bias_sigma_px", 0.0))
        self.tip_bias_px = np.random.default_rng([self.seed, 8]).normal(0.0, tip_bias, 2) if tip_bias else np.zeros(2)
        self._tip_rng = np.random.default_rng([self.seed, 9])  # own stream: the other sequences stay as they were
        axis_bias = float(getattr(self.config, "axis_bias_sigma_rad", 0.0))
        self.axis_bias_rotvec = np.random.default_rng([self.seed, 10]).normal(0.0, axis_bias, 3) if axis_bias else None
        self._next_frame_t = -np.inf   # rate_hz: the next capture time the perception is free
        # the trocar-model fit's axes (fit_axis_prob): streams of their own, the others unchanged
        self._fit_rng = np.random.default_rng([self.seed, 11])
        fit_bias = float(getattr(self.config, "fit_axis_bias_sigma_rad", 0.0))
        self.fit_bias_rotvec = np.random.default_rng([self.seed, 12]).normal(0.0, fit_bias, 3) if fit_bias else None

    def inject(self, wrong) -> None:
        """A wrong-but-confident perception under the noise (``oracle.WrongPerception``)."""
        self.oracle.inject(wrong)

    def _corrupt_tip(self, tip_px: np.ndarray | None) -> np.ndarray | None:
        c, rng = self.config, self._tip_rng
        if tip_px is None or rng.random() >= c.tip_detect_prob:
            return None
        tip = tip_px + self.tip_bias_px + rng.normal(0.0, c.tip_sigma_px, 2)
        if rng.random() < c.tip_outlier_prob:
            tip = tip + rng.normal(0.0, c.tip_outlier_sigma_px, 2)
        return tip

    def _corrupt(self, est: Estimate) -> Estimate:
        c, rng = self.config, self.rng
        if not est.found:
            return est
        if rng.random() < c.dropout_prob:
            return Estimate.missing(est.timestamp, est.frame_index, reason="dropout")
        if est.timestamp < self._occluded_until:
            return Estimate.missing(est.timestamp, est.frame_index, reason="occlusion")
        tep = est.tep_px + rng.normal(0.0, c.tep_sigma_px, 2)
        outlier = rng.random() < c.outlier_prob
        if outlier:
            tep = tep + rng.normal(0.0, c.outlier_sigma_px, 2)
        axis = est.axis_cam if self.axis_bias_rotvec is None else _rotated(est.axis_cam, self.axis_bias_rotvec)
        axis = perturb_axis(axis, c.axis_sigma_rad, rng)
        if rng.random() < c.axis_outlier_prob:
            axis = perturb_axis(axis, c.axis_outlier_rad, rng)
        fit_axis, source = self._fitted_axis(est.axis_cam)
        wrong = self.oracle.wrong
        if fit_axis is not None and wrong is not None:
            fit_axis = wrong.fit_axis(fit_axis, self.camera.unproject(np.asarray(est.tep_px, float)[None])[0],
                                      est.timestamp)
        axis = axis if fit_axis is None else fit_axis
        hub = None
        if est.hub_major_px is not None:
            scale = (1.0 + self.hub_bias_rel) * (1.0 + rng.normal(0.0, c.hub_rel_sigma))
            hub = max(1.0, est.hub_major_px * scale + rng.normal(0.0, c.hub_sigma_px))
        if not self.camera.in_image(tep[None])[0]:
            return Estimate.missing(est.timestamp, est.frame_index, reason="out_of_image")
        conf = float(np.clip(rng.normal(0.9, 0.05), 0.0, 1.0)) if not outlier else float(rng.uniform(0.3, 0.9))
        extra = {"outlier": bool(outlier), **({"axis_source": source} if source else {})}
        return Estimate(found=True, timestamp=est.timestamp, tep_px=tep, axis_cam=axis, confidence=conf,
                        hub_major_px=hub, frame_index=est.frame_index, extra=extra,
                        tip_px=self._corrupt_tip(est.tip_px))

    def _fitted_axis(self, true_axis: np.ndarray) -> tuple[np.ndarray | None, str | None]:
        """(the trocar-model fit's axis, "fit") on ``fit_axis_prob`` of the found frames, (None, "net")
        on the others (the network's axis stays); (None, None) without the fit in the model."""
        c = self.config
        if c.fit_axis_prob <= 0:
            return None, None
        if self._fit_rng.random() >= c.fit_axis_prob:
            return None, "net"
        axis = true_axis if self.fit_bias_rotvec is None else _rotated(true_axis, self.fit_bias_rotvec)
        return perturb_axis(axis, c.fit_axis_sigma_rad, self._fit_rng), "fit"

    def process(self, frame=None, truth: FrameTruth | None = None, now: float | None = None) -> Estimate | None:
        c, rng = self.config, self.rng
        if truth is not None:
            t = truth.timestamp
            if self._last_t is not None and c.occlusion_rate_hz > 0:
                dt = max(0.0, t - self._last_t)
                if t >= self._occluded_until and rng.random() < 1.0 - np.exp(-c.occlusion_rate_hz * dt):
                    self._occluded_until = t + rng.uniform(*c.occlusion_duration_s)
            self._last_t = t
            if not self._takes_frame(t):
                return self._deliver(now)
            est = self._hidden_by_instrument(self._corrupt(self.oracle.truth_estimate(truth)), truth)
            ready = t + max(0.0, c.latency_s + rng.normal(0.0, c.latency_jitter_s))
            ready = max(ready, self._last_ready)  # results come out in order
            self._last_ready = ready
            self._queue.append((ready, est))
        return self._deliver(now)

    def _hidden_by_instrument(self, est: Estimate, truth: FrameTruth) -> Estimate:
        """``instrument_hides_px``: the tip, on the camera->TEP ray once aligned, covers the entry
        point (the tip itself stays visible)."""
        hides = float(getattr(self.config, "instrument_hides_px", 0.0))
        if not est.found or hides <= 0 or truth.T_cam_tool is None:
            return est
        px = self.camera.project(np.stack([truth.T_cam_tool[:3, 3], truth.T_cam_trocar[:3, 3]]))
        if np.linalg.norm(px[0] - px[1]) >= hides:
            return est
        miss = Estimate.missing(est.timestamp, est.frame_index, reason="instrument")
        miss.tip_px = est.tip_px
        return miss

    def _takes_frame(self, t: float) -> bool:
        """``rate_hz``: a frame is processed only once the previous one is done (1 / rate later)."""
        rate = getattr(self.config, "rate_hz", None)
        if rate is None:
            return True
        if t < self._next_frame_t - 1e-9:
            return False
        self._next_frame_t = t + 1.0 / rate
        return True

    def _deliver(self, now: float | None) -> Estimate | None:
        """The newest estimate whose latency has passed (None: nothing new)."""
        now = self._last_t if now is None else now
        out = None
        while self._queue and self._queue[0][0] <= now + 1e-9:
            out = self._queue.popleft()[1]
        return out
