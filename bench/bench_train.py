"""Training throughput: the full ASA model vs the bare backbone with a single CE head.

Both train on the same synthetic batches (satellite + drone, random pixels) with the same SGD settings:
  * full: ASANet (backbone, ASA, K+1 ClassBlocks), CE per head per view + cross-view triplet;
  * bare: the same backbone, one Linear(D -> C) on the CLS token, CE per view.
Rounds alternate the two; images/s counts both views. Goal: full / bare >= 0.9.

Usage: python bench/bench_train.py [--preset vit_micro --size 128 --batch 16] [--steps 10] [--json OUT]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from common import machine, report

from model.config import ModelConfig
from model.losses import asa_loss
from model.network import ASANet
from model.vit import build_vit


class BareModel(torch.nn.Module):
    def __init__(self, preset: str, size: int, classes: int) -> None:
        super().__init__()
        self.backbone = build_vit(preset, size)
        self.head = torch.nn.Linear(self.backbone.embed_dim, classes)

    def loss(self, satellite: torch.Tensor, drone: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        return sum(F.cross_entropy(self.head(self.backbone(x)[0]), labels) for x in (satellite, drone))


def step_fn(model, loss_fn, batch):
    optimizer = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9, nesterov=True, weight_decay=5e-4)

    def step():
        optimizer.zero_grad(set_to_none=True)
        loss_fn(*batch).backward()
        optimizer.step()

    return step


def timed(fn, steps: int) -> float:
    start = time.perf_counter()
    for _ in range(steps):
        fn()
    return time.perf_counter() - start


def bench(preset: str, size: int, batch: int, classes: int, steps: int, rounds: int) -> dict:
    torch.manual_seed(0)
    satellite, drone = torch.randn(batch, 3, size, size), torch.randn(batch, 3, size, size)
    labels = torch.arange(batch) // 2 % classes  # pairs of a class, as k x sampling gives
    full_model = ASANet(ModelConfig(backbone=preset, img_size=size, num_classes=classes)).train()
    bare_model = BareModel(preset, size, classes).train()
    full = step_fn(
        full_model, lambda s, d, y: asa_loss(full_model(s, d), y).total, (satellite, drone, labels)
    )
    bare = step_fn(bare_model, bare_model.loss, (satellite, drone, labels))
    full(), bare()  # warm-up
    full_times, bare_times = [], []
    for _ in range(rounds):
        full_times.append(timed(full, steps))
        bare_times.append(timed(bare, steps))
    images = 2 * batch * steps
    full_rate, bare_rate = images / statistics.median(full_times), images / statistics.median(bare_times)
    return {
        "preset": preset, "img_size": size, "batch": batch, "steps": steps, "rounds": rounds,
        "full_images_per_s": full_rate, "bare_images_per_s": bare_rate, "ratio": full_rate / bare_rate,
    }  # fmt: skip


def training_parser(description: str, size: int, classes: int, steps: int) -> argparse.ArgumentParser:
    """The options of the training-step benchmarks (this one and bench_train_precision.py)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--preset", default="vit_micro")
    parser.add_argument("--size", type=int, default=size)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--classes", type=int, default=classes)
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=Path)
    return parser


def main() -> None:
    args = training_parser(__doc__.splitlines()[0], size=128, classes=160, steps=10).parse_args()
    run = bench(args.preset, args.size, args.batch, args.classes, args.steps, args.rounds)
    print(f"{args.preset} {args.size}px batch {args.batch}: full {run['full_images_per_s']:.1f} img/s, "
          f"bare {run['bare_images_per_s']:.1f} img/s, ratio {run['ratio']:.3f}")  # fmt: skip
    report({"machine": machine(), "runs": [run]}, args.json)


if __name__ == "__main__":
    main()
