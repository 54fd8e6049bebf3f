# ColibriDoc docking runtime (colibri-dock run | sim). Units: mm, s, rad (degrees only in
# CLI flags / reports). Every key is optional; omitted keys take the defaults shown here.
# Schema: colibri_dock/config.py (DockConfig); unknown keys are errors.

files:                    # null = the bundled defaults in configs/
  camera: null            # OpenCV FileStorage intrinsics (configs/camera.yaml)
  hand_eye: null          # T_tool_cam (configs/hand_eye.yaml); `run --hand-eye` overrides
  robot: null             # configs/robot.yaml
  trocar: null            # configs/trocar_23g.yaml

control:
  rate_hz: 30.0           # control cycle = camera frame rate
  velocity_ttl_s: 0.07    # TTL of every velocity command (> one cycle; the safety step cap / TTL caps speed)
  tracking_gain: 8.0
  brake_fraction: 0.8

perception:
  kind: noisy             # oracle | noisy | learned (run: learned on a real camera, with --models or the shipped models)
  stale_after_s: 0.3      # an estimate older than this does not count as "seeing the trocar" (> latency +
  #                         frame period + a cycle of a 10 Hz perception; < safety.max_perception_age_s)
  noisy:                  # oracle + error model; set from `colibri-train eval` numbers
    tep_sigma_px: 1.0     # per-axis TEP noise
    outlier_prob: 0.02    # fraction of TEP outliers ...
    outlier_sigma_px: 60.0  # ... and their spread
    axis_sigma_rad: 0.0349  # 2 deg per tangent component
    axis_outlier_prob: 0.02
    axis_outlier_rad: 0.436   # 25 deg
    hub_sigma_px: 1.0     # noise of the hub ellipse's major axis (monocular depth) ...
    hub_rel_sigma: 0.02   # ... relative per frame (the fit on renders: ~2 %) ...
    hub_bias_rel_sigma: 0.01   # ... and a per-trial relative bias (what hub_scale leaves: ~1 % on renders)
    latency_s: 0.05       # capture -> estimate available
    latency_jitter_s: 0.01
    dropout_prob: 0.03    # single-frame misses
    occlusion_rate_hz: 0.05   # starts of longer occlusions (instrument, blood, ...)
    occlusion_duration_s: [0.2, 1.0]
    tip_detect_prob: 0.6  # the tip is seen in this share of the frames with a TEP (renders: ~90 % at the start, ~20 % near the hub) ...
    tip_sigma_px: 1.0     # ... with this noise per frame and axis (renders: ~1.2 px median error at 1280x720) ...
    tip_bias_sigma_px: 1.0  # ... and a per-trial bias per axis (what the detector's error leaves after averaging)
    tip_outlier_prob: 0.05  # wrong fits ...
    tip_outlier_sigma_px: 10.0  # ... of 6-14 px on renders
  learned:
    models_dir: null      # output of `colibri-train export` (--models overrides); null: the shipped models/
    backend: auto         # auto | onnx | torch
    filter_frames: 1      # 7: the paper's 7-frame TEP filter and axis average, in the camera frame: on a
    #                       moving camera they lag (40 px on renders while aligning); the planner fuses
    #                       the per-frame estimates in the base frame at their capture poses instead
    axis_average: robust  # markley (the paper) | robust (outlier-rejecting axis mean)
    min_confidence: 0.3
    measure_hub: true     # fit the hub in the image (monocular depth; 1.3-1.6 % median error on renders)
    hub_every: 2          # ... on every N-th frame with a TEP (a fit costs ~20-35 ms at 1280x720; 1: every frame)
    hub_scale: 0.989      # x both measured hub sizes (hub fit, model fit): their mean bias in the render-in-the-loop
    #                       trials (+1.1 %, benchmarks/dock_refit_noisy.py; static sharp renders: -0.7 %); recalibrate on the rig
    hub_axis_search_deg: 24  # the hub fit scores the axes within this of the network's, + an 8 deg refine (not where
    #                       the tip is over the hub); the size and the model fit's seed take the best: the network 10-29 deg off beside
    #                       the trocar had the hub 1.5-15 mm deep or "defocused"; training-look renders 28/40 (was
    #                       27/40) with the gate's max_few_fit_dev_rad, whose case it made (BENCHMARKS.md (q)-(r));
    #                       it costs rate: 13.5-14.7 vs 17.9-22.4 Hz at 1280x720 (0: off)
    tracking: true        # after a detection: the detector runs on an ROI around the last filtered TEP ...
    tracking_roi_px: 128  # ... of this side (full-resolution pixels; the shipped detector's fine crop. 96 px is 1.1-1.4x
    #                       the rate (BENCHMARKS.md "The rate") but lost 7 of 40 training-look render trials that 128
    #                       docks, and docked 1 it does not: BENCHMARKS.md (l)-(m)) ...
    tracking_full_every: 30   # ... with a whole-frame pass at least every N frames (and whenever the ROI loses it)
    flip_check: false     # pose net: also the flipped crop (confidence from the disagreement; 2x the cost)
    pose_precision: auto  # auto: models/pose_int8.onnx where the export has it (colibri-train quantize; ~2x faster), fp: pose.onnx
    coarse_to_fine: null  # whole-frame detector pass: true | false | null (as exported)
    whole_frame_fallback: false  # coarse pass and its window found nothing: the whole 1280x720 frame at full
    #                       resolution (null: as exported). Off on a CPU: it blocks the loop 3.6-8 s per frame
    #                       (the link's hung-host guard stops the heartbeat after 5 s); on with a GPU
    coarse_min_peak: 0.1  # the coarse pass's peak threshold (null: the exported decoder's 0.45): it only proposes
    #                       the fine window, whose own 0.45 decides. Without the fallback, test720 (cold start, per
    #                       frame): failure 22.1 -> 16.6 % at 0.3, no-TEP detections 0/19 (2026-12-17 (f)); 0.1 with
    #                       3 peaks (2026-12-18): a defocused start (7-13 px blur) peaks at 0.12-0.27 in the shrunk
    #                       frame while its fine window finds it at 0.51-0.54 (render trials' acquire timeouts)
    coarse_peaks: 3       # > 1: the fine window at up to this many coarse maxima above coarse_min_peak, strongest
    #                       first, until one detects; 1: the top one only. Loop-pose frames of the training look:
    #                       found 56 -> 63 of 80 (seed 2030), 47 -> 48 (2031), none at a wrong place (BENCHMARKS.md)
    measure_tip: true     # find the instrument tip in the image (corrects the hand-eye; needs --hand-eye) ...
    tip_search_px: 60.0   # ... this far (1280x720 px) around where the calibration puts it (> planner.tip.max_correction_px)
    tip_every: 2          # ... on every N-th frame (~30 ms per call at 1280x720) ...
    tip_frames: 40        # ... until found this often (= planner.tip.refine_frames); 0: always
    fit:                  # the trocar model fitted to the frame (perception/trocar_fit.py): the networks seed, the fit decides
      enabled: true
      net_every: 5        # while the fit holds, the axis network runs on every N-th frame only (the fit tracks itself)
      min_collar_support: 0.7   # accept: the collar's edge found along 70 % of its visible length (the tilt's cue) ...
      max_axis_std_deg: 0.4     # ... and the fit's axis standard deviation below this; else the networks' TEP and axis,
      weak_axis: false          # true: a fit refused on those tilt tests alone gives the axis (per frame 4.7 vs 8.3 deg on
      #                           test720; the 40 render trials: 37/40 with 1 hub contact, trial 24's ray depth: not adopted)

