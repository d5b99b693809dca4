"""Flights over a gallery of a million tiles against the same flights over their world alone (issue 30).

The world: an asa-synth city exported as an orthomosaic and cut into 140 m tiles every 35 m (13,225 tiles,
bench_scale's base), with flights rendered over it (`asa-synth --flights`, same seed and places: the same
world). The large gallery: that world as replica 0 among look-alike replicas of its real descriptors
(bench_scale's generator and build, `--auto` at 4 GiB: a compressed index with its vector store), placed
side by side on the ground, `--vectors` tiles in all. Both galleries hold the world's real descriptors at
the world's positions; the large one has a million look-alikes besides.

For each flight, without verification (the look-alikes have no pixels to verify against):
- recorded (`asa-track --no-refine`'s path): the frames described once, then per gallery the states
  (`GalleryStates.for_frames`: every item of the world; around the candidates in the large gallery) and
  their scores, and the forward-backward grid filter;
- live (`/tracks`' path, `verify=false`): every frame through a `LiveTrack` over the world's states
  (loaded once, as the server does) or over the large gallery (`LargeGallery`: states per frame).
Reported: the fused (recorded) and live errors in metres, and the milliseconds per frame of each part;
the cost per frame includes describing the frame (the same for both galleries: the flight's frames in
batches for a recorded flight, one by one for a live track, as `/tracks` receives them). Beside them, the
errors of a live track over the large gallery that holds every state of the recorded pass from its first
frame (it knows the flight's future candidates, so it is no live method): what forward filtering alone can
do among the look-alikes, whatever states it follows. For each live run, the frame from which it stays within
SETTLED_M of the truth and its errors from there on.

Usage: python bench/tracking_scale.py --world-index DIR --flights DIR --large DIR [--vectors 1000000]
       [--json OUT]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from bench_scale import Base, GeneratedGallery, build
from common import machine, report

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from index.build.options import BuildOptions  # noqa: E402
from index.describer import describe_files  # noqa: E402
from index.faiss_index import parse_memory  # noqa: E402
from index.gallery import GalleryIndex  # noqa: E402
from index.torch_describer import TorchDescriber  # noqa: E402
from locate.flight import read_frames, track_flight  # noqa: E402
from locate.grid import MotionModel  # noqa: E402
from locate.live import LiveTrack  # noqa: E402
from locate.posterior import DEFAULT_TEMPERATURE  # noqa: E402
from locate.states import GalleryStates, LargeGallery  # noqa: E402
from model.checkpoint import DEMO_CHECKPOINT  # noqa: E402
from model.metres import geodesic_m, metre_errors  # noqa: E402
from model.poses import POSES_FILE  # noqa: E402

MOTION = MotionModel()
SETTLED_M = 200.0  # a live track has found its place when it stays this close


def recorded(index: GalleryIndex, descriptors: np.ndarray, flight) -> dict:
    started = time.perf_counter()
    states = GalleryStates.for_frames(index, descriptors)
    scores = states.scores(descriptors)
    scored = time.perf_counter()
    estimates = track_flight(states.latlon, scores, flight.times_s, DEFAULT_TEMPERATURE, MOTION)
    done = time.perf_counter()
    n = len(descriptors)
    return {
        "states": len(states),
        "fused": metre_errors(estimates["fused"], flight.truth),
        "ms_per_frame": {
            "states_and_scores": 1000 * (scored - started) / n,
            "grid": 1000 * (done - scored) / n,
        },
    }


def live(gallery: GalleryStates | LargeGallery, descriptors: np.ndarray, flight) -> dict:
    track = LiveTrack(gallery, MOTION, DEFAULT_TEMPERATURE, max_frames=len(descriptors))
    fixes, sizes = [], []
    started = time.perf_counter()
    for descriptor, t in zip(descriptors, flight.times_s, strict=True):
        fix = track.step(descriptor, None, float(t))
        fixes.append((fix.lat, fix.lon))
        sizes.append(len(track.gallery))
    seconds = time.perf_counter() - started
    return {
        "errors": metre_errors(np.array(fixes), flight.truth),
        **settling(np.array(fixes), flight.truth),
        "states_per_frame": float(np.mean(sizes)),
        "ms_per_step": 1000 * seconds / len(descriptors),
    }


def settling(fixes: np.ndarray, truth: np.ndarray) -> dict:
    """The first frame (1-based) from which every live fix is within SETTLED_M of the truth, and the
    errors from there on: among look-alikes a forward filter is lost until the frames tell the true
    place apart, whatever states it holds; after that it should be as good as over the world alone."""
    metres = geodesic_m(fixes, truth)
    beyond = np.flatnonzero(metres > SETTLED_M)
    first = int(beyond[-1]) + 1 if len(beyond) else 0
    settled = metre_errors(fixes[first:], truth[first:]) if first < len(fixes) else None
    return {"settled_frame": first + 1 if settled else None, "settled_errors": settled}


def settled_median(run: dict) -> str:
    return "-" if run["settled_errors"] is None else f"{run['settled_errors']['median_m']:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world-index", type=Path, required=True)
    parser.add_argument("--flights", type=Path, required=True, help="the folder of the world's flight-NN")
    parser.add_argument("--large", type=Path, required=True, help="the large gallery (built if absent)")
    parser.add_argument("--vectors", type=int, default=1_000_000)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    if not (args.large / "manifest.json").is_file():
        gallery = GeneratedGallery(Base.of_index(args.world_index), args.vectors)
        options = BuildOptions(view="satellite", factory="auto", memory_budget=parse_memory("4G"))
        build(args.large, gallery, options)
    describer = TorchDescriber.from_checkpoint(DEMO_CHECKPOINT, "cpu")
    world, large = GalleryIndex.open(args.world_index), GalleryIndex.open(args.large)
    world_states = GalleryStates.of(world)  # what a server loads once for its live tracks
    results = {"machine": machine(), "world": len(world), "large": len(large), "flights": {}}
    for folder in sorted(p for p in args.flights.iterdir() if p.is_dir()):
        flight = read_frames(folder, folder / POSES_FILE)
        started = time.perf_counter()
        descriptors = describe_files(describer, [str(p) for p in flight.paths])
        describe_ms = 1000 * (time.perf_counter() - started) / len(flight.paths)
        started = time.perf_counter()
        for path in flight.paths:  # a live track's frames arrive one by one: described at batch 1
            describe_files(describer, [str(path)])
        one_ms = 1000 * (time.perf_counter() - started) / len(flight.paths)
        row = {"frames": len(flight.paths), "describe_ms_per_frame": describe_ms}
        row["describe_ms_batch_1"] = one_ms
        for name, index, gallery in (("world", world, world_states), ("large", large, LargeGallery(large))):
            row[name] = {
                "recorded": recorded(index, descriptors, flight),
                "live": live(gallery, descriptors, flight),
            }
        # The live filter's own limit over the look-alikes: a live track that holds, from its first frame,
        # every state the recorded pass holds (the flight's future candidates too: not a live method).
        held = GalleryStates.for_frames(large, descriptors)
        over_all = live(held, descriptors, flight)
        row["large"]["live_over_all_states"] = {k: over_all[k] for k in ("errors", "settled_frame")}
        for kind, described, cost in (
            ("recorded", describe_ms, lambda r: sum(r["recorded"]["ms_per_frame"].values())),
            ("live", one_ms, lambda r: r["live"]["ms_per_step"]),
        ):
            row[f"{kind}_cost_ratio"] = (described + cost(row["large"])) / (described + cost(row["world"]))
        results["flights"][folder.name] = row
        w, g = row["world"], row["large"]
        print(
            f"{folder.name}: fused median {w['recorded']['fused']['median_m']:.1f} / "
            f"{g['recorded']['fused']['median_m']:.1f} m, p95 {w['recorded']['fused']['p95_m']:.1f} / "
            f"{g['recorded']['fused']['p95_m']:.1f} m (world / large); live median "
            f"{w['live']['errors']['median_m']:.1f} / {g['live']['errors']['median_m']:.1f} m (holding all "
            f"the flight's states: {g['live_over_all_states']['errors']['median_m']:.1f} m); settled at "
            f"frame {w['live']['settled_frame']} / {g['live']['settled_frame']} (all states: "
            f"{g['live_over_all_states']['settled_frame']}), then median "
            f"{settled_median(w['live'])} / {settled_median(g['live'])} m; cost ratio "
            f"recorded {row['recorded_cost_ratio']:.2f}, live {row['live_cost_ratio']:.2f}"
        )
    report(results, args.json)


if __name__ == "__main__":
    main()
