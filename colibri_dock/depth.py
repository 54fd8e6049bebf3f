"""Depth of the TEP along its camera ray.

A TEP pixel fixes only a ray; two estimates give the distance along it:

* **Ray following** (the paper): the robot moves the camera (align axis, align XY) and every
  frame's ray through the TEP, placed in the robot base frame by the kinematics and the
  hand-eye transform, constrains the point laterally. The bundle of rays, least squares,
  triangulates the TEP; its conditioning is the angle the rays span.
* **Monocular, from the hub size**: the hub's top rim is a circle of known diameter; its
  image is an ellipse whose major axis is nearly independent of the viewing angle, so
  ``distance ~ f * D / major_px``, refined by projecting the rim exactly (distortion included).

:class:`TepPointEstimator` fuses both in information form (each frame a 3D point with an
anisotropic covariance: tight across its ray, ``hub_rel_sigma`` along it, or uninformative
along it in ``ray`` mode), over a sliding window so that a slowly moving trocar is followed.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from colibri_core.camera import CameraModel


def _perp_basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


_RIM_CACHE: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def hub_rim_points(tep_cam: np.ndarray, axis_cam: np.ndarray, hub_diameter_mm: float, n: int = 24) -> np.ndarray:
    """Points (n, 3) of the hub's top rim (a circle around the TEP, normal = the axis)."""
    if n not in _RIM_CACHE:
        ang = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
        _RIM_CACHE[n] = (np.cos(ang)[:, None], np.sin(ang)[:, None])
    c, s = _RIM_CACHE[n]
    e1, e2 = _perp_basis(axis_cam)
    r = 0.5 * hub_diameter_mm
    return np.asarray(tep_cam, float)[None] + r * (c * e1[None] + s * e2[None])


def hub_ellipse(camera: CameraModel, tep_cam: np.ndarray, axis_cam: np.ndarray, hub_diameter_mm: float):
    """The projected hub rim as ``((u, v), (major_px, minor_px), angle_deg)`` (``cv2.fitEllipse``)."""
    import cv2

    uv = camera.project(hub_rim_points(tep_cam, axis_cam, hub_diameter_mm)).astype(np.float32)
    (cu, cv_), (a, b), ang = cv2.fitEllipse(uv)
    return (cu, cv_), (max(a, b), min(a, b)), ang


def hub_major_px(camera: CameraModel, tep_cam: np.ndarray, axis_cam: np.ndarray, hub_diameter_mm: float) -> float:
    """Apparent hub diameter in pixels: the major axis of the projected rim ellipse."""
    return float(hub_ellipse(camera, tep_cam, axis_cam, hub_diameter_mm)[1][0])


def hub_depth(camera: CameraModel, tep_px: np.ndarray, axis_cam: np.ndarray, major_px: float,
              hub_diameter_mm: float, iterations: int = 3) -> float:
    """Distance (mm) from the camera centre to the TEP along its ray, from the hub's apparent
    major axis. Starts from ``f D / major`` and rescales by exact projections (the ratio is
    almost exactly inverse-proportional, so 2-3 iterations reach < 0.01 %)."""
    ray = camera.unproject(np.asarray(tep_px, float)[None])[0]
    f = 0.5 * (camera.fx + camera.fy)
    rho = f * hub_diameter_mm / max(float(major_px), 1e-6)
    for _ in range(iterations):
        pred = hub_major_px(camera, ray * rho, axis_cam, hub_diameter_mm)
        rho *= pred / float(major_px)
    return float(rho)


