"""The foveated render camera (colibri_dock/cameras/foveated.py): its full-resolution windows are
the pixels of a whole render of the same state, the perception reads nothing outside them (or
the frame is re-rendered), and its estimates on foveated frames are those on whole frames."""

from __future__ import annotations

import numpy as np
import pytest

from colibri_core.kinematics import Kinematics
from colibri_core.transforms import invert_T, make_T
from colibri_dock.cameras.foveated import Box, FoveaConfig, ReadPlan, image_motion_px, merge_boxes
from colibri_dock.config import DockConfig
from colibri_dock.sim.trial import load_sim_setup
from colibri_dock.sim.world import sample_trial

W, H = 320, 180


def test_boxes_merge_only_when_one_render_costs_fewer_pixels_and_align_to_the_coarse_grid():
    a, b, far = Box(0, 0, 10, 10), Box(2, 2, 12, 12), Box(100, 100, 110, 110)
    merged = merge_boxes([a, b, far])
    assert Box(0, 0, 12, 12) in merged and far in merged and len(merged) == 2
    apart = [Box(0, 0, 100, 10), Box(0, 90, 100, 100)]   # their bounding box: 5x the pixels
    assert merge_boxes(apart) == apart
    assert Box(1, 2, 9, 13).aligned(4) == Box(0, 0, 12, 16)
    assert Box(-3, -3, 400, 5).clip(W, H) == Box(0, 0, W, 5)


def test_image_motion_is_zero_at_rest_and_the_parallax_of_a_small_shift():
    cfg = DockConfig()
    camera, *_ = load_sim_setup(cfg)
    T = make_T(np.eye(3), np.array([1.0, -2.0, 40.0]))
    assert image_motion_px(camera, T, T) == 0.0
    shifted = make_T(np.eye(3), np.array([0.0, 0.01, 0.0])) @ T   # 10 um sideways at 40 mm
    assert image_motion_px(camera, T, shifted) == pytest.approx(camera.fy * 0.01 / 40.0, rel=0.05)


# ----------------------------------------------------------------------------- renders (tiny)
@pytest.fixture(scope="module")
def world():
    cfg = DockConfig()
    camera, geometry, robot_cfg, T_tool_cam = load_sim_setup(cfg)
    kin = Kinematics(robot_cfg)
    spec = sample_trial(cfg.sim, kin, camera, geometry, T_tool_cam, seed=4711, index=0)

    def pose(k: int) -> np.ndarray:   # camera -> trocar a little way along the start -> docked path
        q = spec.q_start + (spec.q_docked - spec.q_start) * 0.03 * k
        return invert_T(kin.forward(q) @ spec.T_tool_cam_true) @ spec.T_base_trocar(k / 30.0)

    return {"cfg": cfg, "camera": camera, "geometry": geometry, "spec": spec, "pose": pose,
            "T_cam_tool": invert_T(spec.T_tool_cam_true)}


@pytest.fixture(scope="module")
def fovea_camera(world):
    pytest.importorskip("bpy")
    from colibri_dock.cameras.foveated import FoveatedRenderCamera

    cam = FoveatedRenderCamera(world["camera"], W, H, samples=2, fovea=FoveaConfig())
    yield cam
    cam.close()


