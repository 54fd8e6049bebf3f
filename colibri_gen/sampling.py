"""Every randomized value of a frame, in pure numpy (no bpy): frame i depends only on (seed, i).

Independent streams (``SeedSequence([seed, i, stream])``) keep the pose independent of the
appearance ranges: changing a light range does not move any trocar.
"""

from __future__ import annotations

import colorsys
from dataclasses import asdict, dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from colibri_core.camera import CameraModel
from colibri_core.eye import T_eye_trocar
from colibri_core.rotations import rotation_from_axis
from colibri_core.schemas import TrocarEyeConfig, load_trocar_config
from colibri_core.transforms import apply_T, invert_T, load_transform_yaml, make_T
from colibri_gen.config import GenConfig, resolve_path

STREAM_POSE, STREAM_APPEARANCE, STREAM_BACKGROUND, STREAM_POST, STREAM_RENDER = range(5)
STREAM_LOOK = 5   # sample_look's three draws: STREAM_LOOK .. STREAM_LOOK + 2


@dataclass
class GenContext:
    """The fixed (non-random) inputs of a dataset: camera at output size, hand-eye, geometry."""

    camera: CameraModel  # output size; dist zeroed when distortion is not applied
    T_tool_cam: np.ndarray
    geometry: TrocarEyeConfig
    n_photos: int = 0

    @classmethod
    def from_config(cls, cfg: GenConfig, n_photos: int = 0) -> GenContext:
        cam = CameraModel.from_yaml(resolve_path(cfg.camera_file)).scaled(cfg.width, cfg.height)
        if not cfg.distortion.apply:
            cam = CameraModel(cam.K, cam.width, cam.height, np.zeros(5))
        T_tool_cam = load_transform_yaml(resolve_path(cfg.hand_eye_file), "T_tool_cam")
        geometry = load_trocar_config(resolve_path(cfg.trocar_file))
        return cls(cam, T_tool_cam, geometry, n_photos)


@dataclass
class LightParams:
    direction_cam: list[float]  # unit vector the light travels along, OpenCV camera frame
    strength: float
    color: list[float]
    angle_rad: float


@dataclass
class FrameParams:
    """All sampled values of one frame (JSON-able via :meth:`to_dict`)."""

    frame_id: int
    seed: int
    hard_case: bool
    attempts: int
    # placement of the trocar on the eye
    meridian_rad: float
    trocar_tilt_rad: float
    trocar_tilt_direction_rad: float
    # tool (and camera) relative to the trocar
    tip_to_tep_mm: float
    tool_angle_rad: float
    tool_angle_direction_rad: float
    lateral_offset_mm: float
    lateral_direction_rad: float
    tool_roll_rad: float
    camera_jitter_mm: list[float]
    camera_jitter_rotvec: list[float]
    T_eye_trocar: list[list[float]]
    T_eye_tool: list[list[float]]
    T_eye_cam: list[list[float]]
    # scene content and appearance
    eye_visible: bool
    instrument_visible: bool
    material: dict[str, Any] = field(default_factory=dict)
    eye: dict[str, Any] = field(default_factory=dict)
    lights: list[LightParams] = field(default_factory=list)
    ambient: dict[str, Any] = field(default_factory=dict)
    background: dict[str, Any] = field(default_factory=dict)
    post: dict[str, Any] = field(default_factory=dict)
    render_seed: int = 0
    hard_case_kind: str = "none"  # none | out_of_frame | occluded_by_instrument

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> FrameParams:
        d = dict(d)
        d["lights"] = [LightParams(**x) for x in d.get("lights", [])]
        return cls(**d)

    @cached_property
    def T_cam_eye(self) -> np.ndarray:
        return invert_T(np.asarray(self.T_eye_cam))

    @property
    def T_cam_trocar(self) -> np.ndarray:
        return self.T_cam_eye @ np.asarray(self.T_eye_trocar)

    @property
    def T_cam_tool(self) -> np.ndarray:
        return self.T_cam_eye @ np.asarray(self.T_eye_tool)


def _rng(master_seed: int, frame_index: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(master_seed), int(frame_index), stream]))


