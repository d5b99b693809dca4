"""Model helpers for tests that compare ASA outputs."""

import torch

from model.network import ASANet


def give_trained_like_final_norm(model: ASANet, seed: int = 0) -> ASANet:
    """A fresh ViT ends in LayerNorm(weight 1, bias 0), which makes every patch's channel mean (ASA's Q)
    zero up to rounding, so ASA's discrete choices are rounding noise. Trained and ImageNet weights are not
    like that; tests that compare ASA outputs give the model a final norm like theirs."""
    g = torch.Generator().manual_seed(seed)
    norm = model.backbone.norm
    with torch.no_grad():
        norm.weight.copy_(1 + 0.5 * torch.randn(norm.weight.shape, generator=g))
        norm.bias.copy_(0.5 * torch.randn(norm.bias.shape, generator=g))
    return model
