# colibri-gen default config (schema: colibri_gen.config.GenConfig; unknown keys are errors).
# Lengths in mm, angles in rad, pixels in px. CLI flags (--count, --seed, --width, ...) override.
seed: 0                      # master seed: frame i depends only on (seed, i)
count: 24                    # frames (a run setting: not part of the dataset identity)
width: 640                   # output size; the camera below is rescaled to it
height: 360
camera_file: configs/camera.yaml      # OpenCV FileStorage intrinsics + distortion (rig camera)
hand_eye_file: configs/hand_eye.yaml  # T_tool_cam: the camera rigidly mounted on the tool
trocar_file: configs/trocar_23g.yaml  # trocar and eye dimensions

render:
  engine: cycles             # cycles | eevee | workbench
  samples: 4                 # Cycles/EEVEE samples per pixel
  denoise: false             # OpenImageDenoise (slower; smooths sensor-like noise away)
  threads: 0                 # Cycles CPU threads per worker (0 = CPU cores / worker count)
  max_bounces: 4
  tmp_dir: null              # scratch for the worker's pass EXR (default /dev/shm)

distortion:
  apply: true                # warp renders with the camera's distortion; labels use the distorted projection

outputs:
  heatmap: true              # heatmaps/NNNNNN.exr, float32 Gaussian at the sub-pixel TEP
  depth: true                # depth/NNNNNN.exr, mm along the optical axis (0 = no surface)
  mask: true                 # masks/NNNNNN.png, 255 on trocar pixels
  heatmap_sigma_px: 1.0      # paper: sigma 1 px ...
  heatmap_radius_px: 15.0    # ... truncated 15 px from the centre
  depth_tolerance_mm: 0.3    # TEP visible if the rendered depth at its pixel >= z_TEP - tolerance

pose:                        # the docking-start configuration (tool and camera above the trocar)
  tip_to_tep_mm: [5.0, 15.0]         # tool tip distance from the TEP
  tool_axis_max_angle_rad: 0.349     # tool axis off the anti-parallel of the trocar axis (20 deg)
  lateral_offset_mm: [0.0, 2.0]      # the tool points this far beside the TEP
  tool_roll_rad: [-3.141593, 3.141593]
  meridian_rad: [0.0, 6.283185]      # trocar position around the limbus
  trocar_tilt_rad: [0.0, 0.349]      # trocar axis tilt about the scleral normal
  camera_jitter_mm: 0.5              # camera offset from the nominal T_tool_cam (ball radius)
  camera_jitter_rad: 0.01745         # and rotation (1 deg)
  tep_margin_px: 12.0                # ordinary frames are resampled until the TEP is this far inside
  max_attempts: 100

hard_cases:                  # frames whose TEP is not visible on purpose: labelled tep_visible false
  out_of_frame: 0.05                 # fraction whose TEP projects outside the image
  occluded_by_instrument: 0.05       # fraction whose TEP is hidden behind the instrument's shaft
  out_of_frame_lateral_offset_mm: [2.0, 12.0]  # out of frame: the tool points this far beside the TEP
  out_of_frame_tool_angle_scale: 2.0 # ... with the tool-axis cone widened this much
  out_of_frame_max_px: 160.0         # ... and the TEP at most this far outside the image
  occluder_behind_tip_mm: [3.0, 10.0] # occluded: the shaft crosses the TEP's line of sight this far behind the tip
  max_attempts: 200                  # draws per hard case before it falls back to an ordinary frame

scene:
  eye_off_fraction: 0.2      # paper: the eye is not rendered in 20 % of the frames
  instrument_fraction: 0.9   # frames that show the instrument at the tool pose

material:                    # trocar (and instrument) materials
  metallic: [0.5, 1.0]
  roughness: [0.05, 0.55]
  base_gray: [0.45, 0.9]
  hub_tint_fraction: 0.3     # coloured hubs
  lumen_gray: [0.0, 0.04]    # the dark entry opening
  instrument_roughness: [0.1, 0.4]

eye:
  sclera_gray: [0.6, 0.9]
  sclera_redness: [0.0, 0.15]
  vein_strength: [0.2, 1.0]
  vein_scale: [0.3, 1.2]     # vessel noise frequency per mm
  iris_hue: [0.0, 1.0]

lights:
  count: [1, 3]              # sun lights
  strength: [1.5, 6.0]       # irradiance
  cone_rad: 1.047            # light directions within 60 deg of the camera's view direction
  temperature_K: [3500.0, 7500.0]
  ambient: [0.05, 0.4]       # world (environment) strength
  angle_rad: [0.02, 0.3]     # sun disc size: shadow softness

background:
  folder: null               # a folder of photographs (e.g. COCO val2017); null = embedded default
  procedural_fraction: 0.3   # share of procedural textures among the backgrounds

post:                        # optional, seeded sensor effects on the final image
  noise_fraction: 0.5
  noise_std: [0.002, 0.02]
  blur_fraction: 0.3
  blur_sigma_px: [0.3, 1.2]
  jpeg_fraction: 0.3
  jpeg_quality: [50, 95]

models:                      # user models instead of the procedural ones, e.g.
  trocar: null               # {path: my_trocar.glb, point_mm: [0, 0, 1.35], axis: [0, 0, 1], scale_to_mm: 1000}
  instrument: null           # {path: needle.obj, point_mm: [0, 0, 0], axis: [0, 0, 1]}

workers:
  count: 1                   # Blender worker processes
  restart_every: 50          # frames per worker process before it is replaced (flat memory)
  max_retries: 2             # a frame whose worker crashed is retried this often, then listed as failed
