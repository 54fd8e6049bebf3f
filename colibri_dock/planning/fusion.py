"""Depth of the TEP along its camera ray.

A TEP pixel fixes only a ray; two estimates give the distance along it:

* **Ray following** (the paper): the robot moves the camera (align axis, align XY) and every
  frame's ray through the TEP, placed in the robot base frame by the kinematics and the
  hand-eye transform, constrains the point laterally. The bundle of rays, least squares,
  triangulates the TEP; its conditioning is the angle the rays span.
* **Monocular, from the hub size**: the hub's top rim is a circle of known diameter; its
  image is an ellipse whose major axis is nearly independent of the viewing angle, so
  ``distance ~ f * D / major_px``, refined by projecting the rim exactly (distortion included):
  :func:`colibri_dock.perception.geometry.hub_depth`. The size is measured in the image by
  :mod:`colibri_dock.perception.hub_fit`.

:class:`TepPointEstimator` fuses both in information form (each frame a 3D point with an
anisotropic covariance: tight across its ray, ``hub_rel_sigma`` along it, or uninformative
along it in ``ray`` mode), over a sliding window so that a slowly moving trocar is followed.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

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
    current estimate by more than ``gate_sigma`` stds (at least ``gate_min_mm``; the ray's lateral
    std and the estimate's own in the direction of the miss, so an estimate whose depth is not yet
    known gates only across its ray) is rejected as an outlier and counted in ``rejected``;
    ``max_reject_run`` consecutive
    rejections restart the estimate (it was poisoned by an early outlier, or the trocar moved;
    counted in ``restarts``).

    ``mode``: ``fused`` (both), ``ray`` (the rays alone; the hub depths kept for the checks) or
    ``hub`` (monocular: the depth along the newest ray is the window's hub depth, the rays give only
    the position across it).

    ``depth_window_s`` (> ``window_s``) keeps the measurements that left the lateral window for
    longer, but uses them only *along the newest ray*: the depth information from the wide
    baseline of the alignment moves (the approach itself moves the camera along its own TEP ray,
    which adds no parallax) is kept, while the lateral position follows the recent rays (a
    slowly moving trocar). Without it, ray-only depth forgets its baseline within ``window_s``.

    ``hub_bias_rel_sigma`` > 0: the hub depths are not independent per frame (the fit has a bias
    per view that averaging does not remove), so they enter as one along-ray measurement, the
    mean hub point of the window with the variance ``(rho hub_rel_sigma)^2 / N + (rho
    hub_bias_rel_sigma)^2``; 0: each frame's hub depth enters on its own (independent errors).

    ``point_motion_mm`` > 0: the TEP moves (the eye pulses, breathes) by about this much, so the
    rays' lateral std cannot fall below it; where hub depths enter, the ray information is scaled
    to that floor (:meth:`_motion_floored`), which gives the ray depth its motion floor too
    (without it a 0.1 mm eye motion on a 4 deg baseline made a "0.2 mm" ray depth 1.5 mm wrong).

    The consistency checks of the planner's pre-insertion gate read the two cues apart:
    :meth:`ray_only` (the rays alone), :meth:`hub_only` (the hub depths alone; kept in ``ray``
    mode too, where they do not enter the estimate) and :meth:`ray_spread_mm` (how far the kept
    rays pass from the estimate).
    """

    def __init__(self, mode: str = "fused", window_s: float = 3.0, ray_sigma_rad: float = 1e-3,
                 hub_rel_sigma: float = 0.02, gate_sigma: float = 6.0, gate_min_mm: float = 0.15,
                 max_reject_run: int = 5, depth_window_s: float | None = None,
                 prior_distance_mm: float = 45.0, min_distance_mm: float = 10.0,
                 hub_bias_rel_sigma: float = 0.0, point_motion_mm: float = 0.0) -> None:
        if mode not in ("ray", "hub", "fused"):
            raise ValueError(f"depth mode {mode!r}: expected ray, hub or fused")
        self.mode = mode
        self.window_s = window_s
        self.ray_sigma_rad = ray_sigma_rad
        self.hub_rel_sigma = hub_rel_sigma
        self.hub_bias_rel_sigma = float(hub_bias_rel_sigma)
        self.point_motion_mm = float(point_motion_mm)
        self.gate_sigma = gate_sigma
        self.gate_min_mm = gate_min_mm
        self.max_reject_run = max_reject_run
        self.depth_window_s = float(depth_window_s) if depth_window_s and depth_window_s > window_s else None
        self.restarts = 0   # estimates restarted by a run of rejections (kept across the restarts)
        self.prior_distance_mm = float(prior_distance_mm)   # nominal camera-to-TEP distance (weak prior)
        self.min_distance_mm = float(min_distance_mm)       # floor of the distance in the ray weights
        self.reset()

    def reset(self) -> None:
        # entries: (t, A_ray, b_ray, u, origin, A_hub, b_hub); A_hub / b_hub: a per-frame hub depth
        # (hub_bias_rel_sigma == 0), else zero. The sums keep the rays and the hub terms apart.
        self._meas: deque[tuple] = deque()
        self._A, self._b = np.zeros((3, 3)), np.zeros(3)
        self._A_h, self._b_h = np.zeros((3, 3)), np.zeros(3)
        self._est: PointEstimate | None = None
        self._dir_sum = np.zeros(3)
        self._old: deque[tuple] = deque()  # left the lateral window
        self._A_old, self._b_old = np.zeros((3, 3)), np.zeros(3)
        self._A_old_h, self._b_old_h = np.zeros((3, 3)), np.zeros(3)
        self._prior_point: np.ndarray | None = None
        self._hub: deque[tuple[float, np.ndarray, float]] = deque()  # (t, hub point, distance) in use
        self._hub_sum = np.zeros(3)
        self._hub_rho_sum = 0.0
        self._seen_hub: deque[tuple[float, np.ndarray, float]] = deque()  # every hub depth (the checks)
        self._seen_sum, self._seen_rho = np.zeros(3), 0.0
        self._u_last: np.ndarray | None = None
        self.rejected = 0
        self._reject_run = 0

    def _gated_out(self, o: np.ndarray, u: np.ndarray) -> bool:
        """The outlier gate; True: reject this ray. A run of rejections restarts the estimate."""
        est = self._est
        if est is None or est.n < 3:
            self._reject_run = 0
            return False
        w = est.point - o
        along = float(w @ u)
        miss = w - along * u
        lateral = float(np.linalg.norm(miss))
        # the estimate's own uncertainty in the direction it is missed by: a depth not yet known (no hub
        # size, no parallax) is no reason to reject a ray that sees the point from another angle
        m = miss / max(lateral, 1e-12)
        var = (max(along, 1.0) * self.ray_sigma_rad) ** 2 + max(float(m @ est.cov @ m), 0.0)
        if lateral <= max(self.gate_min_mm, self.gate_sigma * np.sqrt(var)):
            self._reject_run = 0
            return False
        self.rejected += 1
        self._reject_run += 1
        if self._reject_run < self.max_reject_run:
            return True
        # many consecutive rejections: the estimate itself is wrong (an early outlier or the trocar
        # moved): start again from the new measurements
        rejected = self.rejected
        self.reset()
        self.rejected = rejected
        self.restarts += 1
        return False

    def add(self, t: float, origin: np.ndarray, direction: np.ndarray, distance: float | None = None) -> bool:
        """Add a measurement; returns False if gated out as an outlier."""
        o = np.asarray(origin, float)
        u = np.asarray(direction, float)
        u = u / np.linalg.norm(u)
        hub_distance = distance
        if self.mode == "ray":
            distance = None   # kept for the checks only
        if self._gated_out(o, u):
            return False
        est = self._est
        if distance is not None:
            rho = float(distance)
        elif est is not None:
            rho = float((est.point - o) @ u)
        else:
            rho = self.prior_distance_mm
        if self._prior_point is None:
            # the weak prior of the first solves: the nominal distance along the first ray (a prior
            # at the base origin made early ray-only estimates collapse towards the camera, where the
            # distance-scaled ray weights then claimed a sub-mm depth from a 0.1 deg baseline)
            self._prior_point = o + self.prior_distance_mm * u
        rho = max(rho, self.min_distance_mm)
        uu = np.outer(u, u)
        A = (np.eye(3) - uu) / (rho * self.ray_sigma_rad) ** 2
        b = A @ o
        A_h, b_h = np.zeros((3, 3)), np.zeros(3)
        if distance is not None and self.hub_bias_rel_sigma > 0:
            point = o + rho * u
            self._hub.append((t, point, rho))
            self._hub_sum += point
            self._hub_rho_sum += rho
        elif distance is not None:
            A_h = uu / (rho * self.hub_rel_sigma) ** 2
            b_h = A_h @ (o + rho * u)
        if hub_distance is not None:
            self._seen_hub.append((t, o + float(hub_distance) * u, float(hub_distance)))
            self._seen_sum += self._seen_hub[-1][1]
            self._seen_rho += float(hub_distance)
        self._meas.append((t, A, b, u, o, A_h, b_h))
        self._A += A
        self._b += b
        self._A_h += A_h
        self._b_h += b_h
        self._dir_sum += u
        self._forget(t)
        self._u_last = u
        self._est = self._solve(u)
        return True

    def _forget(self, t: float) -> None:
        """Move measurements older than ``window_s`` to the depth window; drop what is older still."""
        while self._meas and self._meas[0][0] < t - self.window_s:
            entry = self._meas.popleft()
            _, A0, b0, u0, _, Ah0, bh0 = entry
            self._A -= A0
            self._b -= b0
            self._A_h -= Ah0
            self._b_h -= bh0
            self._dir_sum -= u0
            if self.depth_window_s is not None:
                self._old.append(entry)
                self._A_old += A0
                self._b_old += b0
                self._A_old_h += Ah0
                self._b_old_h += bh0
        hub_keep = self.depth_window_s or self.window_s
        while self._hub and self._hub[0][0] < t - hub_keep:
            _, p0, r0 = self._hub.popleft()
            self._hub_sum -= p0
            self._hub_rho_sum -= r0
        while self._seen_hub and self._seen_hub[0][0] < t - hub_keep:
            _, p0, r0 = self._seen_hub.popleft()
            self._seen_sum -= p0
            self._seen_rho -= r0
        while self._old and self._old[0][0] < t - self.depth_window_s:
            _, A0, b0, _, _, Ah0, bh0 = self._old.popleft()
            self._A_old -= A0
            self._b_old -= b0
            self._A_old_h -= Ah0
            self._b_old_h -= bh0

    def _with_old_depth(self, A: np.ndarray, b: np.ndarray, u_last: np.ndarray, ref: np.ndarray,
                        prior_w: float, use_hub: bool) -> tuple[np.ndarray, np.ndarray]:
        """The rays (and per-frame hub depths) that left the lateral window, as one measurement
        along the newest ray: their depth, not their lateral position."""
        A_old, b_old = (self._A_old + self._A_old_h, self._b_old + self._b_old_h) if use_hub else (
            self._A_old, self._b_old)
        try:
            cov_old = _inv3(A_old + prior_w * np.eye(3))
        except np.linalg.LinAlgError:
            return A, b
        p_old = cov_old @ (b_old + prior_w * ref)
        w_along = 1.0 / max(float(u_last @ cov_old @ u_last), 1e-12)
        uu = np.outer(u_last, u_last)
        return A + w_along * uu, b + w_along * uu @ p_old

    def _motion_floored(self, A: np.ndarray, b: np.ndarray, u_last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The rays' information scaled down so that their lateral std is at least ``point_motion_mm``.

        Triangulation assumes a still point; a trocar moving with the eye by ``m`` mm shifts every
        ray by up to ``m`` at the point, and the bundle's depth by ``m`` times its geometric
        dilution (depth std / lateral std), which averaging over frames does not remove. Scaling
        the whole ray covariance by ``1 + m^2 / lateral_var`` keeps the lateral solution and gives
        the depth its floor, so the fusion leans on the hub depth where the baseline is short."""
        if self.point_motion_mm <= 0:
            return A, b
        try:
            cov = _inv3(A)
        except np.linalg.LinAlgError:
            return A, b
        lateral_var = 0.5 * max(float(np.trace(cov) - u_last @ cov @ u_last), 1e-12)
        scale = 1.0 + self.point_motion_mm ** 2 / lateral_var
        return A / scale, b / scale

    def _solve(self, u_last: np.ndarray, use_hub: bool = True) -> PointEstimate | None:
        ref = self._est.point if self._est is not None else self._prior_point
        prior_w = 1e-6  # keeps the system invertible while the rays are (nearly) parallel
        A = self._A + prior_w * np.eye(3)
        b = self._b + prior_w * ref
        if self._old:
            # the older rays' information along the newest ray only (their depth, not their lateral)
            A, b = self._with_old_depth(A, b, u_last, ref, prior_w, use_hub)
        if use_hub and (self._hub or np.any(self._A_h)):
            A, b = self._motion_floored(A, b, u_last)
        if use_hub:
            A = A + self._A_h
            b = b + self._b_h
        if self._hub and use_hub:
            # the window's hub depths as one along-ray measurement with a bias floor
            n_h = len(self._hub)
            rho = self._hub_rho_sum / n_h
            var = (rho * self.hub_rel_sigma) ** 2 / n_h + (rho * self.hub_bias_rel_sigma) ** 2
            uu = np.outer(u_last, u_last)
            A = A + uu / var
            b = b + uu @ (self._hub_sum / n_h) / var
        try:
            cov = _inv3(A)
        except np.linalg.LinAlgError:
            return self._est
        p = cov @ b
        if use_hub and self.mode == "hub" and self._seen_hub:
            p, cov = self._monocular(p, cov, u_last)
        along = float(np.sqrt(max(u_last @ cov @ u_last, 0.0)))
        n = len(self._meas)
        mean_dir = self._dir_sum / max(np.linalg.norm(self._dir_sum), 1e-12)
        # spread of the ray directions (from the running mean; 0 for one ray)
        baseline = 2.0 * float(np.arccos(np.clip(u_last @ mean_dir, -1.0, 1.0))) if n > 1 else 0.0
        return PointEstimate(point=p, cov=cov, along_std_mm=along, n=n, baseline_rad=baseline)

    def _monocular(self, p: np.ndarray, cov: np.ndarray, u_last: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``hub`` mode: the depth along the newest ray is the hub's alone (:meth:`hub_only`), the
        position across it the rays'; so no triangulated depth enters."""
        hub_point, hub_std, _ = self.hub_only()
        uu = np.outer(u_last, u_last)
        P = np.eye(3) - uu
        return p + u_last * float((hub_point - p) @ u_last), P @ cov @ P + uu * hub_std ** 2

    @property
    def estimate(self) -> PointEstimate | None:
        return self._est

    # ------------------------------------------------------------------ the two cues apart (checks)
    @property
    def newest_ray(self) -> np.ndarray | None:
        """The direction of the newest ray (what ``along_std_mm`` is measured along)."""
        return self._u_last

    def ray_only(self) -> PointEstimate | None:
        """The TEP from the rays alone (triangulation; the hub depths left out)."""
        if self._u_last is None or not self._meas:
            return None
        return self._solve(self._u_last, use_hub=False)

    def hub_only(self) -> tuple[np.ndarray, float, int] | None:
        """The mean hub point of the window (every hub depth seen, in any mode), its std along the
        newest ray (``hub_rel_sigma`` per frame averaged, with the ``hub_bias_rel_sigma`` floor) and
        the number of hub depths; None without any."""
        n = len(self._seen_hub)
        if n == 0:
            return None
        point, rho = self._seen_sum / n, self._seen_rho / n
        std = rho * float(np.sqrt(self.hub_rel_sigma ** 2 / n + self.hub_bias_rel_sigma ** 2))
        return point, std, n

    def ray_spread_mm(self, point: np.ndarray | None = None) -> tuple[float, int]:
        """RMS distance of the kept rays (lateral and depth window) from ``point`` (default: the
        estimate), and their number: how well the views agree on one point."""
        if point is None:
            point = self._est.point if self._est is not None else None
        entries = list(self._old) + list(self._meas)
        if point is None or not entries:
            return 0.0, 0
        O = np.stack([e[4] for e in entries])
        U = np.stack([e[3] for e in entries])
        W = np.asarray(point, float)[None] - O
        lateral = W - np.sum(W * U, axis=1, keepdims=True) * U
        return float(np.sqrt(np.mean(np.sum(lateral ** 2, axis=1)))), len(entries)
