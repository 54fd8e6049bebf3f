"""ChArUco calibration boards from a one-line spec ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT``,
and detection of their chessboard corners in images.

Board frame (OpenCV's): origin at the outer top-left corner of the printed board, +x along the
columns, +y along the rows (down the printed page), +z into the board (so a camera facing the
printed side looks roughly along +z). Units: mm.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

DEFAULT_BOARD = "charuco:11x7:2.5:1.8:DICT_4X4_50"

_SPEC_RE = re.compile(r"^charuco:(\d+)x(\d+):([0-9.eE+-]+):([0-9.eE+-]+):([A-Za-z0-9_]+)$")


class BoardSpecError(ValueError):
    """A board spec string is malformed."""


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``cols`` x ``rows`` squares of ``square_mm`` with ``marker_mm`` markers."""

    cols: int
    rows: int
    square_mm: float
    marker_mm: float
    dictionary: str

    @classmethod
    def parse(cls, spec: str) -> BoardSpec:
        """Parse ``charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT`` (e.g. ``charuco:9x6:2.5:1.8:DICT_4X4_50``)."""
        import cv2

        expected = "expected charuco:COLSxROWS:SQUARE_MM:MARKER_MM:DICT, e.g. " + DEFAULT_BOARD
        m = _SPEC_RE.match(spec.strip())
        if not m:
            raise BoardSpecError(f"board spec {spec!r}: {expected}")
        cols, rows = int(m.group(1)), int(m.group(2))
        try:
            square, marker = float(m.group(3)), float(m.group(4))
        except ValueError:
            raise BoardSpecError(f"board spec {spec!r}: square and marker sizes must be numbers (mm)") from None
        dict_name = m.group(5).upper()
        if not dict_name.startswith("DICT_"):
            dict_name = "DICT_" + dict_name
        if cols < 2 or rows < 2:
            raise BoardSpecError(f"board spec {spec!r}: needs at least 2x2 squares, got {cols}x{rows}")
        if not (square > 0 and 0 < marker < square):
            raise BoardSpecError(
                f"board spec {spec!r}: need 0 < MARKER_MM < SQUARE_MM, got square {square} mm, marker {marker} mm")
        if not hasattr(cv2.aruco, dict_name):
            raise BoardSpecError(f"board spec {spec!r}: unknown ArUco dictionary {m.group(5)!r} "
                                 "(e.g. DICT_4X4_50, DICT_5X5_100, DICT_6X6_250)")
        spec_obj = cls(cols, rows, square, marker, dict_name)
        n_markers = (cols * rows) // 2
        dict_size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dict_name)).bytesList.shape[0]
        if n_markers > dict_size:
            raise BoardSpecError(f"board spec {spec!r}: {n_markers} markers needed but {dict_name} "
                                 f"has only {dict_size}")
        return spec_obj

    def __str__(self) -> str:
        return f"charuco:{self.cols}x{self.rows}:{self.square_mm:g}:{self.marker_mm:g}:{self.dictionary}"

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the square grid in mm."""
        return self.cols * self.square_mm, self.rows * self.square_mm

    @property
    def centre_mm(self) -> np.ndarray:
        """Centre of the grid in the board frame (mm)."""
        w, h = self.size_mm
        return np.array([w / 2.0, h / 2.0, 0.0])

    @property
    def marker_inset(self) -> float:
        """White gap between a square's edge and its marker, as a fraction of the square."""
        return (self.square_mm - self.marker_mm) / (2.0 * self.square_mm)

    @property
    def n_corners(self) -> int:
        return (self.cols - 1) * (self.rows - 1)

    def make_board(self):
        """The ``cv2.aruco.CharucoBoard``."""
        import cv2

        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_mm, self.marker_mm, dictionary)

    def corners_mm(self) -> np.ndarray:
        """Chessboard (ChArUco) corners in the board frame, (N, 3) mm, indexed by corner id."""
        return np.asarray(self.make_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)


