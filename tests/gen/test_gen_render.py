"""The real renderer (Cycles): the labelled TEP lies on the rendered entry opening, K is
reproduced exactly by the Blender camera, depth is along the optical axis, distortion is
applied to images and labels alike."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colibri_core.camera import CameraModel
from colibri_core.transforms import make_T
from colibri_gen.config import load_gen_config
from colibri_gen.sampling import GenContext, sample_frame_params

pytestmark = pytest.mark.blender

W, H = 320, 180


def _entry_centroid(cov: np.ndarray, around: np.ndarray, radius: int = 12) -> tuple[np.ndarray, float]:
    u0, v0 = np.rint(around).astype(int)
    v_lo, v_hi = max(0, v0 - radius), min(cov.shape[0], v0 + radius + 1)
    u_lo, u_hi = max(0, u0 - radius), min(cov.shape[1], u0 + radius + 1)
    win = cov[v_lo:v_hi, u_lo:u_hi].astype(np.float64)
    yy, xx = np.mgrid[v_lo:v_hi, u_lo:u_hi]
    s = win.sum()
    return np.array([(win * xx).sum() / s, (win * yy).sum() / s]), float(s)


def _frames(cfg, camera, n, seed=11):
    ctx = GenContext.from_config(cfg)
    ctx = GenContext(camera, ctx.T_tool_cam, ctx.geometry)
    out = []
    i = 0
    while len(out) < n:
        f = sample_frame_params(cfg, seed, i, ctx)
        i += 1
        if not f.hard_case:
            out.append(f)
    return out


@pytest.fixture(scope="module")
def cfg():
    return load_gen_config(overrides={"width": W, "height": H, "post": {"noise_fraction": 0, "blur_fraction": 0,
                                                                       "jpeg_fraction": 0}})


@pytest.mark.parametrize("K", [
    # the rig camera scaled to 320x180, principal point moved off-centre
    [[453.1, 0.0, 171.4], [0.0, 452.4, 83.2], [0.0, 0.0, 1.0]],
    # fx != fy (pixel aspect), principal point far off-centre: K <-> Blender lens/shift/aspect exactness
    [[430.0, 0.0, 141.0], [0.0, 455.0, 101.5], [0.0, 0.0, 1.0]],
])
def test_tep_label_on_rendered_entry_opening(cfg, K):
    from colibri_gen.renderer import SceneRenderer

    cam = CameraModel(np.array(K), W, H)  # zero distortion
    r = SceneRenderer(cfg, camera=cam, samples=16)
    try:
        assert not r.warp.active and r.camera.size == (W, H)
        errors = []
        for f in _frames(cfg, cam, 3):
            res = r.render(f.T_cam_eye, np.asarray(f.T_eye_trocar), None, f.eye_visible, f)
            assert res.rgb.shape == (H, W, 3) and res.depth_mm.shape == (H, W) and res.mask.shape == (H, W)
            assert res.tep_visible and res.tep_in_image
            # zero distortion: the label is exactly CameraModel.project of the pose
            p = (f.T_cam_eye @ np.asarray(f.T_eye_trocar))[:3, 3]
            assert np.allclose(res.tep_px, cam.project(p)[0], atol=1e-9)
            c, area = _entry_centroid(res.entry_coverage, res.tep_px)
            assert area > 5.0  # the opening covers several pixels at this distance
            errors.append(float(np.linalg.norm(c - res.tep_px)))
            # depth pass: distance along the optical axis; at the TEP pixel it is the opening itself
            assert res.rendered_depth_at_tep_mm == pytest.approx(res.tep_z_mm, abs=0.05)
            assert res.mask[int(round(res.tep_px[1])), int(round(res.tep_px[0]))] == 255
        assert max(errors) < 0.5, errors
    finally:
        r.close()


def test_distortion_applied_to_image_and_label(cfg):
    from colibri_gen.renderer import SceneRenderer

    K = np.array([[453.1, 0.0, 161.2], [0.0, 452.4, 89.1], [0.0, 0.0, 1.0]])
    cam = CameraModel(K, W, H, np.array([-0.35, 0.25, 0.002, -0.001, 0.0]))  # strong barrel
    r = SceneRenderer(cfg, camera=cam, samples=16)
    try:
        assert r.warp.active
        f = _frames(cfg, cam, 1, seed=5)[0]
        # turn the camera so that the TEP lands near a corner, where the distortion is large
        p = (f.T_cam_eye @ np.asarray(f.T_eye_trocar))[:3, 3]
        target = np.linalg.solve(K, [285.0, 150.0, 1.0])
        a, b = p / np.linalg.norm(p), target / np.linalg.norm(target)
        R = Rotation.from_rotvec(np.cross(a, b) / np.linalg.norm(np.cross(a, b)) * np.arccos(a @ b)).as_matrix()
        T_cam_eye = make_T(R) @ f.T_cam_eye
        p = R @ p
        res = r.render(T_cam_eye, np.asarray(f.T_eye_trocar), None, f.eye_visible, f)
        dist_px, und_px = cam.project(p)[0], cam.project(p, distort=False)[0]
        assert np.allclose(res.tep_px, dist_px)
        assert np.linalg.norm(dist_px - und_px) > 3.0  # the distortion matters at this point
        c, _ = _entry_centroid(res.entry_coverage, res.tep_px)
        assert np.linalg.norm(c - dist_px) < 0.5
        assert np.linalg.norm(c - und_px) > np.linalg.norm(c - dist_px)
    finally:
        r.close()


def _cylinder_obj(path, radius, height, segments=48):
    """A closed cylinder along +Y from y=0 to y=height (file units)."""
    import math

    lines = []
    for y in (0.0, height):
        for j in range(segments):
            a = 2 * math.pi * j / segments
            lines.append(f"v {radius * math.cos(a):.9f} {y:.9f} {radius * math.sin(a):.9f}")
    lines.append(f"v 0 {height:.9f} 0")
    lines.append("v 0 0 0")
    top_c, bot_c = 2 * segments + 1, 2 * segments + 2
    for j in range(segments):
        k = (j + 1) % segments
        lines.append(f"f {j + 1} {k + 1} {segments + k + 1} {segments + j + 1}")
        lines.append(f"f {segments + j + 1} {segments + k + 1} {top_c}")
        lines.append(f"f {k + 1} {j + 1} {bot_c}")
    path.write_text("\n".join(lines) + "\n")


def _obj_to_glb(obj, glb):
    """Convert with Blender's own importer/exporter (glTF is Y-up; the importer turns it back to Z-up)."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.obj_import(filepath=str(obj), forward_axis="Y", up_axis="Z")
    bpy.ops.export_scene.gltf(filepath=str(glb), export_format="GLB")
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert glb.is_file() and glb.read_bytes()[:4] == b"glTF"


