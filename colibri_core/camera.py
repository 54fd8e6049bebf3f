"""Pinhole camera with OpenCV's 5-coefficient distortion, OpenCV FileStorage I/O, and the
intrinsics <-> Blender camera conversion.

Pixel convention (CONVENTIONS.md): the centre of the top-left pixel is (0, 0); a centred
principal point is ``((W - 1) / 2, (H - 1) / 2)``. Projection and unprojection call OpenCV
(``cv2.projectPoints`` / ``cv2.undistortPoints``), the reference implementation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class CalibrationFileError(ValueError):
    """A camera calibration file is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class BlenderCameraParams:
    """What a Blender camera + render settings need to reproduce K exactly.

    ``sensor_fit`` is always ``HORIZONTAL``; shifts are in units of the sensor width, as
    Blender defines them for that fit.
    """

    lens_mm: float
    sensor_width_mm: float
    shift_x: float
    shift_y: float
    pixel_aspect_x: float
    pixel_aspect_y: float
    resolution_x: int
    resolution_y: int
    sensor_fit: str = "HORIZONTAL"


def rescale_px(uv, scale, inverse: bool = False) -> np.ndarray:
    """Pixel coordinates ``uv`` (any shape ending in u, v; or one coordinate) of an image in the
    same image resized by ``scale`` (new size / old size: a number, or per axis ``(sx, sy)``),
    with pixel centres at integers (CONVENTIONS.md): ``(uv + 0.5) * scale - 0.5``. ``inverse``:
    from the resized image back, ``(uv + 0.5) / scale - 0.5``. The one place this mapping lives."""
    uv = np.asarray(uv, dtype=float)
    scale = np.asarray(scale, dtype=float)
    return (uv + 0.5) / scale - 0.5 if inverse else (uv + 0.5) * scale - 0.5


SKEW_TOLERANCE = 1e-6  # |K[0,1]| / fx below this is rounding, read as 0


def check_intrinsics(K: np.ndarray, dist: np.ndarray, width: int, height: int) -> None:
    """Refuse intrinsics the projection cannot honour, with one line saying which value is wrong.

    Skew is refused, not supported: ``cv2.projectPoints`` and ``cv2.undistortPoints`` (the
    reference projection) ignore ``K[0,1]``, ``cv2.calibrateCamera`` never estimates it and Blender
    cannot render it, so a skewed K would be silently dropped everywhere. A skew below
    ``SKEW_TOLERANCE * fx`` (what a file written by another tool may hold) is read as 0.
    """
    if not np.all(np.isfinite(K)):
        raise CalibrationFileError(f"camera_matrix holds a non-finite value (NaN or inf): {K.reshape(-1).tolist()}")
    if not np.all(np.isfinite(dist)):
        raise CalibrationFileError(f"distortion_coefficients hold a non-finite value: {dist.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationFileError(f"camera_matrix must have fx, fy > 0 (a singular K otherwise), "
                                   f"got fx {K[0, 0]:g}, fy {K[1, 1]:g}")
    if abs(K[2, 2] - 1) > 1e-9 or np.any(K[[1, 2, 2], [0, 0, 1]] != 0):
        raise CalibrationFileError("camera_matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "
                                   f"got {K.reshape(-1).tolist()}")
    if abs(K[0, 1]) > SKEW_TOLERANCE * K[0, 0]:
        raise CalibrationFileError(f"camera_matrix has skew K[0,1] = {K[0, 1]:g}: not supported (OpenCV's "
                                   "projection ignores it); calibrate without skew (cv2.calibrateCamera has none)")
    K[0, 1] = 0.0
    if not (-0.5 <= K[0, 2] <= width - 0.5 and -0.5 <= K[1, 2] <= height - 0.5):
        raise CalibrationFileError(f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) is outside the "
                                   f"{width}x{height} image")


