"""``DockConfig``: the docking runtime's settings (``configs/dock/default.yaml``).

Units: mm, s, rad in the file (``_deg`` appears only in CLI flags and reports). Every section
is a :class:`colibri_core.config.StrictModel`, so a typo in a key is a one-line error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from colibri_core.config import StrictModel, default_config_path, load_config
from colibri_dock.perception.trocar_fit import TrocarFitConfig

try:  # the safety layer's own schema (issue 6); typed here so a docking config validates it
    from colibri_dock.safety import SafetyConfig
except ImportError:  # pragma: no cover - only while the safety layer is not yet in the checkout
    class SafetyConfig(StrictModel):  # type: ignore[no-redef]
        model_config = {"extra": "allow"}

from colibri_dock.robot.client import LinkConfig  # noqa: E402 - the host link (watchdog, heartbeat)

DEG = np.pi / 180.0


class FilesConfig(StrictModel):
    """Calibration and geometry files; ``null`` = the bundled defaults in ``configs/``."""

    camera: str | None = None
    hand_eye: str | None = None
    robot: str | None = None
    trocar: str | None = None


class ControlConfig(StrictModel):
    rate_hz: float = Field(30.0, gt=1, le=1000)     # control cycle = camera frame rate
    velocity_ttl_s: float = Field(0.07, gt=0, le=0.1)  # > the cycle; step cap / TTL caps speed
    tracking_gain: float = Field(8.0, gt=0)           # 1/s, joint-space P gain near targets
    brake_fraction: float = Field(0.8, gt=0, le=1)    # of max deceleration used for braking


class NoisyPerceptionConfig(StrictModel):
    """Oracle + error model. Defaults follow a good detector (set them from
    ``colibri-train eval`` results: ``tep_sigma_px`` = robust std of the TEP error, etc.)."""

    tep_sigma_px: float = Field(1.0, ge=0)
    outlier_prob: float = Field(0.02, ge=0, le=1)
    outlier_sigma_px: float = Field(60.0, ge=0)
    axis_sigma_rad: float = Field(2.0 * DEG, ge=0)
    axis_outlier_prob: float = Field(0.02, ge=0, le=1)
    axis_outlier_rad: float = Field(25.0 * DEG, ge=0)
    axis_bias_sigma_rad: float = Field(0.0, ge=0)    # a per-trial axis error (the learned axis errs per view)
    fit_axis_prob: float = Field(0.0, ge=0, le=1)     # a found frame's axis is the trocar-model fit's with this
    #                                                   probability (axis_source "fit", planner.axis_fit_min); 0: never
    fit_axis_sigma_rad: float = Field(1.0 * DEG, ge=0)  # ... its error per frame (instead of the axis_* above)
    fit_axis_bias_sigma_rad: float = Field(0.0, ge=0)   # ... and per trial
    rate_hz: float | None = Field(None, gt=0)         # estimates at this rate (the frames between are not
    #                                                   processed); None: every camera frame
    instrument_hides_px: float = Field(0.0, ge=0)     # the TEP is missed while the instrument tip's pixel is
    #                                                   this close to it (renders: 8 px); 0: never hidden
    hub_sigma_px: float = Field(1.0, ge=0)           # noise on the hub ellipse's major axis
    hub_rel_sigma: float = Field(0.02, ge=0)          # ... relative, per frame (measured on renders: ~2 %)
    hub_bias_rel_sigma: float = Field(0.01, ge=0)     # ... a per-trial relative bias (left after hub_scale)
    hub_bias_rel_mean: float = Field(0.0, gt=-0.5, lt=0.5)  # ... its mean over trials (a hub_scale that is off)
    latency_s: float = Field(0.05, ge=0, le=1)
    latency_jitter_s: float = Field(0.01, ge=0, le=1)
    dropout_prob: float = Field(0.03, ge=0, le=1)     # single-frame misses
    occlusion_rate_hz: float = Field(0.05, ge=0)      # starts of longer occlusions
    occlusion_duration_s: tuple[float, float] = (0.2, 1.0)
    # the instrument tip (perception/tip.py on renders, benchmarks/results/dock_tip.md: found in ~90 % of
    # start frames and ~20 % near the hub, modelled as a flat 60 %; ~1.2 px median error at 1280x720;
    # a few 6-14 px wrong fits). Like the TEP, only on frames where the trocar is found.
    tip_detect_prob: float = Field(0.6, ge=0, le=1)   # the instrument tip is seen in this share of frames
    tip_sigma_px: float = Field(1.0, ge=0)            # its pixel noise per frame and axis
    tip_bias_sigma_px: float = Field(1.0, ge=0)       # ... a per-trial bias per axis (not averaged away)
    tip_outlier_prob: float = Field(0.05, ge=0, le=1)
    tip_outlier_sigma_px: float = Field(10.0, ge=0)


class LearnedPerceptionConfig(StrictModel):
    models_dir: str | None = None
    backend: Literal["auto", "onnx", "torch"] = "auto"
    filter_frames: int = Field(1, ge=1, le=31)      # 7: the paper's camera-frame filters (they lag a moving camera)
    axis_average: Literal["markley", "robust"] = "robust"
    min_confidence: float = Field(0.3, ge=0, le=1)
    measure_hub: bool = True                         # fit the hub in the image (monocular depth)
    hub_every: int = Field(2, ge=1)                  # fit the hub on every N-th frame (~20-35 ms per fit)
    hub_scale: float = Field(1.0, gt=0)              # x the measured major axis: the fit's bias (1280x720 renders,
    #                                                  the camera lens: -0.7 % median, benchmarks/dock_hub_blur.py;
    #                                                  0.985 before, from 640x360 sharp renders; the YAML: 0.989, the
    #                                                  render-in-the-loop trials); recalibrate on the rig. Both sizes
    #                                                  get it: the hub fit's and the trocar-model fit's
    hub_axis_search_deg: float = Field(0.0, ge=0, le=40)  # the hub fit scores the axes within this of the
    #                                                  network's, + one refine step (where the instrument tip is off
    #                                                  the hub); the hub size and the model fit's seed take the best
    #                                                  (0: off)
    tracking: bool = True                            # after a detection: detector on an ROI around the last TEP
    tracking_roi_px: int = Field(256, ge=32)         # ROI side (full-resolution pixels)
    tracking_full_every: int = Field(30, ge=1)       # a whole-frame pass at least every N frames
    flip_check: bool = False                         # pose net: second pass on the flipped crop (confidence)
    pose_precision: Literal["auto", "int8", "fp"] = "auto"   # auto: the export's int8 pose file where it has
    #                                                  one (colibri-train quantize), else pose.onnx
    coarse_to_fine: bool | None = None               # whole-frame pass; None: as exported
    whole_frame_fallback: bool | None = None         # coarse-to-fine found nothing: the network on the whole
    #                                                  full-resolution frame (seconds on a CPU); None: as exported
    coarse_min_peak: float | None = Field(None, gt=0, le=1)  # coarse pass's peak threshold (None: the
    #                                                  exported decoder's); lower, it only proposes the window and
    #                                                  the fine pass (its own threshold) decides
    coarse_peaks: int = Field(1, ge=1)               # the fine window at up to this many of the shrunk frame's
    #                                                  local maxima above coarse_min_peak, strongest first, until one
    #                                                  detects (1: the top one only, as exported)
    measure_tip: bool = True                         # find the instrument tip in the image (hand-eye check)
    tip_search_px: float = Field(60.0, gt=0)         # ... this far (1280x720 px) around the calibrated prediction
    #                                                  (must exceed planner.tip.max_correction_px)
    tip_every: int = Field(2, ge=1)                  # ... on every N-th frame (~30 ms per call at 1280x720)
    tip_frames: int = Field(40, ge=0)                # ... until it was found this often (the planner's
    #                                                  planner.tip.refine_frames); 0: on every N-th frame always
    fit: TrocarFitConfig = TrocarFitConfig()         # the trocar model fitted to the image (TEP, axis, size)


class PerceptionConfig(StrictModel):
    kind: Literal["oracle", "noisy", "learned"] = "noisy"
    noisy: NoisyPerceptionConfig = NoisyPerceptionConfig()
    learned: LearnedPerceptionConfig = LearnedPerceptionConfig()
    stale_after_s: float = Field(0.3, gt=0)           # an estimate older than this is not used


class DepthConfig(StrictModel):
    """How the TEP's 3D position is estimated from the camera.

    ``ray``: the paper's ray following; the point is triangulated from the bundle of camera
    rays through the TEP collected while the robot moves (known kinematics + hand-eye).
    ``hub``: monocular, from the apparent size of the hub (its projected ellipse).
    ``fused``: both, weighted by their uncertainty.
    """

    mode: Literal["ray", "hub", "fused"] = "fused"
    window_s: float = Field(1.0, gt=0)                # forget older rays for the lateral position (trocar motion)
    hub_rel_sigma: float = Field(0.02, gt=0)          # relative std of one hub depth (per frame)
    hub_bias_rel_sigma: float = Field(0.01, ge=0)     # ... of its bias per view (not averaged away); 0: none
    min_baseline_rad: float = Field(2.0 * DEG, ge=0)  # ray bundle conditioning for `ray`
    ray_sigma_px: float = Field(1.5, gt=0)            # lateral std of one ray
    max_along_std_mm: float = Field(0.1, gt=0)        # ray mode: depth std needed before the approach
    max_along_std_fused_mm: float = Field(0.0, ge=0)  # fused / hub: the same (probes if above); 0: never
    depth_window_s: float = Field(20.0, ge=0)         # keep older rays this long for the depth only (0: off)
    point_motion_mm: float = Field(0.0, ge=0)         # the TEP moves this much (eye motion): floor of the rays'
    #                                                   lateral std where they are fused with hub depths (0: off)


class StageTimeouts(StrictModel):
    acquire_s: float = Field(5.0, gt=0)
    align_axis_s: float = Field(8.0, gt=0)
    align_xy_s: float = Field(8.0, gt=0)
    approach_s: float = Field(30.0, gt=0)
    insert_s: float = Field(10.0, gt=0)
    retreat_s: float = Field(5.0, gt=0)


class TipCorrectionConfig(StrictModel):
    """The hand-eye correction from the instrument tip seen in the image.

    The camera rides on the tool, so the tip's pixel is constant; where it is seen differs
    from where the calibrated ``T_tool_cam`` puts it by the calibration's (or a bent tip's)
    error. The planner rotates the calibrated camera frame so that the tip projects where it is
    seen: then "tip on the camera->TEP ray" holds in the image itself."""

    enabled: bool = True
    min_frames: int = Field(5, ge=1)                  # tip sightings before the first correction
    refine_frames: int = Field(40, ge=1)              # re-estimated at 2x, 4x, ... min_frames up to this
    wait_s: float = Field(0.5, ge=0)                  # acquire waits this long for min_frames, then uses
    #                                                   the calibration alone
    max_spread_px: float = Field(3.0, gt=0)           # robust spread of the sightings above this: not used
    max_correction_px: float = Field(40.0, gt=0)      # seen this far from the calibrated tip: abort
    required: bool = False                            # no usable sightings within wait_s: abort (else go on
    #                                                   with the calibration alone)


class GateConfig(StrictModel):
    """The pre-insertion gate (``colibri_dock.planning.gate``): before the tip goes the last
    ``near_mm`` to the TEP, the estimate must agree with itself across the views; if it does
    not, the tool retreats along its axis and the trocar is acquired afresh."""

    enabled: bool = True
    max_ray_spread_mm: float = Field(0.25, gt=0)      # RMS distance of the kept TEP rays from the estimate
    max_axis_spread_rad: float = Field(6.0 * DEG, gt=0)  # latest axes vs the one in use (median), and the
    #                                                   axes seen from the views farthest apart
    depth_sigma: float = Field(4.0, gt=0)             # hub depth vs ray depth: allowed difference in joint stds ...
    depth_tol_mm: float = Field(0.3, ge=0)            # ... plus this
    max_ray_std_mm: float = Field(1.0, gt=0)          # ray depth std needed to confirm the hub depth (align_xy probes)
    hub_error_rel: float = Field(0.1, ge=0)           # until the rays confirm the hub depth, the tip keeps this
    #                                                   share of the distance more from the TEP (the fit's worst ~8 %)
    require_hub: bool = True                          # no hub size measured around the TEP: fail
    min_hub: int = Field(5, ge=1)                     # hub depths needed in the window ...
    hub_within_frames: int = Field(30, ge=1)          # ... within this many good frames, else fail at once
    max_tip_offset_mm: float = Field(0.2, gt=0)       # seen tip vs detected TEP pixel (as mm at the tip)
    max_net_axis_spread_rad: float = Field(0.0, ge=0)  # the axis checks' limit for the network's axes where the fit
    #                                                   check requires the fit's (min_fit_axes > 0), when larger
    fit_turn_views: int = Field(10, ge=1, le=10)      # the turn-with-the-view check of the fit's axes compares groups
    #                                                   of this many views or more (10: as the network's; fewer catch
    #                                                   a fit wrong from the first views before it has 20)
    min_fit_axes: int = Field(0, ge=0)                # > 0, where the perception fits the trocar model: the axis
    #                                                   in use must be the mean of this many of the fit's axes
    #                                                   (planner.axis_fit_min > 0), not the network's alone; 0: off
    max_few_fit_dev_rad: float = Field(0.0, ge=0)    # > 0: with fewer fitted axes in use than the axis check's
    #                                                   median needs (InsertionGate.MIN_AXES), each within this of
    #                                                   their mean; 0: off
    tip_frames: int = Field(3, ge=1)                  # latest TEP detections (median) compared with the tip
    lead_mm: float = Field(1.0, ge=0)                 # checked this far before the near zone (while moving)
    retreat_mm: float = Field(3.0, gt=0)              # back along the tool axis after a failed gate
    max_retries: int = Field(2, ge=0)                 # failed gates re-acquired before the clean abort
    rays_after_hub_contradiction: bool = True         # a hub size the rays contradicted: the retries take the
    #                                                   rays' depth alone (ray mode; the hub's presence still checked)
    target_switch: bool = True                        # the TEP estimate restarted while aligning / approaching (the
    #                                                   rays jumped to another target): fail at once (retreat), and
    #                                                   abort after the retreat where the re-acquired TEP is ...
    max_target_shift_mm: float = Field(2.0, gt=0)     # ... farther than this from the one before the switch


class PlannerConfig(StrictModel):
    """The staged planner (paper, Trajectory Planning) with ViSP's adaptive gain."""

    acquire_frames: int = Field(3, ge=1)
    min_confidence: float = Field(0.3, ge=0, le=1)
    axis_window: int = Field(30, ge=1)                # frames averaged (base frame) for the trocar axis
    axis_fit_min: int = Field(0, ge=0)                # > 0: with this many axes of the trocar-model fit in the
    #                                                   window (axis_source "fit"), its mean is theirs alone (the
    #                                                   network's errs per view); 0: every axis alike
    axis_tol_rad: float = Field(3.0 * DEG, gt=0)      # align-axis convergence (approach refines)
    xy_tol_mm: float = Field(0.3, gt=0)               # align-XY convergence (tip to ray; approach refines)
    approach_tol_mm: float = Field(0.05, gt=0)        # remaining distance that ends the approach
    approach_lateral_tol_mm: float = Field(0.05, gt=0)
    approach_axis_tol_rad: float = Field(1.5 * DEG, gt=0)
    settle_cycles: int = Field(2, ge=1)               # cycles a convergence test must hold
    gain_zero: float = Field(10.0, gt=0)               # lambda(0)        [1/s]
    gain_inf: float = Field(6.0, gt=0)                # lambda(infinity) [1/s]
    gain_slope: float = Field(60.0, gt=0)             # lambda'(0)       [1/(s mm)]
    v_max_mm_s: float = Field(4.85, gt=0)             # tip speed cap (<= limit_fraction x safety max_tip_speed)
    w_max_rad_s: float = Field(0.35, gt=0)            # tilt speed cap
    use_depth_speed: bool = True                      # fast while far, slow near (depth known)
    v_blind_mm_s: float = Field(1.0, gt=0)            # approach speed when no depth is trusted
    near_mm: float = Field(0.3, gt=0)                 # 'near' (beyond the depth margin): v_near cap
    v_near_mm_s: float = Field(2.0, gt=0)
    insertion_depth_mm: float = Field(2.0, gt=0)      # past the TEP along the tool axis
    v_insert_mm_s: float = Field(2.0, gt=0)
    resume_frames: int = Field(4, ge=1)               # good frames to resume after a loss
    abort_lost_s: float = Field(3.0, gt=0)            # lost this long -> abort
    lost_retreat_s: float = Field(0.0, ge=0)          # > 0: lost this long in align-xy / the approach (not blind) ->
    #                                                   the gate flow's retreat and a fresh acquisition (a retry)
    timeouts: StageTimeouts = StageTimeouts()
    tip: TipCorrectionConfig = TipCorrectionConfig()
    gate: GateConfig = GateConfig()
    combine_alignment: bool = False                   # align axis and XY in one stage
    probe_mm: float = Field(4.0, ge=0)                # sideways probe for parallax (ray mode)
    hub_standoff_mm: float = Field(1.5, ge=0)         # while the gate waits for a focused hub size, align-xy keeps
    #                                                   the tip this far beside the camera->TEP ray, across the
    #                                                   shaft's image, so the instrument does not hide the hub; 0: off
    turn_standoff: bool = False                       # true: align-xy keeps the tip hub_standoff_mm beside the ray
    #                                                   (the same way) while the axis error is above axis_tol_rad: on
    #                                                   the ray the tip hides the TEP, and the blind finish needs the
    #                                                   axis aligned (a window switching to the fit's axes turns it)
    hub_focus_blur_px: float = Field(3.5, ge=0)       # ... and the tip closes in (the rays' own margin kept) until
    #                                                   the camera is where the lens (the camera file's optics) images
    #                                                   the TEP with a blur disc this small; 0 / no optics: off
    fit_focus_s: float = Field(0.0, ge=0)             # > 0: while the gate's fit check lacks the trocar-model
    #                                                   fit's axes, align-xy holds the same way (beside the ray, closing
    #                                                   in to the focused distance) until they come, or this long
    #                                                   there; 0: off
    gain_rot: float = Field(8.0, gt=0)                # 1/s on the axis angle
    gain_lateral: float = Field(6.0, gt=0)            # 1/s on the tip-to-ray offset while approaching
    depth_margin_sigma: float = Field(2.0, ge=0)      # approach stops this many depth stds short
    depth_margin_sources: bool = False                # ... or as far as the rays or the hub put the TEP nearer
    #                                                   than the fused estimate, when that is more
    overlap_approach: bool = True                     # move along the ray already while aligning
    overlap_standoff_mm: float = Field(1.0, ge=0)     # ... but not closer than this (+ depth margin)
    overlap_axis_rad: float = Field(0.0, ge=0)        # > 0: along-ray speed x (1 - axis err / this); 0: off
    overlap_lateral_mm: float = Field(0.0, ge=0)      # > 0: ... x (1 - tip-to-ray offset / this); 0: off
    pass_through: bool = True                         # aligned near the TEP: cross it at v_near into the
    #                                                   insertion (no stop); false: stop at the TEP, then move
    pass_through_overshoot_sigma: float = Field(2.0, ge=0)  # stay on the ray this many depth stds past the TEP
    pass_through_overshoot_max_mm: float = Field(0.3, ge=0)   # ... at most this far
    blind_finish_mm: float = Field(12.0, ge=0)        # within this of the TEP, on the ray, a lost TEP is the
    #                                                   instrument tip hiding it: align-xy / the approach go on,
    #                                                   blind, on the base-frame estimate; 0: pause instead
    limit_fraction: float = Field(0.97, gt=0, le=1)   # share of the safety layer's speed / step caps used
    accel_fraction: float = Field(0.9, gt=0, le=1)    # share of its acceleration caps used
    decel_mm_s2: float = Field(0.0, ge=0)             # > 0: brake like a trapezoid (sqrt(2 a x)) before the gain tail

    @model_validator(mode="after")
    def _fit_check_has_a_fitted_window(self) -> PlannerConfig:
        if self.gate.min_fit_axes > 0 and self.axis_fit_min == 0:
            raise ValueError("gate.min_fit_axes > 0 needs planner.axis_fit_min > 0 (the axis window must average "
                             "the trocar-model fit's axes apart, or the gate's fit check never passes)")
        return self


