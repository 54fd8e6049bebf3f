"""The hub's apparent size measured in the image (issue 14; moved here from ``depth.py``, issue 17).

:func:`hub_major_from_image` / :func:`fit_hub`: a model-based fit of the lumen rim and the top
face's outer edge along the TEP ray, blur-aware (the camera's optics and the blur measured at the
lumen rim, :func:`hub_edge_blur_px`). The geometry it projects and the depth from a size live in
:mod:`colibri_dock.perception.geometry`; the ray/hub depth fusion in :mod:`colibri_dock.planning.fusion`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colibri_core.camera import CameraModel
from colibri_dock.perception.geometry import hub_major_px, hub_rim_points

DEFAULT_MAX_BLUR_PX = 7.0   # the hub fit's cap on the blur disc (a larger one biases the size)


def hub_major_from_image(rgb: np.ndarray, camera: CameraModel, tep_px: np.ndarray, axis_cam: np.ndarray,
                         hub_diameter_mm: float, distance_range_mm: tuple[float, float] = (15.0, 120.0),
                         steps: int = 60, *, trocar=None, min_major_px: float = 12.0,
                         max_runner_up: float = 0.8, tep_search_px: float = 2.0, min_lumen_contrast: float = 0.3,
                         min_edge_contrast: float = 0.1, optics=None,
                         max_blur_px: float = DEFAULT_MAX_BLUR_PX) -> tuple[float | None, float]:
    """Measure the hub's apparent size (major axis of the projected top rim, pixels of ``camera``).

    A model-based fit of the whole visible top of the trocar for each candidate distance ``rho``
    of the TEP along its ray (the TEP pixel and the trocar axis are given): the dark lumen's rim
    (with its polarity: dark inside) and the outer edge of the flat, uniform top face (where the
    rim chamfer starts, or the rim below it) are projected exactly (``CameraModel.project``,
    distortion included) and probed one pixel inside and outside along their normals; the score
    ``sqrt(lumen * top)`` needs both at once (see :func:`_hub_scores`), so a lumen-only lock (a
    third of the size) or a collar / texture lock scores low. Coarse log-spaced search over
    ``distance_range_mm`` (``steps``), a sub-pixel refinement of the TEP pixel (within
    ``tep_search_px`` image pixels), then a fine search with a parabolic peak.

    ``trocar``: a :class:`~colibri_core.schemas.TrocarGeometry` for the lumen / collar / chamfer
    (default: the 23G defaults; the hub diameter is always ``hub_diameter_mm``).

    ``optics``: the lens (:class:`~colibri_core.camera.CameraOptics`, the camera file's optional
    fields): after the coarse search the edges are probed half the depth-of-field blur disc at its
    peak inside and outside (at least a pixel), so a defocused hub still shows its full edge steps;
    a blur disc above ``max_blur_px`` is refused ("defocused"): the larger of the optics' disc at
    the fitted depth and the one measured from the image, the rise across the fitted lumen rim
    (:func:`hub_edge_blur_px`; with or without ``optics``). The size alone cannot say: on static
    Cycles renders with the camera file's lens (``benchmarks/dock_hub_blur.py``, true TEP and axis)
    the sizes are within +1.2 % (median) up to a 6 px disc and +6-10 % from 8.6 px on, and a fit
    that large thinks itself nearer, where the optics predict under 7 px; the rim's rise tells the
    two apart (2.6-3.2 px at a 6 px disc, 3.5-4.5 px at 8.6 px with 1.5 px / 3 deg seed errors).
    Synthetic (uniformly blurred) hubs at 1280x720: within 1.5 % up to a 7.3 px disc.

    The image is compared in linear intensity (sRGB decoded, a 3x3 median against fireflies and
    salt noise, a light blur) inside a region of interest around the TEP, so the cost does not
    grow with the frame size beyond the hub's own size.

    Returns ``(major_px, quality)``; ``major_px`` is None when the fit is unusable: degenerate
    ray or TEP outside the image, the top face not visible, the hub smaller than
    ``min_major_px`` image pixels or not inside the image, no dark lumen (its edge step below
    ``min_lumen_contrast`` of the top face's intensity) or no top face edge (below
    ``min_edge_contrast``), or ambiguous (a runner-up peak at a distance more than 20 % away
    scores more than ``max_runner_up`` of the best). ``quality`` in [0, 1] (0 when rejected) is
    the best peak's dominance ``1 - runner_up / best``.
    """
    fit = fit_hub(rgb, camera, tep_px, axis_cam, hub_diameter_mm, distance_range_mm, steps, trocar=trocar,
                   min_major_px=min_major_px, max_runner_up=max_runner_up, tep_search_px=tep_search_px,
                   min_lumen_contrast=min_lumen_contrast, min_edge_contrast=min_edge_contrast, optics=optics,
                   max_blur_px=max_blur_px)
    return fit.major_px, fit.quality


@dataclass
class _HubFit:
    """Diagnostics of :func:`hub_major_from_image` (``major_px`` None: rejected, ``reason`` says why)."""

    major_px: float | None
    quality: float
    reason: str = ""
    distance_mm: float = float("nan")
    score: float = 0.0
    runner_up: float = 0.0
    lumen_contrast: float = 0.0        # lumen edge step / the top face's intensity (linear)
    edge_contrast: float = 0.0         # top face edge term / the top face's intensity
    tep_px: np.ndarray | None = None   # refined TEP pixel (camera pixels)
    blur_px: float = float("nan")      # blur disc at the fit (px of the image): the larger of the one
    #                                    measured across the lumen rim and the optics' at the fitted depth
    axis_cam: np.ndarray | None = None  # the axis the fit used (the given one, or the axis search's)
    searched: bool = False              # ... the axis search's (it fitted the image better than the given one)


@dataclass(frozen=True)
class _HubEdges:
    """The radii / heights (mm, trocar frame, z = 0 at the TEP) of the edges the fit scores."""

    lumen_r: float
    top_r: float      # outer radius of the flat top face (where the rim chamfer starts)
    hub_r: float
    rim_z: float      # top of the hub wall (below the chamfer)
    wall_z: float     # bottom of the hub wall (collar top)
    collar_r: float


def _hub_edges(hub_diameter_mm: float, trocar) -> _HubEdges:
    from blender_assets.trocar_profile import trocar_profiles
    from colibri_core.schemas import TrocarGeometry

    g = (trocar if trocar is not None else TrocarGeometry()).model_copy(
        update={"hub_diameter_mm": float(hub_diameter_mm)})
    pts = np.array([p for line in trocar_profiles(g)["hub"] for p in line], float)
    hub_r = 0.5 * float(hub_diameter_mm)
    top = pts[np.abs(pts[:, 1]) < 1e-9, 0]
    wall = pts[np.abs(pts[:, 0] - hub_r) < 1e-9, 1]
    return _HubEdges(lumen_r=0.5 * g.lumen_diameter_mm, top_r=float(top.max()), hub_r=hub_r,
                     rim_z=float(wall.max()), wall_z=float(wall.min()), collar_r=0.5 * g.collar_diameter_mm)


def _srgb_to_linear_lut() -> np.ndarray:
    c = np.arange(256) / 255.0
    return (255.0 * np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)).astype(np.float32)


_SRGB_TO_LINEAR = _srgb_to_linear_lut()


class _EdgeImage:
    """Smoothed linear intensity of a region of interest, sampled bilinearly at image points."""

    def __init__(self, rgb: np.ndarray, centre: np.ndarray, half: int, sigma: float = 0.8) -> None:
        import cv2

        H, W = rgb.shape[:2]
        u0, v0 = int(round(centre[0])), int(round(centre[1]))
        self.x0, self.y0 = max(0, u0 - half), max(0, v0 - half)
        x1, y1 = min(W, u0 + half + 1), min(H, v0 + half + 1)
        roi = np.ascontiguousarray(rgb[self.y0:y1, self.x0:x1])
        gray = cv2.cvtColor(roi, cv2.COLOR_RGB2GRAY)
        gray = cv2.medianBlur(gray, 3)  # renders' fireflies, sensor salt noise
        gray = _SRGB_TO_LINEAR[gray]    # edges where the coverage is half (sRGB would shrink dark discs)
        self.sigma = float(sigma)
        self.gray = cv2.GaussianBlur(gray, (0, 0), sigma)

    def sample(self, uv: np.ndarray) -> np.ndarray:
        """Intensity at points ``uv`` (..., 2); NaN outside the region."""
        import cv2

        shape = uv.shape[:-1]
        n = int(np.prod(shape))
        cols = 1024  # remap wants fewer than 32767 columns
        m = np.full((2, -(-n // cols) * cols), -1e6, np.float32)
        m[0, :n] = uv[..., 0].ravel() - self.x0
        m[1, :n] = uv[..., 1].ravel() - self.y0
        m = m.reshape(2, -1, cols)
        out = cv2.remap(self.gray, m[0], m[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
        return out.ravel()[:n].reshape(shape)


def _hub_scores(img: _EdgeImage, cam: CameraModel, rays: np.ndarray, rhos: np.ndarray, axis: np.ndarray,
                edges: _HubEdges, radial: np.ndarray, delta_px: float | np.ndarray = 1.0):
    """``(score, lumen, top, mu)`` (each (N,)) of the hub model with its TEP at ``rays[i] * rhos[i]``.

    ``radial``: (n, 3) unit vectors around the axis (``hub_rim_points`` of a unit circle), or (N, n, 3)
    with ``axis`` (N, 3): one axis per candidate. Each model edge is probed ``delta_px`` (a number, or
    one per candidate) inside and outside along its projected normal:

    * lumen rim: outside minus inside (the lumen is dark), signed;
    * top face: its intensity ``mu`` is the median on a ring between the lumen and the rim; at its
      outer edge (the chamfer start, or the rim below it, whichever fits at that point) the
      outside must differ from ``mu`` and the inside must not: ``|I_out - mu| - |I_in - mu|``
      (any lighting polarity; metal speckle outside helps, a grey level inside hurts).
    The score is ``sqrt(lumen * top)``: both must fit at once."""
    N, n = len(rhos), radial.shape[-2]
    tep = rays * rhos[:, None]                                         # (N, 3)
    e = radial if radial.ndim == 3 else radial[None]                   # (N or 1, n, 3)
    rim = edges.rim_z * (axis[:, None] if np.ndim(axis) == 2 else axis)   # the wall's top along the axis
    ring = 0.5 * (edges.lumen_r + edges.top_r)
    e = np.broadcast_to(e, (N, n, 3))
    p = np.concatenate([tep[:, None] + edges.lumen_r * e,               # dark lumen rim
                        tep[:, None] + edges.top_r * e,                 # top face's outer edge
                        tep[:, None] + edges.hub_r * e + rim,           # the rim below the chamfer
                        tep[:, None] + ring * e], axis=1)               # inside the top face
    q = p[:, :3 * n] + 0.02 * np.concatenate([e, e, e], axis=1)
    uv = cam.project(np.concatenate([p.reshape(-1, 3), q.reshape(-1, 3)]))
    uv_p, uv_q = uv[:N * 4 * n].reshape(N, 4 * n, 2), uv[N * 4 * n:].reshape(N, 3 * n, 2)
    nrm = uv_q - uv_p[:, :3 * n]
    delta = np.broadcast_to(np.asarray(delta_px, float), (N,))[:, None, None]
    nrm *= delta / (np.linalg.norm(nrm, axis=-1, keepdims=True) + 1e-12)
    c = uv_p[:, :3 * n]
    vals = img.sample(np.stack([c - nrm, c + nrm, ], axis=0))       # (2, N, 3n): inside, outside
    mu = np.nanmedian(img.sample(uv_p[:, 3 * n:]), axis=1)[:, None]   # (N, 1)
    lumen = np.nanmean(vals[1, :, :n] - vals[0, :, :n], axis=1)
    # the top face ends at the chamfer or, where the chamfer looks like the face, at the rim below it
    dev = np.abs(vals[1, :, n:] - mu) - np.abs(vals[0, :, n:] - mu)
    t = np.fmax(dev[:, :n], dev[:, n:])
    top = np.nanmean(t, axis=1)
    lumen, top = np.nan_to_num(lumen), np.nan_to_num(top)
    score = np.sqrt(np.maximum(lumen, 0.0) * np.maximum(top, 0.0))
    return score, lumen, top, np.nan_to_num(mu[:, 0])


def _sharp_distances(rhos: np.ndarray, ray: np.ndarray, cam: CameraModel, optics, max_blur_px: float,
                     rho_seed: float) -> np.ndarray:
    """The candidate distances the axis search scores: where the optics image the TEP with at most
    ``max_blur_px`` of blur (a blurred hub does not pin its axis down), without optics within a factor
    1.4 of the seed axis's best distance."""
    if optics is not None:
        keep = np.asarray(optics.blur_px(cam, ray[2] * rhos)) <= max_blur_px
    else:
        keep = np.abs(np.log(rhos / rho_seed)) <= np.log(1.4)
    return rhos[keep]