def frame_seed(master_seed: int, frame_index: int) -> int:
    """The per-frame seed written to the label (63 bits)."""
    state = np.random.SeedSequence([int(master_seed), int(frame_index)]).generate_state(1, dtype=np.uint64)[0]
    return int(state >> np.uint64(1))


def _u(rng: np.random.Generator, r) -> float:
    return float(rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])


def _perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = rotation_from_axis(a)
    return R[:, 0], R[:, 1]


def _tilted(axis: np.ndarray, angle: float, direction: float) -> np.ndarray:
    e1, e2 = _perp_basis(axis)
    d = np.cos(direction) * e1 + np.sin(direction) * e2
    return np.cos(angle) * axis + np.sin(angle) * d


def kelvin_to_rgb(kelvin: float) -> list[float]:
    """Approximate linear RGB of a black body (Tanner Helland's fit), max channel 1."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    rgb = np.clip(np.array([r, g, b]) / 255.0, 0, 1) ** 2.2
    return (rgb / rgb.max()).round(6).tolist()


def tep_in_frame(camera: CameraModel, p_cam: np.ndarray, margin_px: float) -> bool:
    """The TEP is in front of the camera and projects inside the image (with a margin).

    The undistorted projection is checked first so that a far-off point cannot fold back into
    the image through the distortion polynomial.
    """
    if p_cam[2] <= 1e-6:
        return False
    und = camera.project(p_cam, distort=False)[0]
    W, H = camera.width, camera.height
    if not (-0.25 * W <= und[0] <= 1.25 * W and -0.25 * H <= und[1] <= 1.25 * H):
        return False
    return bool(camera.in_image(camera.project(p_cam)[0:1], margin=margin_px)[0])


HARD_NONE, HARD_OUT_OF_FRAME, HARD_OCCLUDED = "none", "out_of_frame", "occluded_by_instrument"


def _sample_pose(cfg: GenConfig, ctx: GenContext, rng: np.random.Generator, kind: str = HARD_NONE) -> dict | None:
    """One draw of the docking-start pose. ``kind`` = a hard case: ``out_of_frame`` widens the
    ranges; ``occluded_by_instrument`` solves the lateral offset so that the camera's line of
    sight to the TEP crosses the instrument's shaft (None when the geometry does not allow it)."""
    pc, hc = cfg.pose, cfg.hard_cases
    geo = ctx.geometry
    out = kind == HARD_OUT_OF_FRAME
    scale = hc.out_of_frame_tool_angle_scale if out else 1.0
    meridian = _u(rng, pc.meridian_rad)
    tilt = _u(rng, pc.trocar_tilt_rad)
    tilt_dir = float(rng.uniform(-np.pi, np.pi))
    T_et = T_eye_trocar(geo.eye, geo.trocar, meridian, axis_tilt=tilt, tilt_direction=tilt_dir)
    tep, axis = T_et[:3, 3], T_et[:3, 2]
    dist = _u(rng, pc.tip_to_tep_mm)
    max_angle = min(pc.tool_axis_max_angle_rad * scale, np.radians(60.0))
    tool_angle = float(max_angle * np.sqrt(rng.uniform()))  # uniform over the cone's solid angle (small angles)
    tool_dir = float(rng.uniform(-np.pi, np.pi))
    z_tool = -_tilted(axis, tool_angle, tool_dir)
    lat = _u(rng, hc.out_of_frame_lateral_offset_mm if out else pc.lateral_offset_mm)
    lat_dir = float(rng.uniform(-np.pi, np.pi))
    e1, e2 = _perp_basis(z_tool)
    roll = _u(rng, pc.tool_roll_rad)
    R_tool = rotation_from_axis(z_tool, roll)
    jit_t = rng.normal(size=3)
    jit_t *= pc.camera_jitter_mm * rng.uniform() ** (1 / 3) / max(np.linalg.norm(jit_t), 1e-12)
    jit_r = rng.normal(size=3)
    jit_r *= pc.camera_jitter_rad * rng.uniform() / max(np.linalg.norm(jit_r), 1e-12)
    T_jit = make_T(Rotation.from_rotvec(jit_r).as_matrix(), jit_t)
    if kind == HARD_OCCLUDED:
        # camera centre C in the tool frame; the shaft point S = (0, 0, -behind) must lie on the
        # segment C -> TEP, with the TEP at z = dist: TEP_tool = C + s (S - C)
        behind = _u(rng, hc.occluder_behind_tip_mm)
        C = (ctx.T_tool_cam @ T_jit)[:3, 3]
        if not C[2] < -behind - 1e-3:
            return None
        s = (dist - C[2]) / (-behind - C[2])
        xy = C[:2] * (1.0 - s)
        lateral = -R_tool[:, :2] @ xy  # eye frame: tip = TEP - dist z_tool + lateral
        lat = float(np.linalg.norm(lateral))
        lat_dir = float(np.arctan2(lateral @ e2, lateral @ e1))
    tip = tep - dist * z_tool + lat * (np.cos(lat_dir) * e1 + np.sin(lat_dir) * e2)
    T_e_tool = make_T(R_tool, tip)
    T_e_cam = T_e_tool @ ctx.T_tool_cam @ T_jit
    return dict(meridian_rad=meridian, trocar_tilt_rad=tilt, trocar_tilt_direction_rad=tilt_dir,
                tip_to_tep_mm=dist, tool_angle_rad=tool_angle, tool_angle_direction_rad=tool_dir,
                lateral_offset_mm=lat, lateral_direction_rad=lat_dir, tool_roll_rad=roll,
                camera_jitter_mm=jit_t.tolist(), camera_jitter_rotvec=jit_r.tolist(),
                T_eye_trocar=T_et, T_eye_tool=T_e_tool, T_eye_cam=T_e_cam)


