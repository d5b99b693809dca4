"""`python -m model.cli.recalibrate CHECKPOINT OUT --config CFG [--data ROOT] [--set KEY=VALUE]`: a checkpoint
with its BatchNorm statistics re-estimated on the training pairs of CFG (model/batchnorm.py), exactly as
`asa-train` with `optim.bn_recalibration_batches` does after the checkpoint's epoch: the same batches (from
`run.seed` and the epoch in the checkpoint's header), the same average. For weights trained without it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from model.checkpoint import load_checkpoint, read_metadata, save_checkpoint
from model.errors import CheckpointError, ConfigError, exit_code_of
from model.train import load_config, recalibrate_for_epoch, training_dataset


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m model.cli.recalibrate",
        description="Re-estimate a checkpoint's BatchNorm statistics on its training pairs.",
    )
    parser.add_argument("checkpoint", type=Path, help="a checkpoint written by asa-train (or strip)")
    parser.add_argument("out", type=Path, help="the checkpoint to write")
    parser.add_argument("--config", type=Path, required=True, help="the run's training config (YAML)")
    parser.add_argument("--data", help="training data root (overrides data.root)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. optim.bn_recalibration_batches=100")  # fmt: skip
    return parser


def run(args: argparse.Namespace) -> int:
    overrides = [*args.set, *([f"data.root={args.data}"] if args.data else [])]
    if args.out.resolve() == args.checkpoint.resolve():
        raise CheckpointError("OUT must differ from the checkpoint")
    config = load_config(args.config, overrides)
    batches = config.optim.bn_recalibration_batches
    if not batches:
        raise ConfigError(
            "optim.bn_recalibration_batches is 0: set it, e.g. --set optim.bn_recalibration_batches=100"
        )
    model = load_checkpoint(args.checkpoint)
    _, extra = read_metadata(args.checkpoint)
    if not isinstance(extra.get("epoch"), int):
        raise CheckpointError(f"{args.checkpoint} records no epoch: the batches are drawn per epoch")
    if model.config.img_size != config.model.img_size:
        raise ConfigError(
            f"the checkpoint is {model.config.img_size} px, the config's model {config.model.img_size} px"
        )
    recalibrate_for_epoch(model, training_dataset(config), config, extra["epoch"])
    save_checkpoint(args.out, model, extra | {"bn_recalibration_batches": batches})
    print(f"{args.out}: BatchNorm statistics from {batches} batches of each view", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return exit_code_of("recalibrate", lambda: run(args), also=(FileNotFoundError,))


if __name__ == "__main__":
    raise SystemExit(main())
