# The "shifted look" evaluation set (issue 13, BENCHMARKS.md): a look the training set never
# had and nobody tuned to — other intrinsics, backgrounds from a folder of photographs
# (benchmarks/make_backgrounds.py) instead of the embedded default, other lights, materials,
# sensor noise, blur and JPEG, denoised 8-spp renders (another noise character).
# Only what differs from configs/gen/default.yaml is listed.
camera_file: benchmarks/configs/camera_shifted.yaml
width: 1280
height: 720
render:
  samples: 8
  denoise: true
material:
  metallic: [0.3, 1.0]
  roughness: [0.02, 0.7]
  base_gray: [0.35, 0.95]
  hub_tint_fraction: 0.5
eye:
  sclera_gray: [0.5, 0.95]
  sclera_redness: [0.0, 0.3]
lights:
  count: [1, 4]
  strength: [1.0, 8.0]
  temperature_K: [2800.0, 9000.0]
  ambient: [0.02, 0.6]
  angle_rad: [0.01, 0.5]
background:
  folder: data/backgrounds_shifted   # made by: python benchmarks/make_backgrounds.py data/backgrounds_shifted
  procedural_fraction: 0.1
post:
  noise_fraction: 0.8
  noise_std: [0.005, 0.03]
  blur_fraction: 0.5
  blur_sigma_px: [0.3, 1.5]
  jpeg_fraction: 0.8
  jpeg_quality: [35, 90]