depth:
  mode: fused             # ray (the paper: triangulated from the rays of the moving camera) | hub | fused
  window_s: 1.0           # forget older rays for the lateral position (follows a moving trocar)
  hub_rel_sigma: 0.02     # assumed relative std of one hub depth, per frame (the fit on renders: ~1-2 %) ...
  hub_bias_rel_sigma: 0.006  # ... and of its bias per view, which averaging does not remove (render trials after hub_scale: 0.6 %)
  ray_sigma_px: 1.5       # assumed lateral std of one TEP ray
  min_baseline_rad: 0.0349
  max_along_std_mm: 0.1   # ray mode: depth std needed before the approach (else a sideways probe)
  max_along_std_fused_mm: 0.0  # fused / hub: the same (0: never probe; 0.2 fixes the worst hub biases but costs ~1 s)
  depth_window_s: 20.0    # older rays kept this long, for the depth (along the newest ray) only; 0: off
  point_motion_mm: 0.0    # > 0: the TEP moves this much with the eye, the rays' lateral std floor where fused
  #                         with hub depths (triangulation assumes a still point: 0.1 mm of eye motion on a
  #                         4 deg baseline put the ray depth 1.5 mm off). It trades that error for trusting a
  #                         biased hub more; 200 noisy trials: 0 -> 3 lumen pushes, 0.05 -> 2 hub / collar
  #                         contacts (0.07-0.09 mm), 0.1 -> 2 (0.12-0.14 mm), and it defeats the fused-mode
  #                         parallax probe (max_along_std_fused_mm). Off until a depth cue free of both

