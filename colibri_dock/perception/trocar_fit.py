"""Model-based fit of the trocar's pose (TEP and axis) to the image edges.

The networks seed, the fit decides. From a seed (TEP pixel, axis, distance along the TEP ray)
the projected trocar model — the dark lumen's rim, the outer edge of the hub's top, the foot of
the hub wall, the collar's edge and the hub wall's two silhouette lines — is aligned to the
image's edges by a robust Gauss-Newton over the five observable degrees of freedom (the TEP in
the camera frame and the axis; the roll about the axis is not observable):

1. every model edge is sampled (``n_circle`` points per circle), kept where it is visible from
   the camera (the top face faces it; the wall's foot and the collar where the hub does not
   hide them), projected exactly (``CameraModel.project``, distortion included);
2. along each point's projected normal the image's edge is searched (``search_px`` either side,
   0.5 px steps, sub-pixel peak; the lumen with its polarity: dark inside);
3. the normal offsets are the residuals; Tukey weights, a damped Gauss-Newton step on the
   pose; the search window shrinks as the fit converges.

With ``try_mirror`` (off by default) two seeds are fitted, the given axis and its mirror about the
line of sight (the two-fold ambiguity of a circle's pose), and the better-supported fit is kept. The result carries the
pose covariance (axis and TEP standard deviations from the residuals), each edge group's
support, ``ok``: whether the pixels allow trusting it, and ``weak``: refused only because the
pixels do not pin the tilt down (its axis is still better than the network's seed).
numpy + OpenCV only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import Field

from colibri_core.camera import CameraModel
from colibri_core.config import StrictModel
from colibri_core.rotations import rotation_from_axis
from colibri_dock.perception.geometry import hub_major_px
from colibri_dock.perception.hub_fit import _EdgeImage, _hub_edges

# edge groups
LUMEN, TOP, FOOT, COLLAR, SIDE = range(5)
GROUP_NAMES = ("lumen", "top", "foot", "collar", "side")


class TrocarFitConfig(StrictModel):
    """Settings of :func:`fit_trocar` (``perception.learned.fit`` in configs/dock/default.yaml)."""

    enabled: bool = True            # the learned perception fits the model (else: the networks' axis)
    net_every: int = Field(1, ge=1)  # while the fit holds, the axis network seeds only every N-th frame
    n_circle: int = Field(48, ge=12)            # sample points per model circle
    n_side: int = Field(8, ge=2)                # sample points per silhouette line
    search_px: float = Field(6.0, gt=0)         # first search either side of the model edge (image px) ...
    min_search_px: float = Field(2.5, gt=0)     # ... shrinking to this
    iterations: int = Field(8, ge=1)
    track_iterations: int = Field(3, ge=1)      # steps when seeded by the previous frame's fit (no axis search)
    grid_deg: float = Field(15.0, ge=0)         # the axis search around the seed (0: none) ...
    grid_step_deg: float = Field(3.0, gt=0)     # ... and its spacing
    wide_deg: float = Field(0.0, ge=0)          # also seeds from every axis this close to the line of sight
    #                                             (0: off; 50 measured worse on renders: wrong minima passed the gate)
    wide_step_deg: float = Field(4.0, gt=0)     # ... on this grid ...
    wide_peaks: int = Field(2, ge=1)            # ... its best this many separated axes, each refined
    try_mirror: bool = False        # also fit the seed's mirror about the line of sight, keep the better
    weights: tuple[float, float, float, float, float] = (2.0, 1.0, 0.0, 1.0, 1.0)  # lumen top foot collar side
    grid_groups: tuple[int, ...] = (1, 3, 4)    # edge groups scoring the axis search (top, collar, side)
    tukey_px: float = Field(2.0, gt=0)          # Tukey's c on the normal residuals (image px)
    min_edge: float = Field(0.04, ge=0)         # an edge steps by this fraction of the top face's intensity
    min_support: float = Field(0.6, ge=0, le=1)  # accept: share of lumen / top points on an inlier edge
    min_collar_support: float = Field(0.7, ge=0, le=1)  # accept: ... of the visible collar points (the tilt's
    #                                             main cue; a shadow or the sclera taking its edge shows here)
    max_axis_std_deg: float = Field(0.4, gt=0)  # accept: the fit's axis standard deviation
    max_seed_deg: float = Field(90.0, gt=0)     # accept: the fitted axis within this of the seed (90: off)
    max_tep_shift_px: float = Field(12.0, gt=0)  # accept: the fitted TEP within this of the seed (image px)
    min_major_px: float = Field(20.0, gt=0)     # accept: the hub's apparent diameter (image px)
    weak_axis: bool = False         # a fit refused on the tilt's evidence alone (edge support, collar, axis std)
    #                                 gives the axis in place of the network's: per frame 4.7 vs 8.3 deg median
    #                                 (test720), but not adopted for docking yet (BENCHMARKS.md, "The weak fit")


@dataclass
class TrocarFitResult:
    """The fitted pose (camera frame) and how far to trust it."""

    ok: bool
    reason: str
    tep_px: np.ndarray | None = None      # the fitted TEP, pixels of the camera given to fit_trocar
    axis_cam: np.ndarray | None = None
    tep_cam_mm: np.ndarray | None = None  # the TEP in the camera frame (mm): its distance is a depth
    axis_std_deg: float = float("inf")
    tep_std_px: float = float("inf")
    distance_std_mm: float = float("inf")
    support: dict[str, float] = field(default_factory=dict)   # inlier share per visible edge group
    residual_px: float = float("nan")     # robust RMS of the inlier normal residuals
    hub_major_px: float | None = None     # apparent hub diameter of the fitted pose (camera pixels)
    seed: str = ""                        # which seed won: "given" or "mirror"
    iterations: int = 0
    weak: bool = False    # refused on the tilt's evidence alone: on the trocar (size, TEP and seed tests passed),
    #                       its axis still nearer the truth than the network's; its TEP, size and depth not trusted

    @property
    def confidence(self) -> float:
        """In [0, 1]: 0 when rejected, else lower for a larger axis uncertainty or less support."""
        if not self.ok:
            return 0.0
        s = min(self.support.get("lumen", 0.0), self.support.get("top", 0.0), self.support.get("collar", 0.0))
        return float(np.clip(s, 0, 1) / (1.0 + (self.axis_std_deg / 0.5) ** 2))


@dataclass(frozen=True)
class _Model:
    """The trocar's edges in its own frame (mm): circles (radius, height, group, polarity) and
    the hub wall (radius, z range) whose silhouette lines are sampled per pose."""

    circles: tuple[tuple[float, float, int, int], ...]
    wall_r: float
    wall_z: tuple[float, float]
    collar_r: float
    foot_z: float       # the collar's top (the hub wall's foot)


_MODELS: dict[tuple, _Model] = {}


def trocar_model(hub_diameter_mm: float, trocar=None) -> _Model:
    """The edge model of the trocar (``trocar``: a TrocarGeometry, default the 23G one); cached."""
    key = (float(hub_diameter_mm), None if trocar is None else trocar.model_dump_json())
    if key not in _MODELS:
        _MODELS[key] = _build_model(hub_diameter_mm, trocar)
    return _MODELS[key]


def _build_model(hub_diameter_mm: float, trocar) -> _Model:
    e = _hub_edges(hub_diameter_mm, trocar)
    # the foot of the hub wall (r = hub_r at wall_z) is left out: the wall and the collar's top are
    # the same metal, usually in the same shade, so it shows no edge and would lock onto the collar's
    circles = ((e.lumen_r, 0.0, LUMEN, +1),                                   # dark inside: brighter outwards
               (0.5 * (e.top_r + e.hub_r), 0.5 * e.rim_z, TOP, 0),            # the top's outer edge (chamfer)
               (e.collar_r, e.wall_z, COLLAR, 0))                             # the collar's top edge
    return _Model(circles, e.hub_r, (e.wall_z + 0.1, e.rim_z - 0.1), e.collar_r, e.wall_z)


# ----------------------------------------------------------------------------- geometry


def _rot(axis_idx: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis_idx == 0:
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _hidden_by_hub(p_tr: np.ndarray, c_tr: np.ndarray, r: float, z0: float, z1: float) -> np.ndarray:
    """True where the segment from the points ``p_tr`` (N, 3) to the camera centre ``c_tr`` passes
    through the hub's solid cylinder (radius ``r``, heights ``z0``..``z1``), trocar frame."""
    d = c_tr[None] - p_tr
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2 * (p_tr[:, 0] * d[:, 0] + p_tr[:, 1] * d[:, 1])
    c = p_tr[:, 0] ** 2 + p_tr[:, 1] ** 2 - r * r
    disc = b * b - 4 * a * c
    hidden = np.zeros(len(p_tr), bool)
    ok = (disc > 0) & (a > 1e-12)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    for sgn in (-1.0, 1.0):
        s = (-b + sgn * sq) / np.where(a > 1e-12, 2 * a, 1.0)
        z = p_tr[:, 2] + s * d[:, 2]
        hidden |= ok & (s > 1e-3) & (s < 1.0) & (z >= z0) & (z <= z1)
    return hidden