class SuccessConfig(StrictModel):
    axis_tol_rad: float = Field(5.0 * DEG, gt=0)      # tool axis vs trocar axis at entry
    lumen_margin_mm: float = Field(0.0, ge=0)         # subtracted from the lumen radius


class RangeConfig(StrictModel):
    lo: float
    hi: float

    @model_validator(mode="after")
    def _ordered(self) -> RangeConfig:
        if self.hi < self.lo:
            raise ValueError("hi must be >= lo")
        return self


class ContactConfig(StrictModel):
    """The simulated instrument touching the eye or the trocar (``colibri_dock.sim.contact``)."""

    max_lumen_push_mm: float = Field(0.5, ge=0)       # in the lumen: reach past its wall allowed (the eye gives)
    tolerance_mm: float = Field(0.0, ge=0)            # outside it: overlaps up to this are not contacts
    shaft_mm: float = Field(30.0, gt=0)               # length of shaft behind the tip that is checked


class RenderLoopConfig(StrictModel):
    """``--perception render``: time and optics as the rig has them (``colibri_dock.sim.render_loop``)."""

    latency_s: float | None = Field(0.1, ge=0)        # estimate reaches the planner this late (the tracking
    #                                                   rate alone, ~10 Hz); None: as long as the perception took
    #                                                   on the frame here (live, inflated by other load)
    latency_scale: float = Field(1.0, gt=0)           # x the measured time (< 1: a faster rig computer)
    exposure_s: float = Field(0.01, ge=0)             # motion blur over this exposure at the joint speeds; 0: off
    depth_of_field: bool = True                       # the camera file's f_number / focus_distance_mm / pixel_pitch_um
    instrument: bool = True                           # the instrument in the frames (it occludes the trocar)
    look: str | None = None                           # a generator config (configs/gen/*.yaml): each trial draws
    #                                                   its materials, lights, background (that config's folder)
    #                                                   and post effects from it; null: one neutral look on black


