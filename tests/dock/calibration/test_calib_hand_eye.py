"""Eye-in-hand calibration against known truth: image-based, exact board poses, pixel noise,
and degenerate pose sets."""

from __future__ import annotations

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.kinematics import Kinematics
from colibri_core.transforms import compose, load_transform_yaml, make_T, save_transform_yaml
from colibri_dock.calibration.board import BoardSpec
from colibri_dock.calibration.hand_eye import (
    METHODS,
    DegeneratePoseSetError,
    View,
    calibrate_hand_eye,
    load_views,
    pose_diversity,
    transform_error,
)
from colibri_dock.calibration.poses import aim_joints
from colibri_dock.calibration.synthetic import RenderOptions, make_synthetic_set, perturb_T, place_board

SPEC = BoardSpec.parse("charuco:11x7:2.5:1.8:DICT_4X4_50")


@pytest.fixture(scope="module")
def camera() -> CameraModel:
    return CameraModel.from_yaml(default_config_path("camera.yaml")).scaled(640, 360)


@pytest.fixture(scope="module")
def truth_T_tool_cam() -> np.ndarray:
    """A truth that differs from the nominal mount (so returning the nominal cannot pass)."""
    nominal = load_transform_yaml(default_config_path("hand_eye.yaml"))
    return perturb_T(nominal, 1.2, np.deg2rad(1.5), np.random.default_rng(7))


@pytest.fixture(scope="module")
def clean_set(module_tmp, camera, truth_T_tool_cam):
    folder = module_tmp("hand_eye_clean")
    s = make_synthetic_set(folder, camera, truth_T_tool_cam, SPEC, n_poses=20, tilt_max_rad=0.45, seed=1)
    views, not_found = load_views(folder, folder / "poses.jsonl", camera, SPEC)
    return s, views, not_found


def test_hand_eye_from_noise_free_images_within_0p1mm_0p1deg(clean_set, camera, truth_T_tool_cam):
    s, views, not_found = clean_set
    assert not not_found and len(views) == 20
    res = calibrate_hand_eye(views, camera, METHODS)
    d_mm, d_deg = transform_error(res.T_tool_cam, truth_T_tool_cam)
    assert d_mm < 0.1 and d_deg < 0.1, (d_mm, d_deg)
    d_mm, d_deg = transform_error(res.T_base_board, s.T_base_board)
    assert d_mm < 0.1 and d_deg < 0.1
    # every closed-form method is close; the refinement is at least as good as the best start
    for m in res.methods:
        m_mm, m_deg = transform_error(m.T_tool_cam, truth_T_tool_cam)
        assert m_mm < 0.5 and m_deg < 0.2, (m.method, m_mm, m_deg)
    assert res.rms_px <= min(m.train_reprojection_px for m in res.methods) + 1e-9
    # held-out residuals exist (every 5th view) and are small
    h = res.holdout.summary()
    assert h["n"] == 4 and res.holdout_views == ["000004.png", "000009.png", "000014.png", "000019.png"]
    assert h["translation_rms_mm"] < 0.05 and h["rotation_rms_deg"] < 0.1 and h["reprojection_rms_px"] < 0.2


def test_hand_eye_solvers_exact_on_exact_board_poses(clean_set, camera, truth_T_tool_cam):
    """The solver chain alone (no detection): board poses and corners from the truth."""
    s, views, _ = clean_set
    exact = [View(v.name, v.T_base_tool, v.object_points, camera.project_T(T, v.object_points), T, 0.0)
             for v, T in zip(views, s.T_cam_board, strict=True)]
    res = calibrate_hand_eye(exact, camera, METHODS)
    for m in res.methods:
        m_mm, m_deg = transform_error(m.T_tool_cam, truth_T_tool_cam)
        assert m_mm < 1e-6 and m_deg < 1e-6, m.method
    d_mm, d_deg = transform_error(res.T_tool_cam, truth_T_tool_cam)
    assert d_mm < 1e-6 and d_deg < 1e-6
    assert res.rms_px < 1e-6