planner:
  acquire_frames: 3       # good frames before moving
  min_confidence: 0.3
  axis_window: 30         # axis estimates averaged in the base frame
  axis_fit_min: 2         # with >= 2 axes of the accepted trocar-model fit in the window, the mean is theirs alone
  #                         (the network errs per view): 40 render trials seed 2026 38/40 -> 40/40, axis at the entry
  #                         max 7.0 -> 4.0 deg; noisy trials unchanged (2026-12-17 (h); 0: every axis alike)
  axis_tol_rad: 0.0524    # 3 deg: align-axis done (the approach keeps refining)
  xy_tol_mm: 0.3          # align-XY done: tip within this of the camera->TEP ray
  approach_tol_mm: 0.05   # approach done: remaining distance to the TEP ...
  approach_lateral_tol_mm: 0.05   # ... tip off the ray ...
  approach_axis_tol_rad: 0.0262   # ... and axis error (1.5 deg)
  settle_cycles: 2        # a convergence test must hold this many cycles
  gain_zero: 10.0         # ViSP adaptive gain lambda(0) [1/s]
  gain_inf: 6.0           # lambda(inf) [1/s]
  gain_slope: 60.0        # lambda'(0) [1/(s mm)]
  v_max_mm_s: 4.85        # tip speed cap (<= limit_fraction x safety.max_tip_speed_mm_s)
  w_max_rad_s: 0.35       # tilt speed cap
  use_depth_speed: true   # true: full speed while far (depth known), false: v_blind_mm_s (the paper's steady approach)
  v_blind_mm_s: 1.0
  near_mm: 0.3            # within near_mm (+ depth margin) of the TEP: at most v_near_mm_s
  v_near_mm_s: 2.0
  depth_margin_sigma: 2.0
  depth_margin_sources: true  # ... or as far short as the rays (once certain) or the hub put the TEP nearer than the
  #                         fused estimate: a hub biased by a wrong axis pulled it 0.9 mm deep at a 0.25 mm std and the
  #                         tip crossed the entry plane before the gate (render 2031/4); noisy 200 per outcome identical
  #                         (+0.6 % time to dock), render +1 / -1 of 17 changed trials; BENCHMARKS (p)
  insertion_depth_mm: 2.0 # pure tool-Z move past the TEP
  v_insert_mm_s: 2.0
  resume_frames: 4        # good frames to resume after the trocar was lost
  abort_lost_s: 3.0       # lost longer -> abort (commanded stop)
  lost_retreat_s: 1.5     # lost this long in align-xy / the approach (not blind): retreat and acquire afresh (a gate
  #                         retry) instead of holding (the tip short of the ray hid the TEP until the abort in 4 of 40
  #                         render trials; noisy 200 per trial identical; 0.5 s changed 4 there); BENCHMARKS (p)
  combine_alignment: false  # true: align axis and XY in one stage
  probe_mm: 4.0           # ray mode: sideways probe for parallax
  hub_standoff_mm: 1.5    # while the gate waits for a focused hub: align-xy keeps the tip this far beside the ray
  turn_standoff: false    # the same standoff while the axis error is above axis_tol_rad in align-xy (the tip on the ray
  #                         hides the TEP before the tool has turned onto a late axis; BENCHMARKS (n))
  hub_focus_blur_px: 3.5  # ... and closes in (the rays' margin kept) to where the lens blurs the TEP this little
  fit_focus_s: 2.0        # the same hold while the gate's fit check lacks the fit's axes (the fit needs < ~7 px of
  #                         blur), up to this long at the focused distance; 0: off
  gain_rot: 8.0           # 1/s on the axis angle
  gain_lateral: 6.0       # 1/s on the tip-to-ray offset during the approach
  overlap_approach: true  # move along the camera->TEP ray already while aligning (axis, XY) ...
  overlap_standoff_mm: 1.0  # ... never closer than this + the depth margin ...
  overlap_axis_rad: 0.0     # > 0: ... at a speed x (1 - axis error / this); 0: full speed (the standoff guards)
  overlap_lateral_mm: 0.0   # > 0: ... x (1 - tip-to-ray offset / this); 0: off
  pass_through: true        # aligned near the TEP: cross it at v_near_mm_s straight into the insertion
  #                           (velocity on the tool-Z joint); false: stop at the TEP, then a pure-Z move
  pass_through_overshoot_sigma: 2.0  # stay on the camera->TEP ray this many depth stds past the estimated TEP ...
  pass_through_overshoot_max_mm: 0.3  # ... at most this far, before the tool-Z insertion takes over
  blind_finish_mm: 12.0     # within this of the TEP, the tip on the ray (xy_tol_mm) and the axis within
  #                           axis_tol_rad, a lost TEP is the instrument tip hiding it (render trials: 95 % of
  #                           the misses had the tip within 10 px of the TEP): align-xy / the approach go on
  #                           blind on the base-frame estimate, the gate checked first; 0: pause instead
  limit_fraction: 0.97      # share of the safety layer's joint-speed, step and tip-speed caps used
  accel_fraction: 0.9       # share of its acceleration caps used
  decel_mm_s2: 0.0        # > 0: trapezoid-like braking sqrt(2 a x) where faster than the gain's tail
  timeouts: {acquire_s: 5.0, align_axis_s: 8.0, align_xy_s: 8.0, approach_s: 30.0, insert_s: 10.0, retreat_s: 5.0}
  tip:                    # hand-eye correction from the instrument tip seen in the image (docs/docking.md)
    enabled: true
    min_frames: 5         # tip sightings (per-axis median) before the first correction ...
    refine_frames: 40     # ... re-estimated at 2x, 4x, ... min_frames up to this many, then frozen
    wait_s: 0.5           # acquire waits this long for min_frames sightings, then goes on with the calibration
    max_spread_px: 3.0    # robust spread of the sightings above this: not used
    max_correction_px: 40.0   # tip seen this far from where the calibration puts it: abort (recalibrate)
    required: false       # true: no usable sightings within wait_s aborts (false: go on with the calibration)
  gate:                   # pre-insertion gate: the estimate must agree with itself across the views (docs/docking.md)
    enabled: true
    max_ray_spread_mm: 0.25   # the kept TEP rays pass this close to the estimate (RMS) ...
    max_axis_spread_rad: 0.10472  # ... the latest axes agree with the one in use, and the axes seen from the views farthest apart (6 deg)
    depth_sigma: 4.0      # ... the hub-size depth agrees with the ray depth within this many joint stds ...
    depth_tol_mm: 0.3     # ... plus this
    max_ray_std_mm: 1.0   # the ray depth is this certain before it can confirm the hub depth (align_xy probes for it)
    hub_error_rel: 0.1    # until then the tip keeps this share of the distance more from the TEP (the hub fit's worst ~8 %)
    require_hub: true     # no hub measured around the TEP: the detection is not confirmed (set false without a hub fit)
    min_hub: 5            # hub sizes needed ...
    hub_within_frames: 30 # ... within this many good frames, else refused at once
    max_tip_offset_mm: 0.2  # the seen instrument tip within this of the detected TEP (as mm at the tip) ...
    tip_frames: 3         # ... median of the latest TEP detections
    min_fit_axes: 2       # where the perception fits the trocar model: the axis in use is the mean of >= 2 of the
    #                       fit's axes (axis_fit_min), not the network's alone (8-10 deg off on randomized looks the
    #                       fit could not read: 2 bad insertions in 20 trials; the neutral look's 80 logs: unchanged)
    fit_turn_views: 4     # the fit's axes turning with the view are compared in groups of >= 4 views (the network's
    #                       need 10): a fit wrong from the first views, right from the later ones, inserted 17.8 deg
    #                       off (render 2029/6, shifted look: lumen push 0.50 mm; now docked, 4.1 deg); 172 logged
    #                       render trials re-planned: both bad insertions caught, 2 of ~100 docked changed (one run
    #                       closed loop: 2030/12 retreats, then loses the trocar); BENCHMARKS (p)
    max_few_fit_dev_rad: 0.10472  # fewer fitted axes than the axis check's median needs (10): each within 6 deg of
    #                       their mean (render 2031/10 with the hub's axis search: 4 fits 13-15 deg off from ~21 deg
    #                       views outvoted the right one, inserted 14 deg off; now retreats, docks at 2.0 deg; costs
    #                       2031/14 and /16, a single fit 19-27 deg off the right majority; noisy 200 unchanged)
    lead_mm: 1.0          # checked this far before the near zone, while moving; the tip waits there until it passes
    retreat_mm: 3.0       # a failed check: back along the tool axis (shortened inside the joint range) ...
    max_retries: 2        # ... and acquire afresh, this many times; then abort (commanded stop)
    rays_after_hub_contradiction: true  # a hub size the rays contradicted: the retries take the rays' depth alone
    #                       (the hub model is wrong for this trocar / look: noisy 20 trials with the hub 3 % small,
    #                       seed 2024: 2 lumen pushes when a weaker re-acquired ray depth let the hub pass; see BENCHMARKS (l))
    target_switch: true   # an established TEP estimate restarted on detections beyond max_target_shift_mm from it while
    #                       aligning / approaching (the perception jumped to another target): fail at once (retreat);
    #                       re-acquired that far from it (across the ray): seen in two places, abort after the retreat
    #                       (noisy, a look-alike with its hub appearing 3 mm beside, phantom:3@3.0: 18 -> 1 eye contacts in 20;
    #                       a render trial's jump to a background blob touched the hub; BENCHMARKS (n))
    max_target_shift_mm: 2.0