class SimConfig(StrictModel):
    """Randomized closed-loop trials."""

    start_distance_mm: tuple[float, float] = (5.0, 15.0)
    start_axis_error_rad: float = Field(20.0 * DEG, ge=0)
    start_lateral_max_mm: float = Field(4.0, ge=0)    # tip offset off the trocar axis
    trocar_tilt_rad: float = Field(15.0 * DEG, ge=0)  # trocar axis vs robot -Z
    trocar_axis_tilt_rad: float = Field(10.0 * DEG, ge=0)  # trocar vs scleral normal
    tep_base_xy_mm: float = Field(3.0, ge=0)          # TEP placement in the robot's workspace
    tep_base_z_mm: tuple[float, float] = (8.0, 14.0)
    hand_eye_translation_sigma_mm: float = Field(0.03, ge=0)
    hand_eye_rotation_sigma_rad: float = Field(0.05 * DEG, ge=0)
    trocar_motion_amplitude_mm: float = Field(0.1, ge=0)
    trocar_motion_period_s: tuple[float, float] = (4.0, 10.0)
    time_limit_s: float = Field(60.0, gt=0)
    image_margin_px: float = Field(40.0, ge=0)        # TEP inside the image at the start ...
    start_view_clearance: float = Field(0.5, ge=0)    # ... and the instrument this many hub radii off the line of
    #                                                   sight to it (sim.world.view_clearance; 0: may touch the TEP)
    min_start_clearance_mm: float = Field(1.0, ge=0)  # tip outside globe + trocar at the start
    contact: ContactConfig = ContactConfig()
    render: RenderLoopConfig = RenderLoopConfig()