@dataclass
class CameraModel:
    """Intrinsics ``K`` (3x3), distortion ``(k1, k2, p1, p2, k3)`` and image size in pixels."""

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        try:
            self.K = np.array(self.K, dtype=np.float64).reshape(3, 3)  # a copy: the skew rounding writes it
            self.dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise CalibrationFileError("camera_matrix must be 3x3 numbers and distortion 5 numbers") from None
        if self.dist.size == 4:
            self.dist = np.append(self.dist, 0.0)
        if self.dist.size != 5:
            raise CalibrationFileError(
                f"distortion must have 5 coefficients (k1 k2 p1 p2 k3), got {self.dist.size}")
        if isinstance(self.width, bool) or isinstance(self.height, bool) or int(self.width) != self.width \
                or int(self.height) != self.height or self.width <= 0 or self.height <= 0:
            raise CalibrationFileError(f"image size must be positive whole pixels, got {self.width}x{self.height}")
        self.width, self.height = int(self.width), int(self.height)
        check_intrinsics(self.K, self.dist, self.width, self.height)

    # -- accessors
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return self.width, self.height

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    # -- projection
    def project(self, points_cam: np.ndarray, distort: bool = True) -> np.ndarray:
        """Project camera-frame points (N, 3) in mm to pixels (N, 2). Points need z > 0."""
        import cv2

        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        dist = self.dist if distort else np.zeros(5)
        uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.K, dist)
        return uv.reshape(-1, 2)

    def project_T(self, T_cam_x: np.ndarray, points_x: np.ndarray, distort: bool = True):
        """Project points given in frame x through ``T_cam_x``: ``s [u v 1] = K (R p + t)``."""
        from colibri_core.transforms import apply_T

        return self.project(apply_T(T_cam_x, np.asarray(points_x, float).reshape(-1, 3)), distort)

    def normalized(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates (N, 2) of pixels (N, 2)."""
        import cv2

        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 1, 2)
        if not self.has_distortion:
            return cv2.undistortPoints(uv, self.K, self.dist).reshape(-1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        return cv2.undistortPointsIter(uv, self.K, self.dist, None, None, criteria).reshape(-1, 2)

    def unproject(self, pixels: np.ndarray, depth_z: np.ndarray | float | None = None):
        """Pixels (N, 2) -> unit rays (N, 3) in the camera frame, or points at ``depth_z``
        (distance along the optical axis, mm, as the Z pass gives it) when given."""
        xy = self.normalized(pixels)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        if depth_z is None:
            return rays / np.linalg.norm(rays, axis=1, keepdims=True)
        return rays * np.asarray(depth_z, dtype=float).reshape(-1, 1)

    def in_image(self, pixels: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True for pixels inside the image (pixel centres from 0 to W-1, H-1), minus a margin."""
        uv = np.asarray(pixels, dtype=float).reshape(-1, 2)
        return (
            (uv[:, 0] >= -0.5 + margin) & (uv[:, 0] <= self.width - 0.5 - margin)
            & (uv[:, 1] >= -0.5 + margin) & (uv[:, 1] <= self.height - 0.5 - margin)
        )

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same camera resampled to another resolution (pixel-centre convention kept)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 1] *= sx
        K[:2, 2] = rescale_px((self.cx, self.cy), (sx, sy))
        return CameraModel(K, width, height, self.dist.copy())

    # -- Blender
    def to_blender(self) -> BlenderCameraParams:
        """Exact Blender camera for this K (distortion is not representable; render without it)."""
        if abs(self.K[0, 1]) > 1e-12:
            raise CalibrationFileError("Blender cannot render a skewed camera (K[0,1] != 0)")
        return blender_params_from_K(self.K, self.width, self.height)

    @classmethod
    def from_blender(cls, params: BlenderCameraParams) -> CameraModel:
        return cls(K_from_blender_params(params), params.resolution_x, params.resolution_y)

    # -- files
    @classmethod
    def from_yaml(cls, path: str | Path) -> CameraModel:
        """Load OpenCV ``FileStorage`` YAML with camera_matrix, distortion_coefficients,
        image_width, image_height."""
        import cv2

        path = Path(path)
        if not path.is_file():
            raise CalibrationFileError(f"{path}: camera file not found")
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as exc:  # OpenCV's parser raises either on garbage
            reason = getattr(exc, "msg", "") or "parse error"
            raise CalibrationFileError(f"{path}: not an OpenCV FileStorage YAML file ({reason.strip()})") from None
        if not fs.isOpened():
            raise CalibrationFileError(f"{path}: not an OpenCV FileStorage YAML file")
        try:
            K = _read_mat(fs, "camera_matrix", path)
            dist = np.zeros(5) if fs.getNode("distortion_coefficients").empty() else \
                _read_mat(fs, "distortion_coefficients", path)
            width, height = (_read_size(fs, key, path) for key in ("image_width", "image_height"))
        finally:
            fs.release()
        if K.shape != (3, 3):
            raise CalibrationFileError(f"{path}: 'camera_matrix' must be 3x3, got {K.shape}")
        dist = np.asarray(dist, float).reshape(-1)
        if dist.size not in (4, 5):
            raise CalibrationFileError(
                f"{path}: 'distortion_coefficients' must have 5 values (k1 k2 p1 p2 k3), got {dist.size}")
        try:
            return cls(K, width, height, dist)
        except CalibrationFileError as exc:
            raise CalibrationFileError(f"{path}: {exc}") from exc

    def to_yaml(self, path: str | Path, extra: dict | None = None) -> None:
        """Write OpenCV ``FileStorage`` YAML (atomically); ``extra`` adds scalar fields (e.g. rms)."""
        import cv2

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.yaml")
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        fs.write("image_width", self.width)
        fs.write("image_height", self.height)
        fs.write("camera_matrix", self.K)
        fs.write("distortion_coefficients", self.dist.reshape(1, 5))
        for key, value in (extra or {}).items():
            fs.write(key, value)
        fs.release()
        tmp.replace(path)

    def to_dict(self) -> dict:
        return {"K": self.K.tolist(), "dist": self.dist.tolist(),
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict) -> CameraModel:
        """Inverse of :meth:`to_dict`; one-line :class:`CalibrationFileError` on a malformed dict."""
        if not isinstance(d, dict) or not {"K", "width", "height"} <= set(d):
            raise CalibrationFileError("camera: expected a mapping with 'K', 'dist', 'width', 'height'")
        try:
            return cls(np.array(d["K"], dtype=float), d["width"], d["height"], np.array(d.get("dist", np.zeros(5)),
                                                                                           dtype=float))
        except (TypeError, ValueError) as exc:
            if isinstance(exc, CalibrationFileError):
                raise
            raise CalibrationFileError(f"camera: malformed intrinsics ({exc})") from None


