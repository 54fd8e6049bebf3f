# The training look (configs/gen/default.yaml) rendered through the rig camera's optics (render.depth_of_field:
# configs/camera.yaml's f/4 lens focused at 40 mm, as the docking simulation renders) with some frames without a
# visible TEP (15 % out of frame, 10 % hidden by the instrument): the shipped TEP detector's fine-tune set.
# The original training set (seed 101) is sharp; the loop's frames at 43-52 mm are 4-15 px out of focus.
# colibri-gen render --config configs/gen/dof_finetune.yaml --out data/dof720 --count 420 --seed 131 --width 1280 --height 720 --samples 2 --workers 2
seed: 0
count: 24
width: 640
height: 360
camera_file: configs/camera.yaml
hand_eye_file: configs/hand_eye.yaml
trocar_file: configs/trocar_23g.yaml
render:
  engine: cycles
  samples: 4
  denoise: false
  threads: 0
  max_bounces: 4
  depth_of_field: true
  tmp_dir: null
distortion:
  apply: true
outputs:
  heatmap: true
  depth: true
  mask: true
  heatmap_sigma_px: 1.0
  heatmap_radius_px: 15.0
  depth_tolerance_mm: 0.3
pose:
  tip_to_tep_mm:
  - 5.0
  - 15.0
  tool_axis_max_angle_rad: 0.349
  lateral_offset_mm:
  - 0.0
  - 2.0
  tool_roll_rad:
  - -3.141593
  - 3.141593
  meridian_rad:
  - 0.0
  - 6.283185
  trocar_tilt_rad:
  - 0.0
  - 0.349
  camera_jitter_mm: 0.5
  camera_jitter_rad: 0.01745
  tep_margin_px: 12.0
  max_attempts: 100
hard_cases:
  out_of_frame: 0.15
  occluded_by_instrument: 0.1
  out_of_frame_lateral_offset_mm:
  - 2.0
  - 12.0
  out_of_frame_tool_angle_scale: 2.0
  out_of_frame_max_px: 160.0
  occluder_behind_tip_mm:
  - 3.0
  - 10.0
  max_attempts: 200
scene:
  eye_off_fraction: 0.2
  instrument_fraction: 0.9
material:
  metallic:
  - 0.5
  - 1.0
  roughness:
  - 0.05
  - 0.55
  base_gray:
  - 0.45
  - 0.9
  hub_tint_fraction: 0.3
  lumen_gray:
  - 0.0
  - 0.04
  instrument_roughness:
  - 0.1
  - 0.4
eye:
  sclera_gray:
  - 0.6
  - 0.9
  sclera_redness:
  - 0.0
  - 0.15
  vein_strength:
  - 0.2
  - 1.0
  vein_scale:
  - 0.3
  - 1.2
  iris_hue:
  - 0.0
  - 1.0
lights:
  count:
  - 1
  - 3
  strength:
  - 1.5
  - 6.0
  cone_rad: 1.047
  temperature_K:
  - 3500.0
  - 7500.0
  ambient:
  - 0.05
  - 0.4
  angle_rad:
  - 0.02
  - 0.3
background:
  folder: null
  procedural_fraction: 0.3
post:
  noise_fraction: 0.5
  noise_std:
  - 0.002
  - 0.02
  blur_fraction: 0.3
  blur_sigma_px:
  - 0.3
  - 1.2
  jpeg_fraction: 0.3
  jpeg_quality:
  - 50
  - 95
models:
  trocar: null
  instrument: null
workers:
  count: 1
  restart_every: 50
  max_retries: 2
