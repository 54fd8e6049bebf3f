"""Camera intrinsics from ChArUco images: detection, ``cv2.calibrateCamera``, a second pass.

Pass 1 detects the corners without intrinsics (OpenCV then interpolates the chessboard
corners from the markers by a homography, which ignores lens distortion) and calibrates.
Pass 2 detects again with the pass-1 intrinsics (corner interpolation through the distorted
lens, so more corners are found, and correctly, near the image border) and calibrates from
the pass-1 result. Both passes refine every corner with ``cornerSubPix``
(see :func:`colibri_dock.calibration.board.refine_corners`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.dataset import read_rgb
from colibri_dock.calibration.board import BoardDetector, BoardSpec, Detection

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


TANGENTIAL_Z = 3.0  # "auto": p1, p2 kept when one is at least this many standard deviations from 0


class CalibrationError(ValueError):
    """Calibration input is unusable (too few images, inconsistent sizes, ...)."""


@dataclass
class ImageResult:
    name: str
    n_corners: int
    error_px: float | None = None  # RMS reprojection error of this image (None if not used)


@dataclass
class IntrinsicsResult:
    camera: CameraModel
    rms_px: float
    images: list[ImageResult] = field(default_factory=list)
    not_found: list[str] = field(default_factory=list)  # board not found / too few corners
    std_K: np.ndarray | None = None  # standard deviations of fx, fy, cx, cy (px)
    passes: int = 2
    tangential: bool = True  # p1, p2 estimated (else held at 0)
    tangential_z: float | None = None  # max |p| / std(p) of the fit with p1, p2 free (the "auto" test)

    @property
    def used(self) -> list[ImageResult]:
        return [r for r in self.images if r.error_px is not None]

    def summary_extra(self, board: str) -> dict:
        """Extra fields for the FileStorage YAML next to the camera model."""
        used = self.used
        return {
            "rms_reprojection_error_px": float(self.rms_px),
            "per_image_error_px": np.array([[r.error_px for r in used]], dtype=np.float64),
            "per_image_corners": np.array([[r.n_corners for r in used]], dtype=np.int32),
            "images_used": " ".join(r.name for r in used),
            "images_not_found": " ".join(self.not_found),
            "board": board,
            "n_images": len(used),
        }


def list_images(folder: str | Path) -> list[Path]:
    """Image files of a folder, sorted by name; a clear error for a missing or empty folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: image folder not found")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise CalibrationError(f"{folder}: no images (*.png, *.jpg, ...) in the folder")
    return files


def read_image(path: Path) -> np.ndarray:
    """RGB uint8 image; a clear error for an unreadable file."""
    return read_rgb(path, CalibrationError)


def _calibrate(detections: list[Detection], spec: BoardSpec, size: tuple[int, int],
               flags: int, initial: CameraModel | None):
    import cv2

    obj = [spec.corners_mm()[d.ids].astype(np.float32).reshape(-1, 1, 3) for d in detections]
    img = [d.pixels.astype(np.float32).reshape(-1, 1, 2) for d in detections]
    K0 = None if initial is None else initial.K.copy()
    dist0 = None if initial is None else initial.dist.reshape(1, 5).copy()
    if initial is not None:
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, _rv, _tv, std_intr, _std_extr, per_view = cv2.calibrateCameraExtended(
        obj, img, size, K0, dist0, flags=flags, criteria=criteria)
    return float(rms), K, np.asarray(dist).reshape(-1)[:5], np.asarray(per_view).reshape(-1), \
        np.asarray(std_intr).reshape(-1)