def hub_major_from_image(rgb: np.ndarray, camera: CameraModel, tep_px: np.ndarray, axis_cam: np.ndarray,
                         hub_diameter_mm: float, distance_range_mm: tuple[float, float] = (15.0, 120.0),
                         steps: int = 60) -> tuple[float | None, float]:
    """Measure the hub's apparent size in an image by a model-based edge fit.

    For candidate distances along the TEP ray, the rim ellipse is predicted from the TEP and
    the axis; the score is the mean image-gradient magnitude along the predicted contour, in
    the direction of the contour normal. Returns ``(major_px, score)`` of the best candidate
    after a coarse-to-fine 1D search (``None`` when the TEP ray is degenerate).
    """
    import cv2

    gray = cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
    gray = cv2.GaussianBlur(gray, (0, 0), 1.0)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    H, W = gray.shape
    ray = camera.unproject(np.asarray(tep_px, float)[None])[0]
    if not np.all(np.isfinite(ray)) or ray[2] <= 0:
        return None, 0.0
    cam = camera if (camera.width, camera.height) == (W, H) else camera.scaled(W, H)

    def score(rho: float) -> float:
        pts = hub_rim_points(ray * rho, axis_cam, hub_diameter_mm, n=72)
        uv = cam.project(pts)
        centre = uv.mean(axis=0)
        normal = uv - centre
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-9
        u = np.clip(np.round(uv[:, 0]).astype(int), 0, W - 1)
        v = np.clip(np.round(uv[:, 1]).astype(int), 0, H - 1)
        g = np.abs(gx[v, u] * normal[:, 0] + gy[v, u] * normal[:, 1])
        return float(np.mean(g))

    lo, hi = np.log(distance_range_mm[0]), np.log(distance_range_mm[1])
    best_rho, best = None, -1.0
    for _ in range(3):
        cands = np.exp(np.linspace(lo, hi, steps if best_rho is None else 21))
        scores = [score(r) for r in cands]
        i = int(np.argmax(scores))
        best_rho, best = float(cands[i]), float(scores[i])
        span = (hi - lo) / (len(cands) - 1)
        lo, hi = np.log(best_rho) - 2 * span, np.log(best_rho) + 2 * span
    major = hub_major_px(cam, ray * best_rho, axis_cam, hub_diameter_mm) * camera.width / W
    return float(major), best


# ----------------------------------------------------------------------------- fusion


@dataclass
class PointEstimate:
    """The TEP in the robot base frame with its uncertainty."""

    point: np.ndarray            # (3,) mm
    cov: np.ndarray              # (3, 3) mm^2
    along_std_mm: float          # std along the newest ray (the depth uncertainty)
    n: int                       # measurements used
    baseline_rad: float          # angle spanned by the rays used

    @property
    def valid(self) -> bool:
        return bool(np.all(np.isfinite(self.point)))


def _inv3(A: np.ndarray) -> np.ndarray:
    """Inverse of a 3x3 matrix by cofactors (much cheaper than LAPACK for one tiny matrix)."""
    a, b, c = A[0]
    d, e, f = A[1]
    g, h, i = A[2]
    co = np.array([[e * i - f * h, c * h - b * i, b * f - c * e],
                   [f * g - d * i, a * i - c * g, c * d - a * f],
                   [d * h - e * g, b * g - a * h, a * e - b * d]])
    det = a * co[0, 0] + b * co[1, 0] + c * co[2, 0]
    if abs(det) < 1e-300:
        raise np.linalg.LinAlgError("singular")
    return co / det


