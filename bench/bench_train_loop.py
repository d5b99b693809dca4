"""Seconds per step of asa-train's real loop (loader workers, augmentations, model, losses, AdamW) on the CPU.

Where a stage-3 step's time went on 2 cores (issue 13): the step's own compute was ~1.6 s, but the loop took
~2.2 s, because the loader's two workers preempted the step's threads inside parallel regions. Variants,
each in a fresh trainer and alternated over rounds so that the machine's drift hits all alike:
  * before: NCHW conv stem, workers at the main process's priority (the code before the change);
  * nhwc:   the conv stem in channels-last only;
  * nice:   the workers at nice 19 only (`model.runtime.yield_to_the_model`);
  * now:    both (what asa-train does).

Usage: python bench/bench_train_loop.py --data TRAIN_ROOT [--config configs/demo-synth-stage3.yaml]
       [--steps 20] [--warmup 3] [--rounds 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import torch
from common import machine, report

import model.train as training
from model.runtime import Processes
from model.vit import ConvStem

VARIANTS = {"before": (False, False), "nhwc": (True, False), "nice": (False, True), "now": (True, True)}


def nchw_forward(self: ConvStem, x: torch.Tensor) -> torch.Tensor:
    return self.proj(self.stem(x)).flatten(2).transpose(1, 2)


@contextmanager
def stem_layout(nhwc: bool):
    saved = ConvStem.forward
    if not nhwc:
        ConvStem.forward = nchw_forward
    try:
        yield
    finally:
        ConvStem.forward = saved


def seconds_per_step(config, nhwc: bool, nice: bool, steps: int, warmup: int) -> float:
    with tempfile.TemporaryDirectory() as out, stem_layout(nhwc):
        trainer = training.build_trainer(config, Path(out), Processes(0, 1, torch.device("cpu")))
        if not nice:
            trainer.loader.worker_init_fn = None
        trainer.model.train()
        autocast = trainer.autocast()
        times, last = [], time.perf_counter()
        for satellite, drone, labels in trainer.loader:
            trainer.step(satellite, drone, labels, autocast)  # asa-train's own step
            now = time.perf_counter()
            times.append(now - last)
            last = now
            if len(times) == warmup + steps:
                break
        del trainer  # stops the workers before the next variant starts its own
    return statistics.mean(times[warmup:])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", type=Path, required=True, help="an asa-synth / University-1652 train root")
    parser.add_argument("--config", default="configs/demo-synth-stage3.yaml")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    config = training.load_config(args.config, [f"data.root={args.data}"])
    runs: dict[str, list[float]] = {name: [] for name in VARIANTS}
    for _ in range(args.rounds):
        for name, (nhwc, nice) in VARIANTS.items():
            runs[name].append(seconds_per_step(config, nhwc, nice, args.steps, args.warmup))
            print(f"{name}: {runs[name][-1]:.3f} s/step", flush=True)
    best = {name: min(values) for name, values in runs.items()}
    result = {
        "machine": machine(),
        "config": args.config,
        "workers": config.data.workers,
        "batch_size": config.optim.batch_size,
        "img_size": config.model.img_size,
        "stem": config.model.stem,
        "steps": args.steps,
        "rounds": args.rounds,
        "seconds_per_step": runs,
        "best": best,
        "speedup_vs_before": {name: best["before"] / value for name, value in best.items()},
    }
    report(result, args.json)


if __name__ == "__main__":
    main()
