"""Soak: a local `asa-serve` under concurrent /localize clients and live tracks, with the satellite index
rebuilt in place and reloaded every minute, for ten minutes.

Setup: an asa-synth region (24 places, 24 distractors, 2 drone views each, 160 px), its satellite gallery
indexed twice (all of it, and without its distractors: two builds to alternate between) with the demo
model. The server: one worker, micro-batched, the default queue and timeouts.

Load, all at once:
- `--localize-clients` clients posting held-out drone views to /localize in a loop;
- `--track-clients` clients each opening a live track, posting `--frames` frames (the drone views in turn,
  one every simulated second, `verify=false`: the filter and the Kalman track, not the matcher), reading
  the trajectory and the NMEA fix, deleting the track, and starting again;
- every `--reload-every` seconds the other build published over the served directory (as `asa-index
  build` publishes: a staged copy swapped in atomically) and `POST /admin/reload`.
Every answer that is not the one asked for (2xx, and `reloaded` after a republish) counts as a failure,
as does any transport error. The server's resident set is sampled every 5 s. Its drift is the median of
the last minute against the median of the first minute after `--warm-up` seconds (a steady growth shows,
the moment of a reload, when the old and the new build are both open, does not); the peak after the
warm-up is reported beside it.

Usage: python bench/soak.py [--seconds 600] [--json bench/results/soak.json]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
from common import machine, proc_memory_mb, report

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from index.build.options import BuildOptions  # noqa: E402
from index.build.runner import build_index  # noqa: E402
from index.publish import publish_directory  # noqa: E402
from index.sources import Sources  # noqa: E402
from model.checkpoint import DEMO_CHECKPOINT  # noqa: E402
from synth.writer import SynthConfig, generate  # noqa: E402


@dataclass
class Tally:
    requests: dict[str, int] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    reloads: int = 0

    def count(self, kind: str, ok: bool, what: str) -> None:
        self.requests[kind] = self.requests.get(kind, 0) + 1
        if not ok:
            self.failures.append(f"{kind}: {what}")


def prepare(folder: Path) -> tuple[list[Path], list[bytes]]:
    """The region, its two satellite builds and the query bodies."""
    region = folder / "region"
    generate(
        SynthConfig(region, seed=5, train_locations=0, test_locations=24, distractors=24, views=2, size=160),
        progress=False,
    )
    gallery = region / "test" / "gallery_satellite"
    without = folder / "without-distractors"
    for place in gallery.iterdir():
        if (region / "test" / "query_drone" / place.name).is_dir():
            shutil.copytree(place, without / place.name)
    builds = []
    for name, images in (("all", gallery), ("fewer", without)):
        out = folder / f"build-{name}"
        sources = Sources(images=[(images, region / "geotags.csv")])
        build_index(out, sources, DEMO_CHECKPOINT, BuildOptions(view="satellite", workers=0), "cpu", False)
        builds.append(out)
    bodies = [p.read_bytes() for p in sorted((region / "test" / "query_drone").rglob("*.jpeg"))]
    return builds, bodies


def start_server(index: Path, port: int) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    command = [
        sys.executable,
        "-m",
        "service.cli.serve",
        "--satellite-index",
        str(index),
        "--port",
        str(port),
    ]
    job = subprocess.Popen(
        [*command, "--log-level", "warning"],
        env=env,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                return job
        except httpx.HTTPError:
            time.sleep(0.3)
    job.kill()
    raise RuntimeError("asa-serve did not become ready")


async def localize_client(
    http: httpx.AsyncClient, bodies: list[bytes], tally: Tally, until: float, n: int
) -> None:
    i = n
    while time.monotonic() < until:
        await request(tally, "localize", http.post("/localize", content=bodies[i % len(bodies)]), 200)
        i += 1


async def track_client(
    http: httpx.AsyncClient, bodies: list[bytes], tally: Tally, until: float, frames: int, n: int
) -> None:
    i = n
    while time.monotonic() < until:
        opened = await request(tally, "open track", http.post("/tracks"), 201)
        if opened is None:
            continue
        track = opened.json()["id"]
        for t in range(frames):
            frame = http.post(
                f"/tracks/{track}/frames",
                params={"time_s": t, "verify": "false"},
                content=bodies[i % len(bodies)],
            )
            await request(tally, "frame", frame, 200)
            i += 1
        await request(tally, "trajectory", http.get(f"/tracks/{track}"), 200)
        await request(tally, "nmea", http.get(f"/tracks/{track}/nmea"), 200)
        await request(tally, "close track", http.delete(f"/tracks/{track}"), 204)


async def reloader(
    http: httpx.AsyncClient, served: Path, builds: list[Path], tally: Tally, until: float, every_s: float
) -> None:
    turn = 1
    while time.monotonic() + every_s < until:
        await asyncio.sleep(every_s)
        await asyncio.to_thread(republish, builds[turn % 2], served)
        answer = await request(tally, "reload", http.post("/admin/reload"), 200)
        if answer is not None and answer.json()["reloaded"] != ["satellite"]:
            tally.failures.append(f"reload: {answer.json()['reloaded']} reloaded, not the satellite index")
        tally.reloads += 1
        turn += 1


def republish(build: Path, served: Path) -> None:
    """A copy of `build` published over `served` as a rebuild publishes (staged, swapped in atomically)."""
    staging = served.parent / f".{served.name}.soak"
    shutil.rmtree(staging, ignore_errors=True)
    shutil.copytree(build, staging)
    publish_directory(staging, served)


async def request(tally: Tally, kind: str, call, expected: int) -> httpx.Response | None:
    try:
        response = await call
    except httpx.HTTPError as exc:
        tally.count(kind, False, f"{type(exc).__name__}: {exc}")
        return None
    ok = response.status_code == expected
    tally.count(kind, ok, f"{response.status_code} {response.text[:200]}")
    return response if ok else None


async def sample_rss(pid: int, samples: list[tuple[float, float]], until: float, started: float) -> None:
    while time.monotonic() < until:
        samples.append((time.monotonic() - started, proc_memory_mb("VmRSS", pid)))
        await asyncio.sleep(5)


async def soak(url: str, pid: int, served: Path, builds: list[Path], bodies: list[bytes], args) -> dict:
    tally, samples = Tally(), []
    started = time.monotonic()
    until = started + args.seconds
    limits = httpx.Limits(max_connections=64, max_keepalive_connections=64)
    async with httpx.AsyncClient(base_url=url, timeout=120, limits=limits) as http:
        await asyncio.gather(
            *(localize_client(http, bodies, tally, until, n) for n in range(args.localize_clients)),
            *(
                track_client(http, bodies, tally, until, args.frames, 7 * n)
                for n in range(args.track_clients)
            ),
            reloader(http, served, builds, tally, until, args.reload_every),
            sample_rss(pid, samples, until, started),
        )
    return {
        "seconds": args.seconds,
        "requests": tally.requests,
        "total_requests": sum(tally.requests.values()),
        "failures": len(tally.failures),
        "failure_examples": tally.failures[:10],
        "reloads": tally.reloads,
        "rss_mb": [[round(t, 1), round(rss, 1)] for t, rss in samples],
        **rss_figures(samples, args.warm_up),
    }


def rss_figures(samples: list[tuple[float, float]], warm_up_s: float) -> dict:
    """The steady drift and the peak of the resident set after the warm-up (see the module doc)."""
    after = [(t, rss) for t, rss in samples if t >= warm_up_s]
    if len(after) < 2:
        return {"rss_drift": None}
    end = after[-1][0]
    first = statistics.median(rss for t, rss in after if t < after[0][0] + 60)
    last = statistics.median(rss for t, rss in after if t > end - 60)
    return {
        "rss_first_minute_mb": round(first, 1),
        "rss_last_minute_mb": round(last, 1),
        "rss_drift": round((last - first) / first, 4),
        "rss_peak_mb": round(max(rss for _, rss in after), 1),
        "rss_peak_over_first": round(max(rss for _, rss in after) / first - 1, 4),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=600)
    parser.add_argument("--warm-up", type=float, default=60, help="seconds before the RSS drift counts")
    parser.add_argument("--localize-clients", type=int, default=4)
    parser.add_argument("--track-clients", type=int, default=2)
    parser.add_argument("--frames", type=int, default=30, help="frames per live track")
    parser.add_argument("--reload-every", type=float, default=60)
    parser.add_argument("--port", type=int, default=8766)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        builds, bodies = prepare(folder)
        served = folder / "served"
        shutil.copytree(builds[0], served)
        job = start_server(served, args.port)
        try:
            result = asyncio.run(soak(f"http://127.0.0.1:{args.port}", job.pid, served, builds, bodies, args))
        finally:
            job.terminate()
            job.wait(timeout=60)
    results = {"machine": machine(), "soak": result}
    report(results, args.json)
    print(
        f"soak {result['seconds']:.0f} s: {result['total_requests']} requests {result['requests']}, "
        f"{result['failures']} failures, {result['reloads']} reloads; RSS {result['rss_first_minute_mb']} MB "
        f"after the warm-up, {result['rss_last_minute_mb']} MB in the last minute "
        f"({result['rss_drift']:+.1%}), peak {result['rss_peak_mb']} MB"
    )


if __name__ == "__main__":
    main()
