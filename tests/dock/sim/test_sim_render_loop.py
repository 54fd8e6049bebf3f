"""The render loop's time and optics (colibri_dock.sim.render_loop, colibri_core.camera optics):
late estimates on the simulated clock, the exposure's camera motion, the thin-lens blur; and, in
Blender (tiny renders), the instrument in the frames, depth of field and motion blur."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from colibri_core.camera import CalibrationFileError, CameraModel, CameraOptics, read_camera_optics
from colibri_core.config import default_config_path
from colibri_core.kinematics import Kinematics
from colibri_core.transforms import load_transform_yaml
from colibri_dock.sim.render_loop import PerceptionDelay, exposure_motion, perception_seconds

ROOT = Path(__file__).resolve().parents[3]

CAM_FILE = default_config_path("camera.yaml")
CAM = CameraModel.from_yaml(CAM_FILE)
KIN = Kinematics()
T_TOOL_CAM = load_transform_yaml(default_config_path("hand_eye.yaml"))


def test_estimates_arrive_as_late_as_the_perception_took_and_frames_wait_for_it():
    delay = PerceptionDelay(latency_scale=1.0)
    dt = 1 / 30
    taken = []
    for i in range(30):
        now = i * dt
        if not delay.busy(now):
            taken.append(i)
            delay.submit(SimpleNamespace(timestamp=now, frame=i), now, seconds=0.1)   # 100 ms per frame
        est = delay.deliver(now)
        if est is not None:
            assert now - est.timestamp == pytest.approx(0.1, abs=dt)   # as old as the perception took
    assert set(np.diff(taken)) == {3} and len(taken) == 10             # 10 Hz: 2 of 3 camera frames skipped
    fixed = PerceptionDelay(latency_s=0.05, latency_scale=3.0)          # a configured latency wins
    fixed.submit("e", 1.0, seconds=0.5)
    assert fixed.deliver(1.04) is None and fixed.deliver(1.05) == "e" and not fixed.busy(1.05)


def test_the_measured_time_is_the_perceptions_parts():
    learned = SimpleNamespace(timings={"detector_s": 0.03, "regressor_s": 0.01, "detector_roi": 1.0, "hub_s": 0.02})
    assert perception_seconds(learned, wall_s=1.0) == pytest.approx(0.06)   # not the render's wall time
    assert perception_seconds(SimpleNamespace(), wall_s=0.2) == 0.2


def test_exposure_motion_follows_the_joint_speeds():
    q = np.array([1.0, -0.5, 5.0, 0.05, -0.1])
    still = exposure_motion(KIN, T_TOOL_CAM, q, np.zeros(5), 0.01)
    assert all(np.allclose(T, np.eye(4)) for T in still)
    start, end = exposure_motion(KIN, T_TOOL_CAM, q, np.array([0.0, 0.0, 4.0, 0.0, 0.0]), 0.01)  # 4 mm/s along Z
    assert np.linalg.norm(end[:3, 3] - start[:3, 3]) == pytest.approx(0.04, rel=1e-3)
    assert np.allclose(start[:3, 3], -end[:3, 3]) and np.allclose(end[:3, :3], np.eye(3), atol=1e-9)
    _, turned = exposure_motion(KIN, T_TOOL_CAM, q, np.array([0.0, 0.0, 0.0, 0.35, 0.0]), 0.01)
    angle = np.arccos((np.trace(turned[:3, :3]) - 1) / 2)
    assert angle == pytest.approx(0.35 * 0.005, rel=0.01)   # half the exposure's turn


def test_the_shipped_camera_file_has_optics_and_the_thin_lens_blur():
    o = read_camera_optics(CAM_FILE)
    assert o is not None and o.width == CAM.width
    f = o.focal_length_mm(CAM)
    assert f == pytest.approx(CAM.fx * o.pixel_pitch_um * 1e-3)
    assert o.focal_length_mm(CAM.scaled(320, 180)) == pytest.approx(f)          # a property of the lens
    assert o.blur_px(CAM, o.focus_distance_mm) == pytest.approx(0.0)
    z = 2 * o.focus_distance_mm                                                  # the thin lens, exactly
    thin = (f / o.f_number) * f * (z - o.focus_distance_mm) / (z * (o.focus_distance_mm - f))
    assert o.blur_px(CAM, z) == pytest.approx(thin / (o.pixel_pitch_um * 1e-3), rel=1e-9)
    assert o.blur_px(CAM.scaled(640, 360), z) == pytest.approx(0.5 * o.blur_px(CAM, z))
    near, far = o.blur_px(CAM, [o.focus_distance_mm - 2, o.focus_distance_mm + 2])
    assert 1.0 < near < 6.0 and 1.0 < far < 6.0   # a magnifier camera: a few mm of depth of field


def test_the_sharp_far_limit_inverts_the_blur_behind_the_focus():
    o = read_camera_optics(CAM_FILE)
    for blur in (1.0, 3.5, 7.0):
        z = o.sharp_far_mm(CAM, blur)
        assert z > o.focus_distance_mm and o.blur_px(CAM, z) == pytest.approx(blur, rel=1e-9)
    assert o.sharp_far_mm(CAM, 3.5) < o.sharp_far_mm(CAM, 7.0)
    assert o.sharp_far_mm(CAM, 1e6) == float("inf")   # a disc that large: sharp enough at any depth behind


def test_optics_fields_are_all_or_nothing(tmp_path):
    text = CAM_FILE.read_text()
    bare = tmp_path / "bare.yaml"
    bare.write_text("\n".join(x for x in text.splitlines() if not x.startswith(("f_number", "focus", "pixel_pitch"))))
    assert read_camera_optics(bare) is None and CameraModel.from_yaml(bare).fx == CAM.fx
    partial = tmp_path / "partial.yaml"
    partial.write_text("\n".join(x for x in text.splitlines() if not x.startswith("pixel_pitch")))
    with pytest.raises(CalibrationFileError, match="partial.yaml: optics fields need all of .*missing pixel_pitch_um"):
        read_camera_optics(partial)
    assert CameraOptics(4.0, 40.0, 2.8, 1280).pinhole_aperture_radius_mm(CAM) > 0.5 * 5.07 / 4.0   # > A / 2


# ---------------------------------------------------------------------- tiny renders (Blender)
W, H = 128, 72


def _scene_pose():
    """The trocar 42 mm in front of the camera (the docking distance), seen obliquely."""
    from colibri_core.eye import T_eye_trocar
    from colibri_core.rotations import rotation_from_axis
    from colibri_core.schemas import load_trocar_config
    from colibri_core.transforms import make_T

    geo = load_trocar_config()
    T_et = T_eye_trocar(geo.eye, geo.trocar, meridian=0.5)
    axis_cam = np.array([0.0, -0.39, -0.92])
    T_cam_trocar = make_T(rotation_from_axis(axis_cam / np.linalg.norm(axis_cam)), [0.0, 0.0, 42.0])
    return SimpleNamespace(T_eye_trocar=T_et), T_cam_trocar


@pytest.fixture(scope="module")
def render_cam():
    pytest.importorskip("bpy")
    from colibri_dock.cameras.render_camera import RenderCamera

    cam = RenderCamera(CAM, W, H, samples=8)
    yield cam
    cam.close()


def _render(cam, optics=None, motion=None, tool=True):
    spec, T = _scene_pose()
    cam.set_optics(optics)
    cam.set_motion(motion)
    from colibri_core.transforms import invert_T

    frame = cam.render_frame(T, spec, 0.0, T_cam_tool=invert_T(T_TOOL_CAM) if tool else None)
    return frame.rgb.astype(float).mean(axis=2)


def _sharpness(img, box):
    y0, y1, x0, x1 = box
    g = np.hypot(*np.gradient(img[y0:y1, x0:x1]))
    return float(np.mean(g ** 2))


@pytest.mark.blender
def test_the_instrument_is_in_the_render_loop_frames(render_cam):
    from colibri_dock.perception.geometry import calibrated_tip_px

    with_tool, without = _render(render_cam), _render(render_cam, tool=False)
    tip = calibrated_tip_px(CAM.scaled(W, H), T_TOOL_CAM)
    diff = np.abs(with_tool - without) > 10
    u, v = np.rint(tip).astype(int)
    assert diff.sum() > 20                                         # the shaft occludes the scene ...
    assert diff[max(v - 6, 0):v + 7, max(u - 6, 0):u + 7].any()    # ... up to the tip
    assert not diff[:, :20].any()                                  # and not where it is not


@pytest.mark.blender
def test_depth_of_field_blurs_the_trocar_by_the_thin_lens_amount(render_cam):
    """Focused 28 mm behind the trocar at f/2 the hub blurs by ~4.7 px at 128x72; the render matches
    the sharp one blurred by a disc of the predicted size better than by half or twice that."""
    import cv2

    sharp = _render(render_cam, tool=False)
    y0, y1, x0, x1 = box = (24, 48, 48, 80)   # around the trocar
    focus = CameraOptics(2.0, 42.0, 2.8, CAM.width)
    in_focus = _render(render_cam, optics=focus, tool=False)
    assert np.mean(np.abs(in_focus - sharp)[y0:y1, x0:x1]) < 3.0   # focused on it: the trocar as sharp (noise)
    defocus = CameraOptics(2.0, 70.0, 2.8, CAM.width)
    blurred = _render(render_cam, optics=defocus, tool=False)
    d = float(defocus.blur_px(CAM.scaled(W, H), 42.0))
    assert 3.0 < d < 7.0
    assert _sharpness(blurred, box) < 0.6 * _sharpness(sharp, box)

    def disc(diameter):
        r = max(diameter / 2, 0.5)
        n = int(np.ceil(r))
        yy, xx = np.mgrid[-n:n + 1, -n:n + 1]
        k = (np.hypot(xx, yy) <= r).astype(float)
        return cv2.filter2D(sharp, -1, k / k.sum())

    err = {f: float(np.mean((disc(f * d) - blurred)[y0:y1, x0:x1] ** 2)) for f in (0.5, 1.0, 2.0)}
    assert err[1.0] < err[0.5] and err[1.0] < err[2.0], err


@pytest.mark.blender
def test_motion_blur_smears_the_scene_along_the_camera_motion(render_cam):
    """A turn of 0.03 rad about the camera's y axis during the exposure (3 rad/s for 10 ms: a test
    size, ~5 px of motion at 128x72) moves the image along x: the frame is smeared along x, not
    along y."""
    from scipy.spatial.transform import Rotation

    from colibri_core.transforms import make_T

    ang = 0.03
    start = make_T(Rotation.from_rotvec([0.0, -ang / 2, 0.0]).as_matrix(), np.zeros(3))
    end = make_T(Rotation.from_rotvec([0.0, ang / 2, 0.0]).as_matrix(), np.zeros(3))
    sharp, smeared = _render(render_cam, tool=False), _render(render_cam, motion=(start, end), tool=False)
    y0, y1, x0, x1 = (24, 48, 48, 80)
    import cv2

    n = int(round(ang * CAM.scaled(W, H).fx))   # the image motion, px
    assert 4 <= n <= 7

    def err(img):
        return float(np.mean((img - smeared)[y0:y1, x0:x1] ** 2))

    along_x = cv2.filter2D(sharp, -1, np.ones((1, n)) / n)
    along_y = cv2.filter2D(sharp, -1, np.ones((n, 1)) / n)
    assert err(along_x) < 0.7 * err(sharp) and err(along_x) < 0.7 * err(along_y)   # smeared along x, by n px
    again = _render(render_cam, tool=False)
    assert np.mean(np.abs(again - sharp)[y0:y1, x0:x1]) < 3.0   # and still again afterwards


def test_a_look_brings_its_appearance_not_its_render_settings(tmp_path):
    """``sim.render.look`` = the shifted look (denoised 8-spp renders, photographs from a folder):
    the trials take its materials / lights / backgrounds / post effects, but render with the sim's
    settings (the look's denoising would change the time per frame, not the look)."""
    import cv2
    import yaml

    from colibri_dock.sim.trial import _load_look
    from colibri_gen.config import load_gen_config
    from colibri_gen.sampling import sample_look

    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(3):
        cv2.imwrite(str(photos / f"p{i}.png"), np.full((30, 40, 3), 40 * i, np.uint8))
    look = yaml.safe_load((ROOT / "benchmarks" / "configs" / "gen_shifted_look.yaml").read_text())
    look["background"]["folder"] = str(photos)
    look_path = tmp_path / "look.yaml"
    look_path.write_text(yaml.safe_dump(look))
    gen_cfg, pool = _load_look(str(look_path))
    shifted, bundled = load_gen_config(look_path), load_gen_config()
    assert shifted.render.denoise and gen_cfg.render == bundled.render and gen_cfg.workers == bundled.workers
    assert gen_cfg.lights == shifted.lights and gen_cfg.post == shifted.post and len(pool) == 3
    drawn = sample_look(gen_cfg, 7, 0, len(pool))
    assert set(drawn) == {"material", "eye", "lights", "ambient", "background", "post"}
    assert 1 <= len(drawn["lights"]) <= 4 and drawn["background"]["kind"] in ("photo", "procedural")
