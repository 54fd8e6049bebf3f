"""The programmatic renderer: one static Blender scene (eye, trocar, instrument, lights,
camera), built once; each call only moves objects and changes material values.

Scene units: ONE Blender unit = 1 mm (scene unit scale 0.001), set in :func:`_setup_units`,
the only place where units are decided; every pose passed in or out is 4x4 in mm, with the
camera in OpenCV convention (Blender <-> OpenCV via ``T_cv_from_blender_cam`` only).

Blender cannot render lens distortion: the scene is rendered undistorted at the true K (on an
overscanned canvas) and warped with the camera's distortion afterwards
(:class:`colibri_gen.post.DistortionWarp`); the TEP label is the distorted projection.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colibri_core.camera import CameraModel, CameraOptics, read_camera_optics
from colibri_core.rotations import rotation_from_axis
from colibri_core.transforms import T_cv_from_blender_cam, invert_T
from colibri_gen.config import GenConfig, load_gen_config
from colibri_gen.post import DistortionWarp, apply_post_effects, composite
from colibri_gen.sampling import FrameParams, GenContext, tep_in_frame
from colibri_gen.scratch import make_scratch

NO_HIT_DEPTH = 1e9  # Cycles writes ~1e10 where a ray hits nothing (EEVEE / Workbench: the clip end)
CLIP_START_MM, CLIP_END_MM = 0.5, 5000.0
MAX_LIGHTS = 8
ENGINES = {"cycles": "CYCLES", "eevee": "BLENDER_EEVEE", "workbench": "BLENDER_WORKBENCH"}

DEFAULT_APPEARANCE = {
    "material": {"metallic": 0.8, "roughness": 0.25, "base_gray": 0.75, "hub_color": [0.75, 0.75, 0.77],
                 "lumen_gray": 0.02, "instrument_roughness": 0.25},
    "eye": {"sclera_gray": 0.8, "sclera_redness": 0.05, "vein_strength": 0.5, "vein_scale": 0.6,
            "iris_color": [0.3, 0.2, 0.1], "texture_offset": [0.0, 0.0, 0.0]},
    "lights": [{"direction_cam": [0.2, 0.3, 0.93], "strength": 3.0, "color": [1.0, 1.0, 1.0], "angle_rad": 0.1}],
    "ambient": {"strength": 0.2, "color": [1.0, 1.0, 1.0]},
    "background": {"kind": "none"},
    "post": {},
    "render_seed": 0,
}



@contextlib.contextmanager
def blender_stdout_silenced():
    """Blender prints a line per render ("Saved: ...") from C straight to file descriptor 1;
    point it at /dev/null for the duration (errors still go to stderr)."""
    import sys

    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no usable fd 1: nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)

@dataclass
class RenderResult:
    """One rendered frame at the output camera (distorted when the camera has distortion)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_mm: np.ndarray  # (H, W) float32, distance along the optical axis; 0 where nothing was hit
    mask: np.ndarray  # (H, W) uint8, 255 on trocar pixels
    tep_px: np.ndarray  # (2,) the TEP's (distorted) projection, OpenCV pixel-centre convention
    tep_visible: bool  # in the image AND not occluded (depth test at the TEP pixel)
    entry_coverage: np.ndarray = field(repr=False, default=None)  # (H, W) float32 coverage of the opening
    tep_in_image: bool = False
    tep_z_mm: float = 0.0  # the TEP's depth along the optical axis
    rendered_depth_at_tep_mm: float = float("inf")


@dataclass
class RawFrame:
    """A rendered frame before post-processing: undistorted passes at the render (overscan) size."""

    passes: dict[str, np.ndarray]  # rgba (premultiplied linear), depth (mm, ~1e10 = no hit), trocar, entry
    appearance: dict
    tep_px: np.ndarray
    tep_visible: bool
    tep_in_image: bool
    tep_z_mm: float
    rendered_depth_at_tep_mm: float


def _setup_units(scene) -> None:
    """The one place units are decided: 1 Blender unit = 1 mm."""
    scene.unit_settings.system = "METRIC"
    scene.unit_settings.scale_length = 0.001
    scene.unit_settings.length_unit = "MILLIMETERS"