def instrument_occludes_tep(p_tep_cam: np.ndarray, T_cam_tool: np.ndarray, radius_fraction: float = 0.8,
                            clearance_mm: float = 0.5) -> bool:
    """Geometric test (numpy): the camera's line of sight to the TEP passes through the
    instrument's full-diameter shaft (within ``radius_fraction`` of its radius) at least
    ``clearance_mm`` in front of the TEP. Instrument dimensions: ``blender_assets.instrument_dims``."""
    from blender_assets.instrument_dims import SHAFT_DIAMETER_MM, SHAFT_LENGTH_MM, TAPER_LENGTH_MM, TIP_LENGTH_MM

    p = np.asarray(p_tep_cam, float)
    T = np.asarray(T_cam_tool, float)
    tip, z = T[:3, 3], T[:3, 2]
    t = np.linspace(TIP_LENGTH_MM + TAPER_LENGTH_MM, SHAFT_LENGTH_MM, 4000)
    q = tip[None, :] - t[:, None] * z[None, :]  # points on the shaft's axis (camera frame)
    L = float(np.linalg.norm(p))
    u = p / L
    along = np.clip(q @ u, 0.0, L)
    d = np.linalg.norm(q - along[:, None] * u[None, :], axis=1)
    hit = (d < radius_fraction * SHAFT_DIAMETER_MM / 2) & (along < L - clearance_mm) & (q[:, 2] > 0)
    return bool(hit.any())


def _hard_pose_ok(cfg: GenConfig, ctx: GenContext, pose: dict, kind: str) -> bool:
    T_cam_eye = invert_T(pose["T_eye_cam"])
    p_cam = apply_T(T_cam_eye, pose["T_eye_trocar"][:3, 3])
    cam = ctx.camera
    if kind == HARD_OUT_OF_FRAME:
        if p_cam[2] <= 1e-6 or tep_in_frame(cam, p_cam, 0.0):
            return False
        m = cfg.hard_cases.out_of_frame_max_px
        u, v = cam.project(p_cam, distort=False)[0]
        return bool(-m <= u <= cam.width - 1 + m and -m <= v <= cam.height - 1 + m)
    if not tep_in_frame(cam, p_cam, cfg.pose.tep_margin_px):
        return False
    return instrument_occludes_tep(p_cam, T_cam_eye @ pose["T_eye_tool"])


def _camera_outside_eye(ctx: GenContext, T_e_cam: np.ndarray) -> bool:
    return float(np.linalg.norm(T_e_cam[:3, 3])) > ctx.geometry.eye.globe_radius_mm + 2.0