class _Points:
    """The model's sample points in the trocar frame, the visible subset chosen per pose."""

    def __init__(self, m: _Model, cfg: TrocarFitConfig) -> None:
        phi = np.linspace(0.0, 2 * np.pi, cfg.n_circle, endpoint=False)
        self.radial = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], 1)
        self.m, self.cfg = m, cfg
        P, G, S = [], [], []
        for r, z, g, pol in m.circles:
            P.append(r * self.radial + [0.0, 0.0, z])
            G.append(np.full(len(phi), g))
            S.append(np.full(len(phi), pol))
        self.p, self.g, self.pol = np.concatenate(P), np.concatenate(G).astype(int), np.concatenate(S)
        self.n = np.tile(self.radial, (len(m.circles), 1))
        self.foot, self.collar = self.g == FOOT, np.flatnonzero(self.g == COLLAR)

    def visible(self, R: np.ndarray, t: np.ndarray):
        """``(p_tr, n_tr, group, polarity)`` of the points visible from the camera at pose ``(R, t)``."""
        m = self.m
        c_tr = -R.T @ t
        vis = np.ones(len(self.p), bool)
        foot = self.foot
        vis[foot] = np.einsum("ij,ij->i", self.n[foot], c_tr[None] - self.p[foot]) > 0
        col = self.collar
        vis[col] = ~_hidden_by_hub(self.p[col], c_tr, m.wall_r * 0.999, m.foot_z, 0.0)
        P, N, G, S = [self.p[vis]], [self.n[vis]], [self.g[vis]], [self.pol[vis]]
        rho = float(np.hypot(c_tr[0], c_tr[1]))
        if rho > 1.05 * m.wall_r:   # the wall's two silhouette lines
            phic, half = np.arctan2(c_tr[1], c_tr[0]), np.arccos(m.wall_r / rho)
            zs = np.linspace(m.wall_z[0], m.wall_z[1], self.cfg.n_side)
            for ang in (phic + half, phic - half):
                rad = np.array([np.cos(ang), np.sin(ang), 0.0])
                P.append(m.wall_r * rad[None] + np.outer(zs, [0.0, 0.0, 1.0]))
                N.append(np.repeat(rad[None], len(zs), 0))
                G.append(np.full(len(zs), SIDE))
                S.append(np.zeros(len(zs)))
        return np.concatenate(P), np.concatenate(N), np.concatenate(G).astype(int), np.concatenate(S)


