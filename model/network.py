"""The two-branch (siamese) ASA network: a shared ViT, the ASA module and one ClassBlock per head."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.asa import AdaptiveSemanticAggregation
from model.config import ModelConfig
from model.lora import add_lora
from model.vit import VisionTransformer, build_vit


class ClassBlock(nn.Module):
    """Additive layer (Linear D->512, BN, Dropout) followed by the classification layer (512->C), no ReLU.

    Initialisation as FSRA's: kaiming-normal (fan_out) first Linear with zero bias, BN weight 1 / bias 0,
    classifier normal(std 0.001) with zero bias.
    """

    def __init__(
        self,
        in_dim: int,
        num_classes: int,
        bottleneck_dim: int = 512,
        dropout: float = 0.5,
        classifier: bool = True,
    ) -> None:
        super().__init__()
        self.add_block = nn.Sequential(
            nn.Linear(in_dim, bottleneck_dim), nn.BatchNorm1d(bottleneck_dim), nn.Dropout(dropout)
        )
        nn.init.kaiming_normal_(self.add_block[0].weight, mode="fan_out")
        nn.init.zeros_(self.add_block[0].bias)
        nn.init.ones_(self.add_block[1].weight)
        nn.init.zeros_(self.add_block[1].bias)
        # The classifier is needed for training only; an inference model (classifier=False) has none.
        self.classifier = nn.Linear(bottleneck_dim, num_classes) if classifier else None
        if self.classifier is not None:
            nn.init.normal_(self.classifier.weight, std=0.001)
            nn.init.zeros_(self.classifier.bias)

    def embed(self, x: Tensor) -> Tensor:
        """The 512-d feature: after dropout in training, after BN in eval (dropout is then the identity)."""
        return self.add_block(x)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        if self.classifier is None:
            raise RuntimeError(
                "this model has no classifier heads (an inference-only checkpoint): it describes images "
                "but cannot be trained; train from the run's full checkpoint"
            )
        feature = self.embed(x)
        return self.classifier(feature), feature


@dataclass
class ViewOutput:
    """Per-head outputs for one view: logits [B, H, C] and features [B, H, 512], head 0 = global (CLS)."""

    logits: Tensor
    features: Tensor


class ASANet(nn.Module):
    """Shared-weight two-branch network. Both views go through the same backbone, ASA and heads; each view is
    a separate forward so that BatchNorm statistics stay per view, as in FSRA. `classifiers=False` builds the
    inference model: the descriptor path without the C-way classifier layers (`inference_only`)."""

    def __init__(self, config: ModelConfig, classifiers: bool = True) -> None:
        super().__init__()
        self.config = config
        self.inference_only = not classifiers
        self.backbone: VisionTransformer = build_vit(
            config.backbone, config.img_size, config.drop_path, config.patch_size, config.stem
        )
        if config.lora_rank:
            add_lora(self.backbone.blocks, config.lora_rank, config.lora_alpha)
        self.asa = AdaptiveSemanticAggregation(
            config.num_parts, config.strategy, config.alpha, config.beta, config.kmeans_iters
        )
        dim = self.backbone.embed_dim
        self.heads = nn.ModuleList(
            ClassBlock(dim, config.num_classes, config.bottleneck_dim, config.dropout, classifiers)
            for _ in range(config.num_heads)
        )

    def head_inputs(self, images: Tensor) -> list[Tensor]:
        """[CLS, part_1, ..., part_K], each [B, D]."""
        cls, patches = self.backbone(images)
        parts = self.asa(patches)
        return [cls, *parts.unbind(dim=1)]

    def forward_view(self, images: Tensor) -> ViewOutput:
        outputs = [head(x) for head, x in zip(self.heads, self.head_inputs(images), strict=True)]
        logits, features = zip(*outputs, strict=True)
        return ViewOutput(torch.stack(logits, dim=1), torch.stack(features, dim=1))

    def forward(self, satellite: Tensor, drone: Tensor) -> dict[str, ViewOutput]:
        return {"satellite": self.forward_view(satellite), "drone": self.forward_view(drone)}

    def head_features(self, images: Tensor) -> Tensor:
        """Per-head 512-d features [B, H, 512] without the classifiers."""
        inputs = self.head_inputs(images)
        return torch.stack([head.embed(x) for head, x in zip(self.heads, inputs, strict=True)], dim=1)

    @torch.inference_mode()
    def describe(self, images: Tensor, flip: bool = True) -> Tensor:
        """Test descriptor [B, (K+1)*512] of unit norm (notes §3), without autograd: see `descriptors`.
        Call in eval mode (BatchNorm running statistics, no dropout)."""
        if self.training:
            raise RuntimeError("describe() needs eval mode: call model.eval() first")
        return self.descriptors(images, flip)

    def descriptors(self, images: Tensor, flip: bool = True) -> Tensor:
        """Per head: the post-BN feature, summed with that of the horizontally flipped image when `flip`;
        each head L2-normalised and divided by sqrt(K+1), so a dot product is the mean per-head cosine.
        The graph `describe` runs and `model.export` exports."""
        if flip:
            both = self.head_features(torch.cat([images, images.flip(-1)]))
            features = both.unflatten(0, (2, -1)).sum(dim=0)  # shape-generic: any exported batch size
        else:
            features = self.head_features(images)
        features = F.normalize(features.float(), dim=-1) / math.sqrt(features.shape[1])
        return features.flatten(1)
