"""A foveated render camera for ``colibri-dock sim --perception render``: render only the pixels
the learned perception reads at full resolution.

In tracking mode the learned perception (:mod:`colibri_dock.perception.learned`) reads full-
resolution pixels only near the TEP (the detector's 128 px window, the axis crop, the trocar
model fit, the hub-size fit) and near the instrument tip (the tip detector's search window); the
whole frame only shrunk 4x (the detector's coarse pass, every ``tracking_full_every`` frames or
after a loss). So a frame here is

* the whole frame rendered at 1/4 resolution (its own overscan canvas and distortion warp),
  upsampled 4x4-nearest underneath (the detector's area shrink gives it back exactly); rendered
  only on frames whose perception reads it, else the last one stays underneath (not read);
* full-resolution windows, aligned to the 4 px grid, where the perception will read: around the
  TEP (its true projection and the perception's tracked point, as large as the readers' crops at
  the TEP's distance) and the tip detector's window. Each is rendered with Blender's render
  border (:meth:`colibri_gen.renderer.SceneRenderer.render_raw_region`) on the undistorted
  overscan canvas and warped like the full frame: its pixels are those of a full render with the
  same render seed.

Honesty check (:class:`PerceptionReads`): after the perception ran, the full-resolution pixels it
actually read (from its timings, its state before the frame and the estimate) must lie inside the
rendered windows, and a coarse pass needs a fresh coarse frame; otherwise its state is put back,
the missing windows are rendered and it runs again (then a whole-frame render). ``stats`` counts
these retries.

Other shortcuts (:class:`FoveaConfig`): reuse the last frame (with its own, older timestamp)
while the scene moved less than ``reuse_px`` in the image; no frame at all in the stages where
the planner does not read the perception (the insertion, done / aborted).
"""

from __future__ import annotations

import contextlib
import copy
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field

from colibri_core.camera import CameraModel, rescale_px
from colibri_core.config import StrictModel
from colibri_core.transforms import invert_T
from colibri_dock.cameras.base import Frame
from colibri_dock.cameras.render_camera import RenderCamera


class FoveaConfig(StrictModel):
    """How ``--perception render`` renders its frames (``colibri-dock sim --render-mode``)."""

    mode: Literal["foveated", "full"] = "foveated"   # full: every frame rendered whole (the reference)
    coarse_factor: int = Field(4, ge=1, le=8)        # the whole frame at 1/N (the detector's coarse scale)
    margin_px: float = Field(8.0, ge=0)              # around each predicted read (px at 1280 wide)
    reuse_px: float = Field(0.0, ge=0)               # reuse the last frame while nothing moved more (px at 1280)
    reuse_max_age_s: float = Field(0.1, gt=0)        # ... and it is at most this old
    skip_stages: list[str] = ["insert", "done", "aborted"]  # no frame: the planner does not read perception
    max_retries: int = Field(2, ge=0)                # uncovered reads: render what is missing, run again; then full
    window_samples: int | None = Field(None, ge=1)   # Cycles samples of the foveated renders (None: --render-samples)
    window_denoise: bool = False                     # ... denoised (OpenImageDenoise)
    coarse_samples: int | None = Field(8, ge=1)      # the coarse frame: samples (its pixels are 1/16 of a frame) ...
    coarse_filter_px: float = Field(1.0, gt=0)       # ... and pixel filter width: nearer the detector's area shrink


