"""`asa-synth` throughput against the size of the world: places/s for sets of N training places.

Each size runs `synth.writer.generate` in a fresh child process (so peak RSS is its own) with only training
places, and reports wall time, places/s and the phases: building the world (city plan and ground raster),
cutting ground patches, rendering views, JPEG encoding, and the rest (writing files, bookkeeping). Phases
are timed in-process, so they are exact with one worker; with more they cover the parent only. CPU seconds
(the child's and its workers') are reported beside wall time: on a shared machine they are the steadier
figure.

Usage: python bench/bench_synth.py [--places 200 800 3200] [--views 2] [--size 160] [--workers 1]
       [--seed 0] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from common import machine, report

PHASES = {  # phase -> (module, attribute) wrapped with a timer in the child
    "world": ("synth.writer", "load_world"),
    "ground_patch": ("synth.world", "World.patch"),
    "render": ("synth.writer", "render_view"),
    "jpeg": ("synth.writer", "_jpeg"),
}


def _timed(fn, totals: dict[str, float], name: str):
    def wrapper(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[name] += time.perf_counter() - start

    return wrapper


def _install_timers(totals: dict[str, float]) -> None:
    import importlib

    for name, (module, attribute) in PHASES.items():
        owner = importlib.import_module(module)
        *path, leaf = attribute.split(".")
        for part in path:
            owner = getattr(owner, part)
        setattr(owner, leaf, _timed(getattr(owner, leaf), totals, name))


def run_one(places: int, views: int, size: int, workers: int, seed: int) -> dict[str, Any]:
    """Generate one set in this process; wall time, phases and peak RSS (this process and its workers)."""
    from synth.writer import SynthConfig, generate

    totals: dict[str, float] = defaultdict(float)
    _install_timers(totals)
    with tempfile.TemporaryDirectory(prefix="bench-synth-") as out:
        config = SynthConfig(
            out=Path(out),
            seed=seed,
            train_locations=places,
            test_locations=0,
            distractors=0,
            views=views,
            size=size,
            workers=workers,
        )
        start = time.perf_counter()
        generate(config, progress=False)
        wall = time.perf_counter() - start
    usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    cpu = sum(u.ru_utime + u.ru_stime for u in usage)  # less disturbed by other load than wall time
    phases = {name: round(totals[name], 3) for name in PHASES}
    phases["other"] = round(wall - sum(phases.values()), 3)
    return {
        "places": places,
        "wall_s": round(wall, 3),
        "places_per_s": round(places / wall, 3),
        "cpu_s": round(cpu, 3),
        "places_per_cpu_s": round(places / cpu, 3),
        "peak_rss_mib": round(max(u.ru_maxrss for u in usage) / 1024, 1),
        "phases_s": phases,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--places", type=int, nargs="+", default=[200, 800, 3200])
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--size", type=int, default=160)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--one", action="store_true", help=argparse.SUPPRESS)  # child mode
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_one(args.places[0], args.views, args.size, args.workers, args.seed)))
        return
    rows = []
    for places in args.places:
        argv = [sys.executable, __file__, "--one", "--places", str(places), "--views", str(args.views)]
        argv += ["--size", str(args.size), "--workers", str(args.workers), "--seed", str(args.seed)]
        row = json.loads(subprocess.run(argv, check=True, capture_output=True, text=True).stdout)
        print(json.dumps(row), flush=True)
        rows.append(row)
    settings = {"views": args.views, "size": args.size, "workers": args.workers, "seed": args.seed}
    report({"machine": machine(), "settings": settings, "results": rows}, args.json)


if __name__ == "__main__":
    main()
