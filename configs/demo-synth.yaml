# The demo model: trained from scratch on the synthetic benchmark (asa-synth) on a 2-core CPU.
# Exact commands, timing and measured metrics: docs/models/demo-synth.md.
model:
  backbone: vit_micro        # 128-d, depth 4, 4 heads, patch 16: 0.65M parameters
  img_size: 128
  num_parts: 2
  strategy: soft
  bottleneck_dim: 512
  dropout: 0.5
data:
  root: null                 # pass --data
  satellite_repeats: 3
  pad: 8
  color_jitter: 0.2
  workers: 2
optim:
  batch_size: 32
  epochs: 60
  lr_heads: 0.03
  lr_backbone: 0.03          # from scratch: no ImageNet weights for this shape
  momentum: 0.9
  nesterov: true
  weight_decay: 0.0005
  milestones: [40, 55]
  gamma: 0.1
loss:
  triplet_margin: 0.3
  triplet_weight: 1.0
run:
  seed: 0
  checkpoint_every: 20
  eval_every: 0