# ----------------------------------------------------------------------------- pixel boxes
@dataclass(frozen=True)
class Box:
    """A pixel block ``[x0, x1) x [y0, y1)`` of a frame."""

    x0: int
    y0: int
    x1: int
    y1: int

    @classmethod
    def around(cls, centre, half: float) -> Box:
        cx, cy = float(centre[0]), float(centre[1])
        return cls(int(np.floor(cx - half)), int(np.floor(cy - half)), int(np.ceil(cx + half)) + 1,
                   int(np.ceil(cy + half)) + 1)

    @property
    def area(self) -> int:
        return max(0, self.x1 - self.x0) * max(0, self.y1 - self.y0)

    @property
    def empty(self) -> bool:
        return self.x1 <= self.x0 or self.y1 <= self.y0

    def clip(self, width: int, height: int) -> Box:
        return Box(max(self.x0, 0), max(self.y0, 0), min(self.x1, width), min(self.y1, height))

    def grow(self, px: float) -> Box:
        p = int(np.ceil(px))
        return Box(self.x0 - p, self.y0 - p, self.x1 + p, self.y1 + p)

    def aligned(self, grid: int) -> Box:
        """Grown outwards to multiples of ``grid``."""
        return Box(self.x0 // grid * grid, self.y0 // grid * grid, -(-self.x1 // grid) * grid,
                   -(-self.y1 // grid) * grid)

    def union(self, other: Box) -> Box:
        return Box(min(self.x0, other.x0), min(self.y0, other.y0), max(self.x1, other.x1), max(self.y1, other.y1))

    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y1), slice(self.x0, self.x1)


def merge_boxes(boxes: list[Box], render_cost_px: int = 1000) -> list[Box]:
    """Two boxes become their bounding box where it has at most ``render_cost_px`` (a render's
    own cost, in pixels) more pixels than the two apart."""
    out = [b for b in boxes if not b.empty]
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                u = out[i].union(out[j])
                if u.area <= out[i].area + out[j].area + render_cost_px:
                    out[j] = u
                    del out[i]
                    merged = True
                    break
            if merged:
                break
    return out


# ----------------------------------------------------------------------------- what the perception reads
@dataclass
class ReadPlan:
    """Full-resolution boxes (frame pixels) and whether the coarse frame / everything is read."""

    boxes: list[Box] = field(default_factory=list)
    coarse: bool = False
    full: bool = False


def snapshot(perception) -> dict:
    """The perception's state (filters, tracking, fit lock, counters), its networks shared."""
    return _copy_state(vars(perception), perception)


def restore(perception, state: dict) -> None:
    """Put a :func:`snapshot` back (a copy of it: it can be put back again)."""
    vars(perception).update(_copy_state(state, perception))


def _copy_state(state: dict, perception) -> dict:
    shared = {id(getattr(perception, k, None)) for k in PerceptionReads.SHARED}
    return {k: (v if id(v) in shared else copy.deepcopy(v)) for k, v in state.items()}


class PerceptionReads:
    """Where :class:`~colibri_dock.perception.learned.LearnedPerception` reads full-resolution
    pixels of a ``width x height`` frame: predicted before the frame from its state, and as it
    happened after (its ``timings`` say which parts ran). Reads its tracking state (the tracked
    TEP, frames since the whole-frame pass, the model fit's lock, the tip counters): the
    perception has no public API for where it will look."""

    SHARED = ("detector", "regressor", "tip_detector", "camera", "trocar", "cfg")

    def __init__(self, perception, width: int, height: int) -> None:
        from colibri_dock.perception.hub_fit import _hub_edges

        p = self.p = perception
        self.W, self.H = int(width), int(height)
        self.cam = p.camera if p.camera.size == (self.W, self.H) else p.camera.scaled(self.W, self.H)
        det = p.detector
        want = getattr(det, "expected_size", None)
        self.det_size = (self.W, self.H) if want is None else (int(want[0]), int(want[1]))
        self.sd = np.array([self.W / self.det_size[0], self.H / self.det_size[1]])  # frame px per detector px
        self.c2f = bool(getattr(det, "coarse_to_fine", False))
        self.crop = tuple(int(x) for x in getattr(det, "crop_size", (128, 128)))
        spec = getattr(p.regressor, "spec", None)
        self.axis_crop = float(spec.crop_size_for(self.det_size[0])) if spec is not None else 128.0
        c = p.cfg
        self.roi = int(c.tracking_roi_px)
        g = p.trocar
        self.collar_r = 0.5 * float(g.collar_diameter_mm)
        f = 0.5 * (self.cam.fx + self.cam.fy)
        self.f = f
        # the hub-size fit: rims up to the hub's radius (+ chamfer, tilt) at 15 mm, probes, 3x3 median,
        # blur (sigma 0.8: 3 px), the +-2 px TEP search
        e = _hub_edges(g.hub_diameter_mm, g)
        self.r_hub = 1.15 * f * max(e.hub_r, e.top_r) / 15.0 + 12.0
        self.tip_box = self._tip_box()

    # -- parts
    def _tip_box(self) -> Box | None:
        td = self.p.tip_detector
        if td is None:
            return None
        mdl = td._model(self.W, self.H)
        pts = mdl["sil"].pts
        r = td._radius(mdl) + 3 * mdl["sigma"] + 2.0 / min(1.0, td.coarse_px_per_mm / mdl["px_per_mm"]) + 10
        b = Box(int(np.floor(pts[:, 0].min() - r)), int(np.floor(pts[:, 1].min() - r)),
                int(np.ceil(pts[:, 0].max() + r)) + 1, int(np.ceil(pts[:, 1].max() + r)) + 1)
        return b.clip(self.W, self.H)

    def fit_half(self, distance_mm: float) -> float:
        """Half side of the trocar fit's image crop (frame px) for a seed at ``distance_mm``."""
        return float(np.ceil(self.f * 1.6 * self.collar_r / max(distance_mm, 1.0) + self.p.cfg.fit.search_px + 8))

    def _det_window(self, centre_det, size: tuple[int, int]) -> Box:
        """The detector's window (``TepDetector._window``: clamped into the frame), frame pixels."""
        w, h = self.det_size
        cw, ch = min(int(size[0]), w), min(int(size[1]), h)
        x0 = int(np.clip(round(float(centre_det[0]) - cw / 2), 0, w - cw))
        y0 = int(np.clip(round(float(centre_det[1]) - ch / 2), 0, h - ch))
        return self._det_box(x0, y0, x0 + cw, y0 + ch)

    def _det_box(self, x0, y0, x1, y1) -> Box:
        """Detector-input pixels -> frame pixels (+1 px where the frame was resampled)."""
        sx, sy = self.sd
        pad = 0 if (sx, sy) == (1.0, 1.0) else 1
        return Box(int(np.floor(x0 * sx)) - pad, int(np.floor(y0 * sy)) - pad, int(np.ceil(x1 * sx)) + pad,
                   int(np.ceil(y1 * sy)) + pad)

    def _axis_box(self, tep_frame) -> Box:
        c = rescale_px(tep_frame, self.sd, inverse=True)
        half = 0.5 * self.axis_crop + 6
        return self._det_box(c[0] - half, c[1] - half, c[0] + half + 1, c[1] + half + 1)

    # -- before and after a frame
    def state(self) -> dict:
        p = self.p
        c = p.cfg
        lock = getattr(p, "_fit_lock", None)
        done = bool(c.tip_frames and p.tip_sightings >= c.tip_frames)
        tip_runs = p.tip_detector is not None and p._tip_wanted and not done and p._tip_count % c.tip_every == 0
        return {"track": None if p._track_px is None else np.asarray(p._track_px, float).copy(),
                "roi_first": bool(p.tracking and p._track_px is not None and p._since_full < c.tracking_full_every),
                "lock_mm": None if lock is None else float(np.linalg.norm(lock.tep_cam_mm)), "tip": bool(tip_runs)}

    def predict(self, st: dict, tep_px, distance_mm: float, margin: float) -> ReadPlan:
        """Where the perception will read on a frame whose TEP projects to ``tep_px`` (frame px)
        at ``distance_mm`` from the camera."""
        plan = ReadPlan()
        half = max(0.5 * self.roi * self.sd.max(), 0.5 * self.axis_crop * self.sd.max() + 6,
                   self.fit_half(0.9 * distance_mm if st["lock_mm"] is None else min(st["lock_mm"], distance_mm)))
        if st["lock_mm"] is None:
            half = max(half, self.r_hub, self.fit_half(0.85 * distance_mm))
        if not st["roi_first"]:
            plan.coarse = True
            plan.full = not self.c2f
            half = max(half, 0.5 * max(self.crop) * self.sd.max() + 6)
        centres = [np.asarray(tep_px, float)]
        if st["track"] is not None:
            centres.append(rescale_px(st["track"], self.sd))
        plan.boxes = [Box.around(c, half + margin) for c in centres]
        if st["tip"] and self.tip_box is not None:
            plan.boxes.append(self.tip_box.grow(margin))
        return plan

    def actual(self, st: dict, est, rgb: np.ndarray) -> ReadPlan:
        """Where it did read, from its timings of this frame, ``st`` (:meth:`state` before it) and
        the estimate."""
        p, c = self.p, self.p.cfg
        tm = p.timings
        plan = ReadPlan()
        if st["roi_first"]:
            plan.boxes.append(self._det_window(st["track"], (self.roi, self.roi)))
        if "detector_full" in tm:
            plan.coarse = True
            if not self.c2f:
                plan.full = True
                return plan
            res = p.detector(self._detector_input(rgb))  # the coarse TEP places the fine window
            if res.coarse_tep_px is not None:
                plan.boxes.append(self._det_window(res.coarse_tep_px, self.crop))
            elif "fallback" in (res.timings_s or {}):
                plan.full = True
                return plan
        if "tip_s" in tm and self.tip_box is not None:
            plan.boxes.append(self.tip_box)
        if est is None or not est.found or est.extra is None or "detector_tep_px" not in est.extra:
            return plan
        s = np.array([self.W / p.camera.width, self.H / p.camera.height])
        tep = rescale_px(est.extra["detector_tep_px"], s)
        if "regressor_s" in tm:
            plan.boxes.append(self._axis_box(tep))
        hub_ran = "hub_s" in tm or (c.fit.enabled and st["lock_mm"] is None)
        if hub_ran:
            plan.boxes.append(Box.around(tep, self.r_hub))
        if "fit_s" in tm:
            dist = st["lock_mm"] if st["lock_mm"] is not None else self._seed_distance(rgb, tep, est)
            if dist is not None:
                plan.boxes.append(Box.around(tep, self.fit_half(dist) + 2))
        return plan

    def _seed_distance(self, rgb, tep, est) -> float | None:
        """The unlocked fit's seed distance: the hub-size fit with the network's axis (as the
        perception computes it)."""
        from colibri_dock.perception.geometry import hub_depth
        from colibri_dock.perception.hub_fit import hub_major_from_image

        axis = est.extra.get("net_axis_cam")
        if axis is None:
            return None
        g = self.p.trocar
        major, _ = hub_major_from_image(rgb, self.cam, tep, np.asarray(axis, float), g.hub_diameter_mm, trocar=g)
        return None if major is None else float(hub_depth(self.cam, tep, np.asarray(axis, float), major,
                                                          g.hub_diameter_mm))

    def _detector_input(self, rgb: np.ndarray) -> np.ndarray:
        if tuple(self.det_size) == (rgb.shape[1], rgb.shape[0]):
            return rgb
        import cv2

        return cv2.resize(rgb, self.det_size, interpolation=cv2.INTER_LINEAR)


# ----------------------------------------------------------------------------- the camera
@dataclass
class _Shot:
    """The last rendered frame and how it was made."""

    frame: Frame
    covered: np.ndarray          # (H, W) bool: full-resolution pixels
    clean: np.ndarray            # frame.rgb before the look's post effects (what a retry renders into)
    coarse_index: int            # frame index of the coarse frame underneath
    T_cam_trocar: np.ndarray
    trial: tuple[int, int]       # (seed, index) of the trial it belongs to


class FoveatedRenderCamera(RenderCamera):
    """:class:`RenderCamera` whose :meth:`perceive` renders a frame for the learned perception
    with only the pixels it reads at full resolution (module docstring). ``render_frame`` still
    renders whole frames."""

    def __init__(self, camera: CameraModel, width: int | None = None, height: int | None = None,
                 engine: str | None = "cycles", samples: int | None = 2, gen_cfg=None, params=None,
                 fovea: FoveaConfig | None = None, backgrounds=None) -> None:
        super().__init__(camera, width, height, engine=engine, samples=samples, gen_cfg=gen_cfg, params=params,
                         backgrounds=backgrounds)
        from colibri_gen.post import DistortionWarp

        self.fovea = fovea or FoveaConfig()
        k = int(self.fovea.coarse_factor)
        if self.width % k or self.height % k:
            raise ValueError(f"foveated render: the frame size {self.width}x{self.height} must be divisible by "
                             f"{k} (the coarse frame's factor); use --render-mode full")
        r = self.renderer
        self.out_camera = r.camera
        self.coarse_warp = DistortionWarp.for_camera(r.camera.scaled(self.width // k, self.height // k), apply=True)
        self.scale = self.width / 1280.0
        self._reads: PerceptionReads | None = None
        self._shot: _Shot | None = None
        self._coarse: np.ndarray | None = None
        self._coarse_index = -1
        self._clean: np.ndarray | None = None
        self.stats = _new_stats()

    # -- the per-cycle call
    def perceive(self, perception, T_cam_trocar: np.ndarray, spec, t: float, T_cam_tool: np.ndarray | None = None,
                 timestamp: float = 0.0, index: int | None = None, stage: str | None = None):
        """Render (or reuse) the frame of this cycle and run ``perception`` on it: ``(frame, estimate)``,
        both None in ``skip_stages``."""
        fc = self.fovea
        if stage is not None and stage in fc.skip_stages:
            self.stats["skipped"] += 1
            return None, None
        i = self._index if index is None else index
        if fc.mode == "full":
            t0 = time.perf_counter()
            frame = RenderCamera.render_frame(self, T_cam_trocar, spec, t, T_cam_tool, timestamp, i)
            self.stats["render_s"] += time.perf_counter() - t0
            self.stats["frames"] += 1
            self.stats["full"] += 1
            self.stats["pixels"] += self.width * self.height
            return frame, perception.process(frame=frame, now=timestamp)
        reads = self._reads_for(perception)
        st = reads.state()
        shot = self._reusable(T_cam_trocar, spec, timestamp)
        fresh = shot is None
        if fresh:
            shot = self._new_shot(reads, st, T_cam_trocar, spec, T_cam_tool, timestamp, i, ReadPlan())
        else:
            self.stats["reused"] += 1
        saved = snapshot(perception)
        for attempt in range(fc.max_retries + 2):
            est = perception.process(frame=shot.frame, now=timestamp)
            need = reads.actual(st, est, shot.frame.rgb)
            missing = self._missing(shot, need)
            if missing is None:
                break
            self.stats["retries"] += 1
            restore(perception, saved)
            if attempt >= fc.max_retries:
                missing.full = True
            # this cycle's frame: render what it lacks into it; a reused one: a new frame
            shot = self._new_shot(reads, st, T_cam_trocar, spec, T_cam_tool, timestamp, i, missing,
                                  base=shot if fresh else None)
            fresh = True
        self._shot = shot
        self._index = i + 1
        return shot.frame, est

    def reset(self) -> None:
        """A new trial: nothing of the last one is reused."""
        self._shot, self._coarse, self._coarse_index = None, None, -1

    def _reads_for(self, perception) -> PerceptionReads:
        if self._reads is None or self._reads.p is not perception:
            self._reads = PerceptionReads(perception, self.width, self.height)
        return self._reads

    # -- reuse
    def _reusable(self, T_cam_trocar, spec, timestamp) -> _Shot | None:
        s, fc = self._shot, self.fovea
        if (s is None or fc.reuse_px <= 0 or s.trial != (spec.seed, spec.index)
                or timestamp - s.frame.timestamp > fc.reuse_max_age_s):
            return None
        return s if image_motion_px(self.out_camera, s.T_cam_trocar, T_cam_trocar) <= fc.reuse_px * self.scale else None

    def _missing(self, shot: _Shot, need: ReadPlan) -> ReadPlan | None:
        """What ``need`` reads that ``shot`` lacks (None: nothing)."""
        if need.full and not shot.covered.all():
            return ReadPlan(full=True)
        out = ReadPlan(coarse=need.coarse and shot.coarse_index != shot.frame.index)
        for b in need.boxes:
            b = b.clip(self.width, self.height)
            if not b.empty and not shot.covered[b.slices()].all():
                out.boxes.append(b)
        return out if (out.boxes or out.coarse) else None

    # -- rendering
    def _new_shot(self, reads: PerceptionReads, st: dict, T_cam_trocar, spec, T_cam_tool, timestamp, index,
                  extra: ReadPlan, base: _Shot | None = None) -> _Shot:
        """Render this cycle's frame: the predicted reads plus ``extra`` (what a first try missed);
        with ``base`` (the first try, same state) only ``extra`` into it."""
        if base is None:
            p = np.asarray(T_cam_trocar, float)[:3, 3]
            plan = reads.predict(st, self.out_camera.project(p[None])[0], float(np.linalg.norm(p)),
                                 self.fovea.margin_px * self.scale)
            plan = ReadPlan(plan.boxes + extra.boxes, plan.coarse or extra.coarse, plan.full or extra.full)
        else:
            plan = extra
        frame, covered = self.render_plan(plan, T_cam_trocar, spec, T_cam_tool, timestamp, index,
                                          base=None if base is None else (base.clean, base.covered))
        coarse_index = index if plan.full else self._coarse_index
        return _Shot(frame, covered, self._clean, coarse_index, np.array(T_cam_trocar, float), (spec.seed, spec.index))

    def render_plan(self, plan: ReadPlan, T_cam_trocar, spec, T_cam_tool=None, timestamp: float = 0.0,
                    index: int = 0, base: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[Frame, np.ndarray]:
        """A frame with ``plan``'s boxes at full resolution over the coarse frame (rendered when
        ``plan.coarse`` or none is there yet), or whole (``plan.full``); and the (H, W) bool mask
        of its full-resolution pixels. ``base``: (rgb, mask) of this state rendered already (before
        the post effects), kept. The look's post effects (blur, noise, JPEG) act on the assembled
        frame, as the camera's on a whole one; :attr:`_clean` keeps it without them."""
        t0 = time.perf_counter()
        r = self.renderer
        app = _appearance(self.frame_params(index))
        post = app.get("post") or {}
        app = {**app, "post": {}}
        covered = np.zeros((self.height, self.width), bool)
        if plan.full:
            T_cam_eye = np.asarray(T_cam_trocar, float) @ invert_T(spec.T_eye_trocar)
            self.last = r.render(T_cam_eye, spec.T_eye_trocar, T_cam_tool=T_cam_tool, eye_visible=True, params=app)
            rgb = self.last.rgb
            covered[:] = True
            self._coarse, self._coarse_index = None, -1
            self.stats["full"] += 1
            self.stats["pixels"] += self.width * self.height
        else:
            r.set_state(np.asarray(T_cam_trocar, float) @ invert_T(spec.T_eye_trocar), spec.T_eye_trocar,
                        T_cam_tool, True, app)
            with self._window_sampling():
                if plan.coarse or self._coarse is None:
                    self._coarse = self._render_coarse(app)
                    self._coarse_index = index
                    self.stats["coarse"] += 1
                k = self.fovea.coarse_factor
                rgb = np.repeat(np.repeat(self._coarse, k, axis=0), k, axis=1)
                if base is not None:
                    rgb[base[1]] = base[0][base[1]]
                    covered |= base[1]
                for b in merge_boxes([b.aligned(k).clip(self.width, self.height) for b in plan.boxes]):
                    rgb[b.slices()] = self._render_window(b, app)
                    covered[b.slices()] = True
                    self.stats["windows"] += 1
                    self.stats["pixels"] += b.area
        self._clean = rgb
        if any(post.get(k) for k in ("blur_sigma_px", "noise_std", "jpeg_quality")):
            from colibri_gen.post import apply_post_effects

            rgb = apply_post_effects(rgb.astype(np.float32) / np.float32(255.0), post)
        self.stats["frames"] += 1
        self.stats["render_s"] += time.perf_counter() - t0
        return Frame(rgb=rgb, timestamp=float(timestamp), index=index), covered

    @contextlib.contextmanager
    def _window_sampling(self):
        """Cycles samples / denoising of the foveated renders (``window_samples``, ``window_denoise``)."""
        fc, sc = self.fovea, self.renderer.scene
        if self.renderer.engine != "cycles" or (fc.window_samples is None and not fc.window_denoise):
            yield
            return
        saved = (sc.cycles.samples, sc.cycles.use_denoising)
        sc.cycles.samples = int(fc.window_samples or saved[0])
        sc.cycles.use_denoising = bool(fc.window_denoise)
        try:
            yield
        finally:
            sc.cycles.samples, sc.cycles.use_denoising = saved

    def _render_coarse(self, app: dict) -> np.ndarray:
        """The whole frame at 1/coarse_factor: its own overscan canvas and distortion warp."""
        w, fc = self.coarse_warp, self.fovea
        sc = self.renderer.scene
        saved = None
        if self.renderer.engine == "cycles":   # area-shrink-like: more samples, a box-wide pixel filter
            saved = (sc.cycles.samples, sc.cycles.filter_width)
            sc.cycles.samples = int(fc.coarse_samples or saved[0])
            sc.cycles.filter_width = float(fc.coarse_filter_px)
        try:
            raw = self.renderer.render_raw_region(render_camera=w.render_camera)
        finally:
            if saved is not None:
                sc.cycles.samples, sc.cycles.filter_width = saved
        return _to_rgb(raw["rgba"], self._background(app, w.render_camera.width, w.render_camera.height), w.apply)

    def _render_window(self, box: Box, app: dict) -> np.ndarray:
        """Output pixels ``box`` at full resolution: the render block under them (the distortion
        map's bounding box + the bilinear support), warped with the full frame's map."""
        import cv2

        warp = self.renderer.warp
        rc = warp.render_camera
        if not warp.active:
            block = box
        else:
            mx, my = warp.map_x[box.slices()], warp.map_y[box.slices()]
            block = Box(int(np.floor(mx.min())) - 1, int(np.floor(my.min())) - 1, int(np.ceil(mx.max())) + 2,
                        int(np.ceil(my.max())) + 2).clip(rc.width, rc.height)
        raw = self.renderer.render_raw_region((block.x0, block.y0, block.x1, block.y1))
        bg = self._background(app, rc.width, rc.height)
        bg = None if bg is None else bg[block.slices()]

        def remap(img):
            if not warp.active:
                return img
            return cv2.remap(img, mx - np.float32(block.x0), my - np.float32(block.y0), cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)

        return _to_rgb(raw["rgba"], bg, remap)

    def _background(self, app: dict, width: int, height: int):
        bg = app.get("background") or {}
        return None if bg.get("kind", "none") == "none" else self.renderer.backgrounds.render(bg, width, height)


def _new_stats() -> dict:
    return {"frames": 0, "reused": 0, "skipped": 0, "retries": 0, "full": 0, "coarse": 0, "windows": 0,
            "pixels": 0, "render_s": 0.0}


def _appearance(params) -> dict:
    from colibri_gen.renderer import _appearance as appearance

    return appearance(params)


def _to_rgb(rgba_linear: np.ndarray, background_linear, warp) -> np.ndarray:
    """Premultiplied linear RGBA (+ background) -> warped -> sRGB uint8, as ``SceneRenderer.finish``."""
    from colibri_gen.backgrounds import linear_to_srgb
    from colibri_gen.post import apply_post_effects, composite

    lin = composite(rgba_linear, background_linear)
    lin = warp(np.ascontiguousarray(lin, dtype=np.float32))
    return apply_post_effects(linear_to_srgb(lin), None)


def image_motion_px(camera: CameraModel, T_a: np.ndarray, T_b: np.ndarray) -> float:
    """Largest image motion (px) of the scene between two camera->trocar poses: the TEP, the
    collar's rim and the frame's corners at the TEP's depth (the eye around it)."""
    T_a, T_b = np.asarray(T_a, float), np.asarray(T_b, float)
    z = float(T_a[2, 3])
    W, H = camera.width, camera.height
    corners = camera.unproject(np.array([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], float))
    corners = corners / corners[:, 2:3] * z
    pts_tr = (invert_T(T_a) @ np.c_[corners, np.ones(4)].T).T[:, :3]
    rim = 1.3 * np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)
    pts_tr = np.vstack([np.zeros((1, 3)), rim, pts_tr])
    P = np.c_[pts_tr, np.ones(len(pts_tr))].T
    a = camera.project((T_a @ P).T[:, :3])
    b = camera.project((T_b @ P).T[:, :3])
    return float(np.max(np.linalg.norm(a - b, axis=1)))
