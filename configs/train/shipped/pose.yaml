# colibri-train pose: the recipe of the SHIPPED axis regressor (models/, scripts/train_shipped.sh):
# full-resolution 128x128 crops of 1280x720 renders (1:1 pixels), allocentric target with mirrored crops,
# one CPU thread. Differences to configs/train/pose.yaml are marked 'shipped'.
# CLI flags override these keys (any key with --set KEY=VALUE); unknown keys are errors.

model:
  hidden: 256             # FC head: Linear(512, hidden) - ReLU - Dropout - Linear(hidden, 6)
  dropout: 0.0
  backbone_weights: null  # local torchvision ResNet34 state dict (--backbone-weights FILE)

data:
  train: []               # dataset folders (--data DIR, repeatable); frames need tep_px and an axis label
  val: []                 # explicit validation folders (--val DIR); empty: split val_fraction off data.train
  val_fraction: 0.1       # share of frame ids (hashed with split_seed) held out for validation
  split_seed: 0
  split_block: 1          # >1 keeps runs of this many consecutive frame ids on one side (videos)
  cache_images: true      # keep decoded frames in memory (per data-loader worker)

crop:
  size_px: 128            # shipped: 128 source pixels at 1280 wide = 1:1 (crop side around the TEP)
  input_size: 128         # network input side (the crop is resampled to it)
  reference_width: 1280   # image width size_px refers to (crops scale with the image width); null: absolute

target:
  rotation: allocentric   # shipped (the paper: plain). plain: regress R_cam_trocar (the paper's); allocentric: relative to the
  #                         ray through the crop centre (GDR-Net / CosyPose), rotated back at inference

loss: mse                 # mse: the paper's MSE on R_Z; cosine: 1 - cos (= 1.5 x mse); angle: arc length

augment:                  # training only
  enabled: true           # false: crops at the ground-truth TEP, nothing else
  shift_frac: 0.1         # crop centre jitter: up to this fraction of the crop side (uniform in a disc)
  log_scale: 0.15         # crop side scaled by exp(U(-s, s))
  p_hflip: 0.5            # shipped. Mirrored crops with the label mirrored (x -> -x) in the target frame;
  #                         exact for allocentric targets, approximate for plain ones off-centre
  photometric: true       # the crop's photometric augmentation (the TEP detector's operations):
  brightness: 0.2
  contrast: 0.25
  saturation: 0.3
  hue_deg: 8.0
  gamma: 0.2
  p_blur: 0.3
  blur_sigma_max: 1.2
  p_noise: 0.3
  noise_std_max: 0.03

train:
  steps: null             # total optimizer steps (wins over epochs)
  epochs: null            # default 1 epoch when both are null
  batch: 32               # shipped
  lr: 0.001               # shipped
  lr_schedule: cosine     # constant | cosine
  warmup_steps: 0
  grad_clip: null
  val_every: 350          # shipped
  ckpt_every: 100
  log_every: 10
  workers: 0
  seed: 0
  amp: false