def _project_jac(cam: CameraModel, P_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of camera-frame points and their derivatives d uv / d P_cam (N, 2, 3)."""
    import cv2

    uv, J = cv2.projectPoints(np.ascontiguousarray(P_cam, np.float64), np.zeros(3), np.zeros(3), cam.K, cam.dist)
    return uv.reshape(-1, 2), J[:, 3:6].reshape(-1, 2, 3)


def _project_local(cam: CameraModel, P_cam: np.ndarray, centre_cam: np.ndarray) -> np.ndarray:
    """Fast projection of many points near ``centre_cam``: the pinhole projection followed by the
    lens distortion's local affine map at the centre (second-order accurate over the hub's size)."""
    c = np.asarray(centre_cam, float)
    e = 1e-3 * c[2]
    probe = np.array([c, c + [e, 0, 0], c + [0, e, 0]])
    uv_c, uv_x, uv_y = cam.project(probe)
    pin = (cam.K @ probe.T).T
    pin = pin[:, :2] / pin[:, 2:]
    A = np.column_stack([uv_x - uv_c, uv_y - uv_c]) @ np.linalg.inv(np.column_stack([pin[1] - pin[0], pin[2] - pin[0]]))
    q = P_cam @ cam.K.T
    q = q[:, :2] / q[:, 2:]
    return uv_c + (q - pin[0]) @ A.T


def _skew(p: np.ndarray) -> np.ndarray:
    """(N, 3, 3) cross-product matrices [p]x."""
    z = np.zeros(len(p))
    return np.stack([np.stack([z, -p[:, 2], p[:, 1]], -1), np.stack([p[:, 2], z, -p[:, 0]], -1),
                     np.stack([-p[:, 1], p[:, 0], z], -1)], 1)


def _linearise(cam: CameraModel, R: np.ndarray, t: np.ndarray, p_tr: np.ndarray, n_tr: np.ndarray):
    """``(uv (N, 2), normal_px (N, 2), J (N, 2, 5))``: J = d uv / d (t_x, t_y, t_z, rot_x, rot_y), the
    rotations about the trocar's own x and y (``R <- R exp([w]x)``)."""
    uv, dP = _project_jac(cam, p_tr @ R.T + t)
    nrm = np.einsum("nij,nj->ni", dP, n_tr @ R.T)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
    z = np.zeros(len(p_tr))
    # d P_cam / d w = R (e_w x p) for R <- R exp([w]x): e_x x p = (0, -p_z, p_y), e_y x p = (p_z, 0, -p_x)
    dwx = np.stack([z, -p_tr[:, 2], p_tr[:, 1]], 1) @ R.T
    dwy = np.stack([p_tr[:, 2], z, -p_tr[:, 0]], 1) @ R.T
    J = np.concatenate([dP, np.einsum("nij,nj->ni", dP, dwx)[:, :, None],
                        np.einsum("nij,nj->ni", dP, dwy)[:, :, None]], axis=2)
    return uv, nrm, J


