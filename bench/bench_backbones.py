"""DINOv2 presets beside the paper's backbone (issue 17): descriptor throughput, peak memory and parameter
counts, each preset in its own process so that peak memory is its own.

Throughput: `describe` (flip-summed, ASA, heads) on random inputs with a trained-like final norm, batch 1 and
8, median of the rounds. Memory: the process's VmHWM after building the inference model and describing.
Parameters: total / trainable with 701 classes (University-1652) under each fine-tuning option.

Usage: python bench/bench_backbones.py [--size 280] [--rounds 3] [--json bench/results/backbones.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

PRESETS = {"vit_small_fsra": 256, "dinov2_vits14": None, "dinov2_vitb14_reg4": None, "dinov2_vitl14": None}
OPTIONS = {
    "full": ({}, {}),
    "lora r16": ({"lora_rank": 16}, {}),
    "last 2 blocks": ({}, {"trainable_blocks": 2}),
}


def measure(preset: str, size: int, rounds: int, threads: int) -> dict:
    import torch
    from bench_descriptor import trained_like
    from common import proc_memory_mb

    from model.config import ModelConfig, TrainConfig
    from model.network import ASANet
    from model.train import freeze_for_tuning, parameter_counts

    torch.set_num_threads(threads)
    model = trained_like(ASANet(ModelConfig(backbone=preset, img_size=size), classifiers=False)).eval()
    rates = {}
    for batch in (1, 8):
        images = torch.randn(batch, 3, size, size)
        model.describe(images)
        times = []
        for _ in range(rounds):
            start = time.perf_counter()
            model.describe(images)
            times.append(time.perf_counter() - start)
        rates[batch] = batch / statistics.median(times)
    peak = proc_memory_mb()  # before the training models below
    tokens = model.backbone.num_patches
    del model
    counts = {}
    for option, (model_options, optim_options) in OPTIONS.items():
        config = TrainConfig.model_validate({
            "model": {"backbone": preset, "img_size": size, "num_classes": 701, **model_options},
            "optim": optim_options,
        })  # fmt: skip
        trainee = ASANet(config.model)
        freeze_for_tuning(trainee, config)
        counts[option] = parameter_counts(trainee)
    return {"preset": preset, "img_size": size, "tokens": tokens,
            "images_per_s": rates, "peak_rss_mb": peak,
            "parameters": {k: {"total": t, "trainable": tr} for k, (t, tr) in counts.items()}}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=280, help="DINOv2 input size (default: the recipe's 280)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--one", nargs=2, metavar=("PRESET", "SIZE"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(measure(args.one[0], int(args.one[1]), args.rounds, args.threads)))
        return
    runs = []
    for preset, size in PRESETS.items():
        command = [sys.executable, __file__, "--one", preset, str(size or args.size),
                   "--rounds", str(args.rounds), "--threads", str(args.threads)]  # fmt: skip
        run = json.loads(subprocess.run(command, capture_output=True, text=True, check=True).stdout)
        runs.append(run)
        p = run["parameters"]
        print(f"{preset:<20} {run['img_size']} px {run['tokens']:>4} tokens  "
              f"b1 {run['images_per_s']['1']:6.2f} img/s  b8 {run['images_per_s']['8']:6.2f} img/s  "
              f"peak {run['peak_rss_mb']:7.0f} MB  params {p['full']['total'] / 1e6:6.1f}M, trainable: "
              + ", ".join(f"{k} {v['trainable'] / 1e6:.2f}M" for k, v in p.items()), flush=True)  # fmt: skip
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"threads": args.threads, "runs": runs}, indent=2) + "\n")


if __name__ == "__main__":
    main()
