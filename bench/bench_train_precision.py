"""Training throughput on the CPU: the full ASA training step in float32 vs under bfloat16 autocast
(`run.cpu_bf16`), on the same synthetic batch and the same SGD step as bench_train.py.

Rounds alternate the two precisions so that noise on a shared machine hits both alike; images/s counts
both views. On CPUs with AMX (Sapphire Rapids and later) bfloat16 matmuls run on the tile unit.

Usage: python bench/bench_train_precision.py [--preset vit_micro --size 320 --batch 16] [--steps 5]
       [--rounds 3] [--json OUT]
"""

from __future__ import annotations

import argparse
import statistics
from contextlib import nullcontext
from pathlib import Path

import torch
from bench_train import step_fn, timed
from common import machine, report

from model.config import ModelConfig
from model.losses import asa_loss
from model.network import ASANet


def bench(preset: str, size: int, batch: int, classes: int, steps: int, rounds: int) -> dict:
    torch.manual_seed(0)
    satellite, drone = torch.randn(batch, 3, size, size), torch.randn(batch, 3, size, size)
    labels = torch.arange(batch) // 2 % classes
    model = ASANet(ModelConfig(backbone=preset, img_size=size, num_classes=classes)).train()

    def loss(precision):
        def fn(s, d, y):
            with precision():
                return asa_loss(model(s, d), y).total

        return fn

    bf16 = lambda: torch.autocast("cpu", dtype=torch.bfloat16)  # noqa: E731
    steps_by = {
        "float32": step_fn(model, loss(nullcontext), (satellite, drone, labels)),
        "bfloat16": step_fn(model, loss(bf16), (satellite, drone, labels)),
    }
    for step in steps_by.values():
        step()  # warm-up
    times: dict[str, list[float]] = {name: [] for name in steps_by}
    for _ in range(rounds):
        for name, step in steps_by.items():
            times[name].append(timed(step, steps))
    rates = {name: 2 * batch * steps / statistics.median(t) for name, t in times.items()}
    return {
        "preset": preset, "img_size": size, "batch": batch, "steps": steps, "rounds": rounds,
        "float32_images_per_s": rates["float32"], "bfloat16_images_per_s": rates["bfloat16"],
        "speedup": rates["bfloat16"] / rates["float32"],
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="vit_micro")
    parser.add_argument("--size", type=int, default=320)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--classes", type=int, default=3200)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    run = bench(args.preset, args.size, args.batch, args.classes, args.steps, args.rounds)
    print(f"{args.preset} {args.size}px batch {args.batch}: float32 {run['float32_images_per_s']:.1f} img/s, "
          f"bfloat16 {run['bfloat16_images_per_s']:.1f} img/s, speedup {run['speedup']:.2f}x")  # fmt: skip
    report({"machine": machine(), "runs": [run]}, args.json)


if __name__ == "__main__":
    main()