def calibrate_intrinsics(
    images: list[tuple[str, np.ndarray]],
    spec: BoardSpec,
    min_corners: int = 8,
    min_images: int = 4,
    fix_k3: bool = True,
    tangential: str = "auto",
    progress=None,
    corners: str = "subpix",
) -> IntrinsicsResult:
    """Calibrate a camera from ``(name, RGB image)`` pairs showing the ChArUco board.

    Images where fewer than ``min_corners`` corners are found are listed in ``not_found``;
    fewer than ``min_images`` usable images raise :class:`CalibrationError`. ``fix_k3`` keeps
    k3 = 0 (the usual choice for a narrow-field lens, where k3 is not observable).

    ``tangential``: ``"auto"`` (default) fits p1, p2 and keeps them only when one differs from 0
    by at least ``TANGENTIAL_Z`` of its standard deviations, else refits with p1 = p2 = 0: the
    principal point trades off against p1, p2, and a spurious tangential term moves it by
    several times its own uncertainty (benchmarks/results/calib.md); ``"estimate"`` always fits
    them, ``"zero"`` never (MATLAB's default). ``corners``: see :class:`BoardDetector`."""
    import cv2

    if tangential not in ("auto", "estimate", "zero"):
        raise ValueError(f"tangential={tangential!r}: expected auto, estimate or zero")

    if not images:
        raise CalibrationError("no images to calibrate from")
    sizes = {img.shape[1::-1] for _, img in images}
    if len(sizes) != 1:
        first = images[0][1].shape[1::-1]
        odd = next(n for n, img in images if img.shape[1::-1] != first)
        raise CalibrationError(f"images differ in size: {images[0][0]} is {first[0]}x{first[1]}, "
                               f"{odd} is not (calibrate one camera resolution at a time)")
    size = sizes.pop()
    flags = (cv2.CALIB_FIX_K3 if fix_k3 else 0) | (cv2.CALIB_ZERO_TANGENT_DIST if tangential == "zero" else 0)

    def detect_all(detector: BoardDetector):
        found, missing = [], []
        for name, img in images:
            d = detector.detect(img)
            (found if len(d) >= min_corners else missing).append((name, d))
            if progress:
                progress(name, len(d))
        return found, missing

    found, missing = detect_all(BoardDetector(spec, corners=corners))
    if len(found) < min_images:
        raise CalibrationError(
            f"only {len(found)} of {len(images)} images show the board with >= {min_corners} corners "
            f"(at least {min_images} needed; is the board spec {spec} right?)")
    _rms1, K1, dist1, _pv, _std = _calibrate([d for _, d in found], spec, size, flags, None)
    first = CameraModel(K1, size[0], size[1], dist1)

    found2, missing2 = detect_all(BoardDetector(spec, camera=first, corners=corners))
    passes = 2
    if len(found2) < min_images:  # the second pass must not lose the calibration
        found2, missing2, passes = found, missing, 1
    rms, K, dist, per_view, std = _calibrate([d for _, d in found2], spec, size, flags, first)
    z = None
    if tangential != "zero":
        z = float(np.max(np.abs(dist[2:4]) / np.maximum(std[6:8], 1e-300)))
        if tangential == "auto" and not z >= TANGENTIAL_Z:
            rms, K, dist, per_view, std = _calibrate([d for _, d in found2], spec, size,
                                                     flags | cv2.CALIB_ZERO_TANGENT_DIST, first)
    camera = CameraModel(K, size[0], size[1], dist)
    errors = dict(zip([n for n, _ in found2], per_view.tolist(), strict=True))
    counts = {n: len(d) for n, d in found2 + missing2}
    results = [ImageResult(n, counts[n], errors.get(n)) for n, _ in images]
    return IntrinsicsResult(camera, rms, results, [n for n, _ in missing2], std[:4], passes,
                            tangential=bool(np.any(dist[2:4] != 0)), tangential_z=z)


def calibrate_folder(folder: str | Path, spec: BoardSpec, **kwargs) -> IntrinsicsResult:
    """:func:`calibrate_intrinsics` on every image of a folder."""
    files = list_images(folder)
    return calibrate_intrinsics([(p.name, read_image(p)) for p in files], spec, **kwargs)
