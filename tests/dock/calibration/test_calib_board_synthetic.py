"""ChArUco board spec, the synthetic renderer's geometry and the corner detector's accuracy."""

from __future__ import annotations

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.kinematics import Kinematics
from colibri_core.transforms import load_transform_yaml, make_T, rot_x, rot_y
from colibri_dock.calibration.board import BoardDetector, BoardSpec, BoardSpecError, refine_corners
from colibri_dock.calibration.synthetic import (
    BoardRenderer,
    RenderOptions,
    SyntheticSetError,
    load_truth,
    make_synthetic_set,
)

SPEC = "charuco:11x7:2.5:1.8:DICT_4X4_50"


@pytest.fixture(scope="module")
def camera() -> CameraModel:
    return CameraModel.from_yaml(default_config_path("camera.yaml")).scaled(640, 360)


def test_board_spec_parses_and_round_trips():
    spec = BoardSpec.parse(SPEC)
    assert (spec.cols, spec.rows, spec.square_mm, spec.marker_mm, spec.dictionary) == (11, 7, 2.5, 1.8, "DICT_4X4_50")
    assert BoardSpec.parse(str(spec)) == spec
    assert spec.n_corners == 60 and spec.corners_mm().shape == (60, 3)
    np.testing.assert_allclose(spec.corners_mm()[0], [2.5, 2.5, 0.0])
    assert BoardSpec.parse("charuco:5x4:10:7:4X4_50").dictionary == "DICT_4X4_50"


@pytest.mark.parametrize("bad, words", [
    ("chessboard:9x6:2.5", "expected charuco:COLSxROWS"),
    ("charuco:9x6:2.5:1.8", "expected charuco:COLSxROWS"),
    ("charuco:9x6:2.5:3.0:DICT_4X4_50", "MARKER_MM < SQUARE_MM"),
    ("charuco:1x6:2.5:1.8:DICT_4X4_50", "at least 2x2"),
    ("charuco:9x6:2.5:1.8:DICT_9X9_50", "unknown ArUco dictionary"),
    ("charuco:20x20:2.5:1.8:DICT_4X4_50", "has only 50"),
])
def test_bad_board_spec_is_one_clear_line(bad, words):
    with pytest.raises(BoardSpecError) as err:
        BoardSpec.parse(bad)
    assert words in str(err.value) and "\n" not in str(err.value)


def test_detected_corners_match_the_exact_projection(camera):
    """Rendered through distortion and detected, corners agree with cv2.projectPoints of the
    truth pose: no half-pixel bias (OpenCV 4.11's CharucoDetector alone is +0.5 px off)."""
    spec = BoardSpec.parse(SPEC)
    renderer = BoardRenderer(spec, camera)
    detector = BoardDetector(spec)
    errors = []
    for tilt in [(0.0, 0.0), (0.35, -0.2), (-0.25, 0.4)]:
        T = make_T(rot_x(tilt[0]) @ rot_y(tilt[1]), -rot_x(tilt[0]) @ rot_y(tilt[1]) @ spec.centre_mm + [0.7, -0.4, 55])
        img = renderer.render(T)
        assert img.shape == (360, 640, 3) and img.dtype == np.uint8
        det = detector.detect(img)
        assert len(det) >= 40
        errors.append(det.pixels - camera.project_T(T, detector.object_points(det)))
    e = np.concatenate(errors)
    assert np.abs(e.mean(axis=0)).max() < 0.03  # unbiased
    assert np.sqrt(np.mean(np.sum(e ** 2, axis=1))) < 0.12  # ~0.06 px, cornerSubPix's own accuracy


def test_refine_corners_removes_opencv_half_pixel_shift():
    """A sharp corner at a pixel boundary (x = 79.5 in pixel-centre coordinates)."""
    import cv2

    img = np.full((160, 160), 220, np.uint8)
    img[:80, :80] = 30
    img[80:, 80:] = 30
    img = cv2.GaussianBlur(img, (0, 0), 0.8)
    out = refine_corners(img, np.array([[80.0, 80.0]]))  # where OpenCV 4.11's detector puts it
    np.testing.assert_allclose(out, [[79.5, 79.5]], atol=0.02)


def test_renderer_nothing_visible_behind_the_camera(camera):
    spec = BoardSpec.parse(SPEC)
    img = BoardRenderer(spec, camera, RenderOptions(background=77)).render(make_T(t=[0, 0, -50]))
    assert np.all(img == 77)


