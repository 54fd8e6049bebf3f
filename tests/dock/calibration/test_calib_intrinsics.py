"""Camera intrinsics recovered from synthetic ChArUco images against the known truth."""

from __future__ import annotations

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.dataset import write_png
from colibri_core.transforms import load_transform_yaml
from colibri_dock.calibration.board import BoardSpec
from colibri_dock.calibration.intrinsics import CalibrationError, calibrate_folder, calibrate_intrinsics, read_image
from colibri_dock.calibration.synthetic import make_synthetic_set

SPEC = BoardSpec.parse("charuco:11x7:2.5:1.8:DICT_4X4_50")


@pytest.fixture(scope="module")
def truth_camera() -> CameraModel:
    return CameraModel.from_yaml(default_config_path("camera.yaml")).scaled(640, 360)


@pytest.fixture(scope="module")
def calib_set(module_tmp, truth_camera):
    folder = module_tmp("intrinsics")
    T_tool_cam = load_transform_yaml(default_config_path("hand_eye.yaml"))
    make_synthetic_set(folder, truth_camera, T_tool_cam, SPEC, n_poses=30, tilt_max_rad=0.45, seed=3)
    return folder


@pytest.fixture(scope="module")
def result(calib_set):
    return calibrate_folder(calib_set, SPEC)


def test_intrinsics_recovered_within_tolerance(result, truth_camera):
    res = result
    cam = res.camera
    assert res.passes == 2 and not res.not_found
    assert abs(cam.fx / truth_camera.fx - 1) < 0.005
    assert abs(cam.fy / truth_camera.fy - 1) < 0.005
    assert abs(cam.cx - truth_camera.cx) < 1.0
    assert abs(cam.cy - truth_camera.cy) < 1.0
    assert abs(cam.dist[0] - truth_camera.dist[0]) < 0.03  # k1 of a narrow-field lens
    assert res.rms_px < 0.15
    assert len(res.used) == 30 and all(0 < r.error_px < 0.3 for r in res.used)
    # the recovered camera projects like the truth over the whole image (corners included)
    uv = np.stack(np.meshgrid(np.linspace(0, 639, 9), np.linspace(0, 359, 5)), -1).reshape(-1, 2)
    rays = truth_camera.unproject(uv, depth_z=55.0)
    assert np.abs(cam.project(rays) - uv).max() < 2.0


def test_output_loads_back_through_the_shared_camera_model(result, tmp_path):
    res = result
    out = tmp_path / "camera.yaml"
    res.camera.to_yaml(out, extra=res.summary_extra(str(SPEC)))
    back = CameraModel.from_yaml(out)
    np.testing.assert_allclose(back.K, res.camera.K)
    np.testing.assert_allclose(back.dist, res.camera.dist)
    assert back.size == (640, 360)
    import cv2

    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert fs.getNode("rms_reprojection_error_px").real() == pytest.approx(res.rms_px)
    assert fs.getNode("per_image_error_px").mat().shape == (1, 30)
    fs.release()


def test_images_without_the_board_are_listed_not_fatal(calib_set):
    images = [(p.name, read_image(p)) for p in sorted(calib_set.glob("*.png"))[:8]]
    images.append(("blank.png", np.full((360, 640, 3), 128, np.uint8)))
    res = calibrate_intrinsics(images, SPEC)
    assert res.not_found == ["blank.png"]
    assert len(res.used) == 8
    assert next(r for r in res.images if r.name == "blank.png").error_px is None


def test_too_few_usable_images_is_one_clear_error(calib_set, tmp_path):
    images = [(p.name, read_image(p)) for p in sorted(calib_set.glob("*.png"))[:2]]
    images += [(f"blank{i}.png", np.zeros((360, 640, 3), np.uint8)) for i in range(3)]
    with pytest.raises(CalibrationError, match=r"only 2 of 5 images show the board"):
        calibrate_intrinsics(images, SPEC)
    with pytest.raises(CalibrationError, match="no images"):
        calibrate_folder(tmp_path, SPEC)
    write_png(tmp_path / "a.png", np.zeros((360, 640, 3), np.uint8))
    write_png(tmp_path / "b.png", np.zeros((180, 320, 3), np.uint8))
    with pytest.raises(CalibrationError, match="differ in size"):
        calibrate_folder(tmp_path, SPEC)