def read_filestorage_matrix(node) -> np.ndarray | None:
    """An ``!!opencv-matrix`` FileStorage node as float64 (rows, cols), read element by element;
    None when it is not one (rows x cols numbers in ``data``). OpenCV's own ``FileNode.mat()``
    (4.11) reads an integer in a ``dt: d`` matrix, ``0`` written for ``0.``, as 2**32 and raises
    on a count mismatch."""
    if not node.isMap():
        return None
    rows, cols, data = node.getNode("rows"), node.getNode("cols"), node.getNode("data")
    if rows.empty() or cols.empty() or not data.isSeq() or not (rows.isInt() and cols.isInt()):
        return None
    r, c = int(rows.real()), int(cols.real())
    if r < 1 or c < 1 or data.size() != r * c:
        return None
    items = [data.at(i) for i in range(data.size())]
    if not all(e.isInt() or e.isReal() for e in items):
        return None
    return np.array([e.real() for e in items], dtype=np.float64).reshape(r, c)


def _read_mat(fs, key: str, path: Path) -> np.ndarray:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationFileError(f"{path}: '{key}' is required")
    m = read_filestorage_matrix(node)
    if m is None:
        raise CalibrationFileError(f"{path}: '{key}' is not an opencv-matrix (rows x cols numbers in 'data')")
    return m


def _read_size(fs, key: str, path: Path) -> int:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationFileError(f"{path}: 'image_width' and 'image_height' are required")
    value = node.real() if node.isReal() or node.isInt() else float("nan")
    if not (np.isfinite(value) and value == int(value) and value > 0):
        raise CalibrationFileError(f"{path}: '{key}' must be a whole number of pixels > 0")
    return int(value)


def blender_params_from_K(K: np.ndarray, width: int, height: int,
                          sensor_width_mm: float = 36.0) -> BlenderCameraParams:
    """Intrinsics + size -> Blender lens, sensor, shift and pixel aspect (HORIZONTAL fit).

    Derivation (Blender image coords have their origin at the bottom-left corner, so with no
    shift the principal point is at ``(W - 1) / 2``, ``(H - 1) / 2`` in pixel-centre coords):
    ``fx = lens / sensor_width * W``; ``fy = fx * aspect_x / aspect_y``;
    ``cx = (W - 1) / 2 - shift_x * W``; ``cy = (H - 1) / 2 + shift_y * W * fy / fx``.
    """
    K = np.asarray(K, dtype=float)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx >= fy:
        ax, ay = 1.0, fx / fy
    else:
        ax, ay = fy / fx, 1.0
    lens = fx * sensor_width_mm / width
    shift_x = -(cx - (width - 1) / 2.0) / width
    shift_y = (cy - (height - 1) / 2.0) * (fx / fy) / width
    return BlenderCameraParams(lens, sensor_width_mm, shift_x, shift_y, ax, ay, int(width), int(height))


