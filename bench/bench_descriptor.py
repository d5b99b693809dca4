"""Descriptor throughput: the full `describe()` path vs the bare backbone forward.

Both sides process the same images with the same number of forwards: `describe(x, flip=True)` runs one
backbone forward on [x, flip(x)] plus ASA (k-means, anchors, attention), the ClassBlocks and normalisation;
the reference runs the backbone alone on the same 2B images. Rounds alternate the two so machine noise hits
both alike; the ratio of median throughputs is the cost of everything ASA adds (goal: >= 0.97).
Random weights with a trained-like final norm (so k-means has real work to do) at 256 px, batch 32.

Usage: python bench/bench_descriptor.py [--presets vit_small_fsra vit_small] [--rounds 5] [--json OUT]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from common import machine, report

from model.config import ModelConfig
from model.network import ASANet


def trained_like(model: ASANet) -> ASANet:
    # A fresh final LayerNorm (weight 1, bias 0) makes every patch's channel mean zero: k-means would stop
    # at once. Perturb it as training does.
    norm = model.backbone.norm
    with torch.no_grad():
        norm.weight.normal_(1.0, 0.5)
        norm.bias.normal_(0.0, 0.5)
    return model


def seconds(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def bench_preset(preset: str, size: int, batch: int, rounds: int) -> dict:
    torch.manual_seed(0)
    model = trained_like(ASANet(ModelConfig(backbone=preset, img_size=size))).eval()
    images = torch.randn(batch, 3, size, size)
    both = torch.cat([images, images.flip(-1)])

    def full():
        model.describe(images, flip=True)

    @torch.inference_mode()
    def backbone():
        model.backbone(both)

    full(), backbone()  # warm-up: allocator, oneDNN kernels
    full_times, backbone_times = [], []
    for _ in range(rounds):
        full_times.append(seconds(full))
        backbone_times.append(seconds(backbone))
    full_rate = batch / statistics.median(full_times)
    backbone_rate = batch / statistics.median(backbone_times)
    return {
        "preset": preset,
        "img_size": size,
        "batch": batch,
        "rounds": rounds,
        "describe_images_per_s": full_rate,
        "backbone_images_per_s": backbone_rate,
        "ratio": full_rate / backbone_rate,
        "describe_seconds": full_times,
        "backbone_seconds": backbone_times,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["vit_small_fsra", "vit_small"])
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results = {"machine": machine(), "runs": []}
    for preset in args.presets:
        run = bench_preset(preset, args.size, args.batch, args.rounds)
        results["runs"].append(run)
        print(
            f"{preset:<15} {args.size}px batch {args.batch}: "
            f"describe {run['describe_images_per_s']:.2f} img/s, "
            f"backbone {run['backbone_images_per_s']:.2f} img/s, ratio {run['ratio']:.3f}",
            flush=True,
        )
    report(results, args.json)


if __name__ == "__main__":
    main()
