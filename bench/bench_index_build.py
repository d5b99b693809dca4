"""Index build throughput (tiles/s) vs the bare descriptor throughput of the same model.

The build side is the real embedding loop of `asa-index build` (`index.build.embedding.embed_partitions`):
GeoTIFF windows read and resized in DataLoader workers, batched `describe()` in the main process. The bare
side is `describe()` alone on ready-made tensors of the same batch size, the same number of images. The
ratio says how much decoding and tiling cost on top of the model (goal: >= 0.9).

The raster is generated: a JPEG-compressed, 256-px-tiled RGB GeoTIFF in EPSG:2056 at 0.5 m/px, with a
texture made of random blocks, so that decoding does real work. Tiles: 140 m every 70 m.

Usage: python bench/bench_index_build.py [--models demo vit_small_fsra] [--tiles 256] [--json OUT]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import rasterio
import torch
from common import machine, report
from rasterio.transform import from_origin

from index.build.embedding import embed_partitions
from index.build.options import BuildOptions
from index.build.plan import BuildRun
from index.build.spool import RecordSpool
from index.geotiff import plan_tiles
from index.store import write_gallery
from index.torch_describer import TorchDescriber
from model.checkpoint import DEMO_CHECKPOINT, file_sha256, save_checkpoint
from model.config import ModelConfig
from model.network import ASANet
from model.runtime import Processes

TILE_M, STRIDE_M, GSD_M = 140.0, 70.0, 0.5


def write_raster(path: Path, tiles: int, seed: int = 0) -> None:
    """A square raster holding at least `tiles` tiles of TILE_M every STRIDE_M."""
    per_side = math.ceil(math.sqrt(tiles))
    side = int(((per_side - 1) * STRIDE_M + TILE_M) / GSD_M) + 1
    rng = np.random.default_rng(seed)
    blocks = rng.integers(0, 256, size=(3, side // 8 + 1, side // 8 + 1), dtype=np.uint8)
    pixels = np.repeat(np.repeat(blocks, 8, axis=1), 8, axis=2)[:, :side, :side]
    pixels = (
        (pixels.astype(np.int16) + rng.integers(-20, 20, size=pixels.shape)).clip(0, 255).astype(np.uint8)
    )
    profile = {
        "driver": "GTiff",
        "width": side,
        "height": side,
        "count": 3,
        "dtype": "uint8",
        "crs": "EPSG:2056",
        "transform": from_origin(2_600_000, 1_200_000, GSD_M, GSD_M),
        "tiled": True,
        "blockxsize": 256,
        "blockysize": 256,
        "compress": "jpeg",
        "photometric": "ycbcr",
    }
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(pixels)


def describer_for(model: str, size: int, folder: Path) -> TorchDescriber:
    if model == "demo":
        return TorchDescriber.from_checkpoint(DEMO_CHECKPOINT, "cpu")
    torch.manual_seed(0)
    path = save_checkpoint(
        folder / f"{model}.safetensors", ASANet(ModelConfig(backbone=model, img_size=size))
    )
    return TorchDescriber.from_checkpoint(path, "cpu")


def bench_model(
    model: str, size: int, raster: Path, tiles: int, batch: int, workers: int, folder: Path
) -> dict:
    describer = describer_for(model, size, folder)
    records = plan_tiles(raster, TILE_M, STRIDE_M)[:tiles]
    options = BuildOptions(view="satellite", batch_size=batch, workers=workers, partition_size=batch * 8)
    processes = Processes(rank=0, world_size=1, device=describer.device)
    images = torch.randn(batch, 3, describer.config.img_size, describer.config.img_size)
    describer.describe_batch(images)  # warm-up

    def bare() -> float:
        start = time.perf_counter()
        for _ in range(math.ceil(len(records) / batch)):
            describer.describe_batch(images)
        return len(records) / (time.perf_counter() - start)

    def build() -> float:
        with tempfile.TemporaryDirectory(dir=folder) as work:
            out = Path(work) / "index"  # never written: only the embedding stage runs
            spool = Path(work) / "records.sqlite"
            write_gallery(spool, records)
            spooled = RecordSpool(spool, len(records))
            run = BuildRun(out, spooled, describer, options, Path(work), processes, progress=False)
            start = time.perf_counter()
            embed_partitions(run)
            return len(records) / (time.perf_counter() - start)

    bare_rates, build_rates = [], []
    for _ in range(2):  # alternate, so that machine noise hits both alike
        bare_rates.append(bare())
        build_rates.append(build())
    bare_rate, build_rate = max(bare_rates), max(build_rates)
    return {
        "model": model,
        "img_size": describer.config.img_size,
        "tiles": len(records),
        "batch": batch,
        "workers": workers,
        "checkpoint_sha256": file_sha256(DEMO_CHECKPOINT) if model == "demo" else None,
        "bare_images_per_s": bare_rate,
        "build_tiles_per_s": build_rate,
        "ratio": build_rate / bare_rate,
        "bare_runs": bare_rates,
        "build_runs": build_rates,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["demo", "vit_small_fsra"])
    parser.add_argument("--size", type=int, default=256, help="input size of the non-demo models")
    parser.add_argument("--tiles", type=int, default=512, help="tiles for the demo model")
    parser.add_argument("--large-tiles", type=int, default=64, help="tiles for the other models (slow)")
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = {"machine": machine(), "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        raster = folder / "raster.tif"
        write_raster(raster, max(args.tiles, args.large_tiles))
        for model in args.models:
            tiles = args.tiles if model == "demo" else args.large_tiles
            run = bench_model(model, args.size, raster, tiles, args.batch, args.workers, folder)
            results["runs"].append(run)
            print(
                f"{model:>16} {run['img_size']} px  bare {run['bare_images_per_s']:7.1f} img/s  "
                f"build {run['build_tiles_per_s']:7.1f} tiles/s  ratio {run['ratio']:.3f}"
            )
    report(results, args.json)


if __name__ == "__main__":
    main()
