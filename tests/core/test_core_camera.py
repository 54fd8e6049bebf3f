"""Camera model contracts: projection == cv2.projectPoints, unproject round trip, pixel-centre
convention, FileStorage I/O, K <-> Blender camera exactness."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from colibri_core.camera import (
    BlenderCameraParams,
    CalibrationFileError,
    CameraModel,
    K_from_blender_params,
    blender_params_from_K,
)
from colibri_core.config import default_config_path
from colibri_core.transforms import make_T, rot_x, rot_y

DIST = np.array([-0.12, 0.08, 0.0009, -0.0011, -0.02])


def _camera(dist=DIST, W=1280, H=720):
    K = np.array([[1812.4, 0.0, 646.2], [0.0, 1809.7, 357.9], [0.0, 0.0, 1.0]])
    return CameraModel(K, W, H, dist)


def _points(rng, n=500):
    xy = rng.uniform(-0.3, 0.3, size=(n, 2))
    z = rng.uniform(20.0, 90.0, size=(n, 1))
    return np.concatenate([xy * z, z], axis=1)


def test_project_matches_cv2_projectPoints_with_distortion():
    rng = np.random.default_rng(0)
    cam = _camera()
    R, t = rot_x(0.2) @ rot_y(-0.3), np.array([1.0, -2.0, 5.0])
    p_world = _points(rng)
    rvec, _ = cv2.Rodrigues(R)
    ref, _ = cv2.projectPoints(p_world, rvec, t, cam.K, cam.dist)
    ours = cam.project_T(make_T(R, t), p_world)
    assert np.abs(ours - ref.reshape(-1, 2)).max() < 1e-6


def test_pinhole_formula_and_pixel_centre_convention():
    K = np.array([[100.0, 0, 9.5], [0, 100.0, 4.5], [0, 0, 1]])  # centred for 20 x 10
    cam = CameraModel(K, 20, 10)
    assert cam.cx == (cam.width - 1) / 2 and cam.cy == (cam.height - 1) / 2
    uv = cam.project(np.array([[0.0, 0.0, 50.0], [1.0, -0.5, 50.0]]))
    np.testing.assert_allclose(uv[0], [9.5, 4.5], atol=1e-12)  # optical axis hits the centre
    np.testing.assert_allclose(uv[1], [9.5 + 2.0, 4.5 - 1.0], atol=1e-12)  # s[u v 1] = K p
    assert cam.in_image(np.array([[-0.49, 0.0], [19.49, 9.49], [-0.51, 0.0], [0, 9.51]])).tolist() == [
        True, True, False, False]


def test_unproject_round_trip_with_distortion():
    rng = np.random.default_rng(1)
    cam = _camera()
    p = _points(rng)
    uv = cam.project(p)
    back = cam.unproject(uv, depth_z=p[:, 2])
    assert np.abs(back - p).max() < 1e-6
    rays = cam.unproject(uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    cosang = np.sum(rays * p / np.linalg.norm(p, axis=1, keepdims=True), axis=1)
    assert np.all(cosang > 1 - 1e-12)


def test_normalized_agrees_with_cv2_undistortPoints():
    rng = np.random.default_rng(2)
    cam = _camera(dist=np.array([-0.05, 0.02, 0.0, 0.0, 0.0]))
    uv = rng.uniform([0, 0], [1279, 719], size=(200, 2))
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
    assert np.abs(cam.normalized(uv) - ref).max() < 1e-5  # cv2's default iteration count


def test_scaled_keeps_pixel_centre_convention():
    cam = _camera(dist=np.zeros(5))
    half = cam.scaled(640, 360)
    p = np.array([[3.0, -2.0, 40.0]])
    uv_full, uv_half = cam.project(p)[0], half.project(p)[0]
    np.testing.assert_allclose((uv_full + 0.5) / 2.0 - 0.5, uv_half, atol=1e-9)


def test_yaml_round_trip_and_default_file(tmp_path):
    cam = _camera()
    path = tmp_path / "cam.yaml"
    cam.to_yaml(path, extra={"rms": 0.25})
    back = CameraModel.from_yaml(path)
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)
    assert back.size == (1280, 720)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)  # readable by OpenCV itself
    assert fs.getNode("camera_matrix").mat().shape == (3, 3)
    assert abs(fs.getNode("rms").real() - 0.25) < 1e-12
    default = CameraModel.from_yaml(default_config_path("camera.yaml"))
    assert default.size == (1280, 720) and default.has_distortion


@pytest.mark.parametrize(
    "content, message",
    [
        ("%YAML:1.0\n---\nimage_width: 10\nimage_height: 10\n", "'camera_matrix' is required"),
        ("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
         "   data: [ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]\n", "'image_width' and 'image_height'"),
        ("%YAML:1.0\n---\nimage_width: 10\nimage_height: 10\ncamera_matrix: !!opencv-matrix\n"
         "   rows: 2\n   cols: 2\n   dt: d\n   data: [ 1., 0., 0., 1. ]\n", "must be 3x3"),
        ("this is : : not yaml [", "not an OpenCV FileStorage"),
    ],
)
def test_yaml_errors_are_one_line_with_the_file(tmp_path, content, message):
    path = tmp_path / "bad.yaml"
    path.write_text(content)
    with pytest.raises(CalibrationFileError) as exc:
        CameraModel.from_yaml(path)
    text = str(exc.value)
    assert message in text and str(path) in text and "\n" not in text


def test_missing_camera_file(tmp_path):
    with pytest.raises(CalibrationFileError, match="not found"):
        CameraModel.from_yaml(tmp_path / "nope.yaml")


@settings(max_examples=200, deadline=None)
@given(
    fx=st.floats(200, 5000), aspect=st.floats(0.8, 1.25),
    dcx=st.floats(-80, 80), dcy=st.floats(-60, 60),
    W=st.integers(64, 2000), H=st.integers(48, 1500),
)
def test_K_to_blender_and_back_is_exact(fx, aspect, dcx, dcy, W, H):
    K = np.array([[fx, 0, (W - 1) / 2 + dcx], [0, fx * aspect, (H - 1) / 2 + dcy], [0, 0, 1]])
    p = blender_params_from_K(K, W, H)
    assert p.sensor_fit == "HORIZONTAL" and min(p.pixel_aspect_x, p.pixel_aspect_y) == 1.0
    np.testing.assert_allclose(K_from_blender_params(p), K, rtol=1e-12, atol=1e-9)


def test_blender_to_K_and_back_is_exact():
    p = BlenderCameraParams(lens_mm=50.0, sensor_width_mm=36.0, shift_x=0.013, shift_y=-0.021,
                            pixel_aspect_x=1.0, pixel_aspect_y=1.05, resolution_x=320, resolution_y=180)
    K = K_from_blender_params(p)
    back = blender_params_from_K(K, 320, 180, sensor_width_mm=36.0)
    for field in ("lens_mm", "shift_x", "shift_y", "pixel_aspect_x", "pixel_aspect_y"):
        assert getattr(back, field) == pytest.approx(getattr(p, field), rel=1e-12, abs=1e-14)
    # a centred camera has no shift, and fx follows the lens formula
    centred = blender_params_from_K(np.array([[400.0, 0, 159.5], [0, 400.0, 89.5], [0, 0, 1]]), 320, 180)
    assert centred.shift_x == 0 and centred.shift_y == 0 and centred.lens_mm == pytest.approx(45.0)


def test_invalid_intrinsics_rejected():
    with pytest.raises(CalibrationFileError):
        CameraModel(np.diag([0.0, 1.0, 1.0]), 10, 10)
    with pytest.raises(CalibrationFileError):
        CameraModel(np.eye(3), 10, 10, np.zeros(3))
    with pytest.raises(CalibrationFileError):
        CameraModel(np.array([[100.0, 1.0, 5], [0, 100, 5], [0, 0, 1]]), 10, 10).to_blender()


def _K(fx=800.0, fy=800.0, cx=319.5, cy=239.5, skew=0.0):
    return np.array([[fx, skew, cx], [0, fy, cy], [0, 0, 1]])


@pytest.mark.parametrize(
    "K, dist, message",
    [
        (_K(fx=np.nan), np.zeros(5), "non-finite"),
        (_K(cy=np.inf), np.zeros(5), "non-finite"),
        (_K(fy=0.0), np.zeros(5), "fx, fy > 0 (a singular K"),
        (_K(fx=-800.0), np.zeros(5), "fx, fy > 0"),
        (_K(skew=2.5), np.zeros(5), "skew K[0,1] = 2.5: not supported"),
        (np.array([[800.0, 0, 319.5], [0.3, 800, 239.5], [0, 0, 1]]), np.zeros(5), "must be [[fx, 0, cx]"),
        (_K(cx=900.0), np.zeros(5), "principal point (900, 239.5) is outside the 640x480 image"),
        (_K(), np.array([0.1, np.nan, 0, 0, 0]), "distortion_coefficients hold a non-finite value"),
    ],
)
def test_intrinsics_the_projection_cannot_honour_are_refused(K, dist, message):
    with pytest.raises(CalibrationFileError) as exc:
        CameraModel(K, 640, 480, dist)
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_rounding_skew_is_read_as_zero_without_touching_the_callers_K():
    K = _K(skew=1e-5)  # below 1e-6 * fx = 8e-4
    cam = CameraModel(K, 640, 480)
    assert cam.K[0, 1] == 0.0 and K[0, 1] == 1e-5
    cam.to_blender()  # renderable


def test_a_nan_focal_in_a_calibration_file_names_the_file_and_the_value(tmp_path):
    path = tmp_path / "camera.yaml"
    CameraModel(_K(), 640, 480).to_yaml(path)
    path.write_text(path.read_text().replace("800.", ".nan", 1))
    with pytest.raises(CalibrationFileError) as exc:
        CameraModel.from_yaml(path)
    assert str(exc.value).startswith(f"{path}: camera_matrix holds a non-finite value")


@pytest.mark.parametrize("d", [None, [], {"K": [[1, 0], [0, 1]], "width": 4, "height": 4},
                               {"K": "x", "width": 4, "height": 4, "dist": [0] * 5},
                               {"K": _K().tolist(), "width": "wide", "height": 480, "dist": [0] * 5},
                               {"K": _K().tolist(), "width": True, "height": 480, "dist": [0] * 5}])
def test_malformed_camera_dicts_are_one_line_errors(d):
    with pytest.raises(CalibrationFileError):
        CameraModel.from_dict(d)


def test_a_hand_written_camera_file_with_integers_reads_right(tmp_path):
    """``0`` instead of ``0.`` in a ``dt: d`` matrix: OpenCV 4.11's FileNode.mat() reads 2**32 there
    (a huge skew / a garbage K); the project reads the numbers one by one."""
    path = tmp_path / "camera.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 1280\nimage_height: 720\ncamera_matrix: !!opencv-matrix\n"
                    "   rows: 3\n   cols: 3\n   dt: d\n   data: [ 1812, 0, 646, 0, 1810, 358, 0, 0, 1 ]\n"
                    "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
                    "   data: [ -0.085, 0.21, 0, 0, 0 ]\n")
    cam = CameraModel.from_yaml(path)
    np.testing.assert_array_equal(cam.K, [[1812, 0, 646], [0, 1810, 358], [0, 0, 1]])
    np.testing.assert_array_equal(cam.dist, [-0.085, 0.21, 0, 0, 0])
    path.write_text(path.read_text().replace("data: [ -0.085, 0.21, 0, 0, 0 ]", "data: [ -0.085, 0.21 ]"))
    with pytest.raises(CalibrationFileError, match="'distortion_coefficients' is not an opencv-matrix"):
        CameraModel.from_yaml(path)