def test_windows_are_the_whole_render_and_the_rest_is_the_quarter_frame(world, fovea_camera):
    import cv2

    cam, spec = fovea_camera, world["spec"]
    T = world["pose"](0)
    windows = [Box(40, 20, 120, 84), Box(148, 100, 188, 180)]   # on the 4 px grid; one at the bottom edge
    frame, covered = cam.render_plan(ReadPlan(windows, coarse=True), T, spec, world["T_cam_tool"], 0.5, 7)
    full = cam.render_frame(T, spec, 0.0, world["T_cam_tool"]).rgb
    assert frame.rgb.shape == (H, W, 3) and frame.timestamp == 0.5 and frame.index == 7
    assert covered.sum() == sum(b.area for b in windows)
    diff = np.abs(frame.rgb.astype(int) - full.astype(int))
    assert diff[covered].max() <= 1                     # the same pixels (same render seed)
    # outside: the quarter-resolution render, 4x4 blocks: the detector's area shrink returns it
    k = cam.fovea.coarse_factor
    small = cv2.resize(frame.rgb, (W // k, H // k), interpolation=cv2.INTER_AREA)
    assert np.array_equal(np.repeat(np.repeat(small, k, 0), k, 1)[~covered], frame.rgb[~covered])
    # ... which is the same scene: close to the whole render shrunk (2 spp per coarse pixel: noise)
    shrunk = cv2.resize(full, (W // k, H // k), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(small.astype(float) - shrunk).mean() < 6.0
    assert diff[~covered].mean() > 1.0                  # and not the full render (else this tests nothing)


@pytest.fixture(scope="module")
def tiny_models(module_tmp):
    """Untrained TEP (coarse-to-fine, 32 px fine window) + pose nets exported for 320x180 frames."""
    torch = pytest.importorskip("torch")
    from colibri_train.checkpoint import save_checkpoint
    from colibri_train.export import export_tep, write_models_json
    from colibri_train.pose.export import export_pose
    from colibri_train.pose.model import AxisNet
    from colibri_train.tep.model import build_tep_model

    torch.set_num_threads(1)
    root = module_tmp("fovea_models")
    torch.manual_seed(0)
    tep_cfg = {"model": {"encoder": "resnet18", "decoder_channels": [16, 16, 16, 16, 16]}, "image_size": [W, H]}
    save_checkpoint(root / "tep.pt", task_name="tep", model=build_tep_model(tep_cfg), step=0, epoch=0,
                    config=tep_cfg, metrics={})
    pose_cfg = {"model": {"hidden": 32}, "crop": {"size_px": 32, "input_size": 32, "reference_width": None}}
    save_checkpoint(root / "pose.pt", task_name="pose", model=AxisNet(hidden=32), step=0, epoch=0, config=pose_cfg,
                    metrics={})
    out = root / "export"
    write_models_json(out, {"tep": export_tep(root / "tep.pt", out, check=False, coarse_to_fine=True,
                                              crop_size=(32, 32)),
                            "pose": export_pose(root / "pose.pt", out, check=False)})
    return out


def _perception(world, models):
    from colibri_dock.perception import make_perception

    cfg = world["cfg"].perception.model_copy(deep=True)
    cfg.learned.min_confidence = 0.0   # untrained: every peak counts, so it tracks (ROI windows) ...
    cfg.learned.filter_frames = 7      # ... around a filtered TEP (the raw peaks of an untrained net jump)
    cfg.learned.backend = "onnx"
    return make_perception("learned", world["camera"], world["geometry"].trocar, cfg, models_dir=str(models),
                           T_tool_cam=world["spec"].T_tool_cam_calib)


def test_a_looks_windows_are_its_whole_render_with_noise_drawn_per_frame(world, fovea_camera):
    """``sim.render.look``: a trial's draw from the generator config (lights, materials, a
    background, post effects) on the foveated frames; the post effects act on the assembled frame
    as on a whole render (the same pixels), the sensor noise anew per frame index."""
    from colibri_gen.config import load_gen_config
    from colibri_gen.sampling import sample_look

    cam, spec = fovea_camera, world["spec"]
    look = sample_look(load_gen_config(), seed=11, index=3, n_photos=len(cam.renderer.backgrounds))
    assert look == sample_look(load_gen_config(), seed=11, index=3, n_photos=len(cam.renderer.backgrounds))
    assert look != sample_look(load_gen_config(), seed=11, index=4, n_photos=len(cam.renderer.backgrounds))
    look["post"].update(noise_std=0.02, blur_sigma_px=0.0, jpeg_quality=0)
    T, windows = world["pose"](0), [Box(40, 20, 120, 84)]
    neutral, _ = cam.render_plan(ReadPlan(windows, coarse=True), T, spec, world["T_cam_tool"], 0.0, 7)
    cam.set_look(look)
    try:
        frame, covered = cam.render_plan(ReadPlan(windows, coarse=True), T, spec, world["T_cam_tool"], 0.0, 7)
        full = cam.render_frame(T, spec, 0.0, world["T_cam_tool"], index=7).rgb
        later, _ = cam.render_plan(ReadPlan(windows, coarse=True), T, spec, world["T_cam_tool"], 0.0, 8)
    finally:
        cam.set_look(None)
    diff = np.abs(frame.rgb.astype(int) - full.astype(int))
    assert np.percentile(diff[covered], 99) <= 1 and diff[covered].max() <= 3   # quantized once more
    assert np.abs(frame.rgb.astype(int) - neutral.rgb.astype(int))[covered].mean() > 3   # another look
    noise = np.abs(later.rgb.astype(int) - frame.rgb.astype(int))[covered]
    assert 0.02 * 255 * 0.5 < noise.mean() < 0.02 * 255 * 2   # two independent draws of 5 levels' noise


def test_the_perception_estimates_the_same_on_foveated_and_whole_frames(world, fovea_camera, tiny_models):
    """Frame by frame, the learned perception on foveated frames and a second one on whole renders
    of the same states: the same TEP and axis. Both start from the same whole first frame (a
    coarse pass reads the quarter render, another rendering than a whole frame shrunk: an untrained
    detector's peak there is arbitrary); then they track (ROI windows, axis crops, model and hub
    fits, the tip detector). The untrained detector looks anywhere: what the predicted windows
    missed was rendered and the frame perceived again."""
    cam, spec = fovea_camera, world["spec"]
    cam.reset()
    cam.stats = {k: 0 for k in cam.stats}
    fov, ref = _perception(world, tiny_models), _perception(world, tiny_models)
    first = cam.render_frame(world["pose"](0), spec, 0.0, world["T_cam_tool"], timestamp=0.0, index=0)
    fov.process(frame=first, now=0.0)
    ref.process(frame=first, now=0.0)
    for k in range(1, 4):
        T, t = world["pose"](k), k / 30.0
        frame, est = cam.perceive(fov, T, spec, t, world["T_cam_tool"], timestamp=t, index=k, stage="acquire")
        whole = cam.render_frame(T, spec, t, world["T_cam_tool"], timestamp=t, index=k)
        want = ref.process(frame=whole, now=t)
        covered = cam._shot.covered
        assert 0.0 < covered.mean() < 0.95, "the frame must be foveated (else nothing was tested)"
        assert np.abs(frame.rgb.astype(int) - whole.rgb.astype(int))[covered].max() <= 1
        assert sorted(fov.timings) == sorted(ref.timings)   # the same parts ran
        assert est.found and want.found and est.frame_index == k and est.timestamp == t
        assert np.linalg.norm(np.asarray(est.tep_px) - want.tep_px) <= 0.5
        cos = float(np.clip(np.dot(est.axis_cam, want.axis_cam), -1.0, 1.0))
        assert np.degrees(np.arccos(cos)) <= 0.5
    assert cam.stats["full"] == 0 and cam.stats["windows"] >= 3


def test_reuse_keeps_the_old_frame_and_its_timestamp_and_stages_without_perception_get_none(world, tiny_models):
    pytest.importorskip("bpy")
    from colibri_dock.cameras.foveated import FoveatedRenderCamera

    # windows over the whole frame: the untrained detector's reads are always covered (this is about reuse)
    cam = FoveatedRenderCamera(world["camera"], W, H, samples=1,
                               fovea=FoveaConfig(reuse_px=2.0, reuse_max_age_s=0.1, margin_px=5000.0))
    try:
        spec, p = world["spec"], _perception(world, tiny_models)
        T0 = world["pose"](0)
        f0, e0 = cam.perceive(p, T0, spec, 0.0, world["T_cam_tool"], timestamp=0.0, index=0, stage="acquire")
        nudge = make_T(np.eye(3), np.array([0.0, 0.002, 0.0])) @ T0     # 2 um: < 2 px
        f1, e1 = cam.perceive(p, nudge, spec, 1 / 30, world["T_cam_tool"], timestamp=1 / 30, index=1, stage="acquire")
        assert f1 is f0 and e1.timestamp == 0.0 and e1.frame_index == 0   # honest: as old as the image
        assert cam.stats["reused"] == 1
        # too old: a new frame
        f2, e2 = cam.perceive(p, nudge, spec, 0.2, world["T_cam_tool"], timestamp=0.2, index=2, stage="acquire")
        assert f2 is not f0 and e2.timestamp == 0.2
        # moved: a new frame
        moved = make_T(np.eye(3), np.array([0.0, 0.5, 0.0])) @ T0
        f3, _ = cam.perceive(p, moved, spec, 0.23, world["T_cam_tool"], timestamp=0.23, index=3, stage="approach")
        assert f3 is not f2 and f3.timestamp == 0.23
        frames = cam.stats["frames"]
        assert cam.perceive(p, moved, spec, 0.3, world["T_cam_tool"], timestamp=0.3, index=4,
                            stage="insert") == (None, None)
        assert cam.stats["frames"] == frames and cam.stats["skipped"] == 1
    finally:
        cam.close()


def test_sim_cli_render_mode_bad_input_is_one_line(tmp_path):
    from typer.testing import CliRunner

    from colibri_dock.cli import app

    r = CliRunner().invoke(app, ["sim", "--perception", "render", "--models", str(tmp_path), "--render-mode", "half"])
    assert r.exit_code == 2 and "--render-mode" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["sim", "--perception", "render", "--models", str(tmp_path), "--render-size",
                                 "322x180"])
    assert r.exit_code == 2 and "divisible by 4" in r.output