# ----------------------------------------------------------------------------- edges


class _FitImage(_EdgeImage):
    """The hub fit's smoothed linear intensity, plus a blurred edge-strength gradient for the axis
    search (wide enough to score a pose a few pixels off)."""

    def __init__(self, rgb: np.ndarray, centre: np.ndarray, half: int, grad_sigma: float = 1.5) -> None:
        import cv2

        super().__init__(rgb, centre, half)
        g = cv2.GaussianBlur(self.gray, (0, 0), grad_sigma)
        self.gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        self.gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0

    def sample_grad(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        n, cols = len(uv), 1024      # remap wants fewer than 32767 columns
        m = np.full((-(-n // cols) * cols, 2), -1e6, np.float32)
        m[:n] = uv - [self.x0, self.y0]
        m = m.reshape(-1, cols, 2)
        kw = {"interpolation": cv2.INTER_LINEAR, "borderMode": cv2.BORDER_CONSTANT, "borderValue": 0}
        return (cv2.remap(self.gx, m, None, **kw).ravel()[:n], cv2.remap(self.gy, m, None, **kw).ravel()[:n])


def _search_edges(img: _EdgeImage, uv: np.ndarray, nrm: np.ndarray, pol: np.ndarray, half_px: float,
                  min_step: float) -> tuple[np.ndarray, np.ndarray]:
    """The image edge along each normal: ``(offset_px (N,), found (N,))``. Edges are steps of the
    smoothed linear intensity; ``pol`` +1 wants it brighter outwards, 0 either polarity; the peak
    nearest the model is preferred (a mild prior), and located to sub-pixel by a parabola."""
    step = 0.5
    s = np.arange(-half_px - step, half_px + 1.5 * step, step)
    pts = uv[:, None, :] + s[None, :, None] * nrm[:, None, :]
    I = img.sample(pts)                                      # (N, S)
    D = (I[:, 2:] - I[:, :-2]) / (2 * step)                  # derivative at s[1:-1]
    sd = s[1:-1]
    resp = np.where(pol[:, None] > 0, D, np.where(pol[:, None] < 0, -D, np.abs(D)))
    resp = np.nan_to_num(resp, nan=-np.inf)
    prior = np.exp(-0.5 * (sd / max(half_px, 1e-6)) ** 2)
    k = np.argmax(resp * prior[None], axis=1)
    k = np.clip(k, 1, len(sd) - 2)
    rows = np.arange(len(uv))
    y0, y1, y2 = resp[rows, k - 1], resp[rows, k], resp[rows, k + 1]
    with np.errstate(invalid="ignore"):   # -inf responses (off the image): masked out below
        den = y0 - 2 * y1 + y2
        frac = np.where(np.isfinite(den) & (den < 0), 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
    off = sd[k] + np.clip(frac, -0.5, 0.5) * step
    found = np.isfinite(y1) & (y1 * step * 2 >= min_step) & (np.abs(off) < half_px)
    return off, found


# ----------------------------------------------------------------------------- the fit


@dataclass
class _Pose:
    R: np.ndarray
    t: np.ndarray
    cost: float = float("inf")
    support: dict = field(default_factory=dict)
    cov: np.ndarray | None = None
    residual_px: float = float("nan")
    iterations: int = 0
    seed_deg: float = 0.0     # angle from the given seed's axis


def _top_intensity(img: _EdgeImage, cam: CameraModel, R, t, m: _Model) -> float:
    phi = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    r = 0.5 * (m.circles[LUMEN][0] + m.circles[TOP][0])
    p = np.stack([r * np.cos(phi), r * np.sin(phi), np.zeros_like(phi)], 1)
    v = img.sample(cam.project(p @ R.T + t))
    return float(np.nanmedian(v)) if np.isfinite(v).any() else float("nan")


def _gn_step(img, cam, pts: _Points, pose: _Pose, cfg: TrocarFitConfig, half_px: float, robust: bool,
             min_step: float, dof: int = 5):
    """One robust Gauss-Newton step on the first ``dof`` pose parameters: ``(delta (5,), info)`` or
    ``(None, reason)``."""
    p_tr, n_tr, grp, pol = pts.visible(pose.R, pose.t)
    uv, nrm, J2 = _linearise(cam, pose.R, pose.t, p_tr, n_tr)
    off, found = _search_edges(img, uv, nrm, pol, half_px, min_step)
    if found.sum() < 12:
        return None, "too few image edges along the model"
    J = np.einsum("ni,nik->nk", nrm, J2)[:, :dof]              # (N, dof): the normal component
    w = found.astype(float)
    if robust:
        u = np.clip(np.abs(off) / cfg.tukey_px, 0, 1)
        w *= (1 - u ** 2) ** 2
    w = w * np.asarray(cfg.weights)[grp]
    H = J.T @ (w[:, None] * J)
    g = J.T @ (w * off)
    try:   # Levenberg-Marquardt damping scaled per parameter (mm and rad differ by orders)
        d = np.linalg.solve(H + 1e-3 * np.diag(np.diag(H)) + 1e-12 * np.eye(dof), g)
    except np.linalg.LinAlgError:
        return None, "singular fit"
    delta = np.zeros(5)
    delta[:dof] = d
    inl = found & (np.abs(off) < cfg.tukey_px)
    sup = {GROUP_NAMES[k]: float(inl[grp == k].mean()) for k in range(5) if np.any(grp == k)}
    wsum = max(float(w.sum()), 1e-9)
    res = float(np.sqrt(np.sum(w * off ** 2) / wsum))
    return delta, {"H": H, "support": sup, "residual": res, "wsum": wsum, "n": int(found.sum())}


def _apply(pose: _Pose, delta: np.ndarray) -> _Pose:
    R = pose.R @ _rot(0, delta[3]) @ _rot(1, delta[4])
    U, _, Vt = np.linalg.svd(R)
    return _Pose(U @ Vt, pose.t + delta[:3])


def cone_rotations(max_deg: float, step_deg: float) -> np.ndarray:
    """Local rotations (K, 3, 3) tilting +Z by rings of angles up to ``max_deg`` (about
    ``step_deg`` apart, the identity first): ``R_seed @ Q`` spans a cone around the seed's axis."""
    th, psi = [0.0], [0.0]
    for ring in np.arange(step_deg, max_deg + 1e-9, step_deg):
        k = max(6, int(round(2 * np.pi * ring / step_deg)))
        th += [np.radians(ring)] * k
        psi += list(np.linspace(0, 2 * np.pi, k, endpoint=False))
    th, psi = np.array(th), np.array(psi)
    k = np.stack([-np.sin(psi), np.cos(psi), np.zeros_like(psi)], 1)   # tilt towards psi
    K = _skew(k)
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


def _grid_scores(img: _FitImage, cam: CameraModel, p_tr: np.ndarray, n_tr: np.ndarray, Rs: np.ndarray,
                 t: np.ndarray) -> np.ndarray:
    """The mean blurred edge strength across the model edges ``p_tr`` (normals ``n_tr``) for each
    rotation of ``Rs`` (K, 3, 3) with the TEP at ``t``: (K,)."""
    P = np.einsum("kij,nj->kni", Rs, p_tr) + t
    Pn = np.einsum("kij,nj->kni", Rs, p_tr + 0.02 * n_tr) + t
    uv = _project_local(cam, np.concatenate([P.reshape(-1, 3), Pn.reshape(-1, 3)]), t)
    n = P.shape[0] * P.shape[1]
    nrm = uv[n:] - uv[:n]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12
    gx, gy = img.sample_grad(uv[:n])
    return np.abs(gx * nrm[:, 0] + gy * nrm[:, 1]).reshape(P.shape[0], P.shape[1]).mean(axis=1)


def _grid_axis(img: _FitImage, cam: CameraModel, pts: _Points, pose: _Pose, cfg: TrocarFitConfig) -> _Pose:
    """The axis (TEP kept) whose projected edges lie on the strongest image edges: a search over
    a cone around the current axis, scored on a blurred edge-strength image (the visible points
    of the current pose stand for the cone's)."""
    Rs = pose.R[None] @ cone_rotations(cfg.grid_deg, cfg.grid_step_deg)
    p_tr, n_tr, grp, _ = pts.visible(pose.R, pose.t)
    keep = np.isin(grp, cfg.grid_groups)
    i = int(np.argmax(_grid_scores(img, cam, p_tr[keep], n_tr[keep], Rs, pose.t)))
    return _Pose(Rs[i], pose.t.copy())


def _wide_axes(img: _FitImage, cam: CameraModel, pts: _Points, pose: _Pose, cfg: TrocarFitConfig) -> list[_Pose]:
    """Seeds independent of the network's axis: the ``wide_peaks`` best separated axes of a search
    over every axis within ``wide_deg`` of the line of sight (top and collar circles scored)."""
    view = -pose.t / np.linalg.norm(pose.t)
    Rs = rotation_from_axis(view)[None] @ cone_rotations(cfg.wide_deg, cfg.wide_step_deg)
    keep = np.isin(pts.g, (TOP, COLLAR))
    score = _grid_scores(img, cam, pts.p[keep], pts.n[keep], Rs, pose.t)
    axes = Rs[:, :, 2]
    out: list[_Pose] = []
    for i in np.argsort(-score):
        if len(out) >= cfg.wide_peaks:
            break
        if all(np.degrees(np.arccos(np.clip(axes[i] @ o.R[:, 2], -1, 1))) > 2.5 * cfg.wide_step_deg for o in out):
            out.append(_Pose(Rs[i], pose.t.copy()))
    return out


def _fit_from(img, cam, pts: _Points, R0, t0, cfg: TrocarFitConfig, min_step: float,
              refine_only: bool = False) -> tuple[_Pose | None, str]:
    """The fit from one seed. ``refine_only`` (the seed is a previous frame's fit): only the joint
    Gauss-Newton, ``track_iterations`` steps in a narrow window. Otherwise: the TEP and its
    distance first (the axis held), then the axis from a search around the seed and (``wide_deg``)
    from a search of every axis facing the camera, each refined jointly; the best supported wins,
    the one nearest the seed among equals."""
    pose = _Pose(R0, np.asarray(t0, float))
    if refine_only:
        return _refine(img, cam, pts, pose, cfg, min_step, cfg.min_search_px + 1.0, cfg.track_iterations)
    for it in range(2):
        delta, info = _gn_step(img, cam, pts, pose, cfg, cfg.search_px, robust=it > 0, min_step=min_step, dof=3)
        if delta is None:
            return None, info
        pose = _apply(pose, delta)
    seeds = [_grid_axis(img, cam, pts, pose, cfg) if cfg.grid_deg > 0 else pose]
    if cfg.wide_deg > 0:
        seeds += _wide_axes(img, cam, pts, pose, cfg)
    a_seed = R0[:, 2]
    best, why = None, ""
    for seed in seeds:
        cand, reason = _refine(img, cam, pts, seed, cfg, min_step, cfg.search_px, cfg.iterations)
        if cand is None:
            why = why or reason
            continue
        cand.seed_deg = float(np.degrees(np.arccos(np.clip(cand.R[:, 2] @ a_seed, -1, 1))))
        if best is None or cand.cost < best.cost - 0.05 or (cand.cost <= best.cost + 0.05
                                                             and cand.seed_deg < best.seed_deg):
            best = cand
    return (best, "") if best is not None else (None, why)


def _refine(img, cam, pts: _Points, pose: _Pose, cfg: TrocarFitConfig, min_step: float, half: float,
            iterations: int) -> tuple[_Pose | None, str]:
    """Joint robust Gauss-Newton on all five parameters with a shrinking search window, then the
    final measurement (:func:`_finish`)."""
    for it in range(iterations):
        delta, info = _gn_step(img, cam, pts, pose, cfg, half, robust=True, min_step=min_step)
        if delta is None:
            return None, info
        pose = _apply(pose, delta)
        pose.iterations = it + 1
        if pose.t[2] <= 1.0 or -(pose.R[:, 2] @ pose.t) <= 0:
            return None, "the fit left the camera's view (top face not facing the camera)"
        small = np.linalg.norm(delta[:3]) < 2e-4 * max(1.0, float(np.linalg.norm(pose.t))) and \
            np.linalg.norm(delta[3:]) < 2e-4
        half = max(cfg.min_search_px, 0.7 * half)
        if small and it >= 1:
            break
    return _finish(img, cam, pts, pose, cfg, min_step)


def _finish(img, cam, pts: _Points, pose: _Pose, cfg: TrocarFitConfig, min_step: float) -> tuple[_Pose | None, str]:
    """The final measurement at the converged pose: support, residual and covariance."""
    delta, info = _gn_step(img, cam, pts, pose, cfg, cfg.min_search_px, robust=True, min_step=min_step)
    if delta is None:
        return None, info
    pose.support, pose.residual_px = info["support"], info["residual"]
    dof = max(info["n"] - 5, 1)
    sigma2 = max(info["residual"] ** 2, 0.05 ** 2) * info["n"] / dof
    try:
        pose.cov = sigma2 * np.linalg.inv(info["H"] / max(info["wsum"] / max(info["n"], 1), 1e-9))
    except np.linalg.LinAlgError:
        return None, "singular fit"
    core = [pose.support.get("lumen", 0.0), pose.support.get("top", 0.0)]
    pose.cost = -(sum(core) + 0.5 * sum(v for k, v in pose.support.items() if k not in ("lumen", "top")))
    return pose, ""


def mirror_axis(axis_cam: np.ndarray, tep_cam: np.ndarray) -> np.ndarray:
    """The axis mirrored about the line of sight through the TEP: the circle's other pose."""
    v = np.asarray(tep_cam, float)
    v = v / np.linalg.norm(v)
    a = np.asarray(axis_cam, float)
    m = 2.0 * (a @ v) * v - a
    return m / np.linalg.norm(m)


def fit_trocar(rgb: np.ndarray, camera: CameraModel, tep_px: np.ndarray, axis_cam: np.ndarray,
               distance_mm: float, trocar=None, hub_diameter_mm: float | None = None,
               cfg: TrocarFitConfig | None = None, refine_only: bool = False) -> TrocarFitResult:
    """Fit the trocar model to ``rgb`` from a seed: the TEP pixel ``tep_px`` (pixels of ``rgb``),
    the axis ``axis_cam`` and the TEP's ``distance_mm`` along its ray (e.g. from the hub size).
    ``camera`` is rescaled to the image when its size differs; pixels in the result are the
    image's. ``refine_only``: the seed is a fit of a previous frame (tracking): a few joint steps,
    no axis search."""
    from colibri_core.schemas import TrocarGeometry

    cfg = cfg or TrocarFitConfig()
    g = trocar if trocar is not None else TrocarGeometry()
    D = float(hub_diameter_mm if hub_diameter_mm is not None else g.hub_diameter_mm)
    rgb = np.asarray(rgb)
    H, W = rgb.shape[:2]
    cam = camera if (camera.width, camera.height) == (W, H) else camera.scaled(W, H)
    a0 = np.asarray(axis_cam, float)
    ray = cam.unproject(np.asarray(tep_px, float).reshape(1, 2))[0]
    if not (np.all(np.isfinite(ray)) and np.all(np.isfinite(a0)) and np.isfinite(distance_mm) and distance_mm > 1):
        return TrocarFitResult(False, "degenerate seed (TEP ray, axis or distance)")
    a0 = a0 / np.linalg.norm(a0)
    t0 = ray * float(distance_mm)
    if -(a0 @ t0) <= 0:
        a0 = mirror_axis(a0, t0)   # a seed facing away: its mirror faces the camera
        if -(a0 @ t0) <= 0:
            return TrocarFitResult(False, "the top face does not face the camera")
    m = trocar_model(D, g)
    f = 0.5 * (cam.fx + cam.fy)
    half = int(np.ceil(f * 1.6 * m.collar_r / float(distance_mm) + cfg.search_px + 8))
    img = _FitImage(rgb, cam.project(t0[None])[0], half)
    R0 = rotation_from_axis(a0)
    mu = _top_intensity(img, cam, R0, t0, m)
    if not np.isfinite(mu):
        return TrocarFitResult(False, "the hub is outside the image")
    min_step = cfg.min_edge * max(mu, 8.0)
    pts = _Points(m, cfg)
    seeds = [("given", a0)] + ([("mirror", mirror_axis(a0, t0))] if cfg.try_mirror and not refine_only else [])
    best, why, which = None, "", ""
    for name, a in seeds:
        if -(a @ t0) <= 0:
            continue
        pose, reason = _fit_from(img, cam, pts, rotation_from_axis(a), t0, cfg, min_step, refine_only)
        if pose is None:
            why = why or reason
            continue
        if best is None or pose.cost < best.cost:
            best, which = pose, name
    if best is None:
        return TrocarFitResult(False, why or "no seed converged")
    return _result(best, which, cam, a0, np.asarray(tep_px, float), D, cfg)


def _result(pose: _Pose, which: str, cam: CameraModel, a_seed: np.ndarray, tep_seed_px: np.ndarray, D: float,
            cfg: TrocarFitConfig) -> TrocarFitResult:
    axis = pose.R[:, 2]
    tep = cam.project(pose.t[None])[0]
    cov = pose.cov
    axis_std = float(np.degrees(np.sqrt(max(cov[3, 3] + cov[4, 4], 0.0))))
    J = _linearise(cam, pose.R, pose.t, np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]))[2][0]
    tep_cov = J @ cov @ J.T
    u = pose.t / np.linalg.norm(pose.t)
    res = TrocarFitResult(True, "", tep, axis, pose.t.copy(), axis_std, float(np.sqrt(np.trace(tep_cov))),
                          float(np.sqrt(max(u @ cov[:3, :3] @ u, 0.0))), pose.support, pose.residual_px,
                          hub_major_px(cam, pose.t, axis, D), which, pose.iterations)
    res.reason = _refuse_pose(res, a_seed, tep_seed_px, cfg)
    if not res.reason:                     # on the trocar: do the pixels pin its tilt down?
        res.reason = _refuse_tilt(res, cfg)
        res.weak = bool(res.reason)
    res.ok = not res.reason
    return res


def _refuse_pose(r: TrocarFitResult, a_seed: np.ndarray, tep_seed_px: np.ndarray, cfg: TrocarFitConfig) -> str:
    """Why the fit is not on the seeded trocar at all ("" when it is): too small, or moved far."""
    ang = float(np.degrees(np.arccos(np.clip(abs(r.axis_cam @ a_seed), -1, 1))))
    if r.hub_major_px is None or r.hub_major_px < cfg.min_major_px:
        return f"the hub is too small in the image ({r.hub_major_px or 0:.1f} px)"
    if r.seed == "given" and ang > cfg.max_seed_deg:
        return f"the fit moved {ang:.1f} deg away from the seed"
    if float(np.linalg.norm(r.tep_px - tep_seed_px)) > cfg.max_tep_shift_px:
        return "the fitted TEP moved far from the seed"
    return ""


def _refuse_tilt(r: TrocarFitResult, cfg: TrocarFitConfig) -> str:
    """Why the pixels do not pin the fit's tilt down ("" when they do): the edges' support, the
    collar's (the tilt's main cue) and the fit's axis standard deviation."""
    sup = min(r.support.get("lumen", 0.0), r.support.get("top", 0.0))
    if sup < cfg.min_support:
        return f"weak edge support (lumen {r.support.get('lumen', 0):.2f}, top {r.support.get('top', 0):.2f})"
    if r.support.get("collar", 0.0) < cfg.min_collar_support:
        return f"weak collar edge (support {r.support.get('collar', 0.0):.2f})"
    if r.axis_std_deg > cfg.max_axis_std_deg:
        return f"axis uncertain ({r.axis_std_deg:.2f} deg std)"
    return ""
