"""`python -m model.cli.strip IN OUT`: an inference checkpoint from a training one, without the classifier
layers (`heads.N.classifier.*`, num_classes x 512 per head), which only training needs. The descriptor, the
index, the service and `asa-eval` read the result; `asa-train --resume` refuses it.

`--live`: from a run with `optim.ema_decay`, whose checkpoints hold the EMA, write the live (trained)
weights instead, kept in the `last.state.pt` beside the checkpoint (CHECKPOINT must be that run's
`last.safetensors`, the same epoch)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from model.checkpoint import load_checkpoint, read_metadata, save_checkpoint
from model.errors import CheckpointError, exit_code_of


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m model.cli.strip",
        description="Write an inference checkpoint without classifier heads.",
    )
    parser.add_argument("checkpoint", type=Path, help="a checkpoint written by asa-train")
    parser.add_argument("out", type=Path, help="the inference checkpoint to write")
    parser.add_argument(
        "--live", action="store_true", help="the live weights of an EMA run (from its last.state.pt)"
    )
    return parser


def live_weights(checkpoint: Path, epoch: int | None) -> dict:
    """The live model's state of the EMA run that wrote `checkpoint` (its last.safetensors, at `epoch`)."""
    import torch

    from model.train import STATE_FILE

    state_path = checkpoint.with_name(STATE_FILE)
    if not state_path.is_file():
        raise CheckpointError(f"--live: no {state_path.name} beside {checkpoint}")
    state = torch.load(state_path, map_location="cpu", weights_only=False)
    if "live_model" not in state:
        raise CheckpointError(f"--live: {state_path} is from a run without an EMA: its checkpoint is live")
    if state["epoch"] != epoch:
        raise CheckpointError(f"--live: {checkpoint} (epoch {epoch}) and {state_path} disagree")
    return state["live_model"]


def run(args: argparse.Namespace) -> int:
    if args.out.resolve() == args.checkpoint.resolve():
        raise CheckpointError("OUT must differ from the checkpoint (a run's checkpoint stays resumable)")
    model = load_checkpoint(args.checkpoint)
    _, extra = read_metadata(args.checkpoint)
    if args.live:
        model.load_state_dict(live_weights(args.checkpoint, extra.get("epoch")))
        extra = {"epoch": extra.get("epoch"), "weights": "live"}
    save_checkpoint(args.out, model, extra, heads=False)
    before, after = args.checkpoint.stat().st_size, args.out.stat().st_size
    print(f"{args.out}: {after / 1e6:.1f} MB (from {before / 1e6:.1f} MB), inference only", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return exit_code_of("strip", lambda: run(args))


if __name__ == "__main__":
    raise SystemExit(main())
