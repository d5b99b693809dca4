# ASA on a DINOv2 ViT-B/14 with registers, fine-tuned with LoRA on one consumer GPU: a recipe in the spirit
# of today's leaders on University-1652 (DINOv2 backbones with adapters, contrastive losses, 280 px inputs).
# NOT YET MEASURED BY US on University-1652 (this project has neither the data set nor a GPU here): the
# figures to expect are the literature's, e.g. QDFL (DINOv2 ViT-B/14 + adapter, full gallery) drone->satellite
# R@1 95.00, satellite->drone 97.15; ASA's own paper reaches 85.12 / 89.30 with an ImageNet ViT-S.
#   asa-train --config configs/asa-u1652-dinov2-vitb14.yaml --data DATA/University-1652 \
#             --pretrained weights/dinov2_vitb14_reg4_pretrain.pth --out runs/asa-dinov2-vitb14
# (the authors' file or timm's vit_base_patch14_reg4_dinov2.lvd142m weights, a local file: nothing downloads)
model:
  backbone: dinov2_vitb14_reg4   # 768-d, 12 blocks, patch 14, 4 register tokens (kept out of ASA)
  img_size: 280                  # 20 x 20 patches; the 37 x 37 pre-training grid resampled bicubically
  num_parts: 2
  strategy: soft                 # ASA, as the paper
  bottleneck_dim: 512
  dropout: 0.5
  lora_rank: 16                  # adapters on qkv, proj, fc1, fc2 of every block; the backbone frozen
  lora_alpha: 32
data:
  root: null                     # or pass --data
  satellite_repeats: 3
  pad: 0
  color_jitter: 0.2
  augment:
    crop_scale: 0.8
    crop_p: 0.5
    blur_sigma: 1.0
    blur_p: 0.2
  workers: 8
optim:
  optimizer: adamw
  batch_size: 16                 # per GPU; an estimate for 24 GB with checkpointing + bfloat16 (unmeasured)
  epochs: 40
  lr_adapters: 0.0003
  lr_backbone: 0.00001           # unused while LoRA freezes the backbone's own weights
  lr_heads: 0.001
  weight_decay: 0.05
  warmup_epochs: 2
  milestones: [30, 36]
  gamma: 0.1
loss:
  triplet_margin: 0.3
  triplet_weight: 1.0
  infonce_weight: 1.0            # symmetric InfoNCE, as Sample4Geo / DAC / QDFL train with
  infonce_temperature: 0.1
run:
  seed: 0
  amp: true
  amp_dtype: bfloat16            # Ampere or later; float16 (with the grad scaler) on older GPUs
  grad_checkpointing: true
  device: auto
  checkpoint_every: 5
  eval_every: 0                  # set with data.test_root to evaluate during training
  pretrained: null               # pass --pretrained (a local DINOv2 file)
