"""colibri_core.overlay: markers land on their (sub-)pixel, the uncertainty ellipse, the projected
axis; the generator's contact sheet and the eval sheet draw with it."""

import numpy as np
import pytest

from colibri_core import overlay
from tests.train_fixtures import make_tep_dataset, nominal_camera


def _centroid(img: np.ndarray, channel: int) -> np.ndarray:
    w = img[..., channel].astype(float)
    ys, xs = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    return np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])


@pytest.mark.parametrize("px", [(20.0, 30.0), (20.25, 30.75), (41.5, 12.4)])
def test_tep_cross_is_centred_on_its_subpixel(px):
    img = np.zeros((48, 64, 3), np.uint8)
    overlay.draw_tep(img, px, (0, 255, 0), radius=6)
    np.testing.assert_allclose(_centroid(img, 1), px, atol=0.08)
    assert img[..., 0].max() == 0 and img[..., 2].max() == 0  # only the colour asked for


def test_markers_skip_missing_or_non_finite_points():
    img = np.zeros((20, 20, 3), np.uint8)
    overlay.draw_tep(img, None)
    overlay.draw_tip(img, [np.nan, 3.0])
    overlay.draw_axis(img, None)
    overlay.draw_link(img, [1, 1], None, (255, 0, 0))
    assert img.max() == 0


def test_covariance_ellipse_axes_and_angle():
    a = np.radians(30.0)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    cov = R @ np.diag([9.0, 1.0]) @ R.T  # std 3 px along 30 deg, 1 px across
    (major, minor), angle = overlay.covariance_ellipse(cov, sigma=2.0)
    assert major == pytest.approx(6.0) and minor == pytest.approx(2.0)
    assert (angle - 30.0) % 180.0 == pytest.approx(0.0, abs=1e-6)
    img = np.zeros((60, 60, 3), np.uint8)
    overlay.draw_tep(img, (30, 30), (0, 200, 255), radius=2, cov_px=cov)
    ys, xs = np.nonzero(img[..., 2] > 60)
    d = np.hypot(xs - 30, ys - 30)
    assert 5.0 < d.max() < 7.5  # the ellipse reaches out to 2 sigma along the major axis


def test_axis_polyline_projects_the_axis_and_refuses_behind_the_camera():
    cam = nominal_camera(320, 180)
    T = overlay.axis_pose(np.array([1.0, -2.0, 40.0]), np.array([0.0, 0.6, -0.8]))
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.6, -0.8], atol=1e-12)
    uv = overlay.axis_polyline(cam, T, length_mm=3.0, n=4)
    expect = cam.project(np.array([1.0, -2.0, 40.0]) + np.outer([0, 1, 2, 3], [0.0, 0.6, -0.8]))
    np.testing.assert_allclose(uv, expect, atol=1e-9)
    behind = overlay.axis_pose(np.array([0.0, 0.0, 1.5]), np.array([0.0, 0.0, -1.0]))
    assert overlay.axis_polyline(cam, behind, length_mm=3.0) is None


def test_contact_sheet_and_eval_sheet_draw_with_the_overlay(tmp_path):
    from colibri_core.dataset import Dataset, read_png
    from colibri_gen.tools import contact_sheet, draw_label
    from colibri_train.plots import plot_worst_frames

    root = make_tep_dataset(tmp_path / "ds", n=3, size=(96, 64), with_axis=True)
    ds = Dataset(root)
    lab = ds.labels[0]
    drawn = draw_label(ds.image(lab), lab, ds.camera)
    expect = np.ascontiguousarray(ds.image(lab).copy())
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(lab.R_cam_trocar), lab.t_cam_trocar_mm
    overlay.draw_axis(expect, overlay.axis_polyline(ds.camera, T, 3.0), thickness=1, arrow=False)
    overlay.draw_tep(expect, lab.tep_px, overlay.TEP_SEEN, thickness=1)
    np.testing.assert_array_equal(drawn, expect)
    assert contact_sheet(root, tmp_path / "sheet.png", count=3, cols=3, tile_width=96) == 3
    assert read_png(tmp_path / "sheet.png").shape == (64, 288, 3)
    # the eval sheet: worst frame first, the truth's green cross where the label says
    frames = [{"dataset": str(root), "frame_id": lb.frame_id, "gt_px": lb.tep_px,
               "subpixel_px": [lb.tep_px[0] + 3.0 * i, lb.tep_px[1]]} for i, lb in enumerate(ds.labels)]
    path = plot_worst_frames({"frames": frames}, "subpixel", tmp_path / "worst.png", count=2, cols=2,
                             tile_width=96)
    sheet = read_png(path)
    assert sheet.shape == (64, 192, 3)
    green = (sheet[..., 1] > 200) & (sheet[..., 0] < 80) & (sheet[..., 2] < 80)
    ys, xs = np.nonzero(green[:, :96])
    worst = ds.labels[2].tep_px
    assert abs(np.median(xs) - worst[0]) < 1.0 and abs(np.median(ys) - worst[1]) < 1.0
    assert plot_worst_frames({"frames": [dict(frames[0], gt_px=None)]}, "subpixel", tmp_path / "x.png") is None
