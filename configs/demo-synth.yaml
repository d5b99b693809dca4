# The demo model: trained from scratch on the synthetic benchmark (asa-synth) on a 2-core CPU.
# Exact commands, timing and measured metrics: docs/models/demo-synth.md.
# Differences from the paper's recipe, because this backbone has no ImageNet weights and trains from scratch:
# AdamW with a 5-epoch warm-up instead of SGD, one learning rate for all groups, dropout 0.2 instead of 0.5.
model:
  backbone: vit_micro        # 128-d, depth 4, 4 heads, patch 16: 0.70M parameters with the conv stem
  img_size: 128
  stem: conv                 # early convolutions: stride-2 3x3 conv+BN+ReLU 16-32-64-128, then a 1x1 to 128-d
  num_parts: 2
  strategy: soft
  bottleneck_dim: 512
  dropout: 0.2
data:
  root: null                 # pass --data
  satellite_repeats: 3
  pad: 8
  color_jitter: 0.2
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
loss:
  triplet_margin: 0.3
  triplet_weight: 1.0
run:
  seed: 0
  checkpoint_every: 25
  eval_every: 0              # the documented run passes --set run.eval_every=25 with a test root
