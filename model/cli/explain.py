"""`asa-explain IMAGE [IMAGE ...] --out DIR`: heat-maps of what each ASA part looks at (the paper's
Figure 1(d)): per image, DIR/<name>.explain.png (the image, then one overlay per part) and, with `--json`,
DIR/<name>.explain.json (the raw grids: weights, assignment, anchors, semantic values).

Example: asa-explain data/demo-test/test/query_drone/0003/*.jpeg --out runs/explain
Bad arguments end with one `asa-explain: error: ...` line and exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from PIL import Image, UnidentifiedImageError

from model.checkpoint import DEMO_CHECKPOINT, load_checkpoint
from model.errors import exit_code_of
from model.explain import as_json, explain, panels
from model.images import open_rgb
from model.transforms import EvalTransform

PROG = "asa-explain"
BATCH = 16


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Heat-maps of what each ASA part looks at (the paper's Figure 1(d)): one PNG per image.",
    )
    parser.add_argument("images", nargs="+", type=Path, help="images (JPEG, PNG, ...)")
    parser.add_argument("--out", type=Path, required=True, help="folder for the PNGs (created)")
    parser.add_argument("--checkpoint", type=Path, default=DEMO_CHECKPOINT, help="default: the demo model")
    parser.add_argument("--part", type=int, help="only this part (0-based; default: every part)")
    parser.add_argument("--json", action="store_true", help="also write the raw grids as JSON")
    return parser


def read_image(path: Path) -> Image.Image:
    try:
        return open_rgb(path)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file") from None
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{path}: not a readable image ({exc})") from None


def run(args: argparse.Namespace) -> int:
    model = load_checkpoint(args.checkpoint)
    if args.part is not None and not 0 <= args.part < model.config.num_parts:
        raise ValueError(f"--part must be in 0..{model.config.num_parts - 1}")
    images = [read_image(p) for p in args.images]  # every input checked before any output
    names = [p.stem for p in args.images]
    if len(set(names)) < len(names):
        raise ValueError("two images share a file name: their outputs would collide")
    transform = EvalTransform.for_model(model.config)
    args.out.mkdir(parents=True, exist_ok=True)
    for start in range(0, len(images), BATCH):
        chunk = images[start : start + BATCH]
        explained = explain(model, torch.stack([transform(image) for image in chunk]))
        for i, image in enumerate(chunk):
            name = names[start + i]
            panels(image, explained, i, args.part).save(args.out / f"{name}.explain.png")
            if args.json:
                (args.out / f"{name}.explain.json").write_text(json.dumps(as_json(explained, i)) + "\n")
    print(f"{len(images)} image{'' if len(images) == 1 else 's'} -> {args.out}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return exit_code_of(PROG, lambda: run(args), also=(ValueError,))  # ValueError: an unreadable image


if __name__ == "__main__":
    raise SystemExit(main())
