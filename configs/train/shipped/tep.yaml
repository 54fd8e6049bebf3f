# colibri-train tep: the recipe of the SHIPPED TEP detector (models/, scripts/train_shipped.sh):
# full-resolution 128x128 crops of 1280x720 renders (the fine pass of coarse-to-fine) mixed with crops
# of the frame shrunk 4x (the coarse pass), one CPU thread. Differences to configs/train/tep.yaml are
# marked 'shipped'.
# CLI flags override these keys (--data, --val, --input-size, --loss, --sigma, --encoder,
# --encoder-weights, --steps, --epochs, --batch, --lr, ...; any key with --set KEY=VALUE).
# Units: pixels for image sizes / sigma / radii, degrees only in keys ending in _deg.

model:
  encoder: resnet34                 # smp Unet encoder (paper: ResNet34)
  decoder_channels: [256, 128, 64, 32, 16]
  encoder_weights: null             # local state dict file (e.g. torchvision ImageNet resnet34); no hub access

data:
  train: []                         # dataset folders (CONVENTIONS.md layout), mixed
  val: []                           # empty: split val_fraction of the training folders by frame id
  val_fraction: 0.1
  split_seed: 0
  split_block: 1                    # >1 keeps runs of consecutive frame ids (video sequences) on one side
  input_size: [128, 128]            # shipped: full-resolution crops (the fine pass sees 1:1 pixels)
  val_max_frames: 24                # shipped: 24 whole 1280x720 frames per validation (~1 min on one core)
  cache_images: true                # shipped: 1200 frames x 2.7 MB decoded

target:
  sigma: 2.0                        # shipped: 2 px (paper: 1; trains faster, DARK decodes sub-pixel)
  radius: 15.0                      # truncation radius [px] (paper: 15)
  source: regenerate                # regenerate from tep_px (any sigma) | stored (heatmaps/*.exr, warped)

loss: bce                           # bce (paper) | focal (CenterNet penalty-reduced focal loss)

decoder:                            # used for validation and as the runtime default
  decoder: subpixel                 # subpixel | paper (median of pred >= rel_threshold * max)
  method: dark                      # subpixel method: dark | centroid
  min_peak: 0.25                    # peak below this: "not found" (no trocar)
  rel_threshold: 0.8                # paper decoder
  dark_blur_sigma: 1.0
  centroid_radius: 3

augment:
  enabled: true
  scale_min: 0.8
  scale_max: 1.25
  p_coarse: 0.35                    # samples shrunk by coarse_scale: trains the coarse-to-fine coarse pass
  coarse_scale: 0.25
  rotate_deg: 10.0
  p_hflip: 0.5
  p_exclude: 0.1                    # crops that exclude the TEP (empty target)
  keep_margin_px: 8.0
  exclude_margin_px: 16.0
  brightness: 0.2
  contrast: 0.25
  saturation: 0.3
  hue_deg: 8.0
  gamma: 0.2
  p_blur: 0.3
  blur_sigma_max: 1.5
  p_noise: 0.3
  noise_std_max: 0.03

train:
  steps: null                       # total optimizer steps (wins over epochs)
  epochs: null                      # default 1 epoch when both are null
  batch: 12                         # shipped
  lr: 0.001
  lr_schedule: cosine               # constant | cosine
  warmup_steps: 0
  grad_clip: null
  val_every: 400                    # shipped
  ckpt_every: 100
  log_every: 10
  workers: 0
  seed: 0
  amp: false
