"""`asa-train`: the command line of training (model/train.py). Runs as `python -m model.cli.train`, which is
also how torchrun starts it on several processes."""

from __future__ import annotations

import argparse
from pathlib import Path

from model.errors import ConfigError, exit_code_of
from model.runtime import stop_processes
from model.train import load_config, train


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="asa-train", description="Train the two-branch ASA network.")
    parser.add_argument(
        "--config", type=Path, help="YAML config (see configs/); default: the run's saved one"
    )
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config value, e.g. --set optim.epochs=10 (repeatable)")  # fmt: skip
    parser.add_argument("--data", help="training data root (overrides data.root)")
    parser.add_argument("--out", type=Path, help="run folder (default: runs/<config name>)")
    parser.add_argument(
        "--pretrained", help="ImageNet ViT weights for the backbone (overrides run.pretrained)"
    )
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last epoch")
    return parser


def run(args: argparse.Namespace) -> int:
    overrides = list(args.set)
    if args.data:
        overrides.append(f"data.root={args.data}")
    if args.pretrained:
        overrides.append(f"run.pretrained={args.pretrained}")
    out = args.out or Path("runs") / (args.config.stem if args.config else "default")
    if args.config is None and not (args.resume and (out / "config.yaml").is_file()):
        raise ConfigError("--config is required (unless --resume finds the run's saved config.yaml)")
    config = load_config(args.config or out / "config.yaml", overrides)
    train(config, out, resume=args.resume)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return exit_code_of("asa-train", lambda: run(args), also=(FileNotFoundError,))
    finally:
        stop_processes()


if __name__ == "__main__":
    raise SystemExit(main())