def _search_axis(img: _EdgeImage, cam: CameraModel, ray: np.ndarray, axis: np.ndarray, edges: _HubEdges,
                 rhos: np.ndarray, max_deg: float, step_deg: float) -> tuple[float, np.ndarray] | None:
    """``(score, axis)``: the best hub score over the axes of a cone of ``max_deg`` around ``axis``
    (rings ``step_deg`` apart, then a cone of one step around the best at half the step) and the
    distances ``rhos``; None when there are none or no axis shows the top face."""
    from colibri_core.rotations import rotation_from_axis
    from colibri_dock.perception.trocar_fit import cone_rotations

    if len(rhos) == 0:
        return None
    best: tuple[float, np.ndarray] | None = None
    centre, half, step = axis, max_deg, step_deg
    for _ in range(2):
        axes = (rotation_from_axis(centre)[None] @ cone_rotations(half, step))[:, :, 2]
        axes = axes[axes @ -ray > 0.05]                                  # the top face towards the camera
        if len(axes) == 0:
            return best
        dirs = np.stack([hub_rim_points(np.zeros(3), a, 2.0, n=24) for a in axes])   # (K, 24, 3)
        k, j = np.meshgrid(np.arange(len(axes)), np.arange(len(rhos)), indexing="ij")
        k, j = k.ravel(), j.ravel()
        sc = _hub_scores(img, cam, np.repeat(ray[None], len(k), 0), rhos[j], axes[k], edges, dirs[k])[0]
        i = int(np.argmax(sc))
        if best is None or sc[i] > best[0]:
            best = (float(sc[i]), axes[k[i]])
        centre, half, step = best[1], step, 0.5 * step
    return best


