"""Image post-processing in numpy/OpenCV: background compositing, the camera's lens distortion
(applied to the undistorted render, which Blender cannot distort), and seeded sensor effects."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colibri_core.camera import CameraModel


@dataclass
class DistortionWarp:
    """Maps an undistorted render (camera ``render_camera``, ``margin`` px larger on every side)
    onto the distorted output image of ``camera``.

    For every output pixel the map holds where its ray lands in the undistorted render:
    ``K_render [undistort(u, v), 1]`` (``CameraModel.normalized``, OpenCV's iterative
    undistortion), so the output shows exactly what a camera with this distortion sees.
    """

    camera: CameraModel
    render_camera: CameraModel
    margin: tuple[int, int]
    map_x: np.ndarray | None
    map_y: np.ndarray | None

    @classmethod
    def for_camera(cls, camera: CameraModel, apply: bool = True) -> DistortionWarp:
        K = camera.K
        if not (apply and camera.has_distortion):
            return cls(camera, CameraModel(K, camera.width, camera.height), (0, 0), None, None)
        W, H = camera.width, camera.height
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        xy = camera.normalized(np.stack([uu.ravel(), vv.ravel()], axis=1))
        u_und = K[0, 0] * xy[:, 0] + K[0, 1] * xy[:, 1] + K[0, 2]
        v_und = K[1, 1] * xy[:, 1] + K[1, 2]
        mx = int(np.ceil(max(0.0, -u_und.min(), u_und.max() - (W - 1)))) + 2
        my = int(np.ceil(max(0.0, -v_und.min(), v_und.max() - (H - 1)))) + 2
        K_r = K.copy()
        K_r[0, 2] += mx
        K_r[1, 2] += my
        render_cam = CameraModel(K_r, W + 2 * mx, H + 2 * my)
        map_x = (u_und + mx).reshape(H, W).astype(np.float32)
        map_y = (v_und + my).reshape(H, W).astype(np.float32)
        return cls(camera, render_cam, (mx, my), map_x, map_y)

    @property
    def active(self) -> bool:
        return self.map_x is not None

    def apply(self, img: np.ndarray, nearest: bool = False) -> np.ndarray:
        if not self.active:
            return img
        import cv2

        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(img, self.map_x, self.map_y, interp, borderMode=cv2.BORDER_REPLICATE)


def composite(rgba_linear: np.ndarray, background_linear: np.ndarray | None) -> np.ndarray:
    """Premultiplied linear RGBA over a linear RGB background (black when None)."""
    rgb, a = rgba_linear[..., :3], rgba_linear[..., 3:4]
    if background_linear is None:
        return rgb
    return rgb + (1.0 - np.clip(a, 0.0, 1.0)) * background_linear


def apply_post_effects(srgb: np.ndarray, post: dict | None) -> np.ndarray:
    """sRGB float (H, W, 3) in [0, 1] -> uint8, with the frame's seeded blur, noise and JPEG."""
    import cv2

    img = np.asarray(srgb, dtype=np.float32)
    post = post or {}
    sigma = float(post.get("blur_sigma_px", 0.0))
    if sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    noise = float(post.get("noise_std", 0.0))
    if noise > 0:
        rng = np.random.default_rng(int(post.get("noise_seed", 0)))
        img = img + rng.normal(0.0, noise, size=img.shape).astype(np.float32)
    out = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
    quality = int(post.get("jpeg_quality", 0))
    if quality > 0:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out
