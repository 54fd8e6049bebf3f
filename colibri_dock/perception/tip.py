"""Measure the instrument tip's pixel in the eye-in-hand image.

The camera and the instrument are rigid, so the tip's true pixel is constant in the image; the
calibrated hand-eye ``T_tool_cam`` only predicts it (a hand-eye error of 0.05 mm + 0.1 deg moves
it by several pixels at 1280x720). :class:`TipDetector` measures it: the instrument's silhouette
(the 23G shaft, the taper and the fine tip with its hemispherical end, from
``blender_assets/instrument_dims.py``) is projected with the calibrated ``T_tool_cam`` and then
aligned to the image's edges by a 2D image shift (plus a small rotation about the tip):

1. coarse: an orientation-binned edge template (polarity free, ``|grad I . n|``) correlated with
   ``cv2.matchTemplate`` over the whole search window (every integer shift);
2. fine: point-sampled edge score on a 0.25 px grid around the best shift, a rotation sweep
   about the tip, a quadratic peak fit (sub-pixel);
3. check: each part of the silhouette (both shaft sides, the taper, the fine tip, its end) must
   show edge evidence well above the local gradient noise, the peak must not lie on the window's
   border and must stand out of the score map; otherwise ``detect`` returns None.

The measured tip pixel is the predicted one moved by the fitted image motion, so the small
offsets between the silhouette's visible end and the tool origin (the apex is the hemisphere's
pole, seen obliquely) cancel instead of biasing the result. numpy + cv2 only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from blender_assets.instrument_dims import (
    SHAFT_DIAMETER_MM,
    TAPER_LENGTH_MM,
    TIP_DIAMETER_MM,
    TIP_LENGTH_MM,
)
from colibri_core.camera import CameraModel, rescale_px
from colibri_core.transforms import apply_T, invert_T
from colibri_dock.perception.geometry import calibrated_tip_px

# silhouette part labels
_SIDE, _TAPER, _FINE, _CAP, _ANTI, _ANTI_TIP = 0, 1, 2, 3, 4, 5


def expected_tip(camera: CameraModel, T_tool_cam: np.ndarray, back_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """The tip pixel predicted by ``T_tool_cam`` (tool origin, distorted projection) and the unit
    image direction from the tip back along the shaft (towards the tool point ``back_mm`` along -Z)."""
    tip = calibrated_tip_px(camera, T_tool_cam)
    back = camera.project(apply_T(invert_T(np.asarray(T_tool_cam, float)), np.array([[0.0, 0.0, -float(back_mm)]])))[0]
    d = back - tip
    n = float(np.linalg.norm(d))
    if n < 1e-9:
        raise ValueError("expected_tip: the shaft points straight at the camera (no image direction)")
    return tip, d / n


@dataclass
class TipObservation:
    """A measured tip: ``tip_px`` (u, v) in the pixel frame of the image given to ``detect``
    (OpenCV pixel-centre convention, distorted image), ``score`` (>= 1; the weakest silhouette
    part's edge evidence over the detection threshold), ``shaft_dir_px`` (unit image direction
    from the tip back along the shaft, as fitted)."""

    tip_px: np.ndarray
    score: float
    shaft_dir_px: np.ndarray


@dataclass
class _Silhouette:
    pts: np.ndarray      # (N, 2) contour points, px
    normals: np.ndarray  # (N, 2) unit image normals
    part: np.ndarray     # (N,) part label
    weight: np.ndarray   # (N,) arc length per point, px
    chunk: np.ndarray    # (N,) id of the short outline piece the point belongs to (0 .. n_chunks-1)


def _profile(z: np.ndarray) -> np.ndarray:
    """Instrument radius (mm) at tool-frame z (<= 0): hemispherical end, fine tip, taper, shaft."""
    rs, rt = SHAFT_DIAMETER_MM / 2, TIP_DIAMETER_MM / 2
    z_taper, z_shaft = -TIP_LENGTH_MM, -TIP_LENGTH_MM - TAPER_LENGTH_MM
    w = np.clip((z_taper - z) / (z_taper - z_shaft), 0.0, 1.0)
    r = rt + w * (rs - rt)
    cap = z > -rt
    r[cap] = np.sqrt(np.maximum(rt ** 2 - (z[cap] + rt) ** 2, 0.0))
    return r


def _outline_px(camera: CameraModel, P3: np.ndarray, supersample: int) -> np.ndarray:
    """The outer boundary (pixels) of the union of the projected cross-section circles ``P3``
    (stations x ring points x 3), rasterised at ``supersample``x and traced."""
    uv = camera.project(P3.reshape(-1, 3)).reshape(P3.shape[0], P3.shape[1], 2)
    S = int(supersample)
    lo = np.floor(uv.reshape(-1, 2).min(axis=0)) - 3
    hi = np.ceil(uv.reshape(-1, 2).max(axis=0)) + 3
    size = ((hi - lo) * S).astype(int) + 1
    mask = np.zeros((size[1], size[0]), np.uint8)
    frac = 4  # cv2 fixed-point bits
    polys = np.rint(rescale_px(uv - lo, S) * (1 << frac)).astype(np.int32)
    cv2.fillPoly(mask, list(polys), 255, lineType=cv2.LINE_8, shift=frac)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise ValueError("project_silhouette: the instrument does not project to an outline")
    c = max(contours, key=len).reshape(-1, 2).astype(float)
    return rescale_px(c, S, inverse=True) + lo  # back to pixels (pixel-centre convention)


def _resample_closed(c: np.ndarray, spacing_px: float) -> tuple[np.ndarray, np.ndarray, float]:
    """``(points every ~spacing_px, smoothed unit normals, the spacing used)`` of a closed outline."""
    seg = np.linalg.norm(np.diff(np.vstack([c, c[:1]]), axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    n_out = max(int(arc[-1] / spacing_px), 16)
    sa = np.linspace(0.0, arc[-1], n_out, endpoint=False)
    closed = np.vstack([c, c[:1]])
    pts = np.stack([np.interp(sa, arc, closed[:, 0]), np.interp(sa, arc, closed[:, 1])], axis=1)
    k = 3
    tang = np.roll(pts, -k, axis=0) - np.roll(pts, k, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    return pts, np.stack([-tang[:, 1], tang[:, 0]], axis=1), arc[-1] / n_out


def _chunk_ids(gap: np.ndarray, part: np.ndarray, w: np.ndarray, chunk_px: float) -> np.ndarray:
    """Pieces of ~``chunk_px`` along the outline, new at each gap and part change."""
    chunk = np.zeros(len(part), int)
    cid, run = -1, 0.0
    for i in range(len(part)):
        if gap[i] or (i > 0 and part[i] != part[i - 1]) or run >= chunk_px:
            cid, run = cid + 1, 0.0
        chunk[i] = cid
        run += w[i]
    return chunk


def _anti_lines(camera: CameraModel, t: np.ndarray, axis: np.ndarray, px_per_mm: float, spacing_px: float,
                chunk_px: float, cid: int) -> tuple[list, list, list, list, list]:
    """"Anti" lines: where the outline would be if the fit slid along the shaft (the shaft's sides
    continued past the shoulder towards the tip; the fine tip's sides continued past its end).
    They lie on background at the true pose and are scored negatively. Lists of (points, normals,
    weights, parts, chunk ids), the ids from ``cid`` on."""
    rs, rt = SHAFT_DIAMETER_MM / 2, TIP_DIAMETER_MM / 2
    anti_pts, anti_nrm, anti_w, anti_part, anti_chunk = [], [], [], [], []
    for z0, z1, rad, lab in ((-TIP_LENGTH_MM + 0.3, -0.3, rs, _ANTI), (0.35, 0.9, rt, _ANTI_TIP)):
        za = np.linspace(z0, z1, max(int((z1 - z0) * px_per_mm / spacing_px), 4))
        Ca = t[None, :] + za[:, None] * axis[None, :]
        ma = np.cross(axis[None, :], Ca)
        ma /= np.linalg.norm(ma, axis=1, keepdims=True)
        for sgn in (1.0, -1.0):
            uva = camera.project(Ca + sgn * rad * ma)
            tg = np.gradient(uva, axis=0)
            sl = np.linalg.norm(tg, axis=1)
            anti_pts.append(uva)
            anti_nrm.append(np.stack([-tg[:, 1], tg[:, 0]], axis=1) / np.maximum(sl, 1e-9)[:, None])
            anti_w.append(sl)
            anti_part.append(np.full(len(uva), lab))
            run = np.concatenate([[0.0], np.cumsum(sl)[:-1]])
            ids = (run // chunk_px).astype(int)
            anti_chunk.append(cid + ids)
            cid += int(ids.max()) + 1
    return anti_pts, anti_nrm, anti_w, anti_part, anti_chunk


def project_silhouette(camera: CameraModel, T_tool_cam: np.ndarray, shaft_mm: float = 2.5,
                       spacing_px: float = 0.7, supersample: int = 8, chunk_px: float = 5.0) -> _Silhouette:
    """The instrument's outline as seen through ``T_tool_cam``: the boundary of the union of the
    projected cross-section circles (so the hemispherical end, the shaft's end rim where the taper
    faces away from the camera, and perspective come out right), rasterised at ``supersample``x
    and traced; from the apex back to ``shaft_mm`` of 23G shaft behind the taper (the artificial
    cut at that end is dropped). Points every ~``spacing_px``, unit normals, part labels."""
    T_cam_tool = invert_T(np.asarray(T_tool_cam, float))
    R, t = T_cam_tool[:3, :3], T_cam_tool[:3, 3]
    axis = R[:, 2]
    e1, e2 = R[:, 0], R[:, 1]
    rs, rt = SHAFT_DIAMETER_MM / 2, TIP_DIAMETER_MM / 2
    z_end = -(TIP_LENGTH_MM + TAPER_LENGTH_MM + shaft_mm)
    px_per_mm = camera.fx / max(float(t[2]), 1e-3)
    n_st = int(np.clip(abs(z_end) * px_per_mm / 0.25, 60, 6000))
    z = np.concatenate([np.linspace(0.0, -rt, 12, endpoint=False), np.linspace(-rt, z_end, n_st)])
    r = _profile(z)
    phi = np.linspace(0.0, 2 * np.pi, 36, endpoint=False)
    ring = np.cos(phi)[:, None] * e1[None, :] + np.sin(phi)[:, None] * e2[None, :]
    P3 = t[None, None, :] + z[:, None, None] * axis[None, None, :] + r[:, None, None] * ring[None, :, :]
    pts, nrm, step_px = _resample_closed(_outline_px(camera, P3, supersample), spacing_px)
    # the tool-frame station of each outline point: nearest projected axis point
    axis_uv = camera.project(t[None, :] + z[:, None] * axis[None, :])
    d2 = ((pts[:, None, :] - axis_uv[None, :, :]) ** 2).sum(-1)
    zp = z[np.argmin(d2, axis=1)]
    part = np.where(zp > -rt, _CAP, np.where(zp > -TIP_LENGTH_MM, _FINE,
                                             np.where(zp > -TIP_LENGTH_MM - TAPER_LENGTH_MM - 2 * rs, _TAPER, _SIDE)))
    keep = zp > z_end + 2 * rs  # drop the artificial cut at the far end of the modelled shaft
    w = np.full(len(pts), step_px)
    # start at a dropped point so that no piece wraps around the far cut
    start = int(np.argmin(keep)) if not keep.all() else 0
    order = np.roll(np.arange(len(pts)), -start)
    order = order[keep[order]]
    pts, nrm, part, w = pts[order], nrm[order], part[order], w[order]
    chunk = _chunk_ids(np.concatenate([[True], np.diff(order) != 1]), part, w, chunk_px)
    a_pts, a_nrm, a_w, a_part, a_chunk = _anti_lines(camera, t, axis, px_per_mm, spacing_px, chunk_px,
                                                     int(chunk.max()) + 1)
    return _Silhouette(np.concatenate([pts] + a_pts), np.concatenate([nrm] + a_nrm),
                       np.concatenate([part] + a_part), np.concatenate([w] + a_w),
                       np.concatenate([chunk] + a_chunk))


def _gray(rgb: np.ndarray) -> np.ndarray:
    a = np.asarray(rgb)
    if a.ndim == 2:
        g = a
    elif a.ndim == 3 and a.shape[2] in (3, 4):
        g = cv2.cvtColor(np.ascontiguousarray(a[:, :, :3]), cv2.COLOR_RGB2GRAY)
    else:
        raise ValueError(f"TipDetector.detect: expected an HxWx3 RGB (or HxW gray) image, got shape {a.shape}")
    g = g.astype(np.float32)
    if a.dtype == np.uint8:
        g /= 255.0
    return g


def _gradients(gray: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    g = cv2.GaussianBlur(gray, (0, 0), sigma) if sigma > 0 else gray
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    return gx, gy


NOISE_FLOOR = 0.004  # gradient noise floor (intensity in [0, 1] per px): no image is cleaner than 8-bit + blur


def _noise_level(gx: np.ndarray, gy: np.ndarray) -> float:
    """Robust gradient-noise level of a region: median gradient magnitude, floored."""
    return float(max(np.median(np.hypot(gx, gy)), NOISE_FLOOR))


def _rotate(pts: np.ndarray, centre: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    q = pts - centre
    return centre + np.stack([c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1]], axis=1)


def _rotate_vec(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def _sample_signed(gx: np.ndarray, gy: np.ndarray, ox: float, oy: float, P: np.ndarray, N: np.ndarray) -> np.ndarray:
    """Signed edge response ``grad . n`` at points ``P`` (shape (..., 2), normals ``N`` broadcast
    to it), bilinear, 0 outside the gradient crop whose top-left pixel is (ox, oy)."""
    shp = P.shape[:-1]
    n = int(np.prod(shp))
    cols = 512
    rows = -(-n // cols)
    mx = np.full(rows * cols, -10.0, np.float32)
    my = np.full(rows * cols, -10.0, np.float32)
    mx[:n] = (P[..., 0] - ox).reshape(-1)
    my[:n] = (P[..., 1] - oy).reshape(-1)
    mx, my = mx.reshape(rows, cols), my.reshape(rows, cols)
    kw = {"borderMode": cv2.BORDER_CONSTANT, "borderValue": 0}
    sx = cv2.remap(gx, mx, my, cv2.INTER_LINEAR, **kw).reshape(-1)[:n].reshape(shp)
    sy = cv2.remap(gy, mx, my, cv2.INTER_LINEAR, **kw).reshape(-1)[:n].reshape(shp)
    Nb = np.broadcast_to(N, P.shape)
    return sx * Nb[..., 0] + sy * Nb[..., 1]


class TipDetector:
    """Measures the instrument tip pixel near the one predicted by the calibrated hand-eye.

    ``camera``: the calibrated camera (any resolution; an image of another size is handled by
    rescaling it with :meth:`CameraModel.scaled`). ``T_tool_cam``: the calibrated hand-eye (the
    prior). ``search_radius_px``: how far (px, in the image given to ``detect``) the tip may lie
    from the prediction; default ``search_radius_mm`` times the pixels per mm at the tip's depth
    (1 mm ~ 48 px at 1280x720). ``max_rotation_rad``: the shaft's image direction may differ from
    the predicted one by this much. ``shaft_mm``: 23G shaft behind the taper used in the fit.
    ``chunk_mm``: outline pieces over which the edge polarity must be constant (the score sums
    each piece's signed edge response before taking its magnitude, so render/sensor noise and
    texture average out while a real edge adds up). ``min_evidence``: every silhouette part's
    coherent edge response over the image's gradient noise must reach this, else None.
    ``coarse_px_per_mm``: the coarse search runs on the image downscaled to about this.
    ``anti_weight``: weight of the negative "anti" lines (the shaft's sides continued towards the
    tip, the fine tip's continued past its end), which stop the fit sliding along the shaft.
    ``kappa``: saturation of each outline piece's edge strength, in units of the gradient noise.
    """

    def __init__(self, camera: CameraModel, T_tool_cam: np.ndarray, search_radius_px: float | None = None,
                 search_radius_mm: float = 1.0, max_rotation_rad: float = float(np.deg2rad(3.0)),
                 shaft_mm: float = 2.5, chunk_mm: float = 0.15, min_evidence: float = 1.5,
                 coarse_px_per_mm: float = 26.0, anti_weight: float = 1.0, kappa: float = 1.5,
                 max_second_ratio: float = 0.98, tip_refine_px: float = 1.5) -> None:
        self.camera = camera
        self.T_tool_cam = np.asarray(T_tool_cam, float)
        if self.T_tool_cam.shape != (4, 4):
            raise ValueError(f"TipDetector: T_tool_cam must be 4x4, got {self.T_tool_cam.shape}")
        if search_radius_px is not None and search_radius_px <= 0:
            raise ValueError(f"TipDetector: search_radius_px must be > 0, got {search_radius_px}")
        self.search_radius_px = search_radius_px
        self.search_radius_mm = float(search_radius_mm)
        self.max_rotation_rad = float(max_rotation_rad)
        self.shaft_mm = float(shaft_mm)
        self.chunk_mm = float(chunk_mm)
        self.min_evidence = float(min_evidence)
        self.coarse_px_per_mm = float(coarse_px_per_mm)
        self.anti_weight = float(anti_weight)
        self.kappa = float(kappa)
        self.max_second_ratio = float(max_second_ratio)
        self.tip_refine_px = float(tip_refine_px)
        self._cache: dict[tuple[int, int], dict] = {}
        self.last_debug: dict = {}

    # ------------------------------------------------------------------ per-size model
    def _model(self, width: int, height: int) -> dict:
        key = (int(width), int(height))
        if key in self._cache:
            return self._cache[key]
        cam = self.camera if key == self.camera.size else self.camera.scaled(*key)
        tip, d = expected_tip(cam, self.T_tool_cam)
        depth = float(invert_T(self.T_tool_cam)[2, 3])
        px_per_mm = cam.fx / max(depth, 1e-3)
        sil = project_silhouette(cam, self.T_tool_cam, self.shaft_mm, spacing_px=0.7,
                                 chunk_px=max(3.0, self.chunk_mm * px_per_mm))
        n_chunks = int(sil.chunk.max()) + 1
        M = np.zeros((len(sil.pts), n_chunks))
        M[np.arange(len(sil.pts)), sil.chunk] = sil.weight
        chunk_part = np.zeros(n_chunks, int)
        chunk_part[sil.chunk] = sil.part
        tip_w_px = TIP_DIAMETER_MM * px_per_mm
        chunk_sign = np.where(chunk_part >= _ANTI, -self.anti_weight, 1.0)
        tip_only = np.isin(chunk_part, (_FINE, _CAP, _ANTI_TIP)).astype(float)
        model = {"camera": cam, "tip": tip, "dir": d, "sil": sil, "M": M, "chunk_part": chunk_part,
                 "chunk_sign": chunk_sign, "tip_only": tip_only, "chunk_w": M.sum(axis=0), "px_per_mm": px_per_mm,
                 "sigma": float(np.clip(0.3 * tip_w_px, 0.7, 1.5))}
        self._cache[key] = model
        return model

    def _radius(self, mdl: dict, scale: float = 1.0) -> float:
        if self.search_radius_px is not None:
            return float(self.search_radius_px) * scale
        return max(self.search_radius_mm * mdl["px_per_mm"], 2.0)

    # ------------------------------------------------------------------ detection
    def detect(self, rgb: np.ndarray) -> TipObservation | None:
        """The tip pixel in ``rgb`` (HxWx3 RGB, uint8 or float in [0, 1]), or None when no
        convincing instrument tip lies within the search window around the prediction."""
        gray = _gray(rgb)
        H, W = gray.shape
        self.last_debug = {"reason": ""}
        mdl = self._model(W, H)
        R = self._radius(mdl)
        sil, tip0 = mdl["sil"], mdl["tip"]
        if not mdl["camera"].in_image(tip0[None], margin=-R)[0]:
            return self._reject("the predicted tip is outside the image")
        # ---- coarse: every integer shift in the window, on a downscaled image
        f = min(1.0, self.coarse_px_per_mm / mdl["px_per_mm"])
        if f < 0.9:
            Wc, Hc = max(int(round(W * f)), 8), max(int(round(H * f)), 8)
            gray_c = cv2.resize(gray, (Wc, Hc), interpolation=cv2.INTER_AREA)
        else:
            Wc, Hc, gray_c = W, H, gray
        mdl_c = self._model(Wc, Hc)
        sx, sy = Wc / W, Hc / H
        shift_c = self._coarse(gray_c, mdl_c, R * min(sx, sy))
        if shift_c is None:
            return None
        tip_c = mdl_c["tip"] + shift_c
        shift = rescale_px(tip_c, (sx, sy), inverse=True) - tip0
        # ---- fine: sub-pixel shift and rotation about the tip, full resolution
        gx, gy, ox, oy = self._fine_gradients(gray, sil.pts + shift, mdl["sigma"], margin=2.0 / min(sx, sy) + 4)
        shift, angle = self._refine(gx, gy, ox, oy, mdl, shift, coarse_step=max(1.0 / min(sx, sy), 1.0))
        dist = float(np.linalg.norm(shift))
        self.last_debug.update(shift=shift.copy(), angle=angle)
        if dist > R:
            return self._reject(f"the fit left the search window ({dist:.1f} > {R:.1f} px)")
        # ---- evidence per part
        C = self._chunk_sums(gx, gy, ox, oy, mdl, shift[None], angle)[0]
        noise = _noise_level(gx, gy)
        coh = np.abs(C) / (mdl["chunk_w"] * noise)
        pts = _rotate(sil.pts, tip0, angle) + shift
        dvec = _rotate_vec(mdl["dir"], angle)
        side_of = np.sign((pts - (tip0 + shift)) @ np.array([-dvec[1], dvec[0]]))
        chunk_side = np.zeros(len(coh))
        chunk_side[sil.chunk] = side_of
        inside = mdl["camera"].in_image(pts, margin=1.0)
        chunk_in = np.zeros(len(coh), bool)
        chunk_in[sil.chunk[inside]] = True
        cp, cw = mdl["chunk_part"], mdl["chunk_w"]
        ev = {}
        for name, sel in (("shaft_left", (cp == _SIDE) & (chunk_side < 0)),
                          ("shaft_right", (cp == _SIDE) & (chunk_side > 0)),
                          ("shoulder", cp == _TAPER), ("fine_tip", cp == _FINE), ("tip_end", cp == _CAP),
                          ("anti", cp >= _ANTI)):
            sel = sel & chunk_in
            if not np.any(sel):
                return self._reject(f"the {name} is outside the image")
            ev[name] = float(np.average(coh[sel], weights=cw[sel]))
        anti = ev.pop("anti")
        self.last_debug.update(evidence=ev, anti=anti, noise=noise)
        weakest = min(ev, key=ev.get)
        if ev[weakest] < self.min_evidence:
            return self._reject(f"weak edge evidence ({weakest}: {ev[weakest]:.2f} < {self.min_evidence:g})")
        return TipObservation(tip_px=tip0 + shift, score=float(ev[weakest] / self.min_evidence), shaft_dir_px=dvec)

    def _reject(self, reason: str) -> None:
        self.last_debug["reason"] = reason
        return None

    # ------------------------------------------------------------------ stages
    def _coarse(self, gray: np.ndarray, mdl: dict, R: float) -> np.ndarray | None:
        """Best integer shift in a disc of radius R: chunk-coherent edge score of every shift."""
        H, W = gray.shape
        sil = mdl["sil"]
        r = max(int(np.ceil(R)), 1)
        q = np.rint(sil.pts).astype(int)
        x0, y0 = q.min(axis=0) - r - 1
        x1, y1 = q.max(axis=0) + r + 2
        pad = int(np.ceil(3 * mdl["sigma"])) + 2
        cx0, cy0, cx1, cy1 = max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, W), min(y1 + pad, H)
        if cx1 - cx0 < 4 or cy1 - cy0 < 4:
            return self._reject("the search window is outside the image")
        gx_c, gy_c = _gradients(gray[cy0:cy1, cx0:cx1], mdl["sigma"])
        # the box [x0, x1) x [y0, y1), zero outside the image
        Gx = np.zeros((y1 - y0, x1 - x0), np.float32)
        Gy = np.zeros_like(Gx)
        ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        Gx[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = gx_c[iy0 - cy0:iy1 - cy0, ix0 - cx0:ix1 - cx0]
        Gy[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = gy_c[iy0 - cy0:iy1 - cy0, ix0 - cx0:ix1 - cx0]
        # signed responses in 16 normal directions (half circle; the other half is the negative)
        n_bins = 16
        theta = np.arctan2(sil.normals[:, 1], sil.normals[:, 0])
        b = np.rint(np.mod(theta, 2 * np.pi) / (np.pi / n_bins)).astype(int) % (2 * n_bins)
        sign = np.where(b >= n_bins, -1.0, 1.0)
        b = b % n_bins
        resp = {}
        for k in np.unique(b):
            a = k * np.pi / n_bins
            resp[k] = Gx * np.cos(a) + Gy * np.sin(a)
        n_side = 2 * r + 1
        total = np.zeros((n_side, n_side), np.float32)
        acc = np.zeros_like(total)
        qx, qy = q[:, 0] - x0 - r, q[:, 1] - y0 - r
        w = (sil.weight * sign).astype(np.float32)
        csign, cw = mdl["chunk_sign"], mdl["chunk_w"]
        kappa = self.kappa * _noise_level(gx_c, gy_c)
        cur = sil.chunk[0]
        for i in range(len(q) + 1):
            if i == len(q) or sil.chunk[i] != cur:
                a = np.abs(acc) / cw[cur]
                total += (csign[cur] * cw[cur]) * a / (a + kappa)
                if i == len(q):
                    break
                acc[:] = 0.0
                cur = sil.chunk[i]
            acc += w[i] * resp[b[i]][qy[i]:qy[i] + n_side, qx[i]:qx[i] + n_side]
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        disc = xx ** 2 + yy ** 2 <= R ** 2 + 1e-9
        s_in = np.where(disc, total, -np.inf)
        iy, ix = np.unravel_index(int(np.argmax(s_in)), s_in.shape)
        best = float(total[iy, ix])
        # the best competing fit: outside ~0.25 mm of the best one
        excl = max(0.25 * mdl["px_per_mm"], 2.0)
        far = disc & ((xx - (ix - r)) ** 2 + (yy - (iy - r)) ** 2 > excl ** 2)
        second = float(total[far].max()) if np.any(far) else -np.inf
        ratio = second / best if best > 0 else 1.0
        self.last_debug.update(coarse_best=best, coarse_second=second, second_ratio=ratio)
        if best <= 0:
            return self._reject("no instrument outline in the search window")
        if ratio > self.max_second_ratio:
            return self._reject(f"ambiguous fit (a second fit {ratio:.2f} as good, > {self.max_second_ratio:g})")
        return np.array([ix - r, iy - r], float)

    @staticmethod
    def _fine_gradients(gray, pts, sigma, margin):
        H, W = gray.shape
        pad = int(np.ceil(3 * sigma + margin)) + 2
        lo = np.floor(pts.min(axis=0)).astype(int) - pad
        hi = np.ceil(pts.max(axis=0)).astype(int) + pad
        x0, y0 = max(lo[0], 0), max(lo[1], 0)
        x1, y1 = min(hi[0], W), min(hi[1], H)
        gx, gy = _gradients(np.ascontiguousarray(gray[y0:y1, x0:x1]), sigma)
        return gx, gy, x0, y0

    @staticmethod
    def _chunk_sums(gx, gy, ox, oy, mdl, shifts: np.ndarray, angle: float) -> np.ndarray:
        """(n_shifts, n_chunks) weighted signed edge response summed over each outline piece."""
        sil = mdl["sil"]
        P = _rotate(sil.pts, mdl["tip"], angle)
        Nr = _rotate_vec(sil.normals, angle)
        s = _sample_signed(gx, gy, ox, oy, P[None, :, :] + shifts[:, None, :], Nr[None])
        return s @ mdl["M"]

    @staticmethod
    def _angle_chunk_sums(gx, gy, ox, oy, mdl, shift: np.ndarray, angles: np.ndarray) -> np.ndarray:
        """(n_angles, n_chunks): :meth:`_chunk_sums` of one ``shift`` at each of ``angles``, in one
        sampling pass (the rotation search's candidates)."""
        sil = mdl["sil"]
        c, s = np.cos(angles)[:, None], np.sin(angles)[:, None]
        q, n = sil.pts - mdl["tip"], sil.normals
        P = mdl["tip"] + np.stack([c * q[:, 0] - s * q[:, 1], s * q[:, 0] + c * q[:, 1]], axis=-1)
        N = np.stack([c * n[:, 0] - s * n[:, 1], s * n[:, 0] + c * n[:, 1]], axis=-1)
        return _sample_signed(gx, gy, ox, oy, P + shift, N) @ mdl["M"]

    @staticmethod
    def _saturated(C: np.ndarray, mdl, kappa: float, mask: np.ndarray | None = None) -> np.ndarray:
        """Sum over outline pieces (chunk sums ``C``, (..., n_chunks)) of their saturated coherent
        edge strength ``a / (a + kappa)`` (``a``: the piece's mean signed response, in magnitude),
        times their length; the anti lines count negatively. Saturation keeps strong background
        edges (shadow borders, the hub's rim) from outweighing a faint but complete instrument outline."""
        a = np.abs(C) / mdl["chunk_w"]
        w = mdl["chunk_sign"] * mdl["chunk_w"]
        return (a / (a + kappa)) @ (w if mask is None else w * mask)

    def _score(self, gx, gy, ox, oy, mdl, shifts, angle, kappa: float, mask: np.ndarray | None = None) -> np.ndarray:
        """:meth:`_saturated` score of each of ``shifts`` at ``angle``."""
        return self._saturated(self._chunk_sums(gx, gy, ox, oy, mdl, shifts, angle), mdl, kappa, mask)

    def _refine(self, gx, gy, ox, oy, mdl, shift, coarse_step: float):
        def grid(half: float, step: float) -> np.ndarray:
            off = np.arange(-half, half + 1e-9, step)
            return np.stack(np.meshgrid(off, off, indexing="xy"), axis=-1).reshape(-1, 2), len(off)

        angle = 0.0
        kappa = self.kappa * _noise_level(gx, gy)
        g1, n1 = grid(1.5 * coarse_step, 0.5)
        s = self._score(gx, gy, ox, oy, mdl, shift + g1, angle, kappa)
        shift = shift + g1[int(np.argmax(s))]
        max_rot = self.max_rotation_rad
        n_ang = 2 * int(np.ceil(np.rad2deg(max_rot) / 0.25)) + 1
        angles = np.linspace(-max_rot, max_rot, n_ang) if max_rot > 0 else np.zeros(1)
        g2, n2 = grid(0.75, 0.25)
        for _ in range(2):
            if len(angles) > 1:
                sc = self._saturated(self._angle_chunk_sums(gx, gy, ox, oy, mdl, shift, angles), mdl, kappa)
                j = int(np.argmax(sc))
                da = 0.0
                if 0 < j < len(angles) - 1:
                    den = sc[j - 1] - 2 * sc[j] + sc[j + 1]
                    if den < 0:
                        da = float(np.clip(0.5 * (sc[j - 1] - sc[j + 1]) / den, -0.5, 0.5)) * (angles[1] - angles[0])
                angle = float(angles[j] + da)
            s = self._score(gx, gy, ox, oy, mdl, shift + g2, angle, kappa)
            k = int(np.argmax(s))
            shift = shift + g2[k] + _quad_offset(s.reshape(n2, n2), k, 0.25)
        # the apex from the fine tip alone (its sides, its end, the line ahead of it): the rigid
        # 2D motion of the whole outline is only approximately right (a hand-eye error also changes
        # the foreshortening; a bent tip moves the tip alone)
        if self.tip_refine_px > 0:
            g3, n3 = grid(self.tip_refine_px, 0.25)
            s = self._score(gx, gy, ox, oy, mdl, shift + g3, angle, kappa, mdl["tip_only"])
            k = int(np.argmax(s))
            shift = shift + g3[k] + _quad_offset(s.reshape(n3, n3), k, 0.25)
        return shift, angle


def _quad_offset(S: np.ndarray, k: int, step: float) -> np.ndarray:
    """Sub-grid offset (x, y) of the peak at flat index ``k`` of the score grid ``S`` (parabola
    through the peak and its two neighbours in each direction)."""
    iy, ix = np.unravel_index(k, S.shape)
    out = np.zeros(2)
    if 0 < ix < S.shape[1] - 1:
        a, b, c = S[iy, ix - 1], S[iy, ix], S[iy, ix + 1]
        den = a - 2 * b + c
        if den < 0:
            out[0] = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) * step
    if 0 < iy < S.shape[0] - 1:
        a, b, c = S[iy - 1, ix], S[iy, ix], S[iy + 1, ix]
        den = a - 2 * b + c
        if den < 0:
            out[1] = float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) * step
    return out
