"""Real axis labels from an ArUco marker aligned with the trocar (the paper's DS_trainPoseReal).

The marker's pose ``T_cam_marker`` comes from ``cv2.aruco.ArucoDetector`` (sub-pixel corners)
and ``cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`` (the lower-reprojection-error one of the
two planar solutions). Marker frame (OpenCV's): origin at the marker centre, +x to the right and
+y up in the marker image, +z out of the marker towards the viewer; ``--marker-size`` is the side
of the outer black square. The trocar pose is ``T_cam_trocar = T_cam_marker T_marker_trocar`` with
``T_marker_trocar`` read from a FileStorage YAML (key ``T_marker_trocar``, mm).

Frames are written in the dataset layout (CONVENTIONS.md) with ``R_cam_trocar``,
``t_cam_trocar_mm``, ``axis_cam`` and, unless the transform's translation is not measured
(``with_tep=False``), ``tep_px`` = the projection of the trocar origin. Frames without a usable
marker are listed in ``marker_report.json``, not written.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.dataset import DatasetWriter, FrameLabel, atomic_write_json, read_rgb
from colibri_core.transforms import compose, make_T

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
REPORT_NAME = "marker_report.json"


class MarkerLabelError(ValueError):
    """Bad input to marker labelling (unreadable source, wrong image size, bad option)."""


@dataclass
class MarkerPose:
    """One detected marker: ``T_cam_marker`` (4x4, mm), its id, corners (4, 2) px as detected
    (top-left, top-right, bottom-right, bottom-left) and the RMS reprojection error (px)."""

    T_cam_marker: np.ndarray
    marker_id: int
    corners_px: np.ndarray
    reproj_rms_px: float


def aruco_dictionary(name: str):
    """``cv2.aruco`` predefined dictionary by name, e.g. ``DICT_4X4_50`` (case-insensitive,
    ``DICT_`` optional)."""
    import cv2

    key = name.upper()
    if not key.startswith("DICT_"):
        key = "DICT_" + key
    if not hasattr(cv2.aruco, key):
        known = sorted(k for k in dir(cv2.aruco) if k.startswith("DICT_"))
        raise MarkerLabelError(f"unknown ArUco dictionary '{name}' (known: {', '.join(known)})")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, key))


def marker_object_points(size_mm: float) -> np.ndarray:
    """The 4 corners in the marker frame, in ``SOLVEPNP_IPPE_SQUARE``'s order (4, 3)."""
    h = size_mm / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


class MarkerPoseEstimator:
    """Detect one ArUco marker and solve its pose."""

    def __init__(self, camera: CameraModel, marker_size_mm: float, dictionary: str = "DICT_4X4_50",
                 marker_id: int | None = None, max_reproj_px: float = 2.0) -> None:
        import cv2

        if not marker_size_mm > 0:
            raise MarkerLabelError(f"marker size must be > 0 mm, got {marker_size_mm}")
        self.camera = camera
        self.size_mm = float(marker_size_mm)
        self.marker_id = marker_id
        self.max_reproj_px = float(max_reproj_px)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 5
        params.cornerRefinementMinAccuracy = 0.01
        params.cornerRefinementMaxIterations = 50
        self._detector = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)
        self._obj = marker_object_points(self.size_mm)

    def detect(self, rgb: np.ndarray) -> tuple[MarkerPose | None, str]:
        """(pose, "") or (None, reason)."""
        import cv2

        gray = cv2.cvtColor(np.asarray(rgb), cv2.COLOR_RGB2GRAY) if np.ndim(rgb) == 3 else np.asarray(rgb)
        corners, ids, _ = self._detector.detectMarkers(gray)
        if ids is None or len(ids) == 0:
            return None, "no marker detected"
        ids = ids.reshape(-1).tolist()
        if self.marker_id is not None:
            if self.marker_id not in ids:
                return None, f"marker id {self.marker_id} not found (saw {sorted(ids)})"
            k = ids.index(self.marker_id)
        elif len(ids) > 1:
            return None, f"several markers {sorted(ids)}; choose one with --marker-id"
        else:
            k = 0
        img_pts = np.asarray(corners[k], dtype=np.float64).reshape(4, 2)
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
            self._obj, img_pts, self.camera.K, self.camera.dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if n == 0:
            return None, "solvePnP found no pose"
        best = int(np.argmin(np.asarray(errs).reshape(-1)))
        rvec, tvec = rvecs[best].reshape(3), tvecs[best].reshape(3)
        # one Levenberg-Marquardt refinement from the IPPE start
        rvec, tvec = cv2.solvePnPRefineLM(self._obj, img_pts, self.camera.K, self.camera.dist,
                                          rvec.copy(), tvec.copy())
        R, _ = cv2.Rodrigues(rvec)
        T = make_T(R, tvec.reshape(3))
        proj = self.camera.project_T(T, self._obj)
        rms = float(np.sqrt(np.mean(np.sum((proj - img_pts) ** 2, axis=1))))
        if rms > self.max_reproj_px:
            return None, f"reprojection error {rms:.2f} px > {self.max_reproj_px:g} px"
        if T[2, 3] <= 0:
            return None, "marker pose behind the camera"
        return MarkerPose(T, int(ids[k]), img_pts, rms), ""


# ----------------------------------------------------------------------------- frame sources


