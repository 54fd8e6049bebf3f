"""Eye-in-hand calibration: ``T_tool_cam`` from robot poses and ChArUco board views.

For every image: the robot's ``T_base_tool`` (the "gripper" of ``cv2.calibrateHandEye``) and
the board pose ``T_cam_board`` (``board.matchImagePoints`` + ``cv2.solvePnP``). The board is
fixed in the base frame, so ``T_base_tool_i @ T_tool_cam @ T_cam_board_i = T_base_board`` for
all i. ``cv2.calibrateHandEye`` gives a closed-form start (Tsai, Park, Horaud, Andreff or
Daniilidis), then ``scipy.optimize.least_squares`` minimises the reprojection error of all
corners over ``T_tool_cam`` and ``T_base_board`` jointly. Every ``holdout_every``-th pose is
held out of the fit and used to report residuals.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from colibri_core.camera import CameraModel
from colibri_core.rotations import markley_mean, rotation_angle
from colibri_core.transforms import compose, invert_T, make_T
from colibri_dock.calibration.board import BoardDetector, Detection
from colibri_dock.calibration.intrinsics import CalibrationError

METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")


class DegeneratePoseSetError(CalibrationError):
    """The robot motions do not determine the hand-eye transform."""


def _cv_method(name: str) -> int:
    import cv2

    return {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
            "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
            "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}[name]


@dataclass
class View:
    """One calibration image: robot pose, detected corners and the board pose seen in it."""

    name: str
    T_base_tool: np.ndarray
    object_points: np.ndarray  # (N, 3) board frame, mm
    pixels: np.ndarray  # (N, 2)
    T_cam_board: np.ndarray
    pnp_rms_px: float


def board_pose(detector: BoardDetector, detection: Detection, camera: CameraModel,
               min_corners: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """``(T_cam_board, object_points, pixels, rms_px)`` of a detection, or None when it has
    too few corners. ``board.matchImagePoints`` pairs the corners with board points; the pose
    is ``cv2.solvePnP`` (IPPE for planar targets, then Levenberg-Marquardt refinement)."""
    import cv2

    if len(detection) < min_corners:
        return None
    obj, img = detector.board.matchImagePoints(detection.pixels.reshape(-1, 1, 2).astype(np.float32),
                                               detection.ids.reshape(-1, 1).astype(np.int32))
    obj = np.asarray(obj, dtype=np.float64).reshape(-1, 3)
    img = np.asarray(img, dtype=np.float64).reshape(-1, 2)
    # matchImagePoints works in float32; keep the float64 corners for accuracy
    img = detection.pixels if len(img) == len(detection) else img
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec, tvec,
                                      (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
    T = make_T(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    err = camera.project_T(T, obj) - img
    return T, obj, img, float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))


# ----------------------------------------------------------------------------- pose diversity
@dataclass
class DiversityReport:
    n_motions: int  # relative motions with a rotation above the threshold
    max_rotation_deg: float  # largest relative rotation between two poses
    axis_spread_deg: float  # RMS angle of the motion axes away from their dominant axis
    dominant_axis_tool: np.ndarray  # unit axis (tool frame) of the relative rotations
    degenerate: bool
    message: str


def pose_diversity(T_base_tool: list[np.ndarray], min_rotation_deg: float = 5.0,
                   min_axis_spread_deg: float = 5.0) -> DiversityReport:
    """Check that the relative tool motions rotate about at least two distinct axes.

    ``AX = XB`` has a unique solution only if the rotation axes of the relative motions
    ``inv(T_i) T_j`` are not all parallel: rotations about one axis leave the rotation about
    it and the translation along it undetermined. The axes (tool frame, sign-folded) of all
    pairwise motions rotating by more than 1 deg give a scatter matrix; the spread is
    ``atan(sqrt(l2 / l1))`` from its two largest eigenvalues."""
    from scipy.spatial.transform import Rotation

    Ts = [np.asarray(T, float) for T in T_base_tool]
    axes, angles = [], []
    for i in range(len(Ts)):
        for j in range(i + 1, len(Ts)):
            rv = Rotation.from_matrix((invert_T(Ts[i]) @ Ts[j])[:3, :3]).as_rotvec()
            ang = float(np.linalg.norm(rv))
            if ang > np.deg2rad(1.0):
                axes.append(rv / ang)
                angles.append(ang)
    max_rot = float(np.rad2deg(max(angles))) if angles else 0.0
    if len(axes) < 2:
        return DiversityReport(len(axes), max_rot, 0.0, np.array([0.0, 0.0, 1.0]), True,
                               f"degenerate pose set: too little rotation (largest relative rotation "
                               f"{max_rot:.2f} deg, need > {min_rotation_deg:g} deg about two axes; tilt both A and B)")
    A = np.asarray(axes)
    w = np.asarray(angles)
    M = (A * w[:, None]).T @ A / w.sum()
    evals, evecs = np.linalg.eigh(M)
    l1, l2 = max(evals[2], 1e-300), max(evals[1], 0.0)
    spread = float(np.rad2deg(np.arctan(np.sqrt(l2 / l1))))
    axis = evecs[:, 2] * np.sign(evecs[np.argmax(np.abs(evecs[:, 2])), 2])
    if max_rot < min_rotation_deg:
        return DiversityReport(len(axes), max_rot, spread, axis, True,
                               f"degenerate pose set: too little rotation (largest relative rotation "
                               f"{max_rot:.2f} deg, need > {min_rotation_deg:g} deg; tilt both A and B further)")
    if spread < min_axis_spread_deg:
        ax = np.array2string(axis, precision=3, separator=", ", suppress_small=True)
        return DiversityReport(len(axes), max_rot, spread, axis, True,
                               f"degenerate pose set: all relative rotations are about one axis ({ax} in the tool "
                               f"frame, spread {spread:.2f} deg < {min_axis_spread_deg:g} deg); the rotation about "
                               "it and the translation along it are unobservable: tilt about both A and B")
    return DiversityReport(len(axes), max_rot, spread, axis, False,
                           f"pose set ok: {len(Ts)} poses, largest relative rotation {max_rot:.1f} deg, "
                           f"axis spread {spread:.1f} deg")


# ----------------------------------------------------------------------------- solvers
def solve_hand_eye(T_base_tool: list[np.ndarray], T_cam_board: list[np.ndarray], method: str = "horaud") -> np.ndarray:
    """Closed-form ``T_tool_cam`` by ``cv2.calibrateHandEye`` (eye-in-hand: gripper = tool,
    target = board)."""
    import cv2

    if method not in METHODS:
        raise CalibrationError(f"unknown hand-eye method {method!r} (one of {', '.join(METHODS)}, all)")
    R_g2b = [np.asarray(T, float)[:3, :3] for T in T_base_tool]
    t_g2b = [np.asarray(T, float)[:3, 3].reshape(3, 1) for T in T_base_tool]
    R_t2c = [np.asarray(T, float)[:3, :3] for T in T_cam_board]
    t_t2c = [np.asarray(T, float)[:3, 3].reshape(3, 1) for T in T_cam_board]
    R, t = cv2.calibrateHandEye(R_g2b, t_g2b, R_t2c, t_t2c, method=_cv_method(method))
    R = np.asarray(R, float)
    U, _, Vt = np.linalg.svd(R)  # re-orthonormalise (Andreff's linear solution is not exactly a rotation)
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return make_T(R, np.asarray(t, float).reshape(3))


def board_in_base(T_tool_cam: np.ndarray, views: list[View]) -> np.ndarray:
    """``T_base_board`` implied by a hand-eye estimate: the mean over views of
    ``T_base_tool @ T_tool_cam @ T_cam_board`` (Markley mean of the rotations)."""
    Ts = [compose(v.T_base_tool, T_tool_cam, v.T_cam_board) for v in views]
    R = markley_mean(np.stack([T[:3, :3] for T in Ts]))
    return make_T(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def _params_to_T(p: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return make_T(Rotation.from_rotvec(p[:3]).as_matrix(), p[3:6])


def _T_to_params(T: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def predicted_T_cam_board(T_tool_cam: np.ndarray, T_base_board: np.ndarray, T_base_tool: np.ndarray) -> np.ndarray:
    """``T_cam_board = inv(T_tool_cam) @ inv(T_base_tool) @ T_base_board``."""
    return compose(invert_T(T_tool_cam), invert_T(T_base_tool), T_base_board)


def refine(T_tool_cam: np.ndarray, T_base_board: np.ndarray, views: list[View], camera: CameraModel,
           loss: str = "linear") -> tuple[np.ndarray, np.ndarray, float]:
    """Minimise the reprojection error of every corner of every view over ``T_tool_cam`` and
    ``T_base_board`` (12 parameters, rotation vectors). Returns both and the RMS (px)."""
    from scipy.optimize import least_squares

    def residuals(p: np.ndarray) -> np.ndarray:
        T_tc, T_bb = _params_to_T(p[:6]), _params_to_T(p[6:])
        return np.concatenate([
            (camera.project_T(predicted_T_cam_board(T_tc, T_bb, v.T_base_tool), v.object_points) - v.pixels).ravel()
            for v in views])

    p0 = np.concatenate([_T_to_params(T_tool_cam), _T_to_params(T_base_board)])
    sol = least_squares(residuals, p0, method="trf", x_scale="jac", loss=loss, f_scale=1.0,
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    r = residuals(sol.x).reshape(-1, 2)
    return _params_to_T(sol.x[:6]), _params_to_T(sol.x[6:]), float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))


# ----------------------------------------------------------------------------- evaluation
@dataclass
class Residuals:
    """Errors of predicted board poses against the measured ones (per view and RMS)."""

    names: list[str]
    translation_mm: np.ndarray
    rotation_deg: np.ndarray
    reprojection_px: np.ndarray

    def summary(self) -> dict:
        if not self.names:
            return {"n": 0}
        return {"n": len(self.names),
                "translation_rms_mm": float(np.sqrt(np.mean(self.translation_mm ** 2))),
                "translation_max_mm": float(self.translation_mm.max()),
                "rotation_rms_deg": float(np.sqrt(np.mean(self.rotation_deg ** 2))),
                "rotation_max_deg": float(self.rotation_deg.max()),
                "reprojection_rms_px": float(np.sqrt(np.mean(self.reprojection_px ** 2)))}


def residuals(T_tool_cam: np.ndarray, T_base_board: np.ndarray, views: list[View], camera: CameraModel) -> Residuals:
    """Per view: predicted vs PnP board pose (translation mm, rotation deg) and the RMS
    reprojection error of the predicted pose against the detected corners (px)."""
    tr, rot, rep = [], [], []
    for v in views:
        T_pred = predicted_T_cam_board(T_tool_cam, T_base_board, v.T_base_tool)
        tr.append(float(np.linalg.norm(T_pred[:3, 3] - v.T_cam_board[:3, 3])))
        rot.append(float(np.rad2deg(rotation_angle(T_pred[:3, :3], v.T_cam_board[:3, :3]))))
        e = camera.project_T(T_pred, v.object_points) - v.pixels
        rep.append(float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))))
    return Residuals([v.name for v in views], np.array(tr), np.array(rot), np.array(rep))


def transform_error(T_est: np.ndarray, T_ref: np.ndarray) -> tuple[float, float]:
    """(translation error mm, rotation error deg) between two transforms."""
    return (float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_ref)[:3, 3])),
            float(np.rad2deg(rotation_angle(np.asarray(T_est)[:3, :3], np.asarray(T_ref)[:3, :3]))))


@dataclass
class MethodResult:
    method: str
    T_tool_cam: np.ndarray
    train_reprojection_px: float  # RMS over the fit views with T_base_board from this estimate
    holdout: dict


@dataclass
class HandEyeResult:
    T_tool_cam: np.ndarray  # refined
    T_base_board: np.ndarray
    method: str  # closed-form start of the refinement
    rms_px: float  # refinement RMS over the fit views
    methods: list[MethodResult] = field(default_factory=list)
    fit_views: list[str] = field(default_factory=list)
    holdout_views: list[str] = field(default_factory=list)
    holdout: Residuals | None = None
    train: Residuals | None = None
    diversity: DiversityReport | None = None

    def extra(self) -> dict:
        """Scalar fields for the FileStorage YAML next to ``T_tool_cam``."""
        out: dict = {"method": f"{self.method} + reprojection refinement", "refine_rms_px": self.rms_px,
                     "n_fit_views": len(self.fit_views), "n_holdout_views": len(self.holdout_views),
                     "T_base_board": self.T_base_board}
        if self.holdout is not None and self.holdout.names:
            for k, v in self.holdout.summary().items():
                if k != "n":
                    out[f"holdout_{k}"] = v
        if self.diversity is not None:
            out["pose_axis_spread_deg"] = self.diversity.axis_spread_deg
            out["pose_max_rotation_deg"] = self.diversity.max_rotation_deg
        return out


def split_views(views: list[View], holdout_every: int) -> tuple[list[View], list[View]]:
    """Every ``holdout_every``-th view (1-based: 5 -> views 4, 9, ...) is held out; none
    when ``holdout_every`` is 0 or fewer than 8 views remain."""
    if holdout_every <= 1 or len(views) < 8:
        return list(views), []
    fit = [v for i, v in enumerate(views) if (i + 1) % holdout_every != 0]
    held = [v for i, v in enumerate(views) if (i + 1) % holdout_every == 0]
    return fit, held


def calibrate_hand_eye(views: list[View], camera: CameraModel, methods: list[str] | tuple[str, ...] = ("horaud",),
                       holdout_every: int = 5, refine_loss: str = "linear",
                       check_diversity: bool = True) -> HandEyeResult:
    """Closed-form estimates by each of ``methods``, then the reprojection refinement started
    from the one with the lowest RMS reprojection error on the fit views; residuals on the
    held-out views. Raises :class:`DegeneratePoseSetError` for a degenerate pose set."""
    if len(views) < 3:
        raise CalibrationError(f"hand-eye calibration needs at least 3 views with the board, got {len(views)}")
    fit, held = split_views(views, holdout_every)
    diversity = pose_diversity([v.T_base_tool for v in fit])
    if check_diversity and diversity.degenerate:
        raise DegeneratePoseSetError(diversity.message)
    results: list[MethodResult] = []
    for m in methods:
        T = solve_hand_eye([v.T_base_tool for v in fit], [v.T_cam_board for v in fit], m)
        T_bb = board_in_base(T, fit)
        train_rep = float(np.sqrt(np.mean(residuals(T, T_bb, fit, camera).reprojection_px ** 2)))
        results.append(MethodResult(m, T, train_rep, residuals(T, T_bb, held, camera).summary()))
    finite = [r for r in results if np.isfinite(r.train_reprojection_px)]
    if not finite:
        raise CalibrationError("every hand-eye method failed (non-finite result)")
    best = min(finite, key=lambda r: r.train_reprojection_px)
    T_tc, T_bb, rms = refine(best.T_tool_cam, board_in_base(best.T_tool_cam, fit), fit, camera, refine_loss)
    return HandEyeResult(T_tc, T_bb, best.method, rms, results, [v.name for v in fit], [v.name for v in held],
                         residuals(T_tc, T_bb, held, camera), residuals(T_tc, T_bb, fit, camera), diversity)


# ----------------------------------------------------------------------------- inputs
def match_images_and_poses(images_dir, poses_path, kinematics=None):
    """Pair the images of a folder with the records of a poses file; one clear error when
    they do not match (a pose whose image is missing, or an image without a pose)."""
    from pathlib import Path

    from colibri_dock.calibration.intrinsics import list_images
    from colibri_dock.calibration.poses import read_pose_records

    images_dir = Path(images_dir)
    files = {p.name: p for p in list_images(images_dir)}
    records = read_pose_records(poses_path, kinematics)
    missing = [r.image for r in records if r.image not in files and not (images_dir / r.image).is_file()]
    listed = {Path(r.image).name for r in records}
    unposed = sorted(n for n in files if n not in listed)
    if missing or unposed:
        detail = (f"no image for pose(s) {', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}" if missing
                  else f"no pose for image(s) {', '.join(unposed[:3])}{' ...' if len(unposed) > 3 else ''}")
        raise CalibrationError(
            f"{len(files)} images in {images_dir} but {len(records)} poses in {poses_path}: {detail}")
    return [(r, images_dir / r.image) for r in records]


def load_views(images_dir, poses_path, camera: CameraModel, spec, min_corners: int = 6,
               kinematics=None, progress=None) -> tuple[list[View], list[str]]:
    """Views (robot pose + board pose) of a recorded calibration set, and the names of the
    images where the board was not found (not fatal)."""
    from colibri_dock.calibration.intrinsics import read_image

    pairs = match_images_and_poses(images_dir, poses_path, kinematics)
    detector = BoardDetector(spec, camera=camera)
    views, not_found = [], []
    for rec, path in pairs:
        img = read_image(path)
        if (img.shape[1], img.shape[0]) != camera.size:
            raise CalibrationError(f"{path}: image is {img.shape[1]}x{img.shape[0]} but the camera file is "
                                   f"{camera.width}x{camera.height} (calibrate the camera at this resolution)")
        det = detector.detect(img)
        pose = board_pose(detector, det, camera, min_corners)
        if progress:
            progress(rec.image, len(det))
        if pose is None:
            not_found.append(rec.image)
            continue
        T_cb, obj, pix, rms = pose
        views.append(View(rec.image, rec.T_base_tool, obj, pix, T_cb, rms))
    return views, not_found
