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