def _as_matrix(T: np.ndarray):
    from mathutils import Matrix

    return Matrix(np.asarray(T, dtype=float).tolist())


class SceneRenderer:
    """Renders the generator's scene at arbitrary poses.

    Engines: ``cycles`` (default; all passes), ``eevee`` (all passes; needs OpenGL: on a
    headless CPU machine it runs in software, slowly), ``workbench`` (fast, image and depth
    only: it has no AOVs, so ``mask`` and ``entry_coverage`` are all zero; :attr:`has_masks`).

    ``render(T_cam_eye, T_eye_trocar, T_cam_tool=None, eye_visible=True, params=None)``: all
    poses 4x4 in mm, camera frame = OpenCV. ``params`` is a :class:`FrameParams` (or its dict)
    for the appearance; None gives a neutral look on a black background.

    ``engine``/``samples``/``threads`` default to the config's ``render`` section (the bundled
    default: Cycles, 4 samples); ``camera`` overrides ``camera_file``; ``width``/``height``
    rescale the camera.
    """

    def __init__(self, gen_cfg: GenConfig | None = None, camera: CameraModel | None = None,
                 width: int | None = None, height: int | None = None, engine: str | None = None,
                 samples: int | None = None, apply_distortion: bool | None = None, threads: int | None = None,
                 tmp_dir: str | Path | None = None, backgrounds=None, optics: CameraOptics | None = None) -> None:
        import bpy

        self.bpy = bpy
        self.cfg = gen_cfg or load_gen_config()
        apply = self.cfg.distortion.apply if apply_distortion is None else apply_distortion
        # depth of field: ``optics`` (the sim's render camera), else the camera file's with render.depth_of_field
        self.optics = optics
        if camera is None:
            ctx = GenContext.from_config(self.cfg)
            camera = CameraModel.from_yaml(_resolve(self.cfg.camera_file))
            if optics is None and self.cfg.render.depth_of_field:
                self.optics = read_camera_optics(_resolve(self.cfg.camera_file))
            width, height = width or self.cfg.width, height or self.cfg.height
            self.geometry, self.T_tool_cam = ctx.geometry, ctx.T_tool_cam
        else:
            from colibri_core.schemas import load_trocar_config

            self.geometry = load_trocar_config(_resolve(self.cfg.trocar_file))
            self.T_tool_cam = None
        if width and height and (width, height) != camera.size:
            camera = camera.scaled(width, height)
        if not apply:
            camera = CameraModel(camera.K, camera.width, camera.height, np.zeros(5))
        self.camera = camera
        self.warp = DistortionWarp.for_camera(camera, apply=True)
        self.engine = (engine or self.cfg.render.engine).lower()
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {sorted(ENGINES)}, got {engine!r}")
        self.samples = int(samples or self.cfg.render.samples)
        self.has_masks = self.engine != "workbench"  # the trocar / entry AOVs
        self.threads = self.cfg.render.threads if threads is None else int(threads)
        if backgrounds is None:
            from colibri_gen.backgrounds import BackgroundPool

            backgrounds = BackgroundPool(self.cfg.background.folder)
        self.backgrounds = backgrounds
        self._tmp = make_scratch(self.cfg, tmp_dir)
        self._exr = os.path.join(self._tmp, "passes.exr")
        self._build()

    # ------------------------------------------------------------------ scene
    def _build(self) -> None:
        """A factory-empty Blender scene with the eye, trocar, instrument, lights, world, the camera
        (exact K) and the render settings; the output is one multilayer EXR of all passes."""
        bpy = self.bpy
        from blender_assets.eye import build_eye

        bpy.ops.wm.read_factory_settings(use_empty=True)
        sc = bpy.context.scene
        self.scene = sc
        _setup_units(sc)
        self.eye = build_eye(self.geometry.eye)
        self._build_models()
        # lights (suns: direction and irradiance, independent of the mm scale) and world
        self.lights = []
        for i in range(MAX_LIGHTS):
            ld = bpy.data.lights.new(f"sun{i}", "SUN")
            ob = bpy.data.objects.new(f"sun{i}", ld)
            sc.collection.objects.link(ob)
            self.lights.append(ob)
        from blender_assets.materials import enable_nodes

        sc.world = bpy.data.worlds.new("world")
        enable_nodes(sc.world)
        self.world_bg = sc.world.node_tree.nodes["Background"]
        self._build_camera(sc)
        self._render_settings(sc)
        self.set_optics(self.optics)

    def _build_models(self) -> None:
        """The trocar and the instrument: the user's models (``models.*``) or the procedural ones."""
        from blender_assets.instrument import build_instrument
        from blender_assets.trocar import build_trocar

        self.user_trocar = self.cfg.models.trocar
        if self.user_trocar is not None:
            self.trocar_root, self.trocar_objects, self.trocar_materials = self._user_model(self.user_trocar, "trocar")
        else:
            tro = build_trocar(self.geometry.trocar)
            self.trocar_root, self.trocar_objects = tro.root, tro.objects
            self.trocar_materials = {"steel": tro.steel, "hub": tro.hub, "lumen": tro.lumen}
        self.user_instrument = self.cfg.models.instrument
        if self.user_instrument is not None:
            self.instrument_root, self.instrument_objects, mats = self._user_model(self.user_instrument, "instrument")
            self.instrument_material = mats.get("steel")
        else:
            ins = build_instrument()
            self.instrument_root, self.instrument_objects = ins.root, ins.objects
            self.instrument_material = ins.steel

    def _build_camera(self, sc) -> None:
        """The Blender camera of exactly K (CameraModel.to_blender: HORIZONTAL fit, shifts, pixel aspect)."""
        bpy = self.bpy
        bp = self.warp.render_camera.to_blender()
        cd = bpy.data.cameras.new("camera")
        cd.type = "PERSP"
        cd.sensor_fit = bp.sensor_fit
        cd.sensor_width = bp.sensor_width_mm
        cd.lens = bp.lens_mm
        cd.shift_x, cd.shift_y = bp.shift_x, bp.shift_y
        cd.clip_start, cd.clip_end = CLIP_START_MM, CLIP_END_MM
        self._motion: tuple[np.ndarray, np.ndarray] | None = None
        self.cam = bpy.data.objects.new("camera", cd)
        sc.collection.objects.link(self.cam)
        sc.camera = self.cam
        r = sc.render
        r.resolution_x, r.resolution_y, r.resolution_percentage = bp.resolution_x, bp.resolution_y, 100
        r.pixel_aspect_x, r.pixel_aspect_y = bp.pixel_aspect_x, bp.pixel_aspect_y

    def _render_settings(self, sc) -> None:
        """Engine, threads, colour management, samples, the passes and the multilayer EXR output."""
        from blender_assets.materials import register_aovs

        r = sc.render
        r.engine = ENGINES[self.engine]
        r.film_transparent = True
        r.use_persistent_data = True
        n_threads = self.threads or max(1, (os.cpu_count() or 1) // max(1, self.cfg.workers.count))
        r.threads_mode, r.threads = "FIXED", n_threads
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        sc.view_settings.exposure, sc.view_settings.gamma = 0.0, 1.0
        if self.engine == "cycles":
            sc.cycles.device = "CPU"
            sc.cycles.samples = self.samples
            sc.cycles.use_adaptive_sampling = False
            sc.cycles.use_denoising = bool(self.cfg.render.denoise)
            sc.cycles.max_bounces = self.cfg.render.max_bounces
            sc.cycles.transmission_bounces = max(2, self.cfg.render.max_bounces)
            sc.cycles.caustics_reflective = sc.cycles.caustics_refractive = False
        elif self.engine == "eevee":
            sc.eevee.taa_render_samples = self.samples
        else:
            sc.display.render_aa = "8" if self.samples >= 8 else ("5" if self.samples >= 5 else "FXAA")
            sc.display.shading.light = "STUDIO"
            sc.display.shading.color_type = "MATERIAL"
        vl = sc.view_layers[0]
        vl.use_pass_z = True
        register_aovs(vl)
        im = r.image_settings
        im.media_type = "MULTI_LAYER_IMAGE"
        im.file_format = "OPEN_EXR_MULTILAYER"
        im.color_depth = "32"
        im.exr_codec = "NONE"
        im.use_exr_interleave = True  # one part: multi-part headers conflict when pixel aspect != 1
        r.filepath = self._exr
        self.view_layer = vl

    def _user_model(self, um, kind: str):
        from blender_assets.materials import AOV_TROCAR, add_aov, principled
        from blender_assets.user_model import import_model

        root, meshes = import_model(_resolve(um.path), f"user_{kind}", um.point_mm, um.axis, um.scale_to_mm)
        mats: dict = {}
        if not um.keep_materials:
            aovs = {AOV_TROCAR: 1.0} if kind == "trocar" else None
            steel = principled(f"user_{kind}_steel", (0.8, 0.8, 0.82), 1.0, 0.25, aovs)
            for ob in meshes:
                ob.data.materials.clear()
                ob.data.materials.append(steel)
            mats = {"steel": steel, "hub": steel}
        elif kind == "trocar":
            for ob in meshes:
                for slot in ob.material_slots:
                    if slot.material is not None and slot.material.use_nodes:
                        add_aov(slot.material, AOV_TROCAR, 1.0)
        return root, meshes, mats

    # ------------------------------------------------------------------ per frame
    def set_state(self, T_cam_eye: np.ndarray, T_eye_trocar: np.ndarray, T_cam_tool: np.ndarray | None,
                  eye_visible: bool, appearance: dict) -> None:
        T_eye_cam = invert_T(T_cam_eye)
        T_blendercam_eye = T_cv_from_blender_cam(T_cam_eye)
        self.cam.matrix_world = _as_matrix(invert_T(T_blendercam_eye))
        self.trocar_root.matrix_world = _as_matrix(T_eye_trocar)
        show_tool = T_cam_tool is not None
        if show_tool:
            self.instrument_root.matrix_world = _as_matrix(T_eye_cam @ np.asarray(T_cam_tool, float))
        self._animate(T_eye_cam, T_cam_tool)
        for ob in self.instrument_objects:
            ob.hide_render = not show_tool
        for ob in self.eye.objects:
            ob.hide_render = not eye_visible
        from blender_assets.materials import set_principled

        m = appearance["material"]
        tm = self.trocar_materials
        if "steel" in tm:
            g = float(m["base_gray"])
            set_principled(tm["steel"], (g, g, g * 1.02), m["metallic"], m["roughness"])
        if "hub" in tm and tm["hub"] is not tm.get("steel"):
            set_principled(tm["hub"], m["hub_color"], m["metallic"], m["roughness"])
        if "lumen" in tm:
            lg = float(m["lumen_gray"])
            set_principled(tm["lumen"], (lg, lg, lg))
        if self.instrument_material is not None:
            set_principled(self.instrument_material, roughness=m["instrument_roughness"])
        if eye_visible:
            self.eye.set_appearance(appearance["eye"])
        R_eye_cam = T_eye_cam[:3, :3]
        lights = appearance["lights"]
        for i, ob in enumerate(self.lights):
            on = i < len(lights)
            ob.hide_render = not on
            if not on:
                continue
            lp = lights[i] if isinstance(lights[i], dict) else lights[i].__dict__
            d_eye = R_eye_cam @ np.asarray(lp["direction_cam"], float)
            R = rotation_from_axis(-d_eye)  # a sun shines along its local -Z
            T = np.eye(4)
            T[:3, :3] = R
            ob.matrix_world = _as_matrix(T)
            ob.data.energy = float(lp["strength"])
            ob.data.color = tuple(float(c) for c in lp["color"])
            ob.data.angle = float(lp["angle_rad"])
        amb = appearance["ambient"]
        self.world_bg.inputs["Color"].default_value = (*[float(c) for c in amb["color"]], 1.0)
        self.world_bg.inputs["Strength"].default_value = float(amb["strength"])
        if self.engine == "cycles":
            self.scene.cycles.seed = int(appearance.get("render_seed", 0))

    def set_optics(self, optics: CameraOptics | None) -> None:
        """Depth of field from the lens (:class:`~colibri_core.camera.CameraOptics`; None: a pinhole,
        all sharp): the thin lens is Cycles' aperture disc, radius ``lens * 1e-3 / (2 fstop)`` scene
        units (mm here) around the camera centre, focused at ``focus_distance_mm``."""
        self.optics = optics
        dof = self.cam.data.dof
        dof.use_dof = optics is not None
        if optics is not None:
            dof.focus_distance = optics.focus_distance_mm
            dof.aperture_fstop = self.cam.data.lens * 1e-3 / (2.0 * optics.pinhole_aperture_radius_mm(self.camera))

    def set_motion(self, motion: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Motion blur (Cycles) for the following renders: the camera, and the instrument it carries,
        move during the exposure from ``motion[0]`` to ``motion[1]``, 4x4 poses relative to the pose
        ``set_state`` is given (the camera at the exposure's start / end in the camera frame of that
        pose); None: a still exposure."""
        self._motion = None if motion is None else (np.asarray(motion[0], float), np.asarray(motion[1], float))

    def _animate(self, T_eye_cam: np.ndarray, T_cam_tool: np.ndarray | None) -> None:
        """Key the exposure's start (frame 0) and end (frame 1) poses; the shutter spans them."""
        bpy, sc = self.bpy, self.scene
        movers = [(self.cam, invert_T(T_cv_from_blender_cam(np.eye(4))))]  # the Blender camera in the cv camera
        if T_cam_tool is not None:
            movers.append((self.instrument_root, np.asarray(T_cam_tool, float)))
        for ob, _ in movers:
            ob.animation_data_clear()
        sc.render.use_motion_blur = self._motion is not None and self.engine == "cycles"
        if not sc.render.use_motion_blur:
            return
        prefs = bpy.context.preferences.edit
        interp, prefs.keyframe_new_interpolation_type = prefs.keyframe_new_interpolation_type, "LINEAR"
        for ob, T_cam_ob in movers:
            ob.rotation_mode = "QUATERNION"
            for frame, T_delta in ((1, self._motion[1]), (0, self._motion[0])):
                ob.matrix_world = _as_matrix(T_eye_cam @ T_delta @ T_cam_ob)
                ob.keyframe_insert("location", frame=frame)
                ob.keyframe_insert("rotation_quaternion", frame=frame)
        prefs.keyframe_new_interpolation_type = interp
        sc.frame_set(0)
        sc.render.motion_blur_position, sc.render.motion_blur_shutter = "START", 1.0

    def _read_passes(self) -> dict[str, np.ndarray]:
        import OpenEXR

        out: dict[str, np.ndarray] = {}
        with OpenEXR.File(self._exr, separate_channels=True) as f:
            for name, ch in f.channels().items():
                out[name] = np.asarray(ch.pixels, dtype=np.float32)
        return out

    def render_raw(self) -> dict[str, np.ndarray]:
        """Render the current state; the undistorted passes at the render (overscan) size."""
        with blender_stdout_silenced():
            self.bpy.ops.render.render(write_still=True)
        ch = self._read_passes()

        def get(*suffixes):
            for s in suffixes:
                for k, v in ch.items():
                    if k.endswith(s):
                        return v
            return None

        rgba = np.stack([get(f"Combined.{c}") for c in "RGBA"], axis=-1)
        H, W = rgba.shape[:2]  # the render canvas, or the block of a border render (render_raw_region)
        depth = get("Depth.Z", ".Z")
        trocar = get("trocar.X", "trocar.V", "trocar")
        entry = get("entry.X", "entry.V", "entry")
        zeros = np.zeros((H, W), np.float32)
        return {"rgba": rgba, "depth": depth if depth is not None else np.full((H, W), np.inf, np.float32),
                "trocar": trocar if trocar is not None else zeros, "entry": entry if entry is not None else zeros}

    def render_raw_region(self, box: tuple[int, int, int, int] | None = None,
                          render_camera: CameraModel | None = None) -> dict[str, np.ndarray]:
        """:meth:`render_raw` of part of a frame (the foveated sim camera's entry point): the pixel
        block ``box`` = (x0, y0, x1, y1) (end exclusive, origin top left) of the render canvas
        ``render_camera`` (default the overscan canvas; another one, e.g. the canvas of a smaller
        output, is put on the Blender camera for this render only), through Blender's render border,
        cropped. With the same render seed a block's pixels are those of the whole render."""
        rc = render_camera or self.warp.render_camera
        W, H = rc.width, rc.height
        r, cd = self.scene.render, self.cam.data
        keys = (r, ("resolution_x", "resolution_y", "pixel_aspect_x", "pixel_aspect_y", "use_border",
                    "use_crop_to_border", "border_min_x", "border_max_x", "border_min_y", "border_max_y")), \
               (cd, ("sensor_fit", "sensor_width", "lens", "shift_x", "shift_y"))
        saved = [(ob, k, getattr(ob, k)) for ob, names in keys for k in names]
        try:
            if render_camera is not None:
                from colibri_core.camera import blender_params_from_K

                # the same lens (focal length, aperture: depth of field), another sensor / pixel grid
                bp = blender_params_from_K(render_camera.K, W, H, sensor_width_mm=cd.lens * W / render_camera.fx)
                cd.sensor_fit, cd.sensor_width, cd.lens = bp.sensor_fit, bp.sensor_width_mm, bp.lens_mm
                cd.shift_x, cd.shift_y = bp.shift_x, bp.shift_y
                r.resolution_x, r.resolution_y = bp.resolution_x, bp.resolution_y
                r.pixel_aspect_x, r.pixel_aspect_y = bp.pixel_aspect_x, bp.pixel_aspect_y
            if box is not None:
                x0, y0, x1, y1 = (int(v) for v in box)
                if not (0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H):
                    raise ValueError(f"render_raw_region: box {box} is not inside the {W}x{H} canvas")
                # Blender truncates border * size to pixels (y counts from the bottom): a quarter
                # pixel past each edge lands on it whichever way it rounds
                r.use_border = r.use_crop_to_border = True
                r.border_min_x, r.border_max_x = (x0 + 0.25) / W, min(1.0, (x1 + 0.25) / W)
                r.border_min_y, r.border_max_y = (H - y1 + 0.25) / H, min(1.0, (H - y0 + 0.25) / H)
            raw = self.render_raw()
        finally:
            for ob, k, v in saved:
                setattr(ob, k, v)
        want = (H, W) if box is None else (y1 - y0, x1 - x0)
        if raw["rgba"].shape[:2] != want:
            raise RuntimeError(f"render_raw_region: Blender rendered {raw['rgba'].shape[1]}x{raw['rgba'].shape[0]} "
                               f"pixels for a {want[1]}x{want[0]} block")
        return raw

    def render_bare(self, path: str | Path | None = None) -> None:
        """A plain ``bpy.ops.render.render(write_still=True)`` of the current state (benchmark
        baseline): to a PNG at ``path``, or with ``path=None`` to the same pass EXR the pipeline uses."""
        if path is None:
            self.bpy.ops.render.render(write_still=True)
            return
        r = self.scene.render
        im = r.image_settings
        old = (im.media_type, im.file_format, im.color_depth, r.filepath)
        im.media_type, im.file_format, im.color_depth = "IMAGE", "PNG", "8"
        r.filepath = str(path)
        try:
            self.bpy.ops.render.render(write_still=True)
        finally:
            im.media_type, im.file_format = old[0], old[1]
            im.color_depth, r.filepath = old[2], old[3]

    def render_passes(self, T_cam_eye: np.ndarray, T_eye_trocar: np.ndarray, T_cam_tool: np.ndarray | None = None,
                      eye_visible: bool = True, params: FrameParams | dict | None = None,
                      depth_tolerance_mm: float | None = None) -> RawFrame:
        """Set the state and render: the undistorted passes plus the TEP label and its depth test.

        What Blender must do; :meth:`finish` turns it into the output images (numpy/OpenCV only,
        so it may run in another thread while the next frame renders)."""
        app = _appearance(params)
        T_cam_eye = np.asarray(T_cam_eye, float)
        self.set_state(T_cam_eye, np.asarray(T_eye_trocar, float), T_cam_tool, eye_visible, app)
        raw = self.render_raw()
        rc = self.warp.render_camera
        p = (T_cam_eye @ np.asarray(T_eye_trocar, float))[:3, 3]
        tep_px = self.camera.project(p)[0]
        in_image = tep_in_frame(self.camera, p, 0.0)
        tol = self.cfg.outputs.depth_tolerance_mm if depth_tolerance_mm is None else depth_tolerance_mm
        d_at = float("inf")
        if in_image:
            u, v = rc.project(p, distort=False)[0]
            iu, iv = int(np.clip(np.rint(u), 0, rc.width - 1)), int(np.clip(np.rint(v), 0, rc.height - 1))
            d_at = float(raw["depth"][iv, iu])
        visible = bool(in_image and d_at >= p[2] - tol)
        return RawFrame(passes=raw, appearance=app, tep_px=tep_px, tep_visible=visible, tep_in_image=bool(in_image),
                        tep_z_mm=float(p[2]), rendered_depth_at_tep_mm=d_at)

    def finish(self, raw: RawFrame) -> RenderResult:
        """Background composite, distortion warp, post effects, depth and masks of a rendered frame."""
        from colibri_gen.backgrounds import linear_to_srgb

        ps, app = raw.passes, raw.appearance
        rc = self.warp.render_camera
        bg = app.get("background") or {}
        bg_lin = None if bg.get("kind", "none") == "none" else self.backgrounds.render(bg, rc.width, rc.height)
        lin = composite(ps["rgba"], bg_lin)
        lin = self.warp.apply(np.ascontiguousarray(lin, dtype=np.float32))
        rgb = apply_post_effects(linear_to_srgb(lin), app.get("post"))
        depth = self.warp.apply(ps["depth"], nearest=True)
        depth = np.where(depth >= min(NO_HIT_DEPTH, 0.999 * CLIP_END_MM), 0.0, depth).astype(np.float32)
        trocar_cov = self.warp.apply(ps["trocar"])
        entry_cov = self.warp.apply(ps["entry"]).astype(np.float32)
        mask = np.where(trocar_cov >= 0.5, 255, 0).astype(np.uint8)
        return RenderResult(rgb=rgb, depth_mm=depth, mask=mask, tep_px=raw.tep_px, tep_visible=raw.tep_visible,
                            entry_coverage=entry_cov, tep_in_image=raw.tep_in_image, tep_z_mm=raw.tep_z_mm,
                            rendered_depth_at_tep_mm=raw.rendered_depth_at_tep_mm)

    def render(self, T_cam_eye: np.ndarray, T_eye_trocar: np.ndarray, T_cam_tool: np.ndarray | None = None,
               eye_visible: bool = True, params: FrameParams | dict | None = None,
               depth_tolerance_mm: float | None = None) -> RenderResult:
        """Render one frame. Poses 4x4 in mm, OpenCV camera frame."""
        return self.finish(self.render_passes(T_cam_eye, T_eye_trocar, T_cam_tool, eye_visible, params,
                                              depth_tolerance_mm))

    def render_frame_passes(self, params: FrameParams) -> RawFrame:
        """Render a sampled frame's passes (the dataset pipeline's call; :meth:`finish` completes it)."""
        T_cam_tool = params.T_cam_tool if params.instrument_visible else None
        return self.render_passes(params.T_cam_eye, np.asarray(params.T_eye_trocar), T_cam_tool, params.eye_visible,
                                  params)

    def render_frame(self, params: FrameParams) -> RenderResult:
        """Render a sampled frame (the dataset pipeline's call)."""
        return self.finish(self.render_frame_passes(params))

    def close(self) -> None:
        import shutil

        shutil.rmtree(self._tmp, ignore_errors=True)
        with contextlib.suppress(Exception):  # interpreter shutting down
            self.bpy.ops.wm.read_factory_settings(use_empty=True)

    def __enter__(self) -> SceneRenderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _appearance(params) -> dict:
    if params is None:
        return DEFAULT_APPEARANCE
    d = params.to_dict() if isinstance(params, FrameParams) else dict(params)
    out = dict(DEFAULT_APPEARANCE)
    out.update({k: d[k] for k in DEFAULT_APPEARANCE if k in d})
    return out


def _resolve(p: str) -> Path:
    from colibri_gen.config import resolve_path

    return resolve_path(p)
