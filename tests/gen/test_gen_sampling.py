"""The generator's sampler, labels and post steps, without Blender."""

from __future__ import annotations

import json

import numpy as np
import pytest

from colibri_core.camera import CameraModel
from colibri_core.config import ConfigError
from colibri_core.transforms import apply_T, invert_T, is_rigid
from colibri_gen.backgrounds import BackgroundError, BackgroundPool, procedural_texture
from colibri_gen.config import load_gen_config
from colibri_gen.labels import make_label
from colibri_gen.pipeline import RenderError, parse_frames, parse_shard, select_frames
from colibri_gen.post import DistortionWarp, apply_post_effects
from colibri_gen.sampling import GenContext, sample_frame_params, tep_in_frame


@pytest.fixture(scope="module")
def cfg():
    return load_gen_config(overrides={"width": 320, "height": 180})


@pytest.fixture(scope="module")
def ctx(cfg):
    return GenContext.from_config(cfg, n_photos=10)


@pytest.fixture(scope="module")
def frames(cfg, ctx):
    return [sample_frame_params(cfg, 7, i, ctx) for i in range(500)]


def test_frame_depends_only_on_seed_and_index(cfg, ctx):
    a = sample_frame_params(cfg, 7, 42, ctx).to_dict()
    for i in (0, 41, 43):  # sampling other frames first changes nothing
        sample_frame_params(cfg, 7, i, ctx)
    b = sample_frame_params(cfg, 7, 42, ctx).to_dict()
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    c = sample_frame_params(cfg, 8, 42, ctx).to_dict()
    assert c["T_eye_cam"] != a["T_eye_cam"]
    assert a["seed"] != sample_frame_params(cfg, 7, 43, ctx).seed


def test_appearance_ranges_do_not_move_the_pose(cfg, ctx):
    other = cfg.model_copy(deep=True)
    other.lights.strength = (10.0, 20.0)
    a, b = sample_frame_params(cfg, 3, 5, ctx), sample_frame_params(other, 3, 5, ctx)
    assert a.T_eye_cam == b.T_eye_cam and a.lights != b.lights


def test_eye_off_fraction_and_ranges(cfg, ctx, frames):
    off = np.mean([not f.eye_visible for f in frames])
    assert 0.15 < off < 0.25  # 20 % configured; binomial sd at n=500 is 1.8 %
    geo = ctx.geometry
    pc = cfg.pose
    for f in frames:
        m = f.material
        assert cfg.material.metallic[0] <= m["metallic"] <= cfg.material.metallic[1]
        assert cfg.material.roughness[0] <= m["roughness"] <= cfg.material.roughness[1]
        assert cfg.lights.count[0] <= len(f.lights) <= cfg.lights.count[1]
        assert pc.tip_to_tep_mm[0] <= f.tip_to_tep_mm <= pc.tip_to_tep_mm[1]
        assert f.trocar_tilt_rad <= pc.trocar_tilt_rad[1] + 1e-12
        scale = cfg.hard_cases.out_of_frame_tool_angle_scale if f.hard_case_kind == "out_of_frame" else 1.0
        assert f.tool_angle_rad <= pc.tool_axis_max_angle_rad * scale + 1e-12
        T_et, T_etool, T_ecam = (np.asarray(x) for x in (f.T_eye_trocar, f.T_eye_tool, f.T_eye_cam))
        assert is_rigid(T_et) and is_rigid(T_etool) and is_rigid(T_ecam)
        # the trocar sits on the globe (collar bottom on the sclera), axis near the outward normal
        tep, axis = T_et[:3, 3], T_et[:3, 2]
        collar = tep - axis * geo.trocar.height_above_sclera_mm
        assert abs(np.linalg.norm(collar) - geo.eye.globe_radius_mm) < 1e-9
        n = collar / np.linalg.norm(collar)
        assert np.arccos(np.clip(n @ axis, -1, 1)) <= pc.trocar_tilt_rad[1] + 1e-9
        # tool axis roughly anti-parallel to the trocar axis, tip at the sampled distance
        ang = np.arccos(np.clip(-T_etool[:3, 2] @ axis, -1, 1))
        assert ang == pytest.approx(f.tool_angle_rad, abs=1e-9)
        tip_off = T_etool[:3, 3] - tep
        assert np.dot(tip_off, -T_etool[:3, 2]) == pytest.approx(f.tip_to_tep_mm, abs=1e-9)
        # the camera is the tool's camera: T_eye_tool @ T_tool_cam @ jitter (jitter bounded)
        jit = invert_T(ctx.T_tool_cam) @ invert_T(T_etool) @ T_ecam
        assert np.linalg.norm(jit[:3, 3]) <= pc.camera_jitter_mm + 1e-9
        assert np.linalg.norm(f.camera_jitter_rotvec) <= pc.camera_jitter_rad + 1e-9


