# The demo model, stage 3 (docs/models/demo-synth.md): the stage-2 demo backbone
# (configs/demo-synth-finetune.yaml, 128 px, 64 tokens) at 400 tokens (320 px inputs from 160 px files) on
# 3,200 fresh places x 8 drone views of another world seed, with new 3,200-class heads, CE + triplet +
# symmetric InfoNCE and viewpoint / atmosphere augmentations. No EMA of the weights: the live weights after
# the decay score higher here (docs/models/demo-synth.md), and an EMA would need optim.bn_recalibration_batches.
# Pass the stage-2 checkpoint with --pretrained: its backbone.* tensors initialise the backbone (the position
# table is resampled from 8x8 to 20x20).
model:
  backbone: vit_micro
  img_size: 320
  stem: conv                 # as stages 1 and 2
  num_parts: 2
  strategy: soft
  bottleneck_dim: 512
  dropout: 0.2
data:
  root: null                 # pass --data (asa-synth --seed 5 --train-locations 3200 --views 8 --size 160)
  satellite_repeats: 3
  pad: 8
  color_jitter: 0.2
  augment:
    crop_scale: 0.6
    crop_p: 0.5
    perspective: 0.2
    perspective_p: 0.3
    blur_sigma: 1.5
    blur_p: 0.2
    haze: 0.3
    haze_p: 0.2
  workers: 2
optim:
  optimizer: adamw
  batch_size: 32
  epochs: 12                 # ~1.8 s a step on 2 cores: the three stages fit 3 h (docs/models/demo-synth.md)
  lr_heads: 0.003            # new heads
  lr_backbone: 0.001
  weight_decay: 0.05
  warmup_epochs: 1
  milestones: [9, 11]
  gamma: 0.1
loss:
  triplet_margin: 0.3
  triplet_weight: 1.0
  infonce_weight: 1.0
  infonce_temperature: 0.1
run:
  seed: 0
  checkpoint_every: 1        # about 8 min an epoch on 2 cores: a stopped run loses at most one (--resume)
  eval_every: 0              # the documented run passes --set run.eval_every=4 with a test root
