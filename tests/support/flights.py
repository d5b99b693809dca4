"""A synthetic flight over seed 13's world and a gallery of that world's orthomosaic (one place, one
flight, 140 m tiles every `stride_m`): what the tracking tests run on."""

from __future__ import annotations

from pathlib import Path


def flight_world(root: Path, *flight_args: str, size: int = 128, stride_m: float = 140) -> Path:
    """ROOT/set (asa-synth with `flight_args`, its world as set/w.tif) and ROOT/index; returns ROOT."""
    from index.cli.index import main as index_main
    from synth.cli.synth import main as synth_main

    world = root / "set" / "w.tif"
    args = ["--out", str(root / "set"), "--seed", "13", "--train-locations", "0", "--test-locations", "1"]
    args += ["--distractors", "0", "--views", "1", "--size", str(size), "--flights", "1", "--quiet"]
    assert synth_main([*args, *flight_args, "--export-world", str(world)]) == 0
    build = [
        "build",
        "--view",
        "satellite",
        "--out",
        str(root / "index"),
        "--no-progress",
        "--geotiff",
        str(world),
    ]
    assert index_main([*build, "--tile-size-m", "140", "--stride-m", f"{stride_m:g}"]) == 0
    return root