def _sample_background(cfg: GenConfig, n_photos: int, rng: np.random.Generator) -> dict:
    use_proc = n_photos == 0 or rng.uniform() < cfg.background.procedural_fraction
    crop_scale = float(rng.uniform(0.4, 1.0))
    bg = {
        "kind": "procedural" if use_proc else "photo",
        "index": int(rng.integers(0, max(n_photos, 1))) if not use_proc else -1,
        "crop_scale": crop_scale,
        "crop_x": float(rng.uniform()),
        "crop_y": float(rng.uniform()),
        "flip": bool(rng.uniform() < 0.5),
        "rot90": int(rng.integers(0, 4)),
        "gain": float(rng.uniform(0.5, 1.2)),
        "procedural_seed": int(rng.integers(0, 2**31 - 1)),
        "procedural_type": str(rng.choice(["noise", "stripes", "blobs", "gradient"])),
    }
    return bg


def _sample_appearance(cfg: GenConfig, rng: np.random.Generator) -> dict:
    m, e, lc = cfg.material, cfg.eye, cfg.lights
    gray = _u(rng, m.base_gray)
    if rng.uniform() < m.hub_tint_fraction:
        hue = float(rng.uniform())
        hub = [round(c, 6) for c in colorsys.hsv_to_rgb(hue, float(rng.uniform(0.3, 0.8)), gray)]
    else:
        hub = [gray, gray, gray * float(rng.uniform(0.97, 1.03))]
    material = {
        "metallic": _u(rng, m.metallic), "roughness": _u(rng, m.roughness), "base_gray": gray,
        "hub_color": hub, "lumen_gray": _u(rng, m.lumen_gray),
        "instrument_roughness": _u(rng, m.instrument_roughness),
    }
    iris_rgb = colorsys.hsv_to_rgb(_u(rng, e.iris_hue), float(rng.uniform(0.3, 0.8)), float(rng.uniform(0.15, 0.5)))
    eye = {
        "sclera_gray": _u(rng, e.sclera_gray), "sclera_redness": _u(rng, e.sclera_redness),
        "vein_strength": _u(rng, e.vein_strength), "vein_scale": _u(rng, e.vein_scale),
        "iris_color": [float(c) for c in iris_rgb], "texture_offset": rng.uniform(0, 100, size=3).tolist(),
    }
    n_lights = int(rng.integers(lc.count[0], lc.count[1] + 1))
    lights = []
    for _ in range(n_lights):
        ang = float(lc.cone_rad * np.sqrt(rng.uniform()))
        d = _tilted(np.array([0.0, 0.0, 1.0]), ang, float(rng.uniform(-np.pi, np.pi)))
        lights.append(LightParams(direction_cam=d.tolist(), strength=_u(rng, lc.strength),
                                  color=kelvin_to_rgb(_u(rng, lc.temperature_K)), angle_rad=_u(rng, lc.angle_rad)))
    ambient = {"strength": _u(rng, lc.ambient), "color": kelvin_to_rgb(_u(rng, lc.temperature_K))}
    return {"material": material, "eye": eye, "lights": lights, "ambient": ambient}


def _sample_post(cfg: GenConfig, rng: np.random.Generator) -> dict:
    p = cfg.post
    noise = _u(rng, p.noise_std) if rng.uniform() < p.noise_fraction else 0.0
    blur = _u(rng, p.blur_sigma_px) if rng.uniform() < p.blur_fraction else 0.0
    jpeg = int(rng.integers(p.jpeg_quality[0], p.jpeg_quality[1] + 1)) if rng.uniform() < p.jpeg_fraction else 0
    return {"noise_std": noise, "blur_sigma_px": blur, "jpeg_quality": jpeg,
            "noise_seed": int(rng.integers(0, 2**31 - 1))}


