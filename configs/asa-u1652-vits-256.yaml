# The paper's recipe (ASA, ViT-S, 256 px, K = 2) on University-1652, with FSRA's conventions where the paper
# is silent. Train on a GPU:
#   asa-train --config configs/asa-u1652-vits-256.yaml --data DATA/University-1652 \
#             --pretrained weights/vit_small_p16_224-15ec54c9.pth --out runs/asa-vits-256
# Paper: drone->satellite R@1 85.12 / AP 87.21, satellite->drone R@1 89.30 / AP 84.17.
model:
  backbone: vit_small_fsra   # legacy timm ViT-S: 768-d, depth 8, 8 heads, MLP ratio 3, no qkv bias
  img_size: 256
  num_parts: 2
  strategy: soft             # ASA; kmeans-hard / uniform are the baselines of the paper's Table 2
  alpha: 1.0
  beta: 0.0
  kmeans_iters: 50
  bottleneck_dim: 512
  dropout: 0.5
  drop_path: 0.1
data:
  root: null                 # or pass --data
  test_root: null            # set (with run.eval_every) to evaluate during training
  satellite_repeats: 3       # 3x satellite sampling
  pad: 0
  color_jitter: 0.0
  workers: 4
optim:
  batch_size: 8
  epochs: 120
  lr_heads: 0.01             # ClassBlocks (and ASA, which has no weights)
  lr_backbone: 0.003
  momentum: 0.9
  nesterov: true
  weight_decay: 0.0005
  milestones: [70, 110]
  gamma: 0.1
loss:
  triplet_margin: 0.3
  triplet_weight: 1.0
run:
  seed: 0
  amp: true                  # float16 autocast on CUDA; ignored on CPU
  device: auto
  checkpoint_every: 10
  eval_every: 0
  pretrained: null           # ImageNet ViT-S weights (local file), or pass --pretrained