def test_synthetic_set_files_and_truth(tmp_path, camera):
    spec = BoardSpec.parse(SPEC)
    T_tool_cam = load_transform_yaml(default_config_path("hand_eye.yaml"))
    s = make_synthetic_set(tmp_path / "set", camera, T_tool_cam, spec, n_poses=4)
    names = sorted(p.name for p in (tmp_path / "set").glob("*.png"))
    assert names == [f"{i:06d}.png" for i in range(4)]
    truth = load_truth(tmp_path / "set")
    np.testing.assert_allclose(truth["T_tool_cam"], T_tool_cam, atol=1e-12)
    np.testing.assert_allclose(truth["camera"].K, camera.K)
    kin = Kinematics()
    for rec, T_cb in zip(s.records, s.T_cam_board, strict=True):
        np.testing.assert_allclose(rec.T_base_tool, kin.forward(rec.q), atol=1e-12)
        np.testing.assert_allclose(truth["T_cam_board"][rec.image], T_cb, atol=1e-9)
        np.testing.assert_allclose(rec.T_base_tool @ T_tool_cam @ T_cb, truth["T_base_board"], atol=1e-9)
    # regenerating a synthetic set replaces it; a folder holding anything else is refused
    make_synthetic_set(tmp_path / "set", camera, T_tool_cam, spec, n_poses=3)
    assert len(list((tmp_path / "set").glob("*.png"))) == 3
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("mine")
    with pytest.raises(SyntheticSetError, match="not empty"):
        make_synthetic_set(tmp_path / "other", camera, T_tool_cam, spec, n_poses=3)
    assert (tmp_path / "other" / "keep.txt").read_text() == "mine"


# --- the two renderers agree, and the tool is at least as accurate as plain OpenCV


def _issue_like_set(n_views: int, seed: int = 0):
    """The issue's board (7x5, 10 mm, 7 mm, DICT_5X5_100) on a 640x360 camera, noise sigma 2."""
    from colibri_dock.calibration.synthetic import random_view_poses, render_board_warp

    spec = BoardSpec.parse("charuco:7x5:10:7:DICT_5X5_100")
    cam = CameraModel(np.array([[500.0, 0, 326.2], [0, 500.0, 175.8], [0, 0, 1]]), 640, 360)
    rng = np.random.default_rng(seed)
    poses = random_view_poses(spec, cam, n_views, rng, board_width_px=350)
    opts = RenderOptions(noise_sigma=2.0)
    return spec, cam, poses, [(f"{i}", render_board_warp(spec, cam, T, opts, rng=rng)) for i, T in enumerate(poses)]


def test_the_warp_renderer_agrees_with_the_remap_renderer():
    """Two independent image formations put the corners at the same place: OpenCV's raw corners
    are +0.5 px off in both, the project's refined ones unbiased in both."""
    from colibri_dock.calibration.board import opencv_charuco_bias_px

    spec, cam, poses, warp_images = _issue_like_set(3)
    remap = BoardRenderer(spec, cam, RenderOptions(noise_sigma=2.0), distance_mm=cam.fx * spec.size_mm[0] / 350)
    rng = np.random.default_rng(1)
    for corners, expected in (("opencv", opencv_charuco_bias_px()), ("subpix", 0.0)):
        det = BoardDetector(spec, corners=corners)
        for images in (warp_images, [(n, remap.render(T, rng)) for n, T in zip("abc", poses, strict=True)]):
            e = np.concatenate([d.pixels - cam.project_T(T, det.object_points(d))
                                for d, T in ((det.detect(img), T) for (_, img), T in zip(images, poses, strict=True))])
            assert np.abs(e.mean(axis=0) - expected).max() < 0.02, (corners, e.mean(axis=0))


def test_calibration_is_at_least_as_accurate_as_plain_opencv():
    """On one small set: the refined corners beat OpenCV's (minus its bias), and the calibrated
    principal point and focal lengths are no further from the truth than plain
    cv2.calibrateCamera on OpenCV's own corners (within one of OpenCV's standard deviations; a
    single set cannot tell more, benchmarks/calib_ab.py has the statistics)."""
    import cv2

    from colibri_dock.calibration.intrinsics import calibrate_intrinsics

    spec, cam, poses, images = _issue_like_set(10)
    corner_rms = {}
    for corners in ("opencv-shift", "subpix"):
        det = BoardDetector(spec, corners=corners)
        e = np.concatenate([d.pixels - cam.project_T(T, det.object_points(d))
                            for d, T in ((det.detect(img), T) for (_, img), T in zip(images, poses, strict=True))])
        corner_rms[corners] = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
    assert corner_rms["subpix"] < corner_rms["opencv-shift"] < 0.1
    board, detector = spec.make_board(), cv2.aruco.CharucoDetector(spec.make_board())
    obj, img = [], []
    for _, rgb in images:
        c, ids, _, _ = detector.detectBoard(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        o, p = board.matchImagePoints(c, ids)
        obj.append(o)
        img.append(p)
    _, K_cv, _, _, _, std_cv, _, _ = cv2.calibrateCameraExtended(obj, img, cam.size, None, None)
    tool = calibrate_intrinsics(images, spec)
    idx = [(0, 0), (1, 1), (0, 2), (1, 2)]
    err_cv = np.array([abs(K_cv[i] - cam.K[i]) for i in idx])
    err_tool = np.array([abs(tool.camera.K[i] - cam.K[i]) for i in idx])
    assert np.all(err_tool <= err_cv + np.ravel(std_cv)[:4]), (err_tool, err_cv)
    # no spurious tangential term: a principal point twice as certain as plain OpenCV's, and honest
    assert not tool.tangential and np.all(tool.std_K[2:] < 0.6 * np.ravel(std_cv)[2:4])
    assert np.all(err_tool <= 3 * tool.std_K)