@pytest.mark.parametrize("fmt", ["obj", "glb"])
def test_user_trocar_model_with_declared_tep_and_axis(tmp_path, fmt):
    from colibri_gen.renderer import SceneRenderer

    obj = tmp_path / "trocar.obj"
    _cylinder_obj(obj, 0.001, 0.00135)  # metres, axis +Y, TEP at the centre of the top face
    path = obj
    if fmt == "glb":
        path = tmp_path / "trocar.glb"
        _obj_to_glb(obj, path)
    cfg = load_gen_config(overrides={"width": W, "height": H, "models": {"trocar": {
        "path": str(path), "point_mm": [0.0, 0.00135, 0.0], "axis": [0.0, 1.0, 0.0], "scale_to_mm": 1000.0}}})
    cam = CameraModel(np.array([[453.1, 0.0, 165.0], [0.0, 452.4, 92.0], [0.0, 0.0, 1.0]]), W, H)
    r = SceneRenderer(cfg, camera=cam, samples=4)
    try:
        for f in _frames(cfg, cam, 2, seed=3):
            res = r.render(f.T_cam_eye, np.asarray(f.T_eye_trocar), None, False, f)
            u, v = np.rint(res.tep_px).astype(int)
            assert res.mask[v, u] == 255 and res.tep_visible
            # the declared TEP is on the model's top face: rendered depth there equals the TEP depth
            assert res.rendered_depth_at_tep_mm == pytest.approx(res.tep_z_mm, abs=0.02)
            # the model is 2 mm wide: about 2 mm * fx / z pixels of mask across
            width_px = (res.mask[v] > 0).sum()
            assert width_px == pytest.approx(2.0 * cam.fx / res.tep_z_mm, rel=0.35)
    finally:
        r.close()


def test_workbench_renders_a_tiny_frame_with_depth(cfg):
    """Workbench: fast image + depth (no AOVs, so no mask). EEVEE is not tested here: on this
    headless CPU machine it runs on software OpenGL at ~12 s per 160x90 frame (docs/generator.md)."""
    from colibri_gen.renderer import SceneRenderer

    w, h = 160, 90
    cam = CameraModel(np.array([[226.5, 0.0, 84.0], [0.0, 226.2, 43.5], [0.0, 0.0, 1.0]]), w, h)
    r = SceneRenderer(cfg, camera=cam, engine="workbench", samples=1)
    try:
        assert r.scene.render.engine == "BLENDER_WORKBENCH" and not r.has_masks
        f = _frames(cfg, cam, 1, seed=2)[0]
        res = r.render(f.T_cam_eye, np.asarray(f.T_eye_trocar), None, f.eye_visible, f)
        assert res.rgb.shape == (h, w, 3) and res.rgb.std() > 1.0  # not a blank frame
        assert res.tep_visible and res.rendered_depth_at_tep_mm == pytest.approx(res.tep_z_mm, abs=0.05)
        assert res.depth_mm.min() == 0.0 and res.depth_mm.max() < 200.0  # the background is 0, not the clip end
    finally:
        r.close()


def test_hard_cases_render_as_not_visible():
    """An occluded-by-instrument frame is hidden by the rendered shaft (depth test), an
    out-of-frame frame has its TEP outside the image; both are labelled not visible."""
    from colibri_gen.renderer import SceneRenderer

    cfg = load_gen_config(overrides={"width": W, "height": H, "distortion": {"apply": False}})
    ctx = GenContext.from_config(cfg)
    kinds: dict[str, object] = {}
    i = 0
    while len(kinds) < 2:
        f = sample_frame_params(cfg, 4, i, ctx)
        i += 1
        if f.hard_case_kind != "none":
            kinds.setdefault(f.hard_case_kind, f)
    r = SceneRenderer(cfg, samples=1)
    try:
        occ = r.render_frame_passes(kinds["occluded_by_instrument"])
        assert occ.tep_in_image and not occ.tep_visible
        assert occ.rendered_depth_at_tep_mm < occ.tep_z_mm - cfg.outputs.depth_tolerance_mm
        out = r.render_frame_passes(kinds["out_of_frame"])
        assert not out.tep_in_image and not out.tep_visible
    finally:
        r.close()