class TepPointEstimator:
    """Fuses per-frame rays (and hub depths) into the TEP's 3D position in the base frame.

    ``add(t, origin, direction, distance=None)``: one frame's camera centre and unit ray (base
    frame), optionally the monocular distance along the ray. Each measurement enters the normal
    equations with a lateral weight ``1 / (rho * ray_sigma_rad)^2`` (``rho`` its distance) and,
    with a hub distance, an along-ray weight ``1 / (distance * hub_rel_sigma)^2``. Measurements
    older than ``window_s`` are forgotten (running sums, O(1) per frame); a ray that misses the
    current estimate by more than ``gate_sigma`` lateral stds (at least ``gate_min_mm``) is
    rejected as an outlier and counted in ``rejected``; ``max_reject_run`` consecutive
    rejections restart the estimate (it was poisoned by an early outlier, or the trocar moved).

    ``depth_window_s`` (> ``window_s``) keeps the measurements that left the lateral window for
    longer, but uses them only *along the newest ray*: the depth information from the wide
    baseline of the alignment moves (the approach itself moves the camera along its own TEP ray,
    which adds no parallax) is kept, while the lateral position follows the recent rays (a
    slowly moving trocar). Without it, ray-only depth forgets its baseline within ``window_s``.
    """

    def __init__(self, mode: str = "fused", window_s: float = 3.0, ray_sigma_rad: float = 1e-3,
                 hub_rel_sigma: float = 0.02, gate_sigma: float = 6.0, gate_min_mm: float = 0.15,
                 max_reject_run: int = 5, depth_window_s: float | None = None) -> None:
        if mode not in ("ray", "hub", "fused"):
            raise ValueError(f"depth mode {mode!r}: expected ray, hub or fused")
        self.mode = mode
        self.window_s = window_s
        self.ray_sigma_rad = ray_sigma_rad
        self.hub_rel_sigma = hub_rel_sigma
        self.gate_sigma = gate_sigma
        self.gate_min_mm = gate_min_mm
        self.max_reject_run = max_reject_run
        self.depth_window_s = float(depth_window_s) if depth_window_s and depth_window_s > window_s else None
        self.reset()

    def reset(self) -> None:
        self._meas: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque()
        self._A = np.zeros((3, 3))
        self._b = np.zeros(3)
        self._est: PointEstimate | None = None
        self._dir_sum = np.zeros(3)
        self._old: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # left the lateral window
        self._A_old = np.zeros((3, 3))
        self._b_old = np.zeros(3)
        self.rejected = 0
        self._reject_run = 0

    def add(self, t: float, origin: np.ndarray, direction: np.ndarray, distance: float | None = None) -> bool:
        """Add a measurement; returns False if gated out as an outlier."""
        o = np.asarray(origin, float)
        u = np.asarray(direction, float)
        u = u / np.linalg.norm(u)
        if self.mode == "ray":
            distance = None
        est = self._est
        if est is not None and est.n >= 3:
            w = est.point - o
            along = float(w @ u)
            lateral = float(np.linalg.norm(w - along * u))
            sig = max(along, 1.0) * self.ray_sigma_rad
            if lateral > max(self.gate_min_mm, self.gate_sigma * sig):
                self.rejected += 1
                self._reject_run += 1
                if self._reject_run < self.max_reject_run:
                    return False
                # many consecutive rejections: the estimate itself is wrong (an early outlier or
                # the trocar moved): start again from the new measurements
                rejected = self.rejected
                self.reset()
                self.rejected = rejected
                est = None
        self._reject_run = 0
        if distance is not None:
            rho = float(distance)
        elif est is not None:
            rho = float((est.point - o) @ u)
        else:
            rho = 45.0
        rho = max(rho, 1.0)
        uu = np.outer(u, u)
        w_lat = 1.0 / (rho * self.ray_sigma_rad) ** 2
        A = w_lat * (np.eye(3) - uu)
        b = A @ o
        if distance is not None:
            w_al = 1.0 / (rho * self.hub_rel_sigma) ** 2
            A = A + w_al * uu
            b = b + w_al * uu @ (o + rho * u)
        self._meas.append((t, A, b, u))
        self._A += A
        self._b += b
        self._dir_sum += u
        while self._meas and self._meas[0][0] < t - self.window_s:
            t0, A0, b0, u0 = self._meas.popleft()
            self._A -= A0
            self._b -= b0
            self._dir_sum -= u0
            if self.depth_window_s is not None:
                self._old.append((t0, A0, b0))
                self._A_old += A0
                self._b_old += b0
        while self._old and self._old[0][0] < t - self.depth_window_s:
            _, A0, b0 = self._old.popleft()
            self._A_old -= A0
            self._b_old -= b0
        self._est = self._solve(u)
        return True

    def _solve(self, u_last: np.ndarray) -> PointEstimate | None:
        ref = self._est.point if self._est is not None else None
        prior_w = 1e-6  # keeps the system invertible while the rays are (nearly) parallel
        if ref is None:
            ref = np.zeros(3)
        A = self._A + prior_w * np.eye(3)
        b = self._b + prior_w * ref
        if self._old:
            # the older rays' information along the newest ray only (their depth, not their lateral)
            try:
                cov_old = _inv3(self._A_old + prior_w * np.eye(3))
            except np.linalg.LinAlgError:
                cov_old = None
            if cov_old is not None:
                p_old = cov_old @ (self._b_old + prior_w * ref)
                w_along = 1.0 / max(float(u_last @ cov_old @ u_last), 1e-12)
                uu = np.outer(u_last, u_last)
                A = A + w_along * uu
                b = b + w_along * uu @ p_old
        try:
            cov = _inv3(A)
        except np.linalg.LinAlgError:
            return self._est
        p = cov @ b
        along = float(np.sqrt(max(u_last @ cov @ u_last, 0.0)))
        n = len(self._meas)
        mean_dir = self._dir_sum / max(np.linalg.norm(self._dir_sum), 1e-12)
        # spread of the ray directions (from the running mean; 0 for one ray)
        baseline = 2.0 * float(np.arccos(np.clip(u_last @ mean_dir, -1.0, 1.0))) if n > 1 else 0.0
        return PointEstimate(point=p, cov=cov, along_std_mm=along, n=n, baseline_rad=baseline)

    @property
    def estimate(self) -> PointEstimate | None:
        return self._est
