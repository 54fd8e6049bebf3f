"""Trocar-centred crops for the axis regressor, and the allocentric <-> egocentric conversion.

Pure numpy / OpenCV (no torch): the docking runtime uses this with the ONNX backend.

Crop geometry (pixel centres at integer coordinates, CONVENTIONS.md): a crop of ``size_px``
source pixels centred on ``centre_px`` is resampled to ``input_size`` x ``input_size``
network pixels; output pixel ``(i, j)`` samples the source point
``centre + ((i, j) - (N - 1) / 2) * size_px / N``, so the crop centre lands exactly between
the middle output pixels, whatever the sub-pixel TEP. Parts outside the image are black.

Allocentric targets (GDR-Net, CosyPose): a crop away from the image centre sees the trocar
obliquely, so the same crop appearance corresponds to different camera-frame rotations in
different places of the image. ``R_cam_view`` is the rotation taking the optical axis to the
ray through the crop centre (the minimal one, :func:`colibri_core.rotations.rotation_from_axis`);
the allocentric rotation is ``R_view_trocar = R_cam_view^T R_cam_trocar`` and the network's
allocentric output is rotated back by ``R_cam_trocar = R_cam_view R_view_trocar``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from colibri_core.camera import CameraModel, rescale_px
from colibri_core.rotations import rotation_from_axis

# ImageNet statistics (what a torchvision ResNet backbone expects), RGB order, on [0, 1] input;
# applied inside the model (AxisNet), listed in the export JSON.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class CropSpec:
    """How a crop is taken: ``size_px`` source pixels around the TEP, resampled to
    ``input_size`` network pixels (square)."""

    size_px: float = 256.0
    input_size: int = 128

    def __post_init__(self) -> None:
        if not self.size_px > 1:
            raise ValueError(f"crop size must be > 1 px, got {self.size_px}")
        if int(self.input_size) < 8:
            raise ValueError(f"network input size must be >= 8 px, got {self.input_size}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class CropJitter:
    """Training jitter of the crop window: the centre moves by up to ``shift_frac`` of the crop
    size (uniform in a disc), the size scales by ``exp(U(-log_scale, log_scale))``."""

    shift_frac: float = 0.1
    log_scale: float = 0.15

    def sample(self, rng: np.random.Generator, spec: CropSpec) -> tuple[np.ndarray, float]:
        """(centre offset in source px, crop size in source px)."""
        r = spec.size_px * self.shift_frac * np.sqrt(rng.uniform())
        phi = rng.uniform(0.0, 2 * np.pi)
        size = spec.size_px * float(np.exp(rng.uniform(-self.log_scale, self.log_scale))) \
            if self.log_scale > 0 else spec.size_px
        return np.array([r * np.cos(phi), r * np.sin(phi)]), size


def crop_affine(centre_px: np.ndarray, size_px: float, input_size: int) -> np.ndarray:
    """2x3 affine mapping network pixels (u, v) to source pixels (pixel-centre convention)."""
    s = float(size_px) / int(input_size)
    c = np.asarray(centre_px, dtype=float).reshape(2)
    off = c - s * (int(input_size) - 1) / 2.0
    return np.array([[s, 0.0, off[0]], [0.0, s, off[1]]])


def crop_to_image_px(crop_px: np.ndarray, centre_px: np.ndarray, size_px: float, input_size: int) -> np.ndarray:
    """Network pixels (N, 2) -> source pixels (N, 2)."""
    A = crop_affine(centre_px, size_px, input_size)
    p = np.asarray(crop_px, dtype=float).reshape(-1, 2)
    return p @ A[:, :2].T + A[:, 2]


def image_to_crop_px(image_px: np.ndarray, centre_px: np.ndarray, size_px: float, input_size: int) -> np.ndarray:
    """Source pixels (N, 2) -> network pixels (N, 2)."""
    A = crop_affine(centre_px, size_px, input_size)
    p = np.asarray(image_px, dtype=float).reshape(-1, 2)
    return (p - A[:, 2]) / A[0, 0]


def extract_crop(image: np.ndarray, centre_px: np.ndarray, size_px: float, input_size: int) -> np.ndarray:
    """The (input_size, input_size[, C]) crop of ``image`` around ``centre_px`` (bilinear, or
    area-averaged when shrinking a lot; outside the image is 0)."""
    import cv2

    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise ValueError(f"expected an (H, W) or (H, W, C) image, got shape {img.shape}")
    c = np.asarray(centre_px, dtype=float).reshape(2)
    if not np.all(np.isfinite(c)):
        raise ValueError(f"crop centre must be finite, got {c.tolist()}")
    n = int(input_size)
    f = int(np.floor(float(size_px) / n / 1.5))
    if f >= 2:
        # shrinking a lot: cut the window (zero padded), area-average it by the integer factor
        # f (exact: small pixel k covers source pixels k*f .. k*f + f - 1), then sample bilinearly
        half = 0.5 * float(size_px) + 2 * f
        x0 = int(np.floor(c[0] - half)) // f * f
        y0 = int(np.floor(c[1] - half)) // f * f
        w = (int(np.ceil(c[0] + half)) - x0) // f * f + f
        h = (int(np.ceil(c[1] + half)) - y0) // f * f + f
        window = _padded_window(img, x0, y0, w, h)
        src = cv2.resize(window, (w // f, h // f), interpolation=cv2.INTER_AREA)
        c = rescale_px(c - np.array([x0, y0]), f, inverse=True)
        A = crop_affine(c, float(size_px) / f, n)
    else:
        src = img
        A = crop_affine(c, size_px, n)
    return cv2.warpAffine(src, A, (n, n), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _padded_window(img: np.ndarray, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """``img[y0:y0+h, x0:x0+w]`` with zeros where the window leaves the image."""
    H, W = img.shape[:2]
    out = np.zeros((h, w) + img.shape[2:], dtype=img.dtype)
    sx0, sy0, sx1, sy1 = max(0, x0), max(0, y0), min(W, x0 + w), min(H, y0 + h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = img[sy0:sy1, sx0:sx1]
    return out


def crop_to_input(crop_rgb: np.ndarray) -> np.ndarray:
    """uint8 (N, N, 3) RGB -> float32 (3, N, N) in [0, 1], the network input (the ImageNet
    mean / std normalisation is inside the model, so ONNX and torch take the same input)."""
    x = np.asarray(crop_rgb)
    if x.ndim != 3 or x.shape[2] != 3:
        raise ValueError(f"expected an RGB crop (N, N, 3), got shape {x.shape}")
    return np.ascontiguousarray(x.transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0)


# ----------------------------------------------------------------------------- allocentric


def view_rotation(camera: CameraModel, centre_px: np.ndarray) -> np.ndarray:
    """``R_cam_view``: the minimal rotation taking the optical axis (+Z) to the ray through the
    crop centre (undistorted with the camera's model). Shape (3, 3), or (N, 3, 3) for (N, 2)."""
    c = np.asarray(centre_px, dtype=float)
    rays = camera.unproject(c.reshape(-1, 2))
    Rs = np.stack([rotation_from_axis(r) for r in rays])
    return Rs[0] if c.ndim == 1 else Rs


def allocentric_from_egocentric(R_cam_obj: np.ndarray, R_cam_view: np.ndarray) -> np.ndarray:
    """``R_view_obj = R_cam_view^T R_cam_obj`` (batched over leading dimensions)."""
    return np.swapaxes(np.asarray(R_cam_view, float), -1, -2) @ np.asarray(R_cam_obj, float)


def egocentric_from_allocentric(R_view_obj: np.ndarray, R_cam_view: np.ndarray) -> np.ndarray:
    """``R_cam_obj = R_cam_view R_view_obj`` (batched over leading dimensions)."""
    return np.asarray(R_cam_view, float) @ np.asarray(R_view_obj, float)


# mirror of the image about the vertical line through the crop centre = x -> -x in the
# target frame; ``M R M`` is a proper rotation whose Z column is the mirrored axis
MIRROR_X = np.diag([-1.0, 1.0, 1.0])


def mirror_rotation(R: np.ndarray) -> np.ndarray:
    """The rotation seen in a horizontally mirrored crop: ``M R M`` with ``M = diag(-1, 1, 1)``."""
    return MIRROR_X @ np.asarray(R, float) @ MIRROR_X