success:                  # simulation: tip crosses the entry plane within the lumen radius ...
  axis_tol_rad: 0.0873    # ... with the tool axis within 5 deg of the trocar axis
  lumen_margin_mm: 0.0

sim:                      # randomized trials
  start_distance_mm: [5.0, 15.0]      # tip to TEP at the start
  start_axis_error_rad: 0.349         # up to 20 deg between the tool axis and the docked one
  start_lateral_max_mm: 4.0           # tip offset from the trocar axis at the start
  trocar_tilt_rad: 0.262              # trocar axis vs the robot's -Z (15 deg)
  trocar_axis_tilt_rad: 0.1745        # trocar axis vs the scleral normal (10 deg)
  tep_base_xy_mm: 3.0
  tep_base_z_mm: [8.0, 14.0]
  hand_eye_translation_sigma_mm: 0.03 # true vs calibrated T_tool_cam, per axis
  hand_eye_rotation_sigma_rad: 0.000873  # 0.05 deg per axis
  trocar_motion_amplitude_mm: 0.1     # eye motion (sinusoidal, random direction)
  trocar_motion_period_s: [4.0, 10.0]
  time_limit_s: 60.0
  image_margin_px: 40.0
  start_view_clearance: 0.5  # the instrument at the start this many hub radii off the line of sight to the TEP
  min_start_clearance_mm: 1.0
  contact:                # the instrument (tip + 23G shaft) vs the globe and the trocar (colibri_dock/sim/contact.py)
    max_lumen_push_mm: 0.5  # inside the lumen, reaching this far past its wall is allowed (the eye gives); beyond: a violation
    tolerance_mm: 0.0     # outside the lumen any overlap beyond this is a violation (eye_contact / trocar_contact)
    shaft_mm: 30.0        # shaft length checked behind the tip
  render:                 # --perception render: time and optics as the rig has them (colibri_dock/sim/render_loop.py)
    latency_s: 0.1        # capture -> estimate, and one frame per this long: the learned perception's tracking
    #                       time alone at 1280x720 on 2 cores (~10 Hz, BENCHMARKS.md); null: the time it takes
    #                       here, live (inflated by whatever else runs on this machine)
    latency_scale: 1.0    # with latency_s null: x the live time (< 1: a faster rig computer)
    exposure_s: 0.01      # motion blur over this exposure at the joint speeds; 0: off
    depth_of_field: true  # the camera file's f_number / focus_distance_mm / pixel_pitch_um (the hub fit knows them)
    instrument: true      # the instrument in the frames (it occludes the trocar)
    look: null            # a generator config (configs/gen/default.yaml, benchmarks/configs/gen_shifted_look.yaml):
    #                       each trial draws materials, lights, a background and post effects from it; null: one neutral look

safety: {}                # colibri_dock.safety.SafetyConfig (issue 6); empty = its defaults

robot_link:               # the host's serial link to the robot (colibri_dock.robot.client.LinkConfig)
  watchdog_ms: 50         # device watchdog, set on every connect: no frame for this long -> controlled stop
  heartbeat_ms: 10        # PING whenever no frame went out for this long (<= watchdog / 3) ...
  heartbeat: process      # ... from the link process that owns the port (no GIL shared with perception) | thread
  host_silence_ms: 5000   # the link process stops pinging when the host sent nothing this long (hung host); 0: never
  timeout_ms: 20          # reply timeout per attempt (< watchdog: a retry feeds it) ...
  retries: 6              # ... retried with the same SEQ (a request gives up after ~140 ms)
  link_loss_after: 7      # consecutive failed attempts that declare the link lost
  realtime_heartbeat: true  # ask for SCHED_FIFO for the heartbeat (needs CAP_SYS_NICE; else normal priority)