def test_hard_cases_are_sampled_as_configured_and_are_what_they_claim(cfg, ctx, frames):
    from colibri_gen.sampling import instrument_occludes_tep

    hc = cfg.hard_cases
    kinds = [f.hard_case_kind for f in frames]
    n = len(frames)
    for kind, frac in (("out_of_frame", hc.out_of_frame), ("occluded_by_instrument", hc.occluded_by_instrument)):
        k = kinds.count(kind)
        sd = np.sqrt(n * frac * (1 - frac))
        assert abs(k - n * frac) < 3.5 * sd, (kind, k)  # 5 % each configured
    cam = ctx.camera
    for f in frames:
        p = apply_T(f.T_cam_eye, np.asarray(f.T_eye_trocar)[:3, 3])
        assert 30 < p[2] < 75  # the rig's working distance at docking start
        assert f.hard_case == (f.hard_case_kind != "none")
        if f.hard_case_kind == "none":
            assert f.attempts == cfg.pose.max_attempts or tep_in_frame(cam, p, cfg.pose.tep_margin_px)
        elif f.hard_case_kind == "out_of_frame":
            assert not tep_in_frame(cam, p, 0.0)  # -> tep_in_image false, tep_visible false
            u, v = cam.project(p, distort=False)[0]
            m = hc.out_of_frame_max_px
            assert -m <= u <= cam.width - 1 + m and -m <= v <= cam.height - 1 + m
        else:  # in the image, behind the shaft, and the instrument is rendered
            assert f.instrument_visible and tep_in_frame(cam, p, cfg.pose.tep_margin_px)
            assert instrument_occludes_tep(p, f.T_cam_tool)
    # ordinary frames with the instrument are (almost) never hidden by it by chance
    plain = [f for f in frames if f.hard_case_kind == "none" and f.instrument_visible]
    hidden = sum(instrument_occludes_tep(apply_T(f.T_cam_eye, np.asarray(f.T_eye_trocar)[:3, 3]), f.T_cam_tool)
                 for f in plain)
    assert hidden <= 0.01 * len(plain)


def test_hard_case_fractions_follow_the_config(ctx):
    cfg = load_gen_config(overrides={"width": 320, "height": 180, "hard_cases": {
        "out_of_frame": 0.3, "occluded_by_instrument": 0.0}})
    kinds = [sample_frame_params(cfg, 1, i, ctx).hard_case_kind for i in range(200)]
    assert kinds.count("occluded_by_instrument") == 0
    assert 0.2 < kinds.count("out_of_frame") / 200 < 0.4
    cfg0 = load_gen_config(overrides={"hard_cases": {"out_of_frame": 0.0, "occluded_by_instrument": 0.0}})
    assert all(sample_frame_params(cfg0, 1, i, ctx).hard_case_kind == "none" for i in range(100))
    with pytest.raises(ConfigError, match="out_of_frame"):
        load_gen_config(overrides={"hard_cases": {"out_of_frame": 0.7, "occluded_by_instrument": 0.6}})


def test_label_is_the_projection_of_the_pose(cfg, ctx, frames):
    f = frames[3]
    lab = make_label(f, ctx.camera, True, True)
    T = f.T_cam_trocar
    assert np.allclose(lab.R_cam_trocar, T[:3, :3]) and np.allclose(lab.axis_cam, T[:3, 2])
    assert np.allclose(lab.tep_px, ctx.camera.project(T[:3, 3])[0])
    zero = CameraModel(ctx.camera.K, 320, 180)
    lab0 = make_label(f, zero, True, True)
    assert np.allclose(lab0.tep_px, zero.project(T[:3, 3])[0])
    assert "frame_id" not in lab.params and lab.params["tep_in_image"] is True
    json.loads(lab.to_json())