def iter_frames(source: str | Path, every: int = 1) -> Iterator[tuple[int, str, np.ndarray]]:
    """(frame index, source name, RGB) from a folder of images, one image, or a video file.

    Folder: images sorted by name, index = position. Video: index = frame number (every
    ``every``-th frame)."""
    import cv2

    src = Path(source)
    if every < 1:
        raise MarkerLabelError(f"--every must be >= 1, got {every}")
    if src.is_dir():
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_EXTS and not p.name.startswith("."))
        if not files:
            raise MarkerLabelError(f"{src}: folder holds no images ({', '.join(IMAGE_EXTS)})")
        for i, p in enumerate(files):
            if i % every:
                continue
            yield i, p.name, read_rgb(p, MarkerLabelError)
        return
    if not src.exists():
        raise MarkerLabelError(f"{src}: no such file or folder")
    if src.suffix.lower() in IMAGE_EXTS:
        yield 0, src.name, read_rgb(src, MarkerLabelError)
        return
    cap = cv2.VideoCapture(str(src))
    try:
        if not cap.isOpened():
            raise MarkerLabelError(f"{src}: not a readable video (OpenCV could not open it)")
        i = 0
        got_any = False
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            got_any = True
            if i % every == 0:
                yield i, f"{src.name}#{i}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            i += 1
        if not got_any:
            raise MarkerLabelError(f"{src}: not a readable video (no frame could be decoded)")
    finally:
        cap.release()


# ----------------------------------------------------------------------------- labelling


def trocar_label(frame_id: int, T_cam_marker: np.ndarray, T_marker_trocar: np.ndarray, camera: CameraModel,
                 with_tep: bool = True, params: dict | None = None) -> FrameLabel:
    """The dataset label of a frame from the marker pose (files filled in by the writer)."""
    T = compose(T_cam_marker, T_marker_trocar)
    R, t = T[:3, :3], T[:3, 3]
    tep_px, visible = None, False
    if with_tep and t[2] > 0:
        uv = camera.project(t.reshape(1, 3))[0]
        tep_px = [float(uv[0]), float(uv[1])]
        visible = bool(camera.in_image(uv.reshape(1, 2))[0])
    return FrameLabel(frame_id=int(frame_id), files={}, tep_px=tep_px, tep_visible=visible,
                      R_cam_trocar=R.tolist(), t_cam_trocar_mm=t.tolist(), axis_cam=R[:, 2].tolist(),
                      params=dict(params or {}))


def label_marker(source: str | Path, camera: CameraModel, marker_size_mm: float, T_marker_trocar: np.ndarray,
                 out: str | Path, dictionary: str = "DICT_4X4_50", marker_id: int | None = None,
                 with_tep: bool = True, every: int = 1, max_reproj_px: float = 2.0, resume: bool = False,
                 progress=None) -> dict:
    """Label every frame of ``source`` with the trocar pose from the marker; write ``out``.

    Returns the report (also written to ``out/marker_report.json``): counts, the frames without
    a usable marker with the reason, and the per-frame reprojection errors' median."""
    out = Path(out)
    if np.asarray(T_marker_trocar).shape != (4, 4):
        raise MarkerLabelError(f"T_marker_trocar must be 4x4, got shape {np.asarray(T_marker_trocar).shape}")
    estimator = MarkerPoseEstimator(camera, marker_size_mm, dictionary, marker_id, max_reproj_px)
    settings = {"source": str(Path(source).resolve()), "marker_size_mm": float(marker_size_mm),
                "dictionary": dictionary, "marker_id": marker_id, "with_tep": bool(with_tep), "every": int(every),
                "max_reproj_px": float(max_reproj_px),
                "T_marker_trocar": np.asarray(T_marker_trocar, float).tolist()}
    meta = {"generator": "colibri-train label-marker", "camera": camera.to_dict(), "label_marker": settings,
            "labels": {"axis": True, "tep": bool(with_tep), "source": "aruco marker"}}
    writer = DatasetWriter(out, meta, identity_keys=("label_marker", "camera"), resume=resume)
    done = writer.done_ids()
    report_path = out / REPORT_NAME
    old = _read_report(report_path) if resume else {}
    no_marker = {int(x["frame_id"]): x for x in old.get("no_marker", [])}
    errors: list[float] = list(old.get("reproj_rms_px", [])) if resume else []
    labelled = len(done)
    seen = 0
    sequence = Path(source).stem if not Path(source).is_dir() else Path(source).name
    for frame_id, name, rgb in iter_frames(source, every):
        seen += 1
        if frame_id in done or frame_id in no_marker:
            continue
        if rgb.shape[1] != camera.width or rgb.shape[0] != camera.height:
            raise MarkerLabelError(f"{name}: image is {rgb.shape[1]}x{rgb.shape[0]}, the camera file says "
                                   f"{camera.width}x{camera.height}")
        pose, reason = estimator.detect(rgb)
        if pose is None:
            no_marker[frame_id] = {"frame_id": frame_id, "source": name, "reason": reason}
        else:
            params = {"source": name, "sequence": sequence, "marker_id": pose.marker_id,
                      "marker_reproj_rms_px": pose.reproj_rms_px, "marker_corners_px": pose.corners_px.tolist(),
                      "T_cam_marker": pose.T_cam_marker.tolist()}
            label = trocar_label(frame_id, pose.T_cam_marker, T_marker_trocar, camera, with_tep, params)
            writer.write_frame(label, image=rgb)
            labelled += 1
            errors.append(pose.reproj_rms_px)
        if progress is not None:
            progress(frame_id, name, pose is not None, reason)
    if seen == 0:
        raise MarkerLabelError(f"{source}: no frames")
    writer.update_meta(frame_count=labelled)
    report = {"labelled": labelled, "frames_seen": seen, "no_marker_count": len(no_marker),
              "no_marker": [no_marker[k] for k in sorted(no_marker)],
              "reproj_rms_px_median": float(np.median(errors)) if errors else None,
              "reproj_rms_px": errors}
    atomic_write_json(report_path, report)
    return report


def _read_report(path: Path) -> dict:
    import json

    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}

