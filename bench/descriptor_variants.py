"""Drone -> satellite R@1 of a checkpoint under test-time variants of its descriptor, per altitude ring.

The weights stay the same; only how images are described changes:
- `--sizes 352 384`: the model described at other input sizes, its position table resampled to the new
  grid (train-test resolution, "FixRes"); the test images are resized to that size as the model's own
  size would be;
- `--gallery-crops 0.75 0.6`: each satellite descriptor summed with that of its central crop keeping that
  fraction of the side, resized back (a multi-scale gallery for drone views that see less than the tile),
  one variant per fraction.

Both change the retrieval protocol (the paper's is the flip-summed descriptor at the trained size), so the
model card reports them beside, not instead of, `asa-eval`'s figures. Rings as in bench/per_altitude.py.

Usage: python bench/descriptor_variants.py --checkpoint CKPT --data SYNTH_TEST_ROOT [--sizes N ...]
       [--gallery-crops F ...] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from per_altitude import view_ring_of_files  # noqa: E402

from model.checkpoint import load_checkpoint  # noqa: E402
from model.data import University1652Test  # noqa: E402
from model.evaluate import describe_dataset, retrieval_metrics  # noqa: E402
from model.network import ASANet  # noqa: E402
from model.transforms import EvalTransform  # noqa: E402
from model.vit import resample_pos_embed  # noqa: E402
from synth.camera import RINGS  # noqa: E402


def at_input_size(model: ASANet, size: int) -> ASANet:
    """The same weights as an inference model for `size` px inputs (position table resampled)."""
    resized = ASANet(model.config.model_copy(update={"img_size": size}), classifiers=False).eval()
    state = {key: value for key, value in model.state_dict().items() if key in resized.state_dict()}
    state["backbone.pos_embed"] = resample_pos_embed(state["backbone.pos_embed"], resized.backbone.grid)
    resized.load_state_dict(state)
    return resized


def centre_crop(images: Tensor, fraction: float) -> Tensor:
    """The central `fraction` of each side of a [B, 3, S, S] batch, resized back to S (antialiased)."""
    size = images.shape[-1]
    side = round(size * fraction)
    offset = (size - side) // 2
    window = images[..., offset : offset + side, offset : offset + side]
    return F.interpolate(window, size=(size, size), mode="bilinear", align_corners=False, antialias=True)


@torch.no_grad()
def describe_batched(model: ASANet, images: Tensor, batch_size: int = 32) -> Tensor:
    return torch.cat([model.describe(images[i : i + batch_size]) for i in range(0, len(images), batch_size)])


def zoomed_gallery(model: ASANet, images: Tensor, fractions: tuple[float, ...]) -> Tensor:
    """Unit-norm sum of the descriptors of each image and of its centre crops."""
    total = describe_batched(model, images)
    for fraction in fractions:
        total = total + describe_batched(model, centre_crop(images, fraction))
    return F.normalize(total, dim=1)


def _split(model: ASANet, data: Path, split: str) -> University1652Test:
    return University1652Test(data, split, transform=EvalTransform.for_model(model.config))


def _by_ring(query: tuple[Tensor, Tensor], gallery: tuple[Tensor, Tensor], rings: Tensor) -> dict:
    groups = {f"{RINGS[ring][0]:.0f} m": rings == ring for ring in sorted(set(rings.tolist()))}
    groups["all"] = torch.ones_like(rings, dtype=torch.bool)
    rows = {}
    for name, mask in groups.items():
        metrics = retrieval_metrics(query[0][mask], query[1][mask], *gallery)
        rows[name] = {"R@1": metrics["R@1"], "AP": metrics["AP"]}
    return rows


def variant_metrics(
    checkpoint: Path, data: Path, sizes: list[int], crops: list[float]
) -> dict[str, dict[str, dict[str, float]]]:
    """{variant: {ring or "all": {R@1, AP}}} for the base descriptor, each size and each gallery crop."""
    views = json.loads((data / "synth.json").read_text())["views"]
    base = load_checkpoint(checkpoint, torch.device("cpu"))
    results = {}
    for size in [base.config.img_size, *sizes]:
        model = base if size == base.config.img_size else at_input_size(base, size)
        queries = _split(model, data, "query_drone")
        query = describe_dataset(model, queries, desc=f"query_drone {size}px")
        rings = torch.tensor(view_ring_of_files(queries.paths, views))
        gallery_split = _split(model, data, "gallery_satellite")
        images = torch.stack([gallery_split[i][0] for i in range(len(gallery_split))])
        labels = torch.tensor(gallery_split.labels)
        variants = {f"{size} px": ()}
        if model is base:
            variants |= {f"{size} px + gallery crop {fraction:g}": (fraction,) for fraction in crops}
        for name, fractions in variants.items():
            results[name] = _by_ring(query, (zoomed_gallery(model, images, fractions), labels), rings)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=REPO / "weights" / "demo-synth.safetensors")
    parser.add_argument("--data", type=Path, required=True, help="an asa-synth test set (has synth.json)")
    parser.add_argument("--sizes", type=int, nargs="*", default=[], help="other input sizes to describe at")
    parser.add_argument("--gallery-crops", type=float, nargs="*", default=[], help="side fractions in (0, 1)")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    if any(not 0 < fraction < 1 for fraction in args.gallery_crops):
        parser.error("--gallery-crops: each fraction must lie in (0, 1)")
    results = variant_metrics(args.checkpoint, args.data, args.sizes, args.gallery_crops)
    rings = list(next(iter(results.values())))
    print(f"{'variant':<28}" + "".join(f"{ring + ' R@1':>12}" for ring in rings))
    for name, rows in results.items():
        print(f"{name:<28}" + "".join(f"{rows[ring]['R@1']:>12.2f}" for ring in rings))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