# the lumen rim's 20-80 % rise (px) is sqrt(w0^2 + (k b)^2) for a blur disc of diameter b; w0^2 =
# (1.683 sigma)^2 (the edge image's Gaussian) + 0.85^2 (the pixel footprint); k measured on Cycles
# renders with the camera file's depth of field, 0 to 15 px (benchmarks/dock_hub_blur.py; a straight
# edge would give 0.49, the lumen's curvature and the +-8 px profile less)
_EDGE_RISE_PER_BLUR = 0.42
_EDGE_RISE_PIXEL = 0.85


def _lumen_edge_width(img: _EdgeImage, cam: CameraModel, tep: np.ndarray, axis: np.ndarray, edges: _HubEdges,
                      n: int = 64, reach_px: float = 8.0) -> float:
    """Median 20-80 % rise (px) of the intensity across the lumen rim of the hub model at ``tep``
    (camera frame), each profile normalised by its own dark / bright ends; NaN with fewer than
    ``n // 4`` profiles that show the step."""
    e = hub_rim_points(np.zeros(3), axis, 2.0, n=n)
    p = tep + edges.lumen_r * e
    uv = cam.project(p)
    nrm = cam.project(p + 0.02 * e) - uv
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
    s = np.linspace(-reach_px, reach_px, int(4 * reach_px) + 1)
    prof = img.sample(uv[:, None] + s[None, :, None] * nrm[:, None])      # (n, m): inside -> outside
    k = max(2, len(s) // 6)
    lo, hi = np.median(prof[:, :k], axis=1), np.median(prof[:, -k:], axis=1)
    ok = np.all(np.isfinite(prof), axis=1) & (hi - lo >= 4.0)
    if ok.sum() < n // 4:
        return float("nan")
    f = np.maximum.accumulate((prof[ok] - lo[ok, None]) / (hi - lo)[ok, None], axis=1)
    rise = [np.interp(0.8, fi, s) - np.interp(0.2, fi, s) for fi in f]
    return float(np.median(rise))


def _image_and_camera(rgb, camera: CameraModel) -> tuple[np.ndarray, CameraModel]:
    """``rgb`` as 8-bit RGB and ``camera`` at its size (pixel-centre rescale when it differs)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    if rgb.ndim == 2:
        rgb = np.repeat(rgb[..., None], 3, axis=2)
    H, W = rgb.shape[:2]
    return rgb, camera if (camera.width, camera.height) == (W, H) else camera.scaled(W, H)


def _defocus_px(blur_edge_px: float, optics, cam: CameraModel, z_mm: float) -> float:
    """The blur disc the cap is checked on: the larger of the one measured at the lumen rim and the
    optics' at depth ``z_mm`` (NaN-safe; no optics: the measured one)."""
    blur_optics = 0.0 if optics is None else float(optics.blur_px(cam, z_mm))
    return float(np.nanmax([blur_edge_px, blur_optics]))


def _blur_from_edge_width(width_px: float, sigma: float) -> float:
    """The blur disc diameter (px) that widens the lumen rim's rise to ``width_px`` (0 if sharper)."""
    w0_sq = (1.683 * sigma) ** 2 + _EDGE_RISE_PIXEL ** 2
    return float(np.sqrt(max(width_px ** 2 - w0_sq, 0.0)) / _EDGE_RISE_PER_BLUR)


def hub_edge_blur_px(rgb, camera: CameraModel, tep_cam, axis_cam, hub_diameter_mm: float, trocar=None,
                     optics=None) -> float:
    """The blur disc (px of ``rgb``) measured from the image: the rise across the lumen rim of the hub
    at ``tep_cam`` / ``axis_cam`` (camera frame, mm); NaN where the rim shows no step (with
    ``optics``: the larger of that and the optics' disc at the hub's depth). What the size cannot
    tell: a defocused hub looks bigger (+6-10 % on renders past an 8 px disc), so the depth its size
    implies is nearer, where the optics predict a sharp image."""
    rgb, cam = _image_and_camera(rgb, camera)
    tep = np.asarray(tep_cam, float)
    axis = np.asarray(axis_cam, float) / np.linalg.norm(axis_cam)
    edges = _hub_edges(hub_diameter_mm, trocar)
    half = int(np.ceil(cam.fx * edges.lumen_r / max(tep[2], 1.0) + 12))
    img = _EdgeImage(rgb, cam.project(tep[None])[0], half)
    blur_edge = _blur_from_edge_width(_lumen_edge_width(img, cam, tep, axis, edges), img.sigma)
    return blur_edge if optics is None else _defocus_px(blur_edge, optics, cam, tep[2])


def fit_hub(rgb, camera: CameraModel, tep_px, axis_cam, hub_diameter_mm: float,
             distance_range_mm=(15.0, 120.0), steps: int = 60, trocar=None, min_major_px: float = 12.0,
             max_runner_up: float = 0.8, tep_search_px: float = 2.0, min_lumen_contrast: float = 0.3,
             min_edge_contrast: float = 0.1, optics=None, max_blur_px: float = DEFAULT_MAX_BLUR_PX,
             axis_search_deg: float = 0.0, axis_search_step_deg: float = 8.0,
             axis_search_blur_px: float = 4.5) -> _HubFit:
    """The fit behind :func:`hub_major_from_image`, with its diagnostics (``reason``: why it was
    refused, e.g. ``defocused ...``).

    ``axis_search_deg`` > 0: the given axis is only a seed: the coarse search also scores every axis
    in a cone of that half-angle around it (:func:`_search_axis`, at the distances the optics image
    with at most ``axis_search_blur_px`` of blur) and goes on with the one whose hub fits the image
    best (``_HubFit.axis_cam``). The size and the distance depend on the axis: on the loop's renders
    the axis network was 10-29 deg off beside the trocar, its hub 1.5-15 mm too deep or refused as
    defocused, while the true axis found the distance (BENCHMARKS.md, "The hub fit searches the axis")."""
    rgb, cam = _image_and_camera(rgb, camera)
    axis = np.asarray(axis_cam, float)
    axis = axis / np.linalg.norm(axis)
    ray = camera.unproject(np.asarray(tep_px, float).reshape(1, 2))[0]
    if not np.all(np.isfinite(ray)) or ray[2] <= 0 or not np.all(np.isfinite(axis)):
        return _HubFit(None, 0.0, "degenerate TEP ray or axis")
    if float(-ray @ axis) <= 0.05:
        return _HubFit(None, 0.0, "the hub's top face is not visible (axis points away from the camera)")
    edges = _hub_edges(hub_diameter_mm, trocar)
    tep_img = cam.project(ray[None])[0]
    if not cam.in_image(tep_img[None])[0]:
        return _HubFit(None, 0.0, "the TEP is outside the image")
    f = 0.5 * (cam.fx + cam.fy)
    lo, hi = float(distance_range_mm[0]), float(distance_range_mm[1])
    half = int(np.ceil(1.3 * f * edges.collar_r / lo + tep_search_px + 6))
    img = _EdgeImage(rgb, tep_img, half)
    coarse_dirs = hub_rim_points(np.zeros(3), axis, 2.0, n=48)
    fine_dirs = hub_rim_points(np.zeros(3), axis, 2.0, n=96)

    def along(r: np.ndarray, rhos: np.ndarray, dirs: np.ndarray, probe_px: float = 1.0):
        """Scores along the ray ``r``; the edges probed ``probe_px`` inside and outside."""
        return _hub_scores(img, cam, np.repeat(r[None], len(rhos), 0), rhos, axis, edges, dirs, probe_px)

    # coarse: log-spaced distances with the given TEP ray
    log_r = np.linspace(np.log(lo), np.log(hi), max(int(steps), 8))
    s = along(ray, np.exp(log_r), coarse_dirs)[0]
    ib = int(np.argmax(s))
    searched = False
    if axis_search_deg > 0:
        near = _sharp_distances(np.exp(log_r), ray, cam, optics, axis_search_blur_px, float(np.exp(log_r[ib])))
        found = _search_axis(img, cam, ray, axis, edges, near, axis_search_deg, axis_search_step_deg)
        if found is not None and found[0] > s[ib]:
            axis, searched = found[1], True
            coarse_dirs = hub_rim_points(np.zeros(3), axis, 2.0, n=48)
            fine_dirs = hub_rim_points(np.zeros(3), axis, 2.0, n=96)
            s = along(ray, np.exp(log_r), coarse_dirs)[0]
            ib = int(np.argmax(s))
    rho = float(np.exp(log_r[ib]))
    # runner-up: the best other local maximum at a distance more than 20 % away
    peaks = [i for i in range(len(s)) if (i == 0 or s[i] >= s[i - 1]) and (i == len(s) - 1 or s[i] >= s[i + 1])]
    far = [s[i] for i in peaks if abs(log_r[i] - log_r[ib]) > np.log(1.2)]
    runner_up = float(max(far)) if far else 0.0
    blur_px = 0.0 if optics is None else float(optics.blur_px(cam, ray[2] * rho))
    probe_px = 1.0   # how far the edges are probed (px): half the blur disc at the coarse peak
    if blur_px > max_blur_px:
        return _HubFit(None, 0.0, f"defocused (blur disc {blur_px:.1f} px > {max_blur_px:g} at {rho:.1f} mm)",
                       rho, float(s[ib]), runner_up, axis_cam=axis, searched=searched)
    if blur_px > 2.0:
        # from here on, probe half the blur disc at the coarse peak's depth (one probe distance for
        # every candidate keeps their scores comparable; the runner-up scaled alike)
        probe_px = 0.5 * blur_px
        s_best = along(ray, np.array([rho]), coarse_dirs, probe_px)[0][0]
        runner_up *= s_best / max(float(s[ib]), 1e-12)
    # the TEP pixel at that distance (the networks' TEP is good to a pixel or two)
    if tep_search_px > 0:
        g = np.linspace(-tep_search_px, tep_search_px, 5)
        du, dv = np.meshgrid(g, g)
        rays = cam.unproject(tep_img[None] + np.stack([du.ravel(), dv.ravel()], 1))
        sc = _hub_scores(img, cam, rays, np.full(len(rays), rho), axis, edges, coarse_dirs, probe_px)[0]
        ray = rays[int(np.argmax(sc))]
    # fine: around the coarse peak, parabolic interpolation of the best sample
    step = log_r[1] - log_r[0]
    fine = np.linspace(np.log(rho) - 1.5 * step, np.log(rho) + 1.5 * step, 21)
    sf, lf, tf, mf = along(ray, np.exp(fine), fine_dirs, probe_px)
    j = int(np.argmax(sf))
    x = fine[j]
    if 0 < j < len(fine) - 1:
        den = sf[j - 1] - 2 * sf[j] + sf[j + 1]
        if den < 0:
            x += 0.5 * (sf[j - 1] - sf[j + 1]) / den * (fine[1] - fine[0])
    rho = float(np.exp(x))
    best, lumen, top, mu = float(sf[j]), float(lf[j]), float(tf[j]), max(float(mf[j]), 1.0)
    major_img = hub_major_px(cam, ray * rho, axis, hub_diameter_mm)
    fit = _HubFit(major_img * camera.width / cam.width, 0.0, "", rho, best, runner_up, lumen / mu, top / mu,
                  camera.project((ray * rho)[None])[0], axis_cam=axis, searched=searched)
    uv = cam.project(hub_rim_points(ray * rho, axis, 2.0 * edges.collar_r, n=24))
    blur_edge = _blur_from_edge_width(_lumen_edge_width(img, cam, ray * rho, axis, edges), img.sigma)
    blur_fit = 0.0 if optics is None else float(optics.blur_px(cam, ray[2] * rho))
    fit.blur_px = _defocus_px(blur_edge, optics, cam, ray[2] * rho)
    if not cam.in_image(uv, 1.0).all():
        fit.major_px, fit.reason = None, "the hub is not inside the image"
    elif major_img < min_major_px:
        fit.major_px, fit.reason = None, f"the hub is too small ({major_img:.1f} px < {min_major_px:g})"
    elif fit.blur_px > max_blur_px:
        # the size of a defocused hub is biased (bigger), and so is the depth the optics' blur is
        # computed at: the rim's own blur decides
        fit.major_px, fit.reason = None, (f"defocused (blur disc {fit.blur_px:.1f} px > {max_blur_px:g}: "
                                          f"{blur_edge:.1f} px at the lumen rim, {blur_fit:.1f} px at {rho:.1f} mm)")
    elif lumen < min_lumen_contrast * mu:
        fit.major_px, fit.reason = None, f"no dark lumen (edge contrast {lumen / mu:.2f} of the top face)"
    elif top < min_edge_contrast * mu:
        fit.major_px, fit.reason = None, f"no top face edge (contrast {top / mu:.2f})"
    elif runner_up > max_runner_up * best:
        fit.major_px, fit.reason = None, f"ambiguous (runner-up {runner_up / best:.2f} of the best)"
    if fit.major_px is not None:
        fit.quality = float(np.clip(1.0 - runner_up / best, 0.0, 1.0))
    return fit


_fit_hub = fit_hub   # the name the benchmarks use