def parse_board(spec: str) -> BoardSpec:
    """``BoardSpec.parse``; raises :class:`BoardSpecError` with one line on a malformed spec."""
    return BoardSpec.parse(spec)


@dataclass
class Detection:
    """ChArUco corners found in one image: ids (N,) and pixels (N, 2) (pixel-centre convention)."""

    ids: np.ndarray
    pixels: np.ndarray
    n_markers: int

    def __len__(self) -> int:
        return int(len(self.ids))


CORNER_MODES = ("subpix", "opencv-shift", "opencv")


def opencv_charuco_bias_px() -> float:
    """The offset ``CharucoDetector.detectBoard`` adds to every corner in this OpenCV: +0.5 px up
    to 4.12 (opencv/opencv#25539, fixed by PR #28380, merged January 2026), 0 after."""
    import cv2

    major, minor = (int(x) for x in cv2.__version__.split(".")[:2])
    return 0.5 if (major, minor) <= (4, 12) else 0.0


class BoardDetector:
    """``cv2.aruco.CharucoDetector`` for one board; optionally uses known intrinsics, which lets
    OpenCV interpolate corners through the distorted lens (the calibration's second pass).

    ``corners``: ``"subpix"`` (default) refines every corner again with :func:`refine_corners`;
    ``"opencv-shift"`` keeps OpenCV's corners minus its half-pixel bias; ``"opencv"`` keeps them as
    returned (biased; for comparisons only)."""

    def __init__(self, spec: BoardSpec, camera=None, min_markers: int = 2, corners: str = "subpix") -> None:
        import cv2

        if corners not in CORNER_MODES:
            raise ValueError(f"corners={corners!r}: expected one of {', '.join(CORNER_MODES)}")
        self.corners = corners
        self.spec = spec
        self.board = spec.make_board()
        charuco_params = cv2.aruco.CharucoParameters()
        if camera is not None:
            charuco_params.cameraMatrix = np.asarray(camera.K, dtype=np.float64)
            charuco_params.distCoeffs = np.asarray(camera.dist, dtype=np.float64).reshape(1, -1)
        charuco_params.minMarkers = int(min_markers)
        detector_params = cv2.aruco.DetectorParameters()
        detector_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self._detector = cv2.aruco.CharucoDetector(self.board, charuco_params, detector_params)
        self._links = gap_corner_links(spec)

    def detect(self, image: np.ndarray) -> Detection:
        """Detect the board's corners in an RGB or grey uint8 image (empty detection if absent)."""
        import cv2

        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        corners, ids, marker_corners, marker_ids = self._detector.detectBoard(grey)
        n_markers = 0 if marker_ids is None else len(marker_ids)
        if ids is None or corners is None or len(ids) == 0:
            return Detection(np.zeros(0, dtype=int), np.zeros((0, 2)), n_markers)
        pixels = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
        ids = np.asarray(ids, dtype=int).reshape(-1)
        if self.corners == "subpix":
            halves = gap_half_windows(pixels, ids, marker_corners, marker_ids, self._links, self.spec.marker_inset)
            pixels = refine_corners(grey, pixels, half_windows=halves)
        elif self.corners == "opencv-shift":
            pixels = pixels - opencv_charuco_bias_px()
        return Detection(ids, pixels, n_markers)

    def object_points(self, detection: Detection) -> np.ndarray:
        """Board-frame points (N, 3) mm of a detection's corners."""
        return self.spec.corners_mm()[detection.ids]