class DockConfig(StrictModel):
    files: FilesConfig = FilesConfig()
    control: ControlConfig = ControlConfig()
    perception: PerceptionConfig = PerceptionConfig()
    depth: DepthConfig = DepthConfig()
    planner: PlannerConfig = PlannerConfig()
    success: SuccessConfig = SuccessConfig()
    sim: SimConfig = SimConfig()
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    robot_link: LinkConfig = Field(default_factory=LinkConfig)

    @model_validator(mode="after")
    def _tip_settings_agree(self) -> DockConfig:
        tip, learned = self.planner.tip, self.perception.learned
        if learned.measure_tip and learned.tip_search_px <= tip.max_correction_px:
            raise ValueError(f"perception.learned.tip_search_px ({learned.tip_search_px:g}) must exceed "
                             f"planner.tip.max_correction_px ({tip.max_correction_px:g}), or a far tip is never "
                             f"found and never flagged")
        if learned.tip_frames and learned.tip_frames < tip.refine_frames:
            raise ValueError(f"perception.learned.tip_frames ({learned.tip_frames}) must be 0 or >= "
                             f"planner.tip.refine_frames ({tip.refine_frames})")
        return self


def default_dock_config_path() -> Path:
    return default_config_path("dock/default.yaml")


def load_dock_config(path: str | Path | None = None, overrides: dict | None = None) -> DockConfig:
    """Load a docking config (default: ``configs/dock/default.yaml``); one-line ``ConfigError``."""
    return load_config(path or default_dock_config_path(), DockConfig, overrides)
