"""Synthetic calibration data with known truth.

A ChArUco board drawn by ``board.generateImage`` is mapped into the camera through the exact
plane-to-image homography of a known pose, and the camera's lens distortion is applied by a
remap: for each (super-sampled) output pixel the undistorted ray is found with
:meth:`CameraModel.normalized` (OpenCV's iterative undistortion), intersected with the board
plane and looked up in the board texture. One remap, no double interpolation; the result is
area-averaged from a 3x super-sampled grid, so edges are anti-aliased and unbiased.

Camera poses come from the simulated robot: ``T_base_cam = Kinematics.forward(q) @ T_tool_cam``
with a board fixed in the robot base frame where the camera sees it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel, rescale_px
from colibri_core.kinematics import Kinematics
from colibri_core.transforms import compose, invert_T, make_T, rot_x, rot_y
from colibri_dock.calibration.board import BoardSpec
from colibri_dock.calibration.poses import PoseRecord, append_pose_record, pose_set
from colibri_dock.cameras.base import Camera, Frame

TRUTH_DIR = "truth"


@dataclass
class RenderOptions:
    """Image formation of a synthetic view."""

    supersample: int = 2  # output pixels are the area mean of supersample^2 samples
    noise_sigma: float = 0.0  # Gaussian pixel noise, grey levels (0..255)
    blur_sigma_px: float = 0.0  # Gaussian blur before noise, output pixels
    black: int = 25  # grey level of the printed black
    white: int = 230  # grey level of the paper
    background: int = 90  # grey level around the board plate
    margin_squares: float = 1.0  # white margin around the squares, in squares
    texture_density: float = 1.0  # texels per super-sample at the viewing distance


def _undistorted_rays(camera: CameraModel, us: np.ndarray, vs: np.ndarray, step: float = 4.0) -> np.ndarray:
    """Rays ``(x, y, 1)`` of the pixel grid ``us x vs``: :meth:`CameraModel.normalized` (exact
    iterative undistortion) on a grid every ``step`` px with a margin, interpolated by cubic
    splines (the lens map is smooth: the interpolation error is below 1e-4 px)."""
    from scipy.ndimage import map_coordinates

    gu = np.arange(us.min() - 10 * step, us.max() + 11 * step, step)  # spline boundary effects decay
    gv = np.arange(vs.min() - 10 * step, vs.max() + 11 * step, step)
    guu, gvv = np.meshgrid(gu, gv)
    gxy = camera.normalized(np.stack([guu.ravel(), gvv.ravel()], axis=1)).reshape(len(gv), len(gu), 2)
    iu = (us - gu[0]) / step
    iv = (vs - gv[0]) / step
    ivv, iuu = np.meshgrid(iv, iu, indexing="ij")
    coords = np.stack([ivv.ravel(), iuu.ravel()])
    x = map_coordinates(gxy[..., 0], coords, order=3, mode="nearest")
    y = map_coordinates(gxy[..., 1], coords, order=3, mode="nearest")
    return np.stack([x, y, np.ones_like(x)], axis=1)


class BoardRenderer:
    """Draws one board into one camera from any pose ``T_cam_board``."""

    def __init__(self, spec: BoardSpec, camera: CameraModel, options: RenderOptions | None = None,
                 distance_mm: float = 55.0) -> None:
        self.spec = spec
        self.distance_mm = float(distance_mm)
        self.camera = camera
        self.options = options or RenderOptions()
        s = int(self.options.supersample)
        if s < 1:
            raise ValueError("supersample must be >= 1")
        # undistorted normalised coordinates of every super-sampled pixel centre (computed once)
        W, H = camera.width, camera.height
        us = rescale_px(np.arange(W * s), s, inverse=True)
        vs = rescale_px(np.arange(H * s), s, inverse=True)
        self._rays = _undistorted_rays(camera, us, vs)  # (H*s*W*s, 3)
        self._shape = (H * s, W * s)
        self._texture, self._ppm, self._margin_mm = self._make_texture()

    def _make_texture(self) -> tuple[np.ndarray, float, float]:
        """Board image with about one texel per super-sample at the typical viewing distance
        (bilinear lookup is then a proper tent filter, no aliasing); whole texels per square."""
        spec, o = self.spec, self.options
        px_per_mm_cam = self.camera.fx * o.supersample / self.distance_mm
        px_per_square = int(np.clip(np.round(px_per_mm_cam * spec.square_mm * o.texture_density), 20, 600))
        ppm = px_per_square / spec.square_mm
        margin_px = int(round(o.margin_squares * px_per_square))
        size = (spec.cols * px_per_square + 2 * margin_px, spec.rows * px_per_square + 2 * margin_px)
        img = spec.make_board().generateImage(size, marginSize=margin_px, borderBits=1)
        tex = (o.black + (img.astype(np.float32) / 255.0) * (o.white - o.black)).astype(np.float32)
        return tex, ppm, margin_px / ppm

    def render(self, T_cam_board: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """RGB uint8 image of the board seen from ``T_cam_board``."""
        import cv2

        o = self.options
        T = np.asarray(T_cam_board, dtype=float)
        H_n = np.stack([T[:3, 0], T[:3, 1], T[:3, 3]], axis=1)  # (X, Y, 1) -> ~(x, y, 1)
        plane = self._rays @ np.linalg.inv(H_n).T  # ~(X, Y, 1) / depth
        w = plane[:, 2]
        front = w > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            X = np.where(front, plane[:, 0] / w, -1e6)
            Y = np.where(front, plane[:, 1] / w, -1e6)
        # board mm -> texture pixel (centre of texel (0, 0) is at (0.5 / ppm - margin) mm)
        map_x = ((X + self._margin_mm) * self._ppm - 0.5).astype(np.float32).reshape(self._shape)
        map_y = ((Y + self._margin_mm) * self._ppm - 0.5).astype(np.float32).reshape(self._shape)
        big = cv2.remap(self._texture, map_x, map_y, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=float(o.background))
        s = int(o.supersample)
        img = big if s == 1 else big.reshape(self.camera.height, s, self.camera.width, s).mean(axis=(1, 3))
        if o.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), o.blur_sigma_px)
        if o.noise_sigma > 0:
            rng = rng or np.random.default_rng(0)
            img = img + rng.normal(0.0, o.noise_sigma, img.shape)
        grey = np.clip(np.round(img), 0, 255).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)


def render_board_warp(spec: BoardSpec, camera: CameraModel, T_cam_board: np.ndarray,
                      options: RenderOptions | None = None, supersample: int = 4, texels_per_mm: float = 30.0,
                      rng: np.random.Generator | None = None) -> np.ndarray:
    """An independent renderer (no lens distortion): ``cv2.warpPerspective`` of the board image by
    the plane-to-image homography ``K_s [r1 r2 t] A`` on a ``supersample``-times finer grid, then
    the block mean. ``A`` maps texel centres to board mm, ``K_s`` is ``K`` on the fine grid (pixel
    centres kept). It shares no code with :class:`BoardRenderer`, so their agreement checks both."""
    import cv2

    if camera.has_distortion:
        raise ValueError("render_board_warp draws without lens distortion; use BoardRenderer")
    o = options or RenderOptions()
    margin_px = int(round(o.margin_squares * spec.square_mm * texels_per_mm))
    size = (int(round(spec.size_mm[0] * texels_per_mm)) + 2 * margin_px,
            int(round(spec.size_mm[1] * texels_per_mm)) + 2 * margin_px)
    tex = spec.make_board().generateImage(size, marginSize=margin_px, borderBits=1).astype(np.float32)
    tex = o.black + tex / 255.0 * (o.white - o.black)
    margin_mm = margin_px / texels_per_mm
    A = np.array([[1 / texels_per_mm, 0, 0.5 / texels_per_mm - margin_mm],
                  [0, 1 / texels_per_mm, 0.5 / texels_per_mm - margin_mm], [0, 0, 1]])
    Ks = camera.scaled(camera.width * supersample, camera.height * supersample).K
    T = np.asarray(T_cam_board, dtype=float)
    if T[2, 3] <= 0:
        raise ValueError("the board must be in front of the camera")
    H = Ks @ np.stack([T[:3, 0], T[:3, 1], T[:3, 3]], axis=1) @ A
    big = cv2.warpPerspective(tex, H, (camera.width * supersample, camera.height * supersample),
                              flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float(o.background))
    img = big.reshape(camera.height, supersample, camera.width, supersample).mean(axis=(1, 3))
    if o.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), o.blur_sigma_px)
    if o.noise_sigma > 0:
        img = img + (rng or np.random.default_rng(0)).normal(0.0, o.noise_sigma, img.shape)
    grey = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return np.repeat(grey[:, :, None], 3, axis=2)


def random_view_poses(spec: BoardSpec, camera: CameraModel, n: int, rng: np.random.Generator,
                      board_width_px: float = 700.0, distance_range: tuple[float, float] = (0.8, 1.3),
                      tilt_max_rad: float = 0.75, roll_max_rad: float = 0.6, spread: float = 0.15) -> list[np.ndarray]:
    """``n`` hand-held-style views ``T_cam_board``: the board centre on a ray through a random pixel
    within ``spread`` of the image centre (fraction of the size), at a distance where the board
    is about ``board_width_px`` wide (times a factor in ``distance_range``), tilted by up to
    ``tilt_max_rad`` about a random in-plane axis and rolled by up to ``roll_max_rad``."""
    from scipy.spatial.transform import Rotation

    d_mid = camera.fx * spec.size_mm[0] / board_width_px
    out = []
    for _ in range(n):
        u = (0.5 + rng.uniform(-spread, spread)) * camera.width
        v = (0.5 + rng.uniform(-spread, spread)) * camera.height
        ray = np.linalg.solve(camera.K, [u, v, 1.0])
        centre = ray / ray[2] * d_mid * rng.uniform(*distance_range)
        axis = rng.normal(size=2)
        axis = np.append(axis / np.linalg.norm(axis), 0.0)
        R = (Rotation.from_rotvec(axis * rng.uniform(0.1 * tilt_max_rad, tilt_max_rad)).as_matrix()
             @ Rotation.from_rotvec([0.0, 0.0, rng.uniform(-roll_max_rad, roll_max_rad)]).as_matrix())
        out.append(make_T(R, centre - R @ spec.centre_mm))
    return out


def place_board(kinematics: Kinematics, T_tool_cam: np.ndarray, spec: BoardSpec,
                distance_mm: float = 55.0, q_start: np.ndarray | None = None,
                tilt_rad: tuple[float, float] = (0.12, -0.08)) -> np.ndarray:
    """``T_base_board`` of a board whose centre is ``distance_mm`` ahead of the camera at
    ``q_start`` (home by default), facing the camera, slightly tilted (so no view is exactly
    fronto-parallel)."""
    q0 = np.asarray(kinematics.config.home_position if q_start is None else q_start, dtype=float)
    T_base_cam = compose(kinematics.forward(q0), T_tool_cam)
    centre_base = T_base_cam[:3, 3] + distance_mm * T_base_cam[:3, 2]
    R_base_board = T_base_cam[:3, :3] @ rot_x(tilt_rad[0]) @ rot_y(tilt_rad[1])
    return make_T(R_base_board, centre_base - R_base_board @ spec.centre_mm)


def perturb_T(T: np.ndarray, translation_mm: float, rotation_rad: float, rng: np.random.Generator) -> np.ndarray:
    """``T`` moved by ``translation_mm`` and rotated by ``rotation_rad`` about random directions
    (e.g. a truth hand-eye that differs from the nominal mount)."""
    from scipy.spatial.transform import Rotation

    d = rng.normal(size=3)
    axis = rng.normal(size=3)
    dT = make_T(Rotation.from_rotvec(rotation_rad * axis / np.linalg.norm(axis)).as_matrix(),
                translation_mm * d / np.linalg.norm(d))
    return compose(np.asarray(T, float), dT)


@dataclass
class SyntheticSet:
    """What :func:`make_synthetic_set` wrote (and the truth it used)."""

    folder: Path
    camera: CameraModel
    T_tool_cam: np.ndarray
    T_base_board: np.ndarray
    spec: BoardSpec
    records: list[PoseRecord] = field(default_factory=list)
    T_cam_board: list[np.ndarray] = field(default_factory=list)


def make_synthetic_set(
    folder: str | Path,
    camera: CameraModel,
    T_tool_cam: np.ndarray,
    spec: BoardSpec,
    n_poses: int = 20,
    seed: int = 0,
    options: RenderOptions | None = None,
    kinematics: Kinematics | None = None,
    distance_mm: float = 55.0,
    tilt_max_rad: float = 0.35,
    qs: list[np.ndarray] | None = None,
) -> SyntheticSet:
    """Render a calibration set: ``NNNNNN.png`` + ``poses.jsonl`` (the format of
    ``calibrate record``) + ``truth/`` (camera.yaml, hand_eye.yaml, board.yaml, synth.json).

    ``qs`` overrides the pose set (e.g. a degenerate one); otherwise :func:`pose_set` aims the
    camera at the board from ``n_poses`` poses spanning both tilt axes. Joints are quantized
    to the encoder resolution, and images are rendered from the quantized joints.
    """
    from colibri_core.dataset import write_png

    folder = Path(folder)
    _prepare_folder(folder)
    poses_path = folder / "poses.jsonl"
    kin = kinematics or Kinematics()
    T_base_board = place_board(kin, T_tool_cam, spec, distance_mm)
    target_base = compose(T_base_board, make_T(t=spec.centre_mm))[:3, 3]
    if qs is None:
        qs = pose_set(kin, T_tool_cam, target_base, n_poses=n_poses, tilt_max_rad=tilt_max_rad,
                      aim_spread_mm=0.2 * min(spec.size_mm), seed=seed)
    out = SyntheticSet(folder, camera, np.asarray(T_tool_cam, float), T_base_board, spec)
    for i, q in enumerate(qs):
        q = kin.quantize(q)
        T_base_tool = kin.forward(q)
        out.records.append(PoseRecord(image=f"{i:06d}.png", q=q, T_base_tool=T_base_tool, index=i))
        out.T_cam_board.append(compose(invert_T(compose(T_base_tool, T_tool_cam)), T_base_board))
    # the truth first: an interrupted generation can then be recognised and regenerated
    o = options or RenderOptions()
    write_truth(folder, camera, T_tool_cam, T_base_board, {
        "board": str(spec), "seed": seed, "n_poses": len(qs), "distance_mm": distance_mm,
        "render": dict(o.__dict__),
        "T_cam_board": {r.image: T.tolist() for r, T in zip(out.records, out.T_cam_board, strict=True)},
    })
    renderer = BoardRenderer(spec, camera, o, distance_mm)
    rng = np.random.default_rng(seed)
    for rec, T_cam_board in zip(out.records, out.T_cam_board, strict=True):
        write_png(folder / rec.image, renderer.render(T_cam_board, rng))
        append_pose_record(poses_path, rec)
    return out


class SyntheticBoardCamera(Camera):
    """A :class:`colibri_dock.cameras.base.Camera` that renders the board from the robot's
    current pose (``pose_fn() -> T_base_tool``, e.g. ``SimRobot.true_tool_pose``), so
    ``calibrate record`` can be run and tested end to end against known truth."""

    def __init__(self, pose_fn, renderer: BoardRenderer, T_tool_cam: np.ndarray, T_base_board: np.ndarray,
                 clock=None, seed: int = 0) -> None:
        self.pose_fn = pose_fn
        self.renderer = renderer
        self.T_tool_cam = np.asarray(T_tool_cam, float)
        self.T_base_board = np.asarray(T_base_board, float)
        self.width, self.height = renderer.camera.size
        self.clock = clock
        self._rng = np.random.default_rng(seed)
        self._index = 0

    def read(self):
        import time

        T_cam_board = compose(invert_T(compose(self.pose_fn(), self.T_tool_cam)), self.T_base_board)
        rgb = self.renderer.render(T_cam_board, self._rng)
        t = self.clock.now() if self.clock is not None else time.monotonic()
        self._index += 1
        return Frame(rgb=rgb, timestamp=t, index=self._index - 1)

    def close(self) -> None:
        pass


def write_truth(folder: str | Path, camera: CameraModel, T_tool_cam: np.ndarray, T_base_board: np.ndarray,
                meta: dict) -> None:
    """``truth/`` of a synthetic set: camera.yaml, hand_eye.yaml (T_tool_cam), board.yaml
    (T_base_board), synth.json (``meta`` + the transforms)."""
    from colibri_core.dataset import atomic_write_json
    from colibri_core.transforms import save_transform_yaml

    truth = Path(folder) / TRUTH_DIR
    camera.to_yaml(truth / "camera.yaml")
    save_transform_yaml(truth / "hand_eye.yaml", T_tool_cam, "T_tool_cam", extra={"method": "synthetic truth"})
    save_transform_yaml(truth / "board.yaml", T_base_board, "T_base_board")
    atomic_write_json(truth / "synth.json", {**meta, "T_tool_cam": np.asarray(T_tool_cam).tolist(),
                                             "T_base_board": np.asarray(T_base_board).tolist()})


class SyntheticSetError(ValueError):
    """The output folder of a synthetic set holds other files."""


def _prepare_folder(folder: Path) -> None:
    """Create ``folder``, or clear the previous synthetic set in it (its images, poses and
    truth); refuse a non-empty folder that is not a synthetic set, so nothing else is lost."""
    if folder.exists() and not folder.is_dir():
        raise SyntheticSetError(f"{folder}: exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    entries = list(folder.iterdir())
    if not entries:
        return
    if not (folder / TRUTH_DIR / "synth.json").is_file():
        raise SyntheticSetError(f"{folder}: folder is not empty and holds no synthetic calibration set "
                                "(choose an empty or new folder)")
    meta = json.loads((folder / TRUTH_DIR / "synth.json").read_text())
    for name in meta.get("T_cam_board", {}):
        (folder / name).unlink(missing_ok=True)
    (folder / "poses.jsonl").unlink(missing_ok=True)
    for f in (folder / TRUTH_DIR).iterdir():
        f.unlink()


def load_truth(folder: str | Path) -> dict:
    """The truth of a synthetic set: camera (CameraModel), T_tool_cam, T_base_board, T_cam_board."""
    from colibri_core.transforms import load_transform_yaml

    truth = Path(folder) / TRUTH_DIR
    meta = json.loads((truth / "synth.json").read_text())
    return {
        "camera": CameraModel.from_yaml(truth / "camera.yaml"),
        "T_tool_cam": load_transform_yaml(truth / "hand_eye.yaml", "T_tool_cam"),
        "T_base_board": load_transform_yaml(truth / "board.yaml", "T_base_board"),
        "T_cam_board": {k: np.array(v) for k, v in meta["T_cam_board"].items()},
        "board": meta["board"],
    }