def K_from_blender_params(p: BlenderCameraParams) -> np.ndarray:
    """Inverse of :func:`blender_params_from_K`."""
    if p.sensor_fit != "HORIZONTAL":
        raise ValueError("only HORIZONTAL sensor fit is supported")
    W, H = p.resolution_x, p.resolution_y
    fx = p.lens_mm / p.sensor_width_mm * W
    fy = fx * p.pixel_aspect_x / p.pixel_aspect_y
    cx = (W - 1) / 2.0 - p.shift_x * W
    cy = (H - 1) / 2.0 + p.shift_y * W * fy / fx
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- optics (depth of field)
@dataclass(frozen=True)
class CameraOptics:
    """The lens behind ``K``, for depth of field: the optional camera-file fields ``f_number``,
    ``focus_distance_mm`` and ``pixel_pitch_um`` (at the file's ``image_width``). Thin lens: the
    focal length is ``fx * pitch``, the aperture ``focal / f_number``; a point at depth ``z`` is
    imaged as a disc of :meth:`blur_px`."""

    f_number: float
    focus_distance_mm: float
    pixel_pitch_um: float
    width: int                          # the image width the pitch is given at

    def focal_length_mm(self, camera: CameraModel) -> float:
        return camera.fx * (self.width / camera.width) * self.pixel_pitch_um * 1e-3

    def pinhole_aperture_radius_mm(self, camera: CameraModel) -> float:
        """The radius of the disc around the camera centre that a pinhole camera focused at
        ``focus_distance_mm`` must sample to blur like the thin lens (what Blender's DOF needs)."""
        f = self.focal_length_mm(camera)
        return 0.5 * f / self.f_number * self.focus_distance_mm / max(self.focus_distance_mm - f, 1e-6)

    def blur_px(self, camera: CameraModel, z_mm: float | np.ndarray) -> np.ndarray:
        """Diameter (px of ``camera``) of the blur disc of a point at depth ``z_mm``."""
        defocus = np.abs(1.0 / np.asarray(z_mm, float) - 1.0 / self.focus_distance_mm)
        return camera.fx * 2.0 * self.pinhole_aperture_radius_mm(camera) * defocus

    def sharp_far_mm(self, camera: CameraModel, blur_px: float) -> float:
        """The farthest depth imaged with a blur disc of at most ``blur_px`` (inf: all beyond the
        focus distance are; the inverse of :meth:`blur_px` behind the focus)."""
        inv = 1.0 / self.focus_distance_mm - blur_px / (camera.fx * 2.0 * self.pinhole_aperture_radius_mm(camera))
        return float(np.inf) if inv <= 0 else float(1.0 / inv)


def read_camera_optics(path: str | Path) -> CameraOptics | None:
    """The optics fields of an OpenCV FileStorage camera file; None when it has none (all three or
    none; one-line :class:`CalibrationFileError` otherwise)."""
    import cv2

    keys = ("f_number", "focus_distance_mm", "pixel_pitch_um")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        nodes = {k: fs.getNode(k) for k in keys}
        width = fs.getNode("image_width")
        found = {k: float(n.real()) for k, n in nodes.items() if not n.empty()}
        w = int(width.real()) if not width.empty() else 0
    finally:
        fs.release()
    if not found:
        return None
    if len(found) < len(keys):
        missing = ", ".join(k for k in keys if k not in found)
        raise CalibrationFileError(f"{path}: optics fields need all of {', '.join(keys)} (missing {missing})")
    bad = [k for k, v in found.items() if not v > 0]
    if bad or w <= 0:
        raise CalibrationFileError(f"{path}: {', '.join(bad) or 'image_width'} must be positive")
    return CameraOptics(found["f_number"], found["focus_distance_mm"], found["pixel_pitch_um"], w)
