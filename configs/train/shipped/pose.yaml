# colibri-train pose: the recipe of the SHIPPED axis regressor (models/, scripts/train_shipped.sh):
# full-resolution 128x128 crops of 1280x720 renders (1:1 pixels), allocentric target with mirrored crops,
# one CPU thread. Differences to configs/train/pose.yaml are marked 'shipped'.
# Every key here can be overridden by a CLI flag; unknown keys are errors.
data: []                  # dataset folders (--data DIR, repeatable); frames need tep_px and an axis label
val: []                   # explicit validation folders (--val DIR); empty: split val_fraction off data
val_fraction: 0.1         # share of frame ids (hashed with split_seed) held out for validation
split_seed: 0
split_block: 1            # >1 keeps runs of this many consecutive frame ids on one side (videos)
target: allocentric       # shipped (the paper: plain). plain: regress R_cam_trocar (the paper's); allocentric: relative to the
#                           ray through the crop centre (GDR-Net / CosyPose), rotated back at inference
loss: mse                 # mse: the paper's MSE on R_Z; cosine: 1 - cos (= 1.5 x mse); angle: arc length
crop:
  size_px: 128            # shipped: 128 source pixels at 1280 wide = 1:1 (crop side around the TEP)
  input_size: 128         # network input side (the crop is resampled to it)
  reference_width: 1280   # image width size_px refers to (crops scale with the image width); null: absolute
jitter:                   # training only: crop centre and size jitter around the ground-truth TEP
  shift_frac: 0.1         # up to this fraction of the crop side (uniform in a disc)
  log_scale: 0.15         # side scaled by exp(U(-s, s))
photometric:              # training only, applied to the crop (same operations as the TEP detector's)
  enabled: true
  brightness: 0.2
  contrast: 0.25
  saturation: 0.3
  hue_deg: 8.0
  gamma: 0.2
  p_blur: 0.3
  blur_sigma_max: 1.2
  p_noise: 0.3
  noise_std_max: 0.03
p_hflip: 0.5              # shipped. Mirrored crops with the label mirrored (x -> -x) in the target frame;
#                           exact for allocentric targets, approximate for plain ones off-centre
model:
  hidden: 256             # FC head: Linear(512, hidden) - ReLU - Dropout - Linear(hidden, 6)
  dropout: 0.0
  backbone_weights: null  # local torchvision ResNet34 state dict (--backbone-weights FILE)
cache_images: true        # keep decoded frames in memory (per data-loader worker)