def test_distortion_warp_moves_points_like_the_camera():
    K = np.array([[300.0, 0, 170.0], [0, 298.0, 85.0], [0, 0, 1]])
    cam = CameraModel(K, 320, 180, np.array([-0.25, 0.1, 0.001, -0.002, 0.0]))
    warp = DistortionWarp.for_camera(cam)
    assert warp.active and warp.margin[0] > 0
    rc = warp.render_camera
    # a dot rendered (undistorted) at the render camera's projection lands at the distorted projection
    for p in ([8.0, 5.0, 50.0], [-9.0, -4.0, 50.0], [1.0, 0.5, 40.0]):
        img = np.zeros((rc.height, rc.width), np.float32)
        u, v = rc.project(np.array(p), distort=False)[0]
        yy, xx = np.mgrid[0:rc.height, 0:rc.width]
        img[:] = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 1.5 ** 2))
        out = warp.apply(img)
        yy, xx = np.mgrid[0:180, 0:320]
        w = out * (out > 0.05)
        c = np.array([(w * xx).sum(), (w * yy).sum()]) / w.sum()
        assert np.linalg.norm(c - cam.project(np.array(p))[0]) < 0.15
    assert not DistortionWarp.for_camera(cam, apply=False).active


def test_post_effects_are_seeded():
    img = np.full((20, 30, 3), 0.5, np.float32)
    p = {"noise_std": 0.02, "blur_sigma_px": 0.8, "jpeg_quality": 70, "noise_seed": 5}
    a, b = apply_post_effects(img, p), apply_post_effects(img, p)
    assert a.dtype == np.uint8 and np.array_equal(a, b)
    assert not np.array_equal(a, apply_post_effects(img, {**p, "noise_seed": 6}))
    assert np.all(apply_post_effects(img, {}) == 128)


def test_backgrounds_embedded_and_folder(tmp_path):
    pool = BackgroundPool()
    assert len(pool) >= 10
    bg = pool.render({"kind": "photo", "index": 1, "crop_scale": 0.5, "crop_x": 0.3, "crop_y": 0.9,
                      "flip": True, "rot90": 1, "gain": 1.0}, 64, 36)
    assert bg.shape == (36, 64, 3) and bg.dtype == np.float32 and bg.min() >= 0 and bg.max() <= 1
    for kind in ("noise", "stripes", "blobs", "gradient"):
        t = procedural_texture({"procedural_type": kind, "procedural_seed": 3}, 40, 20)
        assert t.shape == (20, 40, 3) and np.ptp(t) > 0.05
        assert np.array_equal(t, procedural_texture({"procedural_type": kind, "procedural_seed": 3}, 40, 20))
    with pytest.raises(BackgroundError, match="not found"):
        BackgroundPool(tmp_path / "nope")
    (tmp_path / "bg").mkdir()
    with pytest.raises(BackgroundError, match="holds no image"):
        BackgroundPool(tmp_path / "bg")
    (tmp_path / "bg" / "broken.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(BackgroundError, match="not readable"):
        BackgroundPool(tmp_path / "bg")


def test_bad_configs_give_one_line(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("pose:\n  tip_to_tep_mm: [15, 5]\n")
    with pytest.raises(ConfigError) as e:
        load_gen_config(p)
    assert "tip_to_tep_mm" in str(e.value) and "\n" not in str(e.value)
    p.write_text("renderr: {}\n")
    with pytest.raises(ConfigError, match="renderr"):
        load_gen_config(p)
    p.write_text("render: {engine: povray}\n")
    with pytest.raises(ConfigError, match="engine"):
        load_gen_config(p)


def test_frame_selection():
    assert select_frames(10, parse_shard("1/3"), None) == [1, 4, 7]
    assert select_frames(10, None, parse_frames("7", 10)) == [7]
    assert parse_frames("3,5-7", 10) == [3, 5, 6, 7]
    shards = [select_frames(11, parse_shard(f"{i}/4"), None) for i in range(4)]
    assert sorted(sum(shards, [])) == list(range(11))
    for bad in ("4/4", "x", "1/0"):
        with pytest.raises(RenderError):
            parse_shard(bad)
    with pytest.raises(RenderError, match="outside"):
        parse_frames("12", 10)


def test_a_field_added_at_its_old_behaviour_stays_out_of_the_dataset_identity():
    """A dataset written before render.depth_of_field existed still resumes; turning it on makes
    another dataset."""
    from colibri_gen.config import identity_config, load_gen_config

    off = identity_config(load_gen_config())
    assert "depth_of_field" not in off["render"] and "samples" in off["render"]
    on = identity_config(load_gen_config(overrides={"render": {"depth_of_field": True}}))
    assert on["render"]["depth_of_field"] is True and on != off
