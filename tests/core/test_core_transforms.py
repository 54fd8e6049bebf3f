"""Transform helpers and the one Blender->OpenCV camera frame change."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colibri_core.transforms import (
    T_cv_from_blender_cam,
    apply_T,
    compose,
    invert_T,
    is_rigid,
    load_transform_yaml,
    look_at_R,
    make_T,
    save_transform_yaml,
)


def _random_T(rng):
    return make_T(Rotation.random(random_state=rng.integers(1 << 30)).as_matrix(), rng.normal(0, 20, 3))


def test_compose_invert_apply():
    rng = np.random.default_rng(0)
    T_a_b, T_b_c = _random_T(rng), _random_T(rng)
    p_c = rng.normal(0, 10, (7, 3))
    T_a_c = compose(T_a_b, T_b_c)
    np.testing.assert_allclose(apply_T(T_a_c, p_c), apply_T(T_a_b, apply_T(T_b_c, p_c)), atol=1e-12)
    np.testing.assert_allclose(compose(T_a_c, invert_T(T_a_c)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert_T(T_a_b), np.linalg.inv(T_a_b), atol=1e-12)
    assert is_rigid(T_a_c) and not is_rigid(np.diag([1, 1, -1, 1.0]))


def test_blender_camera_to_opencv():
    # A Blender camera looking down -Z with +Y up: a point 10 mm in front of it and 1 mm up
    # is at z=+10 (forward) and y=-1 (up is -y) in OpenCV's camera frame.
    T_blendercam_world = np.eye(4)
    p_world = np.array([0.5, 1.0, -10.0])
    T_cv_world = T_cv_from_blender_cam(T_blendercam_world)
    np.testing.assert_allclose(apply_T(T_cv_world, p_world), [0.5, -1.0, 10.0])
    # the change is an involution and keeps rigidity
    rng = np.random.default_rng(3)
    T = _random_T(rng)
    np.testing.assert_allclose(T_cv_from_blender_cam(T_cv_from_blender_cam(T)), T, atol=1e-15)
    assert is_rigid(T_cv_from_blender_cam(T))


def test_look_at_puts_target_on_optical_axis_with_up_hint():
    c = np.array([0.0, -15.0, -35.0])
    target = np.array([0.0, 0.0, 8.0])
    R = look_at_R(target - c, up_hint=(0, -1, 0))
    assert np.linalg.det(R) == pytest.approx(1.0)
    p_cam = R.T @ (target - c)
    np.testing.assert_allclose(p_cam[:2], 0.0, atol=1e-12)
    assert p_cam[2] > 0
    up_cam = R.T @ np.array([0, -1.0, 0])
    assert up_cam[1] < 0  # the hint points up in the image (-v)


def test_transform_yaml_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(5)
    T = _random_T(rng)
    path = tmp_path / "hand_eye.yaml"
    save_transform_yaml(path, T, "T_tool_cam", {"method": "park"})
    np.testing.assert_allclose(load_transform_yaml(path, "T_tool_cam"), T, atol=1e-12)
    with pytest.raises(ValueError, match="'T_other' missing"):
        load_transform_yaml(path, "T_other")
    with pytest.raises(ValueError, match="not a rigid"):
        save_transform_yaml(tmp_path / "x.yaml", np.diag([2.0, 1, 1, 1]))
    with pytest.raises(FileNotFoundError):
        load_transform_yaml(tmp_path / "missing.yaml")
    (tmp_path / "garbage.yaml").write_text("::: [")
    with pytest.raises(ValueError, match="not an OpenCV FileStorage"):
        load_transform_yaml(tmp_path / "garbage.yaml")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda T: T.__setitem__((0, 3), np.nan), "holds a non-finite value"),
        (lambda T: T.__setitem__((1, 1), np.inf), "holds a non-finite value"),
        (lambda T: T.__setitem__((0, 0), 1.5), "is not a rigid transform"),
        (lambda T: T.__setitem__((3, 0), 0.5), "is not a rigid transform"),
        (lambda T: T[:3, 0].__imul__(-1), "is not a rigid transform"),  # a reflection, det -1
    ],
)
def test_a_broken_hand_eye_file_is_one_line_naming_the_file(tmp_path, edit, message):
    import cv2

    T = _random_T(np.random.default_rng(2))
    edit(T)
    path = tmp_path / "hand_eye.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    fs.write("T_tool_cam", T)
    fs.release()
    with pytest.raises(ValueError) as exc:
        load_transform_yaml(path, "T_tool_cam")
    text = str(exc.value)
    assert text.startswith(f"{path}: 'T_tool_cam' ") and message in text and "\n" not in text


def test_a_hand_written_transform_with_integers_reads_right(tmp_path):
    path = tmp_path / "hand_eye.yaml"
    path.write_text("%YAML:1.0\n---\nT_tool_cam: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n"
                    "   data: [ 1, 0, 0, 0.5, 0, 1, 0, -2, 0, 0, 1, 30, 0, 0, 0, 1 ]\n")
    np.testing.assert_array_equal(load_transform_yaml(path), make_T(np.eye(3), [0.5, -2, 30]))
    path.write_text(path.read_text().replace("0, 0, 0, 1 ]", "0, 0, x, 1 ]"))
    with pytest.raises(ValueError, match="missing or not a 4x4 matrix"):
        load_transform_yaml(path)
