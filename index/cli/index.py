"""`asa-index build | info | query | merge`."""

from __future__ import annotations

import argparse
import json
from dataclasses import MISSING, fields
from pathlib import Path
from typing import TYPE_CHECKING

from index.arguments import NEAR_HELP, near_argument, positive_float, positive_int
from index.build.options import BuildOptions
from model.checkpoint import DEMO_CHECKPOINT
from model.errors import exit_code_of, warnings_in_one_line

if TYPE_CHECKING:
    from index.sources import Sources

PROG = "asa-index"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description="Build, inspect, query and merge gallery indexes."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    build = commands.add_parser(
        "build",
        help="embed a geo-tagged gallery into a new index directory",
        description="Embed a geo-tagged gallery into a new index directory.",
    )
    build.add_argument("--checkpoint", type=Path, default=DEMO_CHECKPOINT, help="default: the demo model")
    build.add_argument(
        "--out", type=Path, required=True, help="index directory to write (replaced atomically)"
    )
    build.add_argument("--view", **_from_options("view"))
    _add_source_options(build)
    _add_index_options(build)
    _add_embedding_options(build)

    info = commands.add_parser(
        "info",
        help="print an index's manifest and counts",
        description="Print an index's manifest and counts.",
    )
    info.add_argument("index", type=Path)
    info.add_argument("--json", action="store_true")

    query = commands.add_parser(
        "query", help="localize image(s) against an index", description="Localize image(s) against an index."
    )
    query.add_argument("index", type=Path)
    query.add_argument("images", type=Path, nargs="+")
    query.add_argument("--checkpoint", type=Path, default=DEMO_CHECKPOINT, help="default: the demo model")
    query.add_argument("--top-k", type=int, default=5)
    query.add_argument("--near", type=near_argument, help=NEAR_HELP)
    query.add_argument("--device", default="cpu")
    query.add_argument("--json", action="store_true", help="print GeoJSON FeatureCollections")

    merge = commands.add_parser(
        "merge",
        help="combine indexes built separately into one",
        description="Combine indexes built separately into one.",
    )
    merge.add_argument("out", type=Path)
    merge.add_argument("shards", type=Path, nargs="+")
    return parser


def _from_options(name: str, default: object = None) -> dict[str, object]:
    """argparse keywords from the BuildOptions field `name`: its help text and its default (or `default`, the
    same value as the command line spells it), shown in --help. A field without a default is required."""
    spec = next(f for f in fields(BuildOptions) if f.name == name)
    keywords = dict(spec.metadata)
    if spec.default is MISSING:
        return keywords | {"required": True}
    keywords["default"] = spec.default if default is None else default
    if keywords["default"] is not None:
        keywords["help"] += " (default: %(default)s)"
    return keywords


def _add_repeated_path(parser: argparse.ArgumentParser, flag: str, metavar: str, help_text: str) -> None:
    parser.add_argument(flag, type=Path, action="append", default=[], metavar=metavar, help=help_text)


def _add_source_options(build: argparse.ArgumentParser) -> None:
    _add_repeated_path(build, "--images", "DIR", "image folder (recursive); pair each with a --geotags table")
    _add_repeated_path(
        build, "--geotags", "CSV", "table with id (or path), lat, lon[, footprint] for the matching --images"
    )
    build.add_argument(
        "--geotiff", type=Path, nargs="+", default=[], metavar="FILE", help="orthomosaics to tile"
    )
    build.add_argument("--tile-size-m", type=positive_float, help="GeoTIFF tile side in ground metres")
    build.add_argument("--stride-m", type=positive_float, help="GeoTIFF tile stride (default: the tile size)")
    build.add_argument(
        "--scales",
        type=positive_float,
        nargs="+",
        default=[1.0],
        help="tile-size multipliers, e.g. 0.75 1 1.5",
    )
    build.add_argument("--max-nodata", type=float, default=0.5, help="skip tiles with more nodata than this")
    _add_repeated_path(
        build, "--flights", "DIR", "UAV flight-record folder (EXIF GPS/time, optional pose table)"
    )


def _add_index_options(build: argparse.ArgumentParser) -> None:
    build.add_argument("--index-key", **_from_options("factory"))
    build.add_argument("--auto", action="store_true", help="pick the index type by gallery size and budget")
    memory = _from_options("memory_budget", _memory_text(BuildOptions.memory_budget))
    build.add_argument("--memory-budget", **memory)
    build.add_argument("--trained-from", type=Path, **_from_options("trained_from"))
    build.add_argument("--train-size", type=positive_int, **_from_options("train_size"))


def _add_embedding_options(build: argparse.ArgumentParser) -> None:
    build.add_argument("--batch-size", type=int, **_from_options("batch_size"))
    build.add_argument("--partition-size", type=int, **_from_options("partition_size"))
    build.add_argument("--workers", type=int, **_from_options("workers"))
    build.add_argument("--device", default="auto", help="cpu, cuda, cuda:1 ... (default: cuda if available)")
    build.add_argument("--no-progress", action="store_true")


def _memory_text(size: int) -> str:
    """Bytes as --memory-budget spells them: 4294967296 -> '4G'."""
    for suffix, scale in (("T", 2**40), ("G", 2**30), ("M", 2**20), ("K", 2**10)):
        if size % scale == 0:
            return f"{size // scale}{suffix}"
    return str(size)


