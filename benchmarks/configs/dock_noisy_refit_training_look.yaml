# configs/dock/default.yaml with perception.noisy re-fitted to the 20 render trials on the generator's
# randomized training look (sim.render.look: configs/gen/default.yaml, seed 2029, 1280x720, 2026-12-17 (i),
# 7b26ba0's runtime), by benchmarks/dock_refit_noisy.py (--yaml), deep-updated into default.yaml.
# Use: colibri-dock sim --trials 200 --seed 2024 -c benchmarks/configs/dock_noisy_refit_training_look.yaml
# Predicted vs measured: 33.5 % of 200 with gate.min_fit_axes 0 (measured 6/20 on seed 2029); with the
# adopted min_fit_axes 2 (in this file) 27 % of 200 and 9 violations instead of 20 (BENCHMARKS.md (i)).
# The look in the loop (per frame): TEP 0.53 px median, axis network 7.5 deg median (per-trial bias
# sigma 6.1 deg), the trocar-model fit on 10 % of the found frames at 2.7 deg, hub -2.3 % mean, 16 % dropouts.
files:
  camera: null
  hand_eye: null
  robot: null
  trocar: null
control:
  rate_hz: 30.0
  velocity_ttl_s: 0.07
  tracking_gain: 8.0
  brake_fraction: 0.8
perception:
  kind: noisy
  stale_after_s: 0.3
  noisy:
    tep_sigma_px: 0.4408
    outlier_prob: 0
    outlier_sigma_px: 60.0
    axis_sigma_rad: 0.05037
    axis_outlier_prob: 0
    axis_outlier_rad: 0.436
    hub_sigma_px: 0
    hub_rel_sigma: 0.01654
    hub_bias_rel_sigma: 0.02347
    latency_s: 0.1
    latency_jitter_s: 0
    dropout_prob: 0.1558
    occlusion_rate_hz: 0.05
    occlusion_duration_s:
    - 0.2
    - 1.0
    tip_detect_prob: 0.6
    tip_sigma_px: 1.0
    tip_bias_sigma_px: 1.0
    tip_outlier_prob: 0.05
    tip_outlier_sigma_px: 10.0
    axis_bias_sigma_rad: 0.1063
    fit_axis_prob: 0.09555
    fit_axis_sigma_rad: 0.03336
    fit_axis_bias_sigma_rad: 0.06483
    hub_bias_rel_mean: -0.02275
    rate_hz: 10
    instrument_hides_px: 8
  learned:
    models_dir: null
    backend: auto
    filter_frames: 1
    axis_average: robust
    min_confidence: 0.3
    measure_hub: true
    hub_every: 2
    hub_scale: 0.989
    tracking: true
    tracking_roi_px: 128
    tracking_full_every: 30
    flip_check: false
    coarse_to_fine: null
    whole_frame_fallback: false
    coarse_min_peak: 0.3
    coarse_peaks: 1
    measure_tip: true
    tip_search_px: 60.0
    tip_every: 2
    tip_frames: 40
    fit:
      enabled: true
      net_every: 5
      min_collar_support: 0.7
      max_axis_std_deg: 0.4
      weak_axis: false
depth:
  mode: fused
  window_s: 1.0
  hub_rel_sigma: 0.02
  hub_bias_rel_sigma: 0.006
  ray_sigma_px: 1.5
  min_baseline_rad: 0.0349
  max_along_std_mm: 0.1
  max_along_std_fused_mm: 0.0
  depth_window_s: 20.0
  point_motion_mm: 0.0
planner:
  acquire_frames: 3
  min_confidence: 0.3
  axis_window: 30
  axis_fit_min: 2
  axis_tol_rad: 0.0524
  xy_tol_mm: 0.3
  approach_tol_mm: 0.05
  approach_lateral_tol_mm: 0.05
  approach_axis_tol_rad: 0.0262
  settle_cycles: 2
  gain_zero: 10.0
  gain_inf: 6.0
  gain_slope: 60.0
  v_max_mm_s: 4.85
  w_max_rad_s: 0.35
  use_depth_speed: true
  v_blind_mm_s: 1.0
  near_mm: 0.3
  v_near_mm_s: 2.0
  depth_margin_sigma: 2.0
  insertion_depth_mm: 2.0
  v_insert_mm_s: 2.0
  resume_frames: 4
  abort_lost_s: 3.0
  combine_alignment: false
  probe_mm: 4.0
  hub_standoff_mm: 1.5
  hub_focus_blur_px: 3.5
  gain_rot: 8.0
  gain_lateral: 6.0
  overlap_approach: true
  overlap_standoff_mm: 1.0
  overlap_axis_rad: 0.0
  overlap_lateral_mm: 0.0
  pass_through: true
  pass_through_overshoot_sigma: 2.0
  pass_through_overshoot_max_mm: 0.3
  blind_finish_mm: 12.0
  limit_fraction: 0.97
  accel_fraction: 0.9
  decel_mm_s2: 0.0
  timeouts:
    acquire_s: 5.0
    align_axis_s: 8.0
    align_xy_s: 8.0
    approach_s: 30.0
    insert_s: 10.0
    retreat_s: 5.0
  tip:
    enabled: true
    min_frames: 5
    refine_frames: 40
    wait_s: 0.5
    max_spread_px: 3.0
    max_correction_px: 40.0
    required: false
  gate:
    enabled: true
    max_ray_spread_mm: 0.25
    max_axis_spread_rad: 0.10472
    depth_sigma: 4.0
    depth_tol_mm: 0.3
    max_ray_std_mm: 1.0
    hub_error_rel: 0.1
    require_hub: true
    min_hub: 5
    hub_within_frames: 30
    max_tip_offset_mm: 0.2
    tip_frames: 3
    min_fit_axes: 2
    lead_mm: 1.0
    retreat_mm: 3.0
    max_retries: 2
success:
  axis_tol_rad: 0.0873
  lumen_margin_mm: 0.0
sim:
  start_distance_mm:
  - 5.0
  - 15.0
  start_axis_error_rad: 0.349
  start_lateral_max_mm: 4.0
  trocar_tilt_rad: 0.262
  trocar_axis_tilt_rad: 0.1745
  tep_base_xy_mm: 3.0
  tep_base_z_mm:
  - 8.0
  - 14.0
  hand_eye_translation_sigma_mm: 0.03
  hand_eye_rotation_sigma_rad: 0.000873
  trocar_motion_amplitude_mm: 0.1
  trocar_motion_period_s:
  - 4.0
  - 10.0
  time_limit_s: 60.0
  image_margin_px: 40.0
  min_start_clearance_mm: 1.0
  contact:
    max_lumen_push_mm: 0.5
    tolerance_mm: 0.0
    shaft_mm: 30.0
  render:
    latency_s: 0.1
    latency_scale: 1.0
    exposure_s: 0.01
    depth_of_field: true
    instrument: true
    look: null
safety: {}
robot_link:
  watchdog_ms: 50
  heartbeat_ms: 10
  heartbeat: process
  host_silence_ms: 5000
  timeout_ms: 20
  retries: 6
  link_loss_after: 7
  realtime_heartbeat: true
