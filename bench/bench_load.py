"""Serving load: throughput and latency of a running `asa-serve` under concurrent clients.

For each model (the demo model, and `vit_small_fsra` at 256 px with random weights) the script builds a
small satellite index from an asa-synth region, starts `asa-serve` twice — micro-batched
(max_batch_size 16, max_wait_ms 5) and one forward per request (max_batch_size 1) — and drives each with
concurrency 1, 4, 16 and 64 (asyncio + httpx, raw-body POST /localize of held-out drone views). It reports
requests/s, p50/p95/p99 latency and errors, next to the offline ceiling: `describe()` on ready tensors at
batch 16 in one process. The server's queue timeout is raised to 600 s so that slow points measure
throughput, not the 503 back-pressure. Client and server share this machine's cores, so the client's own
cost is part of what is measured. `--soak S` adds an S-second run at concurrency 16 on the demo model with
the server's RSS at start and end.

Usage: python bench/bench_load.py [--models demo vit_small_fsra] [--requests 64] [--soak 300] [--json OUT]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import torch
from common import machine, proc_memory_mb, report

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from index.build.options import BuildOptions  # noqa: E402
from index.build.runner import build_index  # noqa: E402
from index.sources import Sources  # noqa: E402
from index.torch_describer import TorchDescriber  # noqa: E402
from model.checkpoint import DEMO_CHECKPOINT, save_checkpoint  # noqa: E402
from model.config import ModelConfig  # noqa: E402
from model.network import ASANet  # noqa: E402
from synth.writer import SynthConfig, generate  # noqa: E402

MODES = {
    "batched": ["--max-batch-size", "16", "--max-wait-ms", "5"],
    "per-request": ["--max-batch-size", "1", "--max-wait-ms", "0"],
}


def checkpoint_for(model: str, folder: Path) -> Path:
    if model == "demo":
        return DEMO_CHECKPOINT
    torch.manual_seed(0)
    return save_checkpoint(folder / f"{model}.safetensors", ASANet(ModelConfig(backbone=model, img_size=256)))


def offline_ceiling(checkpoint: Path, batch: int = 16, rounds: int = 3) -> float:
    describer = TorchDescriber.from_checkpoint(checkpoint, "cpu")
    size = describer.config.img_size
    images = torch.randn(batch, 3, size, size)
    describer.describe_batch(images)
    best = 0.0
    for _ in range(rounds):
        start = time.perf_counter()
        describer.describe_batch(images)
        best = max(best, batch / (time.perf_counter() - start))
    return best


def rss_mb(pid: int) -> float:
    return proc_memory_mb("VmRSS", pid)


class Server:
    def __init__(self, checkpoint: Path, index: Path, mode: str, port: int) -> None:
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        self.job = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "service.cli.serve",
                "--checkpoint",
                str(checkpoint),
                "--satellite-index",
                str(index),
                "--port",
                str(port),
                "--log-level",
                "warning",
                "--queue-size",
                "256",
                "--request-timeout-s",
                "600",
                *MODES[mode],
            ],
            env=env,
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        self.url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.url + "/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.3)
        raise RuntimeError("server did not become ready")

    def stage_means_ms(self) -> dict[str, float]:
        sums, counts = {}, {}
        for line in httpx.get(self.url + "/metrics", timeout=10).text.splitlines():
            for kind, store in (("_sum", sums), ("_count", counts)):
                prefix = f'asa_stage_seconds{kind}{{stage="'
                if line.startswith(prefix):
                    store[line[len(prefix) :].split('"')[0]] = float(line.split()[-1])
        return {s: 1000 * sums[s] / counts[s] for s in sums if counts.get(s)}

    def stop(self) -> None:
        self.job.terminate()
        self.job.wait(timeout=60)


async def drive(url: str, bodies: list[bytes], concurrency: int, requests: int, seconds: float = 0) -> dict:
    """`concurrency` clients post until `requests` are done (or `seconds` have passed, for the soak)."""
    latencies: list[float] = []
    errors = 0
    issued = 0
    stop_at = time.perf_counter() + seconds if seconds else None

    async def client(http: httpx.AsyncClient) -> None:
        nonlocal errors, issued
        while (issued < requests) if stop_at is None else (time.perf_counter() < stop_at):
            body = bodies[issued % len(bodies)]
            issued += 1
            start = time.perf_counter()
            try:
                response = await http.post("/localize", content=body)
                ok = response.status_code == 200
            except httpx.HTTPError:
                ok = False
            latencies.append(time.perf_counter() - start)
            errors += not ok

    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, timeout=300, limits=limits) as http:
        await http.post("/localize", content=bodies[0])  # warm the connection path
        started = time.perf_counter()
        await asyncio.gather(*(client(http) for _ in range(concurrency)))
        elapsed = time.perf_counter() - started
    q = statistics.quantiles(latencies, n=100)
    return {
        "concurrency": concurrency,
        "requests": len(latencies),
        "errors": errors,
        "requests_per_s": len(latencies) / elapsed,
        "p50_ms": 1000 * q[49],
        "p95_ms": 1000 * q[94],
        "p99_ms": 1000 * q[98],
    }


def prepare(folder: Path) -> tuple[Path, list[bytes]]:
    region = folder / "region"
    generate(
        SynthConfig(region, seed=5, train_locations=0, test_locations=24, distractors=24, views=2, size=160),
        progress=False,
    )
    bodies = [p.read_bytes() for p in sorted((region / "test" / "query_drone").rglob("*.jpeg"))]
    return region, bodies


def bench_model(model: str, region: Path, bodies: list[bytes], folder: Path, args, port: int) -> dict:
    checkpoint = checkpoint_for(model, folder)
    index = folder / f"index-{model}"
    sources = Sources(images=[(region / "test" / "gallery_satellite", region / "geotags.csv")])
    build_index(index, sources, checkpoint, BuildOptions(view="satellite", workers=0), "cpu", progress=False)
    ceiling = offline_ceiling(checkpoint)
    result = {"model": model, "offline_ceiling_images_per_s": ceiling, "modes": {}}
    requests = args.requests if model == "demo" else args.large_requests
    for mode in MODES:
        server = Server(checkpoint, index, mode, port)
        try:
            runs = [asyncio.run(drive(server.url, bodies, c, max(requests, 2 * c))) for c in args.concurrency]
            result["modes"][mode] = {"runs": runs, "stage_mean_ms": server.stage_means_ms()}
        finally:
            server.stop()
        for run in runs:
            print(
                f"{model:>15} {mode:>11} c={run['concurrency']:<3} {run['requests_per_s']:7.1f} req/s "
                f"({run['requests_per_s'] / ceiling:.2f} of ceiling {ceiling:.1f})  p50 {run['p50_ms']:7.1f} "
                f"p95 {run['p95_ms']:7.1f} p99 {run['p99_ms']:7.1f} ms  errors {run['errors']}"
            )
    return result


def soak(region: Path, bodies: list[bytes], folder: Path, seconds: float, port: int) -> dict:
    index = folder / "index-demo"
    server = Server(DEMO_CHECKPOINT, index, "batched", port)
    try:
        asyncio.run(drive(server.url, bodies, 16, 200))  # reach a steady state first
        start_rss = rss_mb(server.job.pid)
        run = asyncio.run(drive(server.url, bodies, 16, 0, seconds=seconds))
        end_rss = rss_mb(server.job.pid)
    finally:
        server.stop()
    print(
        f"soak {seconds:.0f} s at c=16: {run['requests']} requests, {run['errors']} errors, "
        f"RSS {start_rss:.0f} -> {end_rss:.0f} MB"
    )
    return {"seconds": seconds, **run, "rss_start_mb": start_rss, "rss_end_mb": end_rss}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["demo", "vit_small_fsra"])
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--requests", type=int, default=256, help="requests per point (demo model)")
    parser.add_argument("--large-requests", type=int, default=48, help="requests per point (other models)")
    parser.add_argument("--soak", type=float, default=0, help="seconds of soak at concurrency 16 (demo)")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = {"machine": machine(), "models": []}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        region, bodies = prepare(folder)
        for model in args.models:
            results["models"].append(bench_model(model, region, bodies, folder, args, args.port))
        if args.soak:
            if "demo" not in args.models:
                bench_model("demo", region, bodies, folder, args, args.port)
            results["soak"] = soak(region, bodies, folder, args.soak, args.port)
    report(results, args.json)


if __name__ == "__main__":
    main()
