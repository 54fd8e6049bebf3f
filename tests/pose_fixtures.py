"""Tiny synthetic trocar frames whose appearance encodes the axis (for the pose tests and
benchmarks): a collar disc, the hub's side wall, the hub's top ring and the dark lumen, each
the exact perspective projection of circles in the trocar frame, drawn with sub-pixel
anti-aliased polygons. Written in the dataset layout with ``DatasetWriter``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.dataset import DatasetWriter, FrameLabel
from colibri_core.rotations import rotation_from_axis
from colibri_core.transforms import make_T

HUB_RADIUS_MM = 1.0
HUB_HEIGHT_MM = 1.1
COLLAR_RADIUS_MM = 1.3
LUMEN_RADIUS_MM = 0.35


def tiny_camera(width: int = 128, height: int = 96, f: float = 260.0) -> CameraModel:
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    return CameraModel(K, width, height)


def _circle(radius: float, z: float, n: int = 72) -> np.ndarray:
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.stack([radius * np.cos(a), radius * np.sin(a), np.full(n, z)], axis=1)


def _poly(img: np.ndarray, uv: np.ndarray, colour, convex_hull: bool = False) -> None:
    pts = np.round(np.asarray(uv) * 16).astype(np.int32)
    if convex_hull:
        pts = cv2.convexHull(pts)
    cv2.fillPoly(img, [pts.reshape(-1, 1, 2)], colour, lineType=cv2.LINE_AA, shift=4)


def render_trocar(camera: CameraModel, T_cam_trocar: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """An RGB frame of the trocar at ``T_cam_trocar`` on a noisy reddish background."""
    H, W = camera.height, camera.width
    base = rng.uniform(120, 200, size=3) * np.array([1.0, 0.55, 0.5])
    img = np.clip(base + rng.normal(0, 6, size=(H, W, 3)), 0, 255).astype(np.uint8)
    img = cv2.GaussianBlur(img, (3, 3), 0)

    def proj(p):
        return camera.project_T(T_cam_trocar, p)

    collar = proj(_circle(COLLAR_RADIUS_MM, -HUB_HEIGHT_MM))
    hub_bottom = proj(_circle(HUB_RADIUS_MM, -HUB_HEIGHT_MM))
    hub_top = proj(_circle(HUB_RADIUS_MM, 0.0))
    lumen = proj(_circle(LUMEN_RADIUS_MM, 0.0))
    _poly(img, collar, (90, 90, 100))
    _poly(img, np.concatenate([hub_bottom, hub_top]), (150, 150, 160), convex_hull=True)
    _poly(img, hub_top, (225, 225, 235))
    _poly(img, lumen, (20, 20, 25))
    # a small notch on the rim (at trocar +X) would make roll observable; leave it out: the
    # trocar is symmetric and roll must not matter
    return img


def random_pose(camera: CameraModel, rng: np.random.Generator, max_tilt_deg: float = 50.0,
                depth_mm: tuple[float, float] = (16.0, 22.0), margin_px: float = 20.0) -> np.ndarray:
    """A trocar pose: TEP anywhere in the image (minus a margin), axis within ``max_tilt_deg`` of
    the direction back to the camera, random roll."""
    u = rng.uniform(margin_px, camera.width - 1 - margin_px)
    v = rng.uniform(margin_px, camera.height - 1 - margin_px)
    ray = camera.unproject(np.array([[u, v]]))[0]
    t = ray * rng.uniform(*depth_mm) / ray[2]
    towards_cam = -ray
    tilt = np.deg2rad(max_tilt_deg) * np.sqrt(rng.uniform())
    R0 = rotation_from_axis(towards_cam)
    phi = rng.uniform(0, 2 * np.pi)
    local = np.array([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.cos(tilt)])
    axis = R0 @ local
    R = rotation_from_axis(axis, roll=rng.uniform(-np.pi, np.pi))
    return make_T(R, t)


def make_pose_dataset(root: str | Path, n: int, seed: int = 0, camera: CameraModel | None = None,
                      max_tilt_deg: float = 50.0, sequence: bool = False) -> Path:
    """Write ``n`` frames with TEP and axis labels. ``sequence=True`` makes a slowly moving
    trocar (consecutive frames, small pose changes) for the temporal-filter paths."""
    camera = camera or tiny_camera()
    rng = np.random.default_rng(seed)
    root = Path(root)
    w = DatasetWriter(root, {"generator": "tests.pose_fixtures", "camera": camera.to_dict(), "seed": seed,
                             "frame_count": n})
    T = random_pose(camera, rng, max_tilt_deg)
    for i in range(n):
        if sequence and i > 0:
            from colibri_core.transforms import rot_x, rot_y

            dR = rot_x(rng.normal(0, 0.01)) @ rot_y(rng.normal(0, 0.01))
            T = make_T(T[:3, :3] @ dR, T[:3, 3] + rng.normal(0, 0.02, 3))
        elif i > 0:
            T = random_pose(camera, rng, max_tilt_deg)
        img = render_trocar(camera, T, rng)
        tep = camera.project(T[:3, 3].reshape(1, 3))[0]
        label = FrameLabel(frame_id=i, files={}, tep_px=tep.tolist(), tep_visible=True,
                           R_cam_trocar=T[:3, :3].tolist(), t_cam_trocar_mm=T[:3, 3].tolist(),
                           axis_cam=T[:3, 2].tolist(), seed=seed, params={"sequence": "s0"} if sequence else {})
        w.write_frame(label, image=img)
    return root
