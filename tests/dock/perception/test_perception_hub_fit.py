"""Monocular hub measurement (`colibri_dock.perception.hub_fit.hub_major_from_image`): a synthetic image drawn
from the projected hub model (no Blender), and tiny Cycles renders of docking poses."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_dock.perception.geometry import hub_depth, hub_major_px, hub_rim_points
from colibri_dock.perception.hub_fit import hub_major_from_image

CAM = CameraModel.from_yaml(default_config_path("camera.yaml"))


def _draw_hub(cam: CameraModel, tep: np.ndarray, axis: np.ndarray, seed: int = 0, ss: int = 8) -> np.ndarray:
    """A textured background, the collar, the hub (wall + rim), the flat top face and the dark
    lumen, filled from their projected outlines, anti-aliased by ``ss``x supersampling."""
    rng = np.random.default_rng(seed)
    W, H = cam.size
    big = np.full((H * ss, W * ss), 190, np.uint8)
    for _ in range(40):  # vessel-like strokes on the "sclera"
        p = rng.uniform([0, 0], [W * ss, H * ss], (2, 2)).astype(np.int32)
        cv2.line(big, tuple(int(x) for x in p[0]), tuple(int(x) for x in p[1]), int(rng.uniform(120, 160)), 3 * ss)

    def fill(radius: float, z: float, value: int) -> None:
        uv = cam.project(hub_rim_points(tep + z * axis, axis, 2.0 * radius, n=180))
        cv2.fillPoly(big, [np.rint((uv + 0.5) * ss - 0.5).astype(np.int32)], value, lineType=cv2.LINE_8)

    fill(1.3, -1.35, 140)    # collar
    fill(1.3, -1.1, 140)
    fill(1.0, -1.1, 225)     # hub wall (bright metal)
    fill(1.0, -0.08, 225)
    fill(0.92, 0.0, 150)     # flat top face
    fill(0.325, 0.0, 15)     # lumen
    img = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA).astype(np.float32)
    img = np.clip(img + rng.normal(0, 3.0, img.shape), 0, 255).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


@pytest.mark.parametrize("size,tep,axis", [
    ((640, 360), (2.0, -1.0, 45.0), (0.25, -0.35, -0.9)),
    ((1280, 720), (-3.0, 2.0, 38.0), (-0.3, 0.2, -0.93)),
])
def test_synthetic_hub_is_measured_to_a_few_percent(size, tep, axis):
    cam = CAM.scaled(*size)
    tep, axis = np.asarray(tep, float), np.asarray(axis, float) / np.linalg.norm(axis)
    rgb = _draw_hub(cam, tep, axis)
    truth = hub_major_px(cam, tep, axis, 2.0)
    tep_px = cam.project(tep[None])[0]
    major, quality = hub_major_from_image(rgb, cam, tep_px, axis, 2.0)
    assert major is not None and quality > 0.3
    assert major == pytest.approx(truth, rel=0.03)
    assert hub_depth(cam, tep_px, axis, major, 2.0) == pytest.approx(np.linalg.norm(tep), rel=0.03)
    # the camera model of another resolution: the result is in that camera's pixels
    major_full, _ = hub_major_from_image(rgb, CAM, (tep_px + 0.5) * CAM.width / size[0] - 0.5, axis, 2.0)
    assert major_full == pytest.approx(truth * CAM.width / size[0], rel=0.03)
    # a TEP pixel 1.5 px off and the axis 2.5 deg off still measure it (the TEP is refined)
    off = np.cross(axis, [1.0, 0.0, 0.0])
    axis2 = np.cos(np.deg2rad(2.5)) * axis + np.sin(np.deg2rad(2.5)) * off / np.linalg.norm(off)
    major2, _ = hub_major_from_image(rgb, cam, tep_px + [1.5, -1.0], axis2, 2.0)
    assert major2 == pytest.approx(truth, rel=0.05)


def test_no_hub_small_hub_or_outside_is_rejected():
    cam = CAM.scaled(640, 360)
    tep, axis = np.array([0.0, 0.0, 45.0]), np.array([0.0, 0.3, -0.95]) / np.linalg.norm([0.0, 0.3, -0.95])
    rgb = _draw_hub(cam, tep, axis)
    tep_px = cam.project(tep[None])[0]
    # the same background without a trocar
    blank = _draw_hub(cam, np.array([0.0, 0.0, 1e4]), axis)  # the hub far away: a sub-pixel speck
    major, quality = hub_major_from_image(blank, cam, tep_px, axis, 2.0)
    assert major is None and quality == 0.0
    # a hub of ~10 px is below min_major_px
    small = cam.scaled(160, 90)
    major, _ = hub_major_from_image(cv2.resize(rgb, (160, 90), interpolation=cv2.INTER_AREA), small,
                                    (tep_px + 0.5) / 4 - 0.5, axis, 2.0)
    assert major is None
    # the top face turned away from the camera, and a TEP outside the image
    assert hub_major_from_image(rgb, cam, tep_px, -axis, 2.0)[0] is None
    assert hub_major_from_image(rgb, cam, np.array([-50.0, 10.0]), axis, 2.0)[0] is None


@pytest.mark.blender
def test_rendered_docking_frames():
    from colibri_core.kinematics import Kinematics
    from colibri_core.transforms import invert_T
    from colibri_dock.config import DockConfig
    from colibri_dock.sim.trial import load_sim_setup
    from colibri_dock.sim.world import sample_trial
    from colibri_gen.renderer import SceneRenderer

    cfg = DockConfig()
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    kin = Kinematics(robot_cfg)
    W, H = 640, 360  # the hub ~40 px (at 320x180, ~20 px, the error grows to ~7 %)
    cam = camera.scaled(W, H)
    spec = sample_trial(cfg.sim, kin, camera, geometry, T_tool_cam, seed=2024, index=1)
    T_bt = spec.T_base_trocar(0.0)
    T_approach = np.eye(4)  # aligned with the axis, the tip 2 mm above the TEP
    T_approach[:3, :3] = T_bt[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    T_approach[:3, 3] = T_bt[:3, 3] + 2.0 * T_bt[:3, 2]
    r = SceneRenderer(camera=camera, width=W, height=H, engine="cycles", samples=2)
    try:
        T_cam_tool = invert_T(spec.T_tool_cam_true)
        for T_base_tool in (kin.forward(spec.q_start), T_approach):
            T_cam_trocar = invert_T(T_base_tool @ spec.T_tool_cam_true) @ T_bt
            T_cam_eye = T_cam_trocar @ np.linalg.inv(spec.T_eye_trocar)
            res = r.render(T_cam_eye, spec.T_eye_trocar, T_cam_tool=T_cam_tool)
            tep, axis = T_cam_trocar[:3, 3], T_cam_trocar[:3, 2]
            major, quality = hub_major_from_image(res.rgb, cam, res.tep_px, axis, 2.0, trocar=geometry.trocar)
            assert major is not None and quality > 0.2
            assert major == pytest.approx(hub_major_px(cam, tep, axis, 2.0), rel=0.06)
        # the same view with the trocar moved out of the scene: nothing to measure at that pixel
        T_away = spec.T_eye_trocar.copy()
        T_away[:3, 3] += 500.0 * T_away[:3, 2]
        res2 = r.render(T_cam_eye, T_away, T_cam_tool=T_cam_tool)
        major, quality = hub_major_from_image(res2.rgb, cam, res.tep_px, axis, 2.0, trocar=geometry.trocar)
        assert major is None and quality == 0.0
    finally:
        r.close()


def _defocused(rgb: np.ndarray, blur_px: float) -> np.ndarray:
    """The image through a uniform blur disc of ``blur_px`` diameter (a defocused thin lens)."""
    r = max(1, int(round(0.5 * blur_px)))
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    cv2.circle(k, (r, r), r, 1.0, -1)
    return cv2.filter2D(rgb, -1, k / k.sum())


def test_defocused_hub_is_measured_with_the_optics_and_refused_beyond_the_cap():
    """The camera file's lens (f/4, focused at 40 mm): at 44 mm the hub is a 6 px blur disc, the fit
    that probes at the blur measures the size within 3 %; at 55 mm (18 px) it says the hub is
    defocused instead of guessing."""
    from colibri_core.camera import read_camera_optics

    optics = read_camera_optics(default_config_path("camera.yaml"))
    axis = np.array([0.25, -0.35, -0.9]) / np.linalg.norm([0.25, -0.35, -0.9])
    tep = np.array([2.0, -1.0, 44.0])
    blur = float(optics.blur_px(CAM, tep[2]))
    assert 5.5 < blur < 6.5
    rgb = _defocused(_draw_hub(CAM, tep, axis), blur)
    tep_px, truth = CAM.project(tep[None])[0], hub_major_px(CAM, tep, axis, 2.0)
    major, quality = hub_major_from_image(rgb, CAM, tep_px, axis, 2.0, optics=optics)
    assert major == pytest.approx(truth, rel=0.03) and quality > 0.2
    far = np.array([2.0, -1.0, 55.0])
    rgb_far = _defocused(_draw_hub(CAM, far, axis), float(optics.blur_px(CAM, far[2])))
    assert hub_major_from_image(rgb_far, CAM, CAM.project(far[None])[0], axis, 2.0, optics=optics) == (None, 0.0)
    from colibri_dock.perception.hub_fit import fit_hub

    assert fit_hub(rgb_far, CAM, CAM.project(far[None])[0], axis, 2.0, optics=optics).reason.startswith("defocused")
    # in focus the optics change nothing
    near = np.array([2.0, -1.0, 40.0])
    sharp, px40 = _draw_hub(CAM, near, axis), CAM.project(near[None])[0]
    assert (hub_major_from_image(sharp, CAM, px40, axis, 2.0, optics=optics)
            == hub_major_from_image(sharp, CAM, px40, axis, 2.0))


def test_the_blur_is_measured_from_the_lumen_rim():
    """A defocused hub looks bigger on renders, and the depth its size implies nearer, where the
    optics predict it sharp: the fit measures the blur from the image (the rise across the lumen
    rim) and refuses a hub past the cap even with optics that would call it focused."""
    from colibri_core.camera import CameraOptics
    from colibri_dock.perception.hub_fit import fit_hub, hub_edge_blur_px

    axis = np.array([0.25, -0.35, -0.9]) / np.linalg.norm([0.25, -0.35, -0.9])
    tep = np.array([2.0, -1.0, 44.0])
    sharp = _draw_hub(CAM, tep, axis)
    measured = [hub_edge_blur_px(_defocused(sharp, b), CAM, tep, axis, 2.0) for b in (4.0, 7.0, 10.0, 13.0)]
    assert np.all(np.diff(measured) > 1.5), measured            # grows with the disc
    assert abs(measured[1] - 7.0) < 1.5 and abs(measured[2] - 10.0) < 1.5, measured
    assert hub_edge_blur_px(sharp, CAM, tep, axis, 2.0) < 3.0
    # with optics: the larger of the measured disc and the optics' at the hub's depth
    far_focus = CameraOptics(f_number=4.0, focus_distance_mm=60.0, pixel_pitch_um=2.8, width=CAM.width)
    assert hub_edge_blur_px(sharp, CAM, tep, axis, 2.0, optics=far_focus) == pytest.approx(
        float(far_focus.blur_px(CAM, tep[2])))
    # optics that put the focus at the hub (blur 0 there) do not make a 10 px blurred hub usable
    focused_here = CameraOptics(f_number=4.0, focus_distance_mm=44.0, pixel_pitch_um=2.8, width=CAM.width)
    fit = fit_hub(_defocused(sharp, 10.0), CAM, CAM.project(tep[None])[0], axis, 2.0, optics=focused_here)
    assert fit.major_px is None and fit.reason.startswith("defocused") and fit.blur_px > 7.0
    # at 4 px the same optics measure it
    fit = fit_hub(_defocused(sharp, 4.0), CAM, CAM.project(tep[None])[0], axis, 2.0, optics=focused_here)
    assert fit.major_px == pytest.approx(hub_major_px(CAM, tep, axis, 2.0), rel=0.03)


def _tilted(axis: np.ndarray, deg: float, about) -> np.ndarray:
    """``axis`` turned by ``deg`` about the normal of the plane it spans with ``about``."""
    k = np.cross(axis, about)
    k = k / np.linalg.norm(k)
    t = np.radians(deg)
    return np.cos(t) * axis + np.sin(t) * np.cross(k, axis)


@pytest.mark.parametrize("seed_deg", [15.0, 20.0])
def test_the_axis_search_finds_the_hub_a_wrong_seed_axis_mis_sized(seed_deg):
    """The hub's size depends on the axis it is fitted with: seeded 15-20 deg off (the axis network
    beside the trocar on the loop's renders) the size is 2-3 % off; with ``axis_search_deg`` the fit
    scores the axes of a cone around the seed and finds the hub's own, the size within 1 %. A seed
    that is right stays (nothing fits better)."""
    from colibri_core.camera import read_camera_optics
    from colibri_core.rotations import angle_between_axes
    from colibri_dock.perception.hub_fit import fit_hub

    optics = read_camera_optics(default_config_path("camera.yaml"))
    tep = np.array([1.5, 2.5, 41.5])
    axis = _tilted(-tep / np.linalg.norm(tep), 21.0, [1.0, 0.0, 0.0])   # 21 deg from the line of sight
    rgb = _defocused(_draw_hub(CAM, tep, axis), float(optics.blur_px(CAM, tep[2])))
    tep_px, truth = CAM.project(tep[None])[0], hub_major_px(CAM, tep, axis, 2.0)
    seed = _tilted(axis, seed_deg, [1.0, 0.0, 0.0])
    plain = fit_hub(rgb, CAM, tep_px, seed, 2.0, optics=optics)
    assert abs(plain.major_px / truth - 1) > 0.015 and not plain.searched
    found = fit_hub(rgb, CAM, tep_px, seed, 2.0, optics=optics, axis_search_deg=24.0)
    assert found.searched and found.major_px == pytest.approx(truth, rel=0.01)
    assert np.degrees(angle_between_axes(found.axis_cam, axis)) < 4.0
    assert found.distance_mm == pytest.approx(np.linalg.norm(tep), rel=0.01)
    right = fit_hub(rgb, CAM, tep_px, axis, 2.0, optics=optics, axis_search_deg=24.0)
    assert not right.searched and right.major_px == fit_hub(rgb, CAM, tep_px, axis, 2.0, optics=optics).major_px
