"""Marker-based axis labels on synthetic images of an ArUco marker with known poses."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from colibri_core.camera import CameraModel
from colibri_core.dataset import Dataset
from colibri_core.rotations import angle_between_axes, rotation_from_axis
from colibri_core.transforms import compose, make_T, rot_x, rot_y, save_transform_yaml
from colibri_train.marker import MarkerLabelError, MarkerPoseEstimator, label_marker

MARKER_MM = 8.0
BOARD_MM = 14.0  # white board around the marker (the quiet zone the detector needs)
# the trocar sits 6 mm beside the marker centre, its axis tilted 10 deg from the marker normal
T_MARKER_TROCAR = make_T(rot_x(np.deg2rad(10.0)) @ rot_y(np.deg2rad(-5.0)), [6.0, -2.0, 1.5])


def _camera(distorted: bool = True) -> CameraModel:
    K = np.array([[900.0, 0, 321.5], [0, 905.0, 238.0], [0, 0, 1]])
    dist = np.array([-0.12, 0.08, 0.0005, -0.0008, 0.0]) if distorted else np.zeros(5)
    return CameraModel(K, 640, 480, dist)


_RAYS: dict[bytes, np.ndarray] = {}


def _pixel_rays(cam: CameraModel) -> np.ndarray:
    """Undistorted rays (z = 1) of every pixel, cached per camera (undistortion is the slow part)."""
    key = cam.K.tobytes() + cam.dist.tobytes() + bytes(str(cam.size), "ascii")
    if key not in _RAYS:
        u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
        xy = cam.normalized(np.stack([u.ravel(), v.ravel()], 1))
        _RAYS[key] = np.concatenate([xy, np.ones((u.size, 1))], 1)
    return _RAYS[key]


def render_marker(camera: CameraModel, T_cam_marker: np.ndarray, marker_id: int = 7, dictionary=cv2.aruco.DICT_4X4_50,
                  supersample: int = 2, background: int = 60) -> np.ndarray:
    """Exact (distortion included) rendering of a planar marker on a white board: each camera
    pixel is unprojected, intersected with the marker plane and looked up in the marker image."""
    side = 600
    marker = cv2.aruco.generateImageMarker(cv2.aruco.getPredefinedDictionary(dictionary), marker_id, side, borderBits=1)
    s = supersample
    cam = camera.scaled(camera.width * s, camera.height * s)
    rays = _pixel_rays(cam)
    R, t = T_cam_marker[:3, :3], T_cam_marker[:3, 3]
    n = R[:, 2]
    lam = (n @ t) / (rays @ n)
    p_marker = (lam[:, None] * rays - t) @ R  # R^T (p - t)
    x, y = p_marker[:, 0], p_marker[:, 1]
    # marker image pixel centres: X = (col + 0.5) / side * S - S/2, Y = S/2 - (row + 0.5) / side * S
    col = (x + MARKER_MM / 2) / MARKER_MM * side - 0.5
    row = (MARKER_MM / 2 - y) / MARKER_MM * side - 0.5
    val = cv2.remap(marker, col.reshape(cam.height, cam.width).astype(np.float32),
                    row.reshape(cam.height, cam.width).astype(np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=255).astype(float)
    on_board = (np.abs(x) < BOARD_MM / 2) & (np.abs(y) < BOARD_MM / 2) & (lam > 0)
    img = np.where(on_board.reshape(cam.height, cam.width), val, background)
    img = cv2.resize(img.astype(np.float32), (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    rng = np.random.default_rng(0)
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def _pose(tilt_deg: float, azimuth_deg: float, t) -> np.ndarray:
    a, b = np.deg2rad(tilt_deg), np.deg2rad(azimuth_deg)
    normal_towards_cam = np.array([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), -np.cos(a)])
    return make_T(rotation_from_axis(normal_towards_cam, roll=0.3 + b), t)


POSES = [_pose(0, 0, [0, 0, 60]), _pose(25, 40, [3, -2, 55]), _pose(40, 200, [-4, 3, 65]),
         _pose(15, 300, [6, 5, 50])]


@pytest.mark.parametrize("distorted", [False, True])
def test_marker_pose_gives_the_trocar_axis_within_a_degree(distorted):
    cam = _camera(distorted)
    est = MarkerPoseEstimator(cam, MARKER_MM, "DICT_4X4_50", marker_id=7)
    for T in POSES:
        pose, reason = est.detect(render_marker(cam, T))
        assert pose is not None, reason
        assert pose.marker_id == 7
        true_axis = compose(T, T_MARKER_TROCAR)[:3, 2]
        got_axis = compose(pose.T_cam_marker, T_MARKER_TROCAR)[:3, 2]
        err = np.degrees(angle_between_axes(got_axis, true_axis))
        print(f"axis error {err:.3f} deg, position error {np.linalg.norm(pose.T_cam_marker[:3, 3] - T[:3, 3]):.3f} mm")
        assert err < 1.0
        assert np.linalg.norm(pose.T_cam_marker[:3, 3] - T[:3, 3]) < 1.0  # mm, at 50-65 mm


def test_label_marker_writes_a_dataset_and_lists_frames_without_marker(tmp_path):
    cam = _camera(True)
    frames = tmp_path / "frames"
    frames.mkdir()
    for i, T in enumerate(POSES):
        cv2.imwrite(str(frames / f"f{i:02d}.png"), render_marker(cam, T))
    cv2.imwrite(str(frames / "f99_empty.png"), np.full((480, 640, 3), 90, np.uint8))
    out = tmp_path / "ds"
    report = label_marker(frames, cam, MARKER_MM, T_MARKER_TROCAR, out, marker_id=7)
    assert report["labelled"] == 4 and report["no_marker_count"] == 1
    assert report["no_marker"][0]["source"] == "f99_empty.png"
    ds = Dataset(out)
    assert len(ds) == 4
    for lab, T in zip(ds.labels, POSES, strict=True):
        T_true = compose(T, T_MARKER_TROCAR)
        assert np.degrees(angle_between_axes(lab.axis, T_true[:3, 2])) < 1.0
        tep_true = cam.project(T_true[:3, 3].reshape(1, 3))[0]
        assert np.linalg.norm(np.asarray(lab.tep_px) - tep_true) < 2.0
        assert lab.tep_visible
        assert ds.image(lab).shape == (480, 640, 3)
    # resume is a no-op with the same settings; another setting is refused, nothing lost
    again = label_marker(frames, cam, MARKER_MM, T_MARKER_TROCAR, out, marker_id=7, resume=True)
    assert again["labelled"] == 4 and len(Dataset(out)) == 4
    from colibri_core.dataset import DatasetError

    with pytest.raises(DatasetError, match="another dataset"):
        label_marker(frames, cam, 9.0, T_MARKER_TROCAR, out, marker_id=7, resume=True)
    assert len(Dataset(out)) == 4


def test_label_marker_cli_and_its_errors(tmp_path):
    from colibri_train.cli import app

    cam = _camera(False)
    cam_yaml = tmp_path / "camera.yaml"
    cam.to_yaml(cam_yaml)
    tf = tmp_path / "marker_trocar.yaml"
    save_transform_yaml(tf, T_MARKER_TROCAR, name="T_marker_trocar")
    frames = tmp_path / "frames"
    frames.mkdir()
    for i, T in enumerate(POSES[:2]):
        cv2.imwrite(str(frames / f"{i}.png"), render_marker(cam, T, marker_id=3))
    runner = CliRunner()
    base = ["label-marker", str(frames), "--camera", str(cam_yaml), "--marker-size", str(MARKER_MM),
            "--marker-to-trocar", str(tf)]
    r = runner.invoke(app, [*base, "--out", str(tmp_path / "ds"), "--marker-id", "3"])
    assert r.exit_code == 0, r.output
    assert len(Dataset(tmp_path / "ds")) == 2
    # the wrong marker id: frames are listed, the run is not fatal, the dataset is empty
    r = runner.invoke(app, [*base, "--out", str(tmp_path / "ds2"), "--marker-id", "5"])
    assert r.exit_code == 0, r.output
    assert "2 without a usable marker" in r.output
    # bad inputs: one line, non-zero exit, no traceback
    for args, msg in (
        ([*base[:3], str(tmp_path / "nope.yaml"), *base[4:], "--out", str(tmp_path / "o1")], "camera file not found"),
        (["label-marker", str(tmp_path / "video.mp4"), *base[2:], "--out", str(tmp_path / "o2")], "no such file"),
        ([*base[:7], str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o3")], "transform file not found"),
        ([*base, "--out", str(tmp_path / "o4"), "--dictionary", "DICT_9X9_1"], "unknown ArUco dictionary"),
    ):
        r = runner.invoke(app, args)
        assert r.exit_code == 2, r.output
        assert msg in r.output, r.output
        assert "Traceback" not in r.output
    bad_video = tmp_path / "broken.mp4"
    bad_video.write_bytes(b"not a video at all")
    r = runner.invoke(app, ["label-marker", str(bad_video), *base[2:], "--out", str(tmp_path / "o5")])
    assert r.exit_code == 2 and "not a readable video" in r.output


def test_label_marker_reads_a_video(tmp_path):
    cam = _camera(False)
    video = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (640, 480))
    assert vw.isOpened()
    for T in POSES[:3]:
        vw.write(render_marker(cam, T))
    vw.release()
    report = label_marker(video, cam, MARKER_MM, T_MARKER_TROCAR, tmp_path / "ds", marker_id=7, every=2)
    assert report["frames_seen"] == 2 and report["labelled"] == 2
    ds = Dataset(tmp_path / "ds")
    assert [lab.frame_id for lab in ds.labels] == [0, 2]
    assert np.degrees(angle_between_axes(ds.labels[1].axis, compose(POSES[2], T_MARKER_TROCAR)[:3, 2])) < 1.5
    with pytest.raises(MarkerLabelError, match="image is 640x480"):
        label_marker(video, _camera(False).scaled(320, 240), MARKER_MM, T_MARKER_TROCAR, tmp_path / "ds3")
