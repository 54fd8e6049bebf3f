"""Schema of ``configs/gen/default.yaml``: the generator config (angles in rad, lengths in mm).

Every randomized quantity has its range here; :mod:`colibri_gen.sampling` draws from them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from colibri_core.config import ConfigError, StrictModel, config_dir, default_config_path, load_config, repo_root

Range = tuple[float, float]
Prob = Annotated[float, Field(ge=0.0, le=1.0)]


def _check_ranges(model: StrictModel) -> None:
    for name, value in model:
        if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, int | float) for v in value):
            lo, hi = value
            if lo > hi:
                raise ValueError(f"{name}: lower bound {lo} must be <= upper bound {hi}")


class RangedModel(StrictModel):
    @model_validator(mode="after")
    def _ranges_ordered(self):
        _check_ranges(self)
        return self


class RenderSettings(StrictModel):
    engine: Literal["cycles", "eevee", "workbench"] = "cycles"
    samples: int = Field(4, ge=1, le=4096)
    denoise: bool = False
    threads: int = Field(0, ge=0, le=256)  # Cycles CPU threads per worker; 0 = the cores / the workers
    max_bounces: int = Field(4, ge=0, le=64)
    tmp_dir: str | None = None  # where a worker's scratch EXR goes; default /dev/shm or the temp dir
    depth_of_field: bool = False  # the camera file's optics (f_number, focus_distance_mm, pixel_pitch_um) as DOF


class DistortionSettings(StrictModel):
    apply: bool = True  # warp the undistorted render with the camera's distortion (and label it so)


class OutputSettings(StrictModel):
    heatmap: bool = True
    depth: bool = True
    mask: bool = True
    heatmap_sigma_px: float = Field(1.0, gt=0, le=50)
    heatmap_radius_px: float = Field(15.0, gt=0, le=200)
    depth_tolerance_mm: float = Field(0.3, gt=0, le=50)


class PoseSettings(RangedModel):
    """The docking-start configuration: the tool (and the camera on it) above the trocar."""

    tip_to_tep_mm: Range = (5.0, 15.0)
    tool_axis_max_angle_rad: float = Field(math.radians(20.0), ge=0, le=math.radians(60))
    lateral_offset_mm: Range = (0.0, 2.0)
    tool_roll_rad: Range = (-math.pi, math.pi)
    meridian_rad: Range = (0.0, 2.0 * math.pi)
    trocar_tilt_rad: Range = (0.0, math.radians(20.0))
    camera_jitter_mm: float = Field(0.5, ge=0, le=20)
    camera_jitter_rad: float = Field(math.radians(1.0), ge=0, le=0.5)
    tep_margin_px: float = Field(12.0, ge=0, le=500)
    max_attempts: int = Field(100, ge=1, le=10000)


class HardCaseSettings(RangedModel):
    """Frames whose TEP is NOT visible, on purpose (labelled ``tep_visible: false``, never dropped)."""

    out_of_frame: Prob = 0.05  # the TEP projects outside the image (the trocar leaves the frame)
    occluded_by_instrument: Prob = 0.05  # the instrument's shaft hides the TEP from the camera
    out_of_frame_lateral_offset_mm: Range = (2.0, 12.0)  # how far beside the TEP the tool points
    out_of_frame_tool_angle_scale: float = Field(2.0, ge=1, le=20)  # widens the tool-axis cone
    out_of_frame_max_px: float = Field(160.0, ge=0, le=10000)  # TEP at most this far outside the image
    occluder_behind_tip_mm: Range = (3.0, 10.0)  # where along the shaft (behind the tip) it covers the TEP
    max_attempts: int = Field(200, ge=1, le=100000)

    @model_validator(mode="after")
    def _fractions_ok(self):
        if self.out_of_frame + self.occluded_by_instrument > 1.0:
            raise ValueError("out_of_frame + occluded_by_instrument must be <= 1")
        return self


class SceneSettings(StrictModel):
    eye_off_fraction: Prob = 0.2
    instrument_fraction: Prob = 0.9


class MaterialSettings(RangedModel):
    metallic: Range = (0.5, 1.0)
    roughness: Range = (0.05, 0.55)
    base_gray: Range = (0.45, 0.9)
    hub_tint_fraction: Prob = 0.3  # hubs with a coloured (gauge-coded) tint
    lumen_gray: Range = (0.0, 0.04)
    instrument_roughness: Range = (0.1, 0.4)


class EyeSettings(RangedModel):
    sclera_gray: Range = (0.6, 0.9)
    sclera_redness: Range = (0.0, 0.15)
    vein_strength: Range = (0.2, 1.0)
    vein_scale: Range = (0.3, 1.2)  # noise frequency per mm
    iris_hue: Range = (0.0, 1.0)


class LightSettings(RangedModel):
    count: tuple[int, int] = (1, 3)
    strength: Range = (1.5, 6.0)  # sun irradiance (Blender units)
    cone_rad: float = Field(math.radians(60.0), ge=0, le=math.pi / 2)  # around the camera's view direction
    temperature_K: Range = (3500.0, 7500.0)
    ambient: Range = (0.05, 0.4)
    angle_rad: Range = (0.02, 0.3)  # sun disc size (shadow softness)

    @model_validator(mode="after")
    def _count_ok(self):
        if not 1 <= self.count[0] <= self.count[1] <= 8:
            raise ValueError("count: expected 1 <= min <= max <= 8")
        return self


class BackgroundSettings(StrictModel):
    folder: str | None = None  # None: the embedded default (skimage photographs + procedural)
    procedural_fraction: Prob = 0.3


class PostSettings(RangedModel):
    noise_fraction: Prob = 0.5
    noise_std: Range = (0.002, 0.02)  # of the full scale
    blur_fraction: Prob = 0.3
    blur_sigma_px: Range = (0.3, 1.2)
    jpeg_fraction: Prob = 0.3
    jpeg_quality: tuple[int, int] = (50, 95)


class UserModel(StrictModel):
    """A user-supplied model (.blend / .obj / .glb) with its declared key point and axis."""

    path: str
    point_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)  # TEP (trocar) or tip (instrument), model units
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)  # trocar: out of the eye; instrument: forward
    scale_to_mm: float = Field(1.0, gt=0)
    keep_materials: bool = False  # False: use the randomized generator materials


class ModelSettings(StrictModel):
    trocar: UserModel | None = None
    instrument: UserModel | None = None


class WorkerSettings(StrictModel):
    count: int = Field(1, ge=0, le=64)  # 0: render in the calling process (no isolation; debugging)
    restart_every: int = Field(50, ge=1, le=100000)
    max_retries: int = Field(2, ge=0, le=10)


class GenConfig(StrictModel):
    """The whole generator config. ``count``/``workers`` are run settings (not dataset identity)."""

    seed: int = Field(0, ge=0, lt=2**63)
    count: int = Field(24, ge=1, le=10_000_000)
    width: int = Field(640, ge=16, le=8192)
    height: int = Field(360, ge=16, le=8192)
    camera_file: str = "configs/camera.yaml"
    hand_eye_file: str = "configs/hand_eye.yaml"
    trocar_file: str = "configs/trocar_23g.yaml"
    render: RenderSettings = RenderSettings()
    distortion: DistortionSettings = DistortionSettings()
    outputs: OutputSettings = OutputSettings()
    pose: PoseSettings = PoseSettings()
    hard_cases: HardCaseSettings = HardCaseSettings()
    scene: SceneSettings = SceneSettings()
    material: MaterialSettings = MaterialSettings()
    eye: EyeSettings = EyeSettings()
    lights: LightSettings = LightSettings()
    background: BackgroundSettings = BackgroundSettings()
    post: PostSettings = PostSettings()
    models: ModelSettings = ModelSettings()
    workers: WorkerSettings = WorkerSettings()


RUN_KEYS = ("count", "workers")  # do not change the frames; left out of the dataset identity
# Fields added after datasets were written: at this value they render what the older generator
# rendered, so they stay out of the identity (an older dataset still resumes).
ADDED_AT_OLD_BEHAVIOUR = {("render", "depth_of_field"): False}


def default_gen_config_path() -> Path:
    return default_config_path("gen/default.yaml")


def load_gen_config(path: str | Path | None = None, overrides: dict | None = None) -> GenConfig:
    """Load a generator config (the bundled default when ``path`` is None)."""
    return load_config(path or default_gen_config_path(), GenConfig, overrides)


def resolve_path(p: str) -> Path:
    """A config path: absolute, relative to the working directory, to the checkout, or a bundled
    default named ``configs/...`` (found in the installed package without a checkout)."""
    path = Path(p).expanduser()
    if path.is_absolute() or path.exists():
        return path
    alt = repo_root() / path
    if alt.exists():
        return alt
    if path.parts[:1] == ("configs",):
        bundled = config_dir().joinpath(*path.parts[1:])
        if bundled.exists():
            return bundled
    return path


def identity_config(cfg: GenConfig) -> dict:
    """The part of the config that determines the frames (run settings removed)."""
    d = cfg.model_dump(mode="json")
    for k in RUN_KEYS:
        d.pop(k, None)
    for (section, key), old in ADDED_AT_OLD_BEHAVIOUR.items():
        if d.get(section, {}).get(key) == old:
            d[section].pop(key)
    return d


__all__ = ["GenConfig", "ConfigError", "load_gen_config", "identity_config", "resolve_path", "UserModel"]
