"""Descriptor throughput: the full `describe()` path vs the bare backbone forward.

Both sides process the same images with the same number of forwards: `describe(x, flip=True)` runs one
backbone forward on [x, flip(x)] plus ASA (k-means, anchors, attention), the ClassBlocks and normalisation;
the reference runs the backbone alone on the same 2B images. Rounds alternate the two so machine noise hits
both alike; the ratio of median throughputs is the cost of everything ASA adds (goal: >= 0.97).
Random weights with a trained-like final norm (so k-means has real work to do) at 256 px, batch 32.

Backbone variants (issue 13's levers): `--stems patchify conv` and `--patch-sizes 16 8` run every
combination for each preset and report the backbone's parameter count and token count beside the rates.

Usage: python bench/bench_descriptor.py [--presets vit_small_fsra vit_small] [--rounds 5] [--json OUT]
       variants: --presets vit_micro --size 128 --stems patchify conv --patch-sizes 16 8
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


def bench_preset(
    preset: str, size: int, batch: int, rounds: int, stem: str = "patchify", patch_size: int | None = None
) -> dict:
    torch.manual_seed(0)
    config = ModelConfig(backbone=preset, img_size=size, stem=stem, patch_size=patch_size)
    model = trained_like(ASANet(config)).eval()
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
        "stem": stem,
        "patch_size": config.patch,
        "tokens": model.backbone.num_patches,
        "backbone_parameters": sum(p.numel() for p in model.backbone.parameters()),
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
    parser.add_argument("--stems", nargs="+", default=["patchify"], choices=["patchify", "conv"])
    parser.add_argument("--patch-sizes", nargs="+", type=int, default=[None], help="default: the preset's")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    results = {"machine": machine(), "runs": []}
    for preset in args.presets:
        for stem in args.stems:
            for patch in args.patch_sizes:
                run = bench_preset(preset, args.size, args.batch, args.rounds, stem, patch)
                results["runs"].append(run)
                print(
                    f"{preset:<15} {stem:<8} patch {run['patch_size']:>2} ({run['tokens']} tokens, "
                    f"{run['backbone_parameters'] / 1e6:.3f}M) {args.size}px batch {args.batch}: "
                    f"describe {run['describe_images_per_s']:.2f} img/s, "
                    f"backbone {run['backbone_images_per_s']:.2f} img/s, ratio {run['ratio']:.3f}",
                    flush=True,
                )
    report(results, args.json)


if __name__ == "__main__":
    main()
