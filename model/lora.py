"""LoRA adapters (Hu et al. 2021) on a ViT's attention and MLP projections: each adapted `nn.Linear` keeps its
weight frozen and learns a rank-r update, W + (alpha / r) B A, B starting at zero (the adapted model starts as
the pretrained one). The adapted layer is still an `nn.Linear` with the same `weight` / `bias` names, so
pretrained weights load into it unchanged; `merge_lora` folds the update back into plain layers."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

# The projections adapted in every block (attention in / out, MLP in / out).
TARGETS = ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")


class LoRALinear(nn.Linear):
    """`nn.Linear` + a trainable low-rank update (`lora_A` [r, in], `lora_B` [out, r])."""

    def __init__(self, base: nn.Linear, rank: int, alpha: float) -> None:
        # On the meta device: nn.Linear's own weight would be allocated and initialised only to be replaced
        # (ViT-L/14's 96 adapted layers: 300M values).
        super().__init__(base.in_features, base.out_features, bias=base.bias is not None, device="meta")
        self.weight, self.bias = base.weight, base.bias  # the same tensors: pretrained values kept
        self.rank, self.scale = rank, alpha / rank
        like = {"device": base.weight.device, "dtype": base.weight.dtype}
        self.lora_A = nn.Parameter(torch.empty(rank, base.in_features, **like))
        self.lora_B = nn.Parameter(torch.zeros(base.out_features, rank, **like))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))  # nn.Linear's own rule

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x) + (x @ self.lora_A.T @ self.lora_B.T) * self.scale

    def merged(self) -> nn.Linear:
        """A plain layer computing the same function (up to float rounding)."""
        layer = nn.Linear(self.in_features, self.out_features, bias=self.bias is not None, device="meta")
        with torch.no_grad():
            layer.weight = nn.Parameter(self.weight + self.scale * self.lora_B @ self.lora_A)
            if self.bias is not None:
                layer.bias = nn.Parameter(self.bias.clone())
        return layer


def add_lora(blocks: nn.ModuleList, rank: int, alpha: float) -> int:
    """Adapt the `TARGETS` of every block in place; returns how many layers were adapted."""
    adapted = 0
    for block in blocks:
        for target in TARGETS:
            parent_name, name = target.split(".")
            parent = getattr(block, parent_name)
            setattr(parent, name, LoRALinear(getattr(parent, name), rank, alpha))
            adapted += 1
    return adapted


def merge_lora(module: nn.Module) -> int:
    """Replace every `LoRALinear` under `module` by its merged plain layer; returns how many."""
    merged = 0
    for parent in list(module.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, LoRALinear):
                setattr(parent, name, child.merged())
                merged += 1
    return merged


def is_adapter(name: str) -> bool:
    """A LoRA parameter (`...lora_A` / `...lora_B`): trained, never in a pretrained file."""
    return name.endswith((".lora_A", ".lora_B"))
