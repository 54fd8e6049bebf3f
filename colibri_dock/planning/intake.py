"""What the docking planner knows: the perception estimates placed in the robot base frame.

Each good estimate is placed with the joint position *at the frame's capture time* (latency
compensation, from the recorded joint history) and the hand-eye ``T_tool_cam``: its TEP ray (and
monocular hub depth) goes into :class:`~colibri_dock.planning.fusion.TepPointEstimator`, its axis into a
window whose robust mean is the trocar axis. The hand-eye is the calibrated one, corrected while
aligning from the instrument tip seen in the images (:mod:`colibri_dock.planning.tip_correction`); each
correction places the kept estimates again with the new transform.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.kinematics import Kinematics
from colibri_core.rotations import angle_between_axes, robust_axis_mean
from colibri_core.schemas import TrocarGeometry
from colibri_core.transforms import apply_T, invert_T
from colibri_dock.config import DockConfig
from colibri_dock.perception.base import Estimate
from colibri_dock.perception.geometry import hub_depth
from colibri_dock.planning.fusion import PointEstimate, TepPointEstimator
from colibri_dock.planning.tip_correction import TipCorrector
from colibri_dock.planning.types import MOTION_STAGES, Stage

TIP_STAGES = (Stage.ACQUIRE, Stage.ALIGN_AXIS, Stage.ALIGN_XY)  # the tip may correct the hand-eye only here
AXIS_GATE_RAD = float(np.deg2rad(12.0))  # an axis this far from the window mean is an outlier


class AxisViews:
    """Every trocar axis seen since the acquire with the camera->TEP ray it was seen along (base
    frame). A true axis is the same from every view; a flipped one (mirrored about the viewing ray)
    or a fit converged to a wrong pose from some views turns with the view: :meth:`spread` compares
    the first views with the ones farthest from them, in groups of ``K`` views, or of half the views
    while there are fewer than ``2 K`` (down to ``k_min``: the fit's axes, ~1 deg apart where right,
    need fewer than the network's, which err by several degrees per view). Cheap per cycle: the
    groups are recomputed only when a view was added."""

    K = 10          # views per group
    MAX = 3000      # entries kept

    def __init__(self, k_min: int = K) -> None:
        self.k_min = max(1, min(int(k_min), self.K))
        self.rays: list[np.ndarray] = []
        self.axes: list[np.ndarray] = []
        self._first: tuple[int, np.ndarray, np.ndarray] | None = None   # (k, mean ray, robust mean axis)
        self._spread: tuple[int, float, float] = (0, 0.0, 0.0)          # (views, view change, axis change)

    def add(self, ray: np.ndarray, axis: np.ndarray) -> None:
        if len(self.rays) >= self.MAX:
            return
        self.rays.append(np.asarray(ray, float) / np.linalg.norm(ray))
        self.axes.append(np.asarray(axis, float))

    def clear(self) -> None:
        self.__init__(self.k_min)

    def _first_group(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if self._first is None or self._first[0] != k:
            m = np.mean(self.rays[:k], axis=0)
            axes = np.stack(self.axes[:k])
            mean = robust_axis_mean(axes)[0] if k >= 3 else axes.mean(axis=0) / np.linalg.norm(axes.mean(axis=0))
            self._first = (k, m / np.linalg.norm(m), mean)
        return self._first[1], self._first[2]

    def spread(self) -> tuple[float, float]:
        """``(view change, axis change)`` rad: the median angle of the ``k`` views farthest from the
        first ``k`` views' mean ray, and the angle between the two groups' mean axes, ``k`` =
        min(``K``, half the views); (0, 0) while ``k`` < ``k_min``."""
        n = len(self.rays)
        k = min(self.K, n // 2)
        if k < self.k_min:
            return 0.0, 0.0
        if self._spread[0] != n:
            ray0, axis0 = self._first_group(k)
            later = np.arange(k, n)
            angles = np.arccos(np.clip(np.stack([self.rays[i] for i in later]) @ ray0, -1.0, 1.0))
            far = np.argpartition(angles, -k)[-k:]
            m = np.median(np.stack([self.axes[later[i]] for i in far]), axis=0)  # robust and cheap
            change = float(np.arccos(np.clip(m @ axis0 / np.linalg.norm(m), -1.0, 1.0)))
            self._spread = (n, float(np.median(angles[far])), change)
        return self._spread[1], self._spread[2]


class BaseFrameEstimates:
    """``record_joints(now, q)`` every cycle, ``ingest(est, now, stage) -> good`` per estimate;
    ``tep_base`` / ``axis_base`` / ``points.estimate`` are what the planner steers by."""

    def __init__(self, config: DockConfig, kinematics: Kinematics, camera: CameraModel, T_tool_cam: np.ndarray,
                 trocar: TrocarGeometry) -> None:
        self.cfg = config
        self.kin = kinematics
        self.camera = camera
        self.trocar = trocar
        self.T_tool_cam_calibrated = np.asarray(T_tool_cam, float)
        self.T_tool_cam = self.T_tool_cam_calibrated.copy()
        tc = config.planner.tip
        self.tip = (TipCorrector(camera, self.T_tool_cam_calibrated, tc.min_frames, tc.refine_frames,
                                 tc.max_spread_px, tc.max_correction_px) if tc.enabled else None)
        self.depth_mode = config.depth.mode   # "ray" for the rest of the trial once the hub size is distrusted
        self.hub_distrusted = False  # the hub size contradicted the rays (:meth:`distrust_hub`)
        self.points = self._new_points()
        self._q_hist: deque[tuple[float, np.ndarray]] = deque(maxlen=256)
        # (capture time, axis, from the trocar-model fit?)
        self._axes: deque[tuple[float, np.ndarray, bool]] = deque(maxlen=max(1, config.planner.axis_window))
        self._axis_cache: np.ndarray | None = None
        self._placed: deque[list] = deque(maxlen=4096)  # [t, q_f, estimate, accepted]: re-placed on a correction
        self.hand_eye_revision = 0   # +1 per tip correction of T_tool_cam (logged by the callers)
        self.hand_eye_stage: str | None = None  # the stage of the last correction
        self.rejected_frames = 0     # estimates the depth estimator refused (recounted on a correction)
        self.hub_depths = 0          # monocular depths in use (0: triangulated only; recounted on a correction)
        self.hub_defocused = 0       # good frames whose hub fit refused a defocused hub (no evidence either way)
        self.switched_from: PointEstimate | None = None   # the TEP before its estimate restarted while aligning
        #                                                   or approaching (rays away from it; the gate's flow reads it)
        self.recent: deque[tuple[float, np.ndarray, np.ndarray | None]] = deque(maxlen=64)  # (t, tep_px, tip_px)
        self.views = AxisViews()                 # every axis seen since the acquire, with its ray (the gate)
        self.views_fitted = AxisViews(config.planner.gate.fit_turn_views)   # ... the trocar-model fit's alone
        self.seen_axes: deque[np.ndarray] = deque(maxlen=max(1, config.planner.axis_window))  # outliers included
        self.seen_fitted: deque[np.ndarray] = deque(maxlen=max(1, config.planner.axis_window))  # ... of the fit
        self.axis_from_fit = False   # the window's mean is of its fitted axes alone (planner.axis_fit_min)

    def _new_points(self) -> TepPointEstimator:
        d = self.cfg.depth
        return TepPointEstimator(mode=self.depth_mode, window_s=d.window_s,
                                 ray_sigma_rad=d.ray_sigma_px / self.camera.fx,
                                 hub_rel_sigma=d.hub_rel_sigma, hub_bias_rel_sigma=d.hub_bias_rel_sigma,
                                 depth_window_s=d.depth_window_s, point_motion_mm=d.point_motion_mm)

    # ------------------------------------------------------------------ joints, frames
    def record_joints(self, now: float, q: np.ndarray) -> None:
        self._q_hist.append((float(now), np.asarray(q, float).copy()))

    def q_at(self, t: float) -> np.ndarray:
        """Joint position at time ``t`` from the recorded history (linear interpolation)."""
        h = self._q_hist
        if not h:
            raise RuntimeError("no joint history yet")
        if t <= h[0][0]:
            return h[0][1]
        if t >= h[-1][0]:
            return h[-1][1]
        for (t0, q0), (t1, q1) in zip(reversed(list(h)[:-1]), reversed(list(h)[1:]), strict=True):
            if t0 <= t <= t1:
                w = (t - t0) / max(t1 - t0, 1e-12)
                return q0 + w * (q1 - q0)
        return h[-1][1]

    def T_base_cam(self, q: np.ndarray) -> np.ndarray:
        return self.kin.forward(q) @ self.T_tool_cam

    def tep_hidden(self) -> bool:
        """No good frame within ``perception.stale_after_s`` of the newest joints (e.g. the
        instrument tip covers the TEP)."""
        if not self._q_hist:
            return False
        return not self.recent or self._q_hist[-1][0] - self.recent[-1][0] > self.cfg.perception.stale_after_s

    def tep_px_now(self) -> np.ndarray | None:
        """The TEP estimate projected into the camera at the newest joints (None without one)."""
        est = self.points.estimate
        if est is None or not self._q_hist:
            return None
        return self.camera.project_T(invert_T(self.T_base_cam(self._q_hist[-1][1])), est.point)[0]

    # ------------------------------------------------------------------ estimates
    @property
    def axis_base(self) -> np.ndarray | None:
        """The trocar axis (+Z, out of the eye) in the base frame: robust mean of the window (of its
        fitted axes alone when it holds ``planner.axis_fit_min`` of them)."""
        if not self._axes:
            return None
        if self._axis_cache is None:
            fit_min = self.cfg.planner.axis_fit_min
            fitted = [a for _, a, fit in self._axes if fit]
            self.axis_from_fit = fit_min > 0 and len(fitted) >= fit_min
            A = np.stack(fitted if self.axis_from_fit else [a for _, a, _ in self._axes])
            m = A.mean(axis=0)
            self._axis_cache = robust_axis_mean(A)[0] if len(A) >= 3 else m / np.linalg.norm(m)
        return self._axis_cache

    @property
    def tep_base(self) -> np.ndarray | None:
        e = self.points.estimate
        return None if e is None else e.point

    def ingest(self, est: Estimate, now: float, stage: Stage) -> bool:
        """Take one estimate in: its tip sighting (while ``stage`` allows a correction), then its TEP
        and axis when it is good (found, confident, fresh). True when it counts as a good frame."""
        if self.tip is not None and est.tip_px is not None and stage in TIP_STAGES:
            # the hand-eye may change only while aligning: from the approach on it is frozen
            self.tip.add(est.tip_px)
            if self.tip.update() is not None:
                self.T_tool_cam = self.tip.T_tool_cam
                self.hand_eye_revision += 1
                self.hand_eye_stage = stage.value
                self._replace_rays()
        good = (est.found and est.tep_px is not None and est.axis_cam is not None
                and est.confidence >= self.cfg.planner.min_confidence
                and now - est.timestamp <= self.cfg.perception.stale_after_s)
        if not good:
            return False
        q_f = self.q_at(est.timestamp)
        if str((est.extra or {}).get("hub_refused", "")).startswith("defocused"):
            self.hub_defocused += 1
        self.recent.append((est.timestamp, np.asarray(est.tep_px, float),
                            None if est.tip_px is None else np.asarray(est.tip_px, float)))
        before, restarts = self.points.estimate, self.points.restarts
        ok = self._place(est.timestamp, q_f, est)
        if self.points.restarts > restarts and stage in MOTION_STAGES and self._jumped(before, q_f, est.tep_px):
            self.switched_from = self.switched_from or before
        self._placed.append([est.timestamp, q_f, est, ok])
        if not ok:
            self.rejected_frames += 1
        return ok and self.axis_base is not None

    def _jumped(self, before: PointEstimate | None, q_f: np.ndarray, tep_px) -> bool:
        """The detection that restarted the estimate lies beyond ``gate.max_target_shift_mm`` (at the
        TEP's depth) from where the estimate before projects in its frame: the perception saw another
        target. (A restart on the depth alone, e.g. a biased hub size the rays refute, keeps the
        detection where the estimate projects.)"""
        if before is None or not before.valid:
            return False
        T_cam_base = invert_T(self.T_base_cam(q_f))
        depth = float(apply_T(T_cam_base, before.point)[2])
        if depth <= 0:   # the estimate behind the camera: no view of it agrees with this detection
            return True
        shift_px = float(np.linalg.norm(self.camera.project_T(T_cam_base, before.point)[0] - np.asarray(tep_px, float)))
        return shift_px * depth / self.camera.fx > self.cfg.planner.gate.max_target_shift_mm

    def _place(self, t: float, q_f: np.ndarray, est: Estimate, gate_axis: np.ndarray | None = None) -> bool:
        """Put a good estimate's TEP ray (and hub depth) and axis into the base frame with the joints
        ``q_f`` at its capture time; False when the depth estimator rejects it. ``gate_axis``: the
        reference axis for the outlier gate and the hub fit (default: the current window mean)."""
        T = self.T_base_cam(q_f)
        R, c = T[:3, :3], T[:3, 3]
        ray = R @ self.camera.unproject(np.asarray(est.tep_px, float)[None])[0]
        axis = R @ (np.asarray(est.axis_cam, float) / np.linalg.norm(est.axis_cam))
        seen_axis = axis
        fitted = (est.extra or {}).get("axis_source") == "fit"
        mean_axis = self.axis_base if gate_axis is None else gate_axis
        # an axis outlier (keep the TEP, drop the axis); not a fitted axis: the fit's own acceptance
        # decided it, and against a mean of the first fits it would lock the window on them (render
        # trial 2030/11: two wrong fits 17 deg off, then every true one refused as an outlier)
        if (not fitted and mean_axis is not None and len(self._axes) >= 3
                and angle_between_axes(axis, mean_axis) > AXIS_GATE_RAD):
            axis = None
        dist = None
        if est.hub_major_px is not None:  # in ray mode too: the gate compares it with the rays
            axis_cam_for_hub = R.T @ (mean_axis if mean_axis is not None else axis if axis is not None else ray)
            dist = hub_depth(self.camera, est.tep_px, axis_cam_for_hub, est.hub_major_px,
                             self.trocar.hub_diameter_mm, iterations=1)
        ok = self.points.add(t, c, ray, dist)
        if ok and dist is not None and self.depth_mode != "ray":
            self.hub_depths += 1
        if ok:
            self.seen_axes.append(seen_axis)
            if fitted:
                self.seen_fitted.append(seen_axis)
            self.views.add(ray, seen_axis)
            if fitted:
                self.views_fitted.add(ray, seen_axis)
        if ok and axis is not None:
            self._axes.append((t, axis, fitted))
            self._axis_cache = None
        return ok

    def _replace_rays(self) -> None:
        """The hand-eye changed: place the kept estimates again (same order, same joints). The
        axis outlier gate uses the window mean from before the change (a correction turns the
        axes by well under a degree; the gate is 12 deg), so the replay costs no robust mean per
        estimate; ``rejected_frames`` follows the new verdicts."""
        keep = max(self.cfg.depth.window_s, self.cfg.depth.depth_window_s)
        newest = self._placed[-1][0] if self._placed else 0.0
        gate = self.axis_base if len(self._axes) >= 3 else None
        self.points = self._new_points()
        self._axes.clear()
        self._axis_cache = None
        self.views.clear()
        self.views_fitted.clear()
        self.seen_axes.clear()
        self.seen_fitted.clear()
        self.hub_depths = 0
        for entry in self._placed:
            t, q_f, est, was_ok = entry
            if t >= newest - keep:
                ok = self._place(t, q_f, est, gate_axis=gate)
                self.rejected_frames += int(was_ok) - int(ok)
                entry[3] = ok

    def fitted_axes(self) -> int:
        """The trocar-model fit's axes in the axis window."""
        self.axis_base   # noqa: B018 (sets axis_from_fit)
        return sum(1 for _, _, fit in self._axes if fit)

    def checked_axes(self) -> np.ndarray:
        """The latest axes seen (outliers included) of the kind the window's mean is made of: the
        fitted ones while it uses those alone (the gate's spread check), else all."""
        mean = self.axis_base   # (sets axis_from_fit)
        seen = self.seen_fitted if mean is not None and self.axis_from_fit else self.seen_axes
        return np.asarray(seen)

    def checked_views(self) -> AxisViews:
        """The views of the kind of axes the window's mean is made of (as :meth:`checked_axes`): the
        gate's turn check. The network's axes may turn with the view while the fit's, in use, do not
        (its error per view is what the fit replaces)."""
        mean = self.axis_base   # (sets axis_from_fit)
        return self.views_fitted if mean is not None and self.axis_from_fit else self.views

    def axes(self) -> np.ndarray:
        """The axis window (N, 3), base frame."""
        return np.stack([a for _, a, _ in self._axes]) if self._axes else np.zeros((0, 3))

    def forget_trocar(self) -> None:
        """Start the trocar estimates afresh (re-acquire after a failed gate); the joints history
        and the hand-eye (with its tip correction) are kept."""
        self.points = self._new_points()
        self._axes.clear()
        self._axis_cache = None
        self._placed.clear()
        self.recent.clear()
        self.views.clear()
        self.views_fitted.clear()
        self.seen_axes.clear()
        self.seen_fitted.clear()
        self.hub_depths = 0
        self.hub_defocused = 0
        self.switched_from = None

    def depth_margin(self, tep_est: PointEstimate) -> float:
        """How far short of the TEP estimate the tip keeps (while the gate is pending, and where the
        speed drops): ``planner.depth_margin_sigma`` of its depth std, or, with
        ``planner.depth_margin_sources``, as far as a depth source in use puts the TEP nearer than the
        fused estimate when that is more (the rays once certain to ``gate.max_ray_std_mm``, the hub
        sizes unless distrusted): a biased hub size pulls the fused estimate deep while its std shrinks
        (render 2031/4: 0.9 mm deep at a 0.25 mm std, the rays 0.05 mm right; the tip crossed the entry
        plane before the gate)."""
        pc, pts = self.cfg.planner, self.points
        margin = pc.depth_margin_sigma * tep_est.along_std_mm
        if not pc.depth_margin_sources or pts.newest_ray is None:
            return margin
        nearer = []
        ray = pts.ray_only()
        if ray is not None and ray.along_std_mm <= pc.gate.max_ray_std_mm:
            nearer.append(float((tep_est.point - ray.point) @ pts.newest_ray))
        hub = pts.hub_only()
        if hub is not None and self.depth_mode != "ray":
            nearer.append(float((tep_est.point - hub[0]) @ pts.newest_ray))
        return max([margin, *nearer])

    def distrust_hub(self) -> None:
        """The hub size contradicted the triangulated depth (the gate's depth check): a hub model
        wrong for this trocar or look stays wrong, so from the next acquisition on the depth is the
        rays' alone (``ray`` mode; the hub sizes still count as the trocar's presence)."""
        self.hub_distrusted = True
        self.depth_mode = "ray"

    # ------------------------------------------------------------------ hand-eye
    def wants_tip(self, stage: Stage) -> bool:
        return self.tip is not None and stage in TIP_STAGES and not self.tip.frozen

    def hand_eye_event(self) -> dict:
        return {"T_tool_cam": self.T_tool_cam.tolist(), "stage": self.hand_eye_stage,
                "tip": self.tip.status.to_json() if self.tip else None}
