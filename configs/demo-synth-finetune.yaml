# The demo model, stage 2: fine-tune the stage-1 demo backbone (configs/demo-synth.yaml, 400 places) on a
# larger synthetic training world (1,600 places x 8 drone views), with new 1,600-class heads.
# Exact commands, timing and measured metrics: docs/models/demo-synth.md.
# Pass the stage-1 checkpoint with --pretrained: its backbone.* tensors initialise the backbone.
model:
  backbone: vit_micro
  img_size: 128
  stem: conv                 # as stage 1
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
  epochs: 20
  lr_heads: 0.003            # new heads
  lr_backbone: 0.001         # a third of stage 1: the backbone is already trained
  weight_decay: 0.05
  warmup_epochs: 1
  milestones: [14, 18]
  gamma: 0.1
loss:
  triplet_margin: 0.3
  triplet_weight: 1.0
run:
  seed: 0
  checkpoint_every: 5
  eval_every: 0              # the documented run passes --set run.eval_every=5 with a test root
