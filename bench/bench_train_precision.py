"""Training throughput on the CPU: the full ASA training step in float32 vs under bfloat16 autocast
(`run.cpu_bf16`), on the same synthetic batch and the same SGD step as bench_train.py.

Rounds alternate the two precisions so that noise on a shared machine hits both alike; images/s counts
both views. On CPUs with AMX (Sapphire Rapids and later) bfloat16 matmuls run on the tile unit.

Usage: python bench/bench_train_precision.py [--preset vit_micro --size 320 --batch 16] [--steps 5]
       [--rounds 3] [--json OUT]
"""

from __future__ import annotations

import statistics
from contextlib import nullcontext

import torch
from bench_train import step_fn, timed, training_parser
from common import machine, report

from model.config import ModelConfig
from model.losses import asa_loss
from model.network import ASANet


def bench(preset: str, size: int, batch: int, classes: int, steps: int, rounds: int) -> dict:
    torch.manual_seed(0)
    satellite, drone = torch.randn(batch, 3, size, size), torch.randn(batch, 3, size, size)
    labels = torch.arange(batch) // 2 % classes
    model = ASANet(ModelConfig(backbone=preset, img_size=size, num_classes=classes)).train()
    precisions = {"float32": nullcontext, "bfloat16": lambda: torch.autocast("cpu", dtype=torch.bfloat16)}

    def step_in(precision):
        def loss(s, d, y):
            with precision():
                return asa_loss(model(s, d), y).total

        return step_fn(model, loss, (satellite, drone, labels))

    steps_by = {name: step_in(precision) for name, precision in precisions.items()}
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
    args = training_parser(__doc__.splitlines()[0], size=320, classes=3200, steps=5).parse_args()
    run = bench(args.preset, args.size, args.batch, args.classes, args.steps, args.rounds)
    print(f"{args.preset} {args.size}px batch {args.batch}: float32 {run['float32_images_per_s']:.1f} img/s, "
          f"bfloat16 {run['bfloat16_images_per_s']:.1f} img/s, speedup {run['speedup']:.2f}x")  # fmt: skip
    report({"machine": machine(), "runs": [run]}, args.json)


if __name__ == "__main__":
    main()