def run_build(args: argparse.Namespace) -> int:
    from index.build.runner import build_index

    _check_build_arguments(args)
    sources = _build_sources(args)
    options = _build_options(args)
    manifest = build_index(args.out, sources, args.checkpoint, options, args.device, not args.no_progress)
    if manifest is not None:
        print(
            f"{args.out}: {manifest.count} {manifest.view} vectors, {manifest.factory}, "
            f"{manifest.build_seconds:.1f} s"
        )
    return 0


def _check_build_arguments(args: argparse.Namespace) -> None:
    from index.errors import SourceError

    if len(args.images) != len(args.geotags):
        raise SourceError(
            f"{len(args.images)} --images but {len(args.geotags)} --geotags: give one table per folder"
        )
    if args.batch_size < 1 or args.workers < 0 or args.partition_size % args.batch_size:
        raise SourceError(
            "need --batch-size >= 1, --workers >= 0, --partition-size a multiple of --batch-size"
        )


def _build_sources(args: argparse.Namespace) -> Sources:
    from index.errors import SourceError
    from index.sources import GeoTiffOptions, Sources

    tiling = None
    if args.geotiff:
        if args.tile_size_m is None:
            raise SourceError("--geotiff needs --tile-size-m")
        tiling = GeoTiffOptions(
            args.tile_size_m, args.stride_m or args.tile_size_m, tuple(args.scales), args.max_nodata
        )
    sources = Sources(
        list(zip(args.images, args.geotags, strict=True)), list(args.geotiff), tiling, list(args.flights)
    )
    if not (sources.images or sources.geotiffs or sources.flights):
        raise SourceError("no source: give --images DIR --geotags CSV, --geotiff FILE..., or --flights DIR")
    return sources


def _build_options(args: argparse.Namespace) -> BuildOptions:
    from index.faiss_index import parse_memory
    from index.store import read_manifest

    factory = "auto" if args.auto else args.index_key
    if args.trained_from is not None:
        factory = read_manifest(args.trained_from).factory
    return BuildOptions(
        view=args.view,
        factory=factory,
        memory_budget=parse_memory(args.memory_budget),
        batch_size=args.batch_size,
        workers=args.workers,
        partition_size=args.partition_size,
        trained_from=args.trained_from,
        train_size=args.train_size,
    )


def format_info(manifest: dict, path: Path) -> str:
    recall = manifest.get("recall")
    if recall:
        recall_text = f"@1 {recall['at_1']:.3f}  @10 {recall['at_10']:.3f} on {recall['queries']} queries"
    else:
        recall_text = "exact search" if manifest["factory"] == "Flat" else "not measured"
    model = manifest["model"]
    lines = [
        f"index      {path}",
        f"view       {manifest['view']}  ({manifest['count']} vectors, {manifest['dim']}-d, "
        f"{manifest['metric']})",
        f"factory    {manifest['factory']}  search params {manifest['search_params'] or '-'}"
        + (f"  trained on {manifest['train_vectors']}" if manifest.get("train_vectors") else ""),
        f"recall     {recall_text}",
        *(
            ["vectors    float16 store (vectors.f16.npy): candidates re-ranked exactly"]
            if manifest["vector_store"]
            else []
        ),
        f"checkpoint {manifest['checkpoint_sha256']}  ({model['backbone']}, {model['img_size']} px, "
        f"K={model['num_parts']})",
        f"built      {manifest['built_at']} in {manifest['build_seconds']:.1f} s",
        *(f"source     {s}" for s in manifest["sources"]),
        *(
            f"features   {f['name']}: {f['keypoints']} keypoints, {f['dim']}-d  {f['settings']}"
            for f in manifest.get("local_features", [])
        ),
    ]
    return "\n".join(lines)


def run_info(args: argparse.Namespace) -> int:
    from index.gallery import GalleryIndex

    index = GalleryIndex.open(args.index)
    manifest = index.manifest.model_dump(mode="json")
    index.close()
    print(json.dumps(manifest, indent=2) if args.json else format_info(manifest, args.index))
    return 0


def run_query(args: argparse.Namespace) -> int:
    from index.errors import IndexConfigError
    from index.gallery import GalleryIndex, Near
    from index.geojson import print_results
    from index.query import localize_files
    from index.torch_describer import TorchDescriber

    if args.top_k < 1:
        raise IndexConfigError(f"--top-k must be >= 1, got {args.top_k}")
    missing = [str(p) for p in args.images if not p.is_file()]
    if missing:
        raise IndexConfigError(f"image(s) not found: {', '.join(missing)}")
    describer = TorchDescriber.from_checkpoint(args.checkpoint, args.device)
    index = GalleryIndex.open(args.index, describer.checkpoint_sha256)
    near = Near(*args.near) if args.near else None
    results = localize_files(describer, index, [str(p) for p in args.images], args.top_k, near)
    print_results(args.images, results, args.json)
    index.close()
    return 0


def run_merge(args: argparse.Namespace) -> int:
    from index.merge import merge_indexes

    manifest = merge_indexes(args.out, args.shards)
    carried = "".join(f", {f.name} features" for f in manifest.local_features)
    print(f"{args.out}: {manifest.count} vectors from {len(args.shards)} shards{carried}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handler = {"build": run_build, "info": run_info, "query": run_query, "merge": run_merge}[args.command]
    warnings_in_one_line(PROG)
    return exit_code_of(PROG, lambda: handler(args))


if __name__ == "__main__":
    raise SystemExit(main())