def sample_frame_params(cfg: GenConfig, master_seed: int | None, frame_index: int,
                        ctx: GenContext | None = None) -> FrameParams:
    """Every random value of frame ``frame_index``; a function of (master seed, index) only.

    Ordinary frames are resampled until the TEP projects into the image (``pose.tep_margin_px``
    inside). The configured fractions of hard cases (``hard_cases``) are drawn until they are
    what they claim: ``out_of_frame`` (the TEP projects outside the image, at most
    ``out_of_frame_max_px`` away) or ``occluded_by_instrument`` (the TEP is in the image but
    the instrument's shaft crosses its line of sight); the renderer's depth test then labels
    them ``tep_visible: false``. A hard case not found in ``hard_cases.max_attempts`` draws
    becomes an ordinary frame (``hard_case_kind: none``).
    """
    seed = cfg.seed if master_seed is None else int(master_seed)
    ctx = ctx or GenContext.from_config(cfg)
    rng = _rng(seed, frame_index, STREAM_POSE)
    hc = cfg.hard_cases
    r = rng.uniform()
    kind = HARD_OUT_OF_FRAME if r < hc.out_of_frame else (
        HARD_OCCLUDED if r < hc.out_of_frame + hc.occluded_by_instrument else HARD_NONE)
    eye_visible = bool(rng.uniform() >= cfg.scene.eye_off_fraction)
    instrument_visible = bool(rng.uniform() < cfg.scene.instrument_fraction) or kind == HARD_OCCLUDED
    attempts = 0
    pose: dict | None = None
    if kind != HARD_NONE:
        for attempts in range(1, hc.max_attempts + 1):  # noqa: B007
            pose = _sample_pose(cfg, ctx, rng, kind)
            if pose is not None and _camera_outside_eye(ctx, pose["T_eye_cam"]) and _hard_pose_ok(cfg, ctx, pose, kind):
                break
            pose = None
        if pose is None:
            kind = HARD_NONE
    if kind == HARD_NONE:
        for attempts in range(1, cfg.pose.max_attempts + 1):  # noqa: B007
            pose = _sample_pose(cfg, ctx, rng, HARD_NONE)
            if not _camera_outside_eye(ctx, pose["T_eye_cam"]):
                continue
            p_cam = apply_T(invert_T(pose["T_eye_cam"]), pose["T_eye_trocar"][:3, 3])
            if tep_in_frame(ctx.camera, p_cam, cfg.pose.tep_margin_px):
                break
    assert pose is not None
    for k in ("T_eye_trocar", "T_eye_tool", "T_eye_cam"):
        pose[k] = np.asarray(pose[k]).tolist()
    app = _sample_appearance(cfg, _rng(seed, frame_index, STREAM_APPEARANCE))
    bg = _sample_background(cfg, ctx.n_photos, _rng(seed, frame_index, STREAM_BACKGROUND))
    post = _sample_post(cfg, _rng(seed, frame_index, STREAM_POST))
    render_seed = int(_rng(seed, frame_index, STREAM_RENDER).integers(0, 2**31 - 1))
    return FrameParams(frame_id=int(frame_index), seed=frame_seed(seed, frame_index), hard_case=kind != HARD_NONE,
                       attempts=attempts, eye_visible=eye_visible, instrument_visible=instrument_visible,
                       background=bg, post=post, render_seed=render_seed, hard_case_kind=kind, **pose, **app)


def sample_look(cfg: GenConfig, seed: int, index: int, n_photos: int) -> dict:
    """One scene's appearance drawn as the dataset's frames draw theirs (materials, eye, lights,
    ambient, background from ``n_photos`` photographs or procedural, post effects), a function of
    ``(seed, index)`` on streams of its own: the look a simulated trial renders with
    (``sim.render.look``), as :meth:`FrameParams.to_dict` holds it."""
    app = _sample_appearance(cfg, _rng(seed, index, STREAM_LOOK))
    app["lights"] = [asdict(light) for light in app["lights"]]
    return {**app, "background": _sample_background(cfg, n_photos, _rng(seed, index, STREAM_LOOK + 1)),
            "post": _sample_post(cfg, _rng(seed, index, STREAM_LOOK + 2))}


def sample_many(cfg: GenConfig, frame_ids, ctx: GenContext | None = None) -> list[FrameParams]:
    ctx = ctx or GenContext.from_config(cfg)
    return [sample_frame_params(cfg, cfg.seed, i, ctx) for i in frame_ids]