def refine_corners(grey: np.ndarray, pixels: np.ndarray, inset: float = 0.14,
                   half_windows: np.ndarray | None = None) -> np.ndarray:
    """Re-run ``cv2.cornerSubPix`` on ChArUco corners.

    OpenCV up to 4.12 returns ``CharucoDetector.detectBoard`` corners shifted by +0.5 px in
    both axes (opencv/opencv#25539, fixed by PR #28380): its refinement shifts the points by
    -0.5 before ``cornerSubPix`` and back by +0.5 after it, although ``cornerSubPix``
    converges to the saddle point regardless. Refining again from the returned points gives
    the saddle point in the pixel-centre convention with any OpenCV version.

    ``half_windows``: the window half-size of each corner (see :func:`gap_half_windows`); without
    them, ``0.85 * inset`` times each corner's distance to its nearest neighbour (``inset``: the
    white gap between a corner and its markers as a fraction of the square). A corner whose
    re-refinement runs away (> 1.5 px, e.g. cut by the image edge) keeps OpenCV's position.
    """
    import cv2

    if len(pixels) == 0:
        return pixels
    if half_windows is None:
        half_windows = np.floor(0.85 * inset * _neighbour_spacing(pixels))
    halves = np.clip(np.nan_to_num(np.asarray(half_windows, float), nan=2.0), 2, 12).astype(int)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    refined = pixels.astype(np.float64).copy()
    for half in np.unique(halves):  # one call per window size
        sel = halves == half
        pts = pixels[sel].astype(np.float32).reshape(-1, 1, 2)
        refined[sel] = cv2.cornerSubPix(grey, pts, (int(half), int(half)), (-1, -1), criteria).reshape(-1, 2)
    moved = np.linalg.norm(refined - pixels, axis=1)
    return np.where((moved < 1.5)[:, None], refined, pixels)


def _neighbour_spacing(pixels: np.ndarray) -> np.ndarray:
    """Each point's distance to its nearest other point (15 px for a lone point)."""
    if len(pixels) < 2:
        return np.full(len(pixels), 15.0)
    d = np.linalg.norm(pixels[:, None, :] - pixels[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def gap_corner_links(spec: BoardSpec) -> list[list[tuple[int, int]]]:
    """For each chessboard corner id: the (marker id, marker corner index) pairs of the two
    markers whose corners face it across the white gap (at ``gap * sqrt(2)`` in the board)."""
    board = spec.make_board()
    gap = (spec.square_mm - spec.marker_mm) / 2.0
    corners = spec.corners_mm()[:, :2]
    marker_pts = np.asarray(board.getObjPoints(), dtype=float)[:, :, :2]  # (markers, 4, 2)
    ids = np.asarray(board.getIds(), dtype=int).reshape(-1)
    d = np.linalg.norm(marker_pts[None] - corners[:, None, None, :], axis=3)  # (corners, markers, 4)
    close = np.abs(d - gap * np.sqrt(2.0)) < 1e-6 * spec.square_mm
    return [[(int(ids[m]), int(k)) for m, k in zip(*np.nonzero(close[c]), strict=True)] for c in range(len(corners))]


def gap_half_windows(pixels: np.ndarray, ids: np.ndarray, marker_corners, marker_ids,
                     links: list[list[tuple[int, int]]], inset: float) -> np.ndarray:
    """Per-corner ``cornerSubPix`` half-window: ``floor(d / sqrt(2) - 0.5)``, ``d`` the image
    distance to the nearest facing marker corner. The facing marker corner sits at the white
    gap's diagonal, so an axis-aligned window of half-size ``d / sqrt(2)`` stays inside the gap
    whatever the board's tilt, roll or perspective; half a pixel more keeps it off the marker's
    anti-aliased edge (OpenCV's own rule, ``d - 2``, enters the markers on a square-on board once
    ``d`` exceeds ~7 px). Corners without a detected facing marker use the spacing rule."""
    found = {}
    if marker_ids is not None:
        for mid, quad in zip(np.asarray(marker_ids).reshape(-1), marker_corners, strict=True):
            found[int(mid)] = np.asarray(quad, dtype=float).reshape(4, 2)
    fallback = np.floor(0.85 * inset * _neighbour_spacing(pixels))
    out = np.empty(len(pixels))
    for i, (cid, p) in enumerate(zip(ids, pixels, strict=True)):
        dists = [np.linalg.norm(found[m][k] - p) for m, k in links[int(cid)] if m in found]
        out[i] = np.floor(min(dists) / np.sqrt(2.0) - 0.5) if dists else fallback[i]
    return out
