"""The instrument-tip measurement (colibri_dock.perception.tip): on synthetic images of the
projected instrument and on Cycles renders of the project's scene with the instrument mounted at
a hand-eye that differs from the calibrated one the detector is given."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from blender_assets.instrument_dims import SHAFT_DIAMETER_MM, TAPER_LENGTH_MM, TIP_DIAMETER_MM, TIP_LENGTH_MM
from colibri_core.camera import CameraModel
from colibri_core.config import default_config_path
from colibri_core.transforms import apply_T, invert_T, load_transform_yaml
from colibri_dock.perception.tip import TipDetector, TipObservation, expected_tip
from colibri_dock.sim.world import perturb_transform

CAMERA = CameraModel.from_yaml(default_config_path("camera.yaml"))
T_TOOL_CAM = load_transform_yaml(default_config_path("hand_eye.yaml"))


def true_tip_px(camera: CameraModel, T_tool_cam: np.ndarray) -> np.ndarray:
    return camera.project(invert_T(T_tool_cam)[:3, 3][None])[0]


def test_expected_tip_is_the_projected_tool_origin_and_shaft_direction():
    tip, d = expected_tip(CAMERA, T_TOOL_CAM, back_mm=2.0)
    T_cam_tool = invert_T(T_TOOL_CAM)
    np.testing.assert_allclose(tip, CAMERA.project(T_cam_tool[:3, 3][None])[0], atol=1e-9)
    back = CAMERA.project(apply_T(T_cam_tool, np.array([[0.0, 0.0, -2.0]])))[0]
    np.testing.assert_allclose(d, (back - tip) / np.linalg.norm(back - tip), atol=1e-9)
    # the geometry the detector relies on: the tip slightly below the centre, the shaft going down
    assert CAMERA.in_image(tip[None])[0] and tip[1] > CAMERA.cy
    assert d[1] > 0.9


def render_instrument(camera: CameraModel, T_tool_cam: np.ndarray, rng: np.random.Generator,
                      fg: float = 0.35, bg: float = 0.7, noise: float = 0.02) -> np.ndarray:
    """A synthetic frame: textured background, the instrument (surface of revolution, cross-section
    circles filled at 8x and area-averaged) as a flat darker shape, Gaussian noise."""
    T_cam_tool = invert_T(T_tool_cam)
    R, t = T_cam_tool[:3, :3], T_cam_tool[:3, 3]
    rs, rt = SHAFT_DIAMETER_MM / 2, TIP_DIAMETER_MM / 2
    z = np.linspace(0.0, -12.0, 6000)
    r = np.interp(-z, [0, TIP_LENGTH_MM, TIP_LENGTH_MM + TAPER_LENGTH_MM, 12.0], [rt, rt, rs, rs])
    cap = z > -rt
    r[cap] = np.sqrt(np.maximum(rt ** 2 - (z[cap] + rt) ** 2, 0))
    phi = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    ring = np.cos(phi)[:, None] * R[:, 0] + np.sin(phi)[:, None] * R[:, 1]
    P = t + z[:, None, None] * R[:, 2] + r[:, None, None] * ring[None]
    uv = camera.project(P.reshape(-1, 3)).reshape(len(z), len(phi), 2)
    S = 8
    mask = np.zeros((camera.height * S, camera.width * S), np.uint8)
    polys = np.rint(((uv + 0.5) * S - 0.5) * 16).astype(np.int32)
    cv2.fillPoly(mask, list(polys), 255, shift=4)
    alpha = cv2.resize(mask.astype(np.float32) / 255, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    tex = cv2.GaussianBlur(rng.normal(0, 1, (camera.height, camera.width)).astype(np.float32), (0, 0), 6)
    back = bg + 0.08 * tex / tex.std()
    img = back * (1 - alpha) + fg * alpha + rng.normal(0, noise, alpha.shape)
    return np.clip(np.repeat(img[:, :, None], 3, axis=2) * 255, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("size", [(640, 360), (320, 180)])
def test_synthetic_tip_is_found_to_subpixel_and_none_without_instrument(size):
    cam = CAMERA.scaled(*size)
    det = TipDetector(CAMERA, T_TOOL_CAM)
    errors = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        T_true = perturb_transform(T_TOOL_CAM, 0.15, np.deg2rad(0.3), rng)
        truth = true_tip_px(cam, T_true)
        pred_err = np.linalg.norm(true_tip_px(cam, T_TOOL_CAM) - truth)
        obs = det.detect(render_instrument(cam, T_true, rng))
        assert isinstance(obs, TipObservation), det.last_debug
        err = np.linalg.norm(obs.tip_px - truth)
        # preliminary tolerance (see docs/dock_tip.md): along the shaft the apex is held by a few px
        # of outline only; across it by the whole shaft
        assert err < 1.5 and err < pred_err, (seed, err, pred_err, det.last_debug)
        errors.append(obs.tip_px - truth)
        assert abs(obs.shaft_dir_px @ expected_tip(cam, T_true)[1]) > np.cos(np.deg2rad(1.0))
    assert np.all(np.abs(np.mean(errors, axis=0)) < 0.6)  # no gross bias
    empty = render_instrument(cam, T_TOOL_CAM, np.random.default_rng(9), fg=0.7)  # instrument invisible
    assert det.detect(empty) is None, det.last_debug


def test_detector_rejects_bad_input():
    det = TipDetector(CAMERA, T_TOOL_CAM)
    with pytest.raises(ValueError, match="RGB"):
        det.detect(np.zeros((90, 160, 2), np.uint8))
    with pytest.raises(ValueError, match="4x4"):
        TipDetector(CAMERA, np.eye(3))
    with pytest.raises(ValueError, match="search_radius_px"):
        TipDetector(CAMERA, T_TOOL_CAM, search_radius_px=0)


# ---------------------------------------------------------------- renders of the project's scene
W, H = 480, 270


@pytest.fixture(scope="module")
def scene():
    from colibri_core.kinematics import Kinematics
    from colibri_dock.config import DockConfig
    from colibri_dock.sim.trial import load_sim_setup
    from colibri_gen.renderer import SceneRenderer

    cfg = DockConfig()
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    renderer = SceneRenderer(gen_cfg=None, camera=camera, width=W, height=H, engine="cycles", samples=2)
    yield {"cfg": cfg, "camera": camera, "geometry": geometry, "kin": Kinematics(robot_cfg),
           "T_tool_cam": T_tool_cam, "renderer": renderer}
    renderer.close()


def render_start(scene, index: int, T_tool_cam_true: np.ndarray | None, instrument: bool = True) -> np.ndarray:
    """The start pose of simulated docking trial ``index`` seen through the TRUE hand-eye."""
    from colibri_dock.sim.world import sample_trial

    spec = sample_trial(scene["cfg"].sim, scene["kin"], scene["camera"], scene["geometry"], scene["T_tool_cam"],
                        seed=3, index=index)
    T_true = spec.T_tool_cam_true if T_tool_cam_true is None else T_tool_cam_true
    T_base_cam = scene["kin"].forward(spec.q_start) @ T_true
    T_cam_trocar = invert_T(T_base_cam) @ spec.T_base_trocar(0.0)
    T_cam_eye = T_cam_trocar @ invert_T(spec.T_eye_trocar)
    res = scene["renderer"].render(T_cam_eye, spec.T_eye_trocar, T_cam_tool=invert_T(T_true) if instrument else None,
                                   eye_visible=True)
    return res.rgb


def test_rendered_tip_found_near_true_projection_not_the_calibrated_one(scene):
    cam = scene["camera"].scaled(W, H)
    det = TipDetector(scene["camera"], scene["T_tool_cam"])
    found = 0
    for index in range(3):
        rng = np.random.default_rng([5, index])
        T_true = perturb_transform(scene["T_tool_cam"], 0.15, np.deg2rad(0.3), rng)  # 3x the sim's sigma
        truth = true_tip_px(cam, T_true)
        pred_err = float(np.linalg.norm(true_tip_px(cam, scene["T_tool_cam"]) - truth))
        obs = det.detect(render_start(scene, index, T_true))
        if obs is None:
            continue
        found += 1
        err = float(np.linalg.norm(obs.tip_px - truth))
        # 1 px at 480x270 is ~0.055 mm at the tip's depth; a wrong detection would be several px off
        assert err < 2.0 and err < pred_err, (index, err, pred_err, det.last_debug)
    assert found >= 2, det.last_debug


def test_render_without_instrument_gives_none(scene):
    det = TipDetector(scene["camera"], scene["T_tool_cam"])
    for index in range(2):
        assert det.detect(render_start(scene, index, None, instrument=False)) is None, det.last_debug