def test_error_grows_smoothly_and_bounded_with_pixel_noise(tmp_path, camera, truth_T_tool_cam):
    """Gaussian pixel noise up to sigma 50 grey levels (board contrast 205): the corner noise
    grows, the hand-eye error stays proportional to it (no breakdown) and bounded."""
    errors = []
    for sigma in (0.0, 20.0, 50.0):
        folder = tmp_path / f"noise{sigma:g}"
        make_synthetic_set(folder, camera, truth_T_tool_cam, SPEC, n_poses=12, tilt_max_rad=0.45, seed=2,
                           options=RenderOptions(noise_sigma=sigma))
        views, not_found = load_views(folder, folder / "poses.jsonl", camera, SPEC)
        assert not not_found
        res = calibrate_hand_eye(views, camera, ("horaud",), holdout_every=0)
        errors.append((*transform_error(res.T_tool_cam, truth_T_tool_cam), res.rms_px))
    mm, deg, px = np.array(errors).T
    print("noise sigma 0/20/50: error mm", mm, "deg", deg, "rms px", px)
    assert px[0] < px[1] < px[2] and px[2] > 2 * px[0]  # the corner noise grows with the pixel noise
    assert np.all(mm < 0.4 * px) and np.all(deg < 0.4 * px)  # error proportional to it: ~0.1 mm / px
    assert mm.max() < 0.25 and deg.max() < 0.25


def test_one_axis_pose_set_is_detected_as_degenerate(tmp_path, camera, truth_T_tool_cam):
    kin = Kinematics()
    T_bb = place_board(kin, truth_T_tool_cam, SPEC)
    target = compose(T_bb, make_T(t=SPEC.centre_mm))[:3, 3]
    qs = [aim_joints(kin, truth_T_tool_cam, target, a, 0.1, 0.0) for a in np.linspace(-0.35, 0.35, 8)]
    report = pose_diversity([kin.forward(q) for q in qs])
    assert report.degenerate and "about one axis" in report.message
    # the axis is tool-frame Ry(-b) e_x, as the kinematics says for a tilt about A at fixed B
    np.testing.assert_allclose(np.abs(report.dominant_axis_tool), np.abs([np.cos(0.1), 0.0, np.sin(0.1)]), atol=1e-6)
    folder = tmp_path / "one_axis"
    make_synthetic_set(folder, camera, truth_T_tool_cam, SPEC, qs=qs)
    views, _ = load_views(folder, folder / "poses.jsonl", camera, SPEC)
    with pytest.raises(DegeneratePoseSetError, match="about one axis"):
        calibrate_hand_eye(views, camera, ("horaud",), holdout_every=0)


def test_too_little_rotation_is_degenerate():
    kin = Kinematics()
    for tilt in (0.01, 0.03):  # 0.6 deg (below the 1 deg motion threshold) and 1.7 deg
        qs = [[x, y, 0, a, b] for x, y, a, b in [(0, 0, 0, 0), (1, 0, tilt, 0), (0, 1, 0, tilt), (1, 1, tilt, tilt)]]
        report = pose_diversity([kin.forward(np.array(q, float)) for q in qs])
        assert report.degenerate and "too little rotation" in report.message
    tilts = [(0, 0), (0.3, 0), (0, 0.3), (-0.2, -0.2)]
    good = pose_diversity([kin.forward(np.array([0, 0, 0, a, b])) for a, b in tilts])
    assert not good.degenerate and good.axis_spread_deg > 20


def test_output_loads_back_as_the_runtime_loads_it(clean_set, camera, tmp_path):
    _, views, _ = clean_set
    res = calibrate_hand_eye(views, camera, ("park",))
    out = tmp_path / "hand_eye.yaml"
    save_transform_yaml(out, res.T_tool_cam, "T_tool_cam", extra=res.extra())
    np.testing.assert_allclose(load_transform_yaml(out, "T_tool_cam"), res.T_tool_cam, atol=1e-12)
    np.testing.assert_allclose(load_transform_yaml(out, "T_base_board"), res.T_base_board, atol=1e-12)


@pytest.mark.parametrize("fields, message", [
    ('"q": ["x", 0, 0, 0, 0]', "'q' must be 5 finite numbers"),
    ('"q": [NaN, 0, 0, 0, 0]', "'q' must be 5 finite numbers"),
    ('"q": [true, 0, 0, 0, 0]', "'q' must be 5 finite numbers"),
    ('"T_base_tool": [[1, 0], [0]]', "'T_base_tool' must be a rigid 4x4"),
    ('"q": [0, 0, 0, 0, 0], "index": "3"', "'index' must be an integer"),
])
def test_a_bad_pose_line_is_one_line_naming_file_and_line(tmp_path, fields, message):
    from colibri_dock.calibration.poses import PoseFileError, read_pose_records

    path = tmp_path / "poses.jsonl"
    path.write_text('{"image": "a.png", "q": [0, 0, 0, 0, 0]}\n{"image": "b.png", ' + fields + "}\n")
    with pytest.raises(PoseFileError) as exc:
        read_pose_records(path)
    assert str(exc.value).startswith(f"{path}:2: ") and message in str(exc.value)
