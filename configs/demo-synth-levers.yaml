# Issue 13's levers, all on, for the ablation experiments (docs/training.md, "Levers"). Not the recipe of
# the committed demo model (that is configs/demo-synth.yaml + configs/demo-synth-finetune.yaml); each lever
# is an opt-in key whose default is the paper's behaviour, so an ablation row turns one of them back off
# with --set, e.g. --set model.stem=patchify or --set loss.infonce_weight=0.
model:
  backbone: vit_micro
  img_size: 128
  stem: conv                 # early convolutions: 3 stride-2 3x3 conv+BN+ReLU (32-64-128), then a 1x1 to 128-d
  patch_size: 8              # total stride 8: 16x16 = 256 tokens at 128 px (4x the patch-16 grid)
  num_parts: 2
  strategy: soft
  bottleneck_dim: 512
  dropout: 0.2
data:
  root: null                 # pass --data (an asa-synth set: it has the geotags.csv the sampler needs)
  satellite_repeats: 3
  pad: 8
  color_jitter: 0.2
  geo_hard_negatives: true   # batches of neighbouring places (from ROOT/geotags.csv, or data.train_geotags)
  augment:
    drone_rotation: 180      # drone views rotated uniformly in +-180 deg (satellite tiles: +-90, always)
    crop_scale: 0.6          # random resized crop keeping 60-100 % of the area ...
    crop_p: 0.5              # ... for half of the samples
    perspective: 0.2         # corners moved inwards by up to 20 % of the half side
    perspective_p: 0.3
    blur_sigma: 1.5          # Gaussian blur, radius 0.1-1.5 px at img_size
    blur_p: 0.2
    haze: 0.3                # blend towards a light grey airlight by up to 30 %
    haze_p: 0.2
  workers: 2
optim:
  optimizer: adamw
  batch_size: 32
  epochs: 150
  lr_heads: 0.003
  lr_backbone: 0.003
  weight_decay: 0.05
  warmup_epochs: 5
  milestones: [120, 140]
  gamma: 0.1
  ema_decay: 0.999           # EMA of the weights per step (~1,000-step horizon); checkpoints hold the EMA
  bn_recalibration_batches: 50  # the EMA's BatchNorm statistics, re-estimated before each save (model/batchnorm.py)
loss:
  triplet_margin: 0.3
  triplet_weight: 1.0
  infonce_weight: 1.0        # symmetric cross-view InfoNCE, in-batch negatives, same-place pairs positives
  infonce_temperature: 0.1
run:
  seed: 0
  checkpoint_every: 25
  eval_every: 0              # pass --set run.eval_every=25 with data.test_root to watch a test split
