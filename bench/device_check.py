"""The prepared GPU check (issue 16), run by `bench/device_check.sh`: the CUDA paths that a CPU machine
cannot exercise, each a pass / fail check with its figures, all in one JSON.

(a) describe on CUDA vs CPU: the demo model on 8 seeded random images. Tolerance: each descriptor's
    cosine to the CPU one >= 0.999 and max |difference| <= 2e-3 (cuDNN may run the patchify convolution in
    TF32, ~1e-3 relative), and the same nearest neighbour among the 8 for every image.
(b) 30 AMP (float16 + grad scaler) training steps of the paper's model (`configs/asa-u1652-vits-256.yaml`,
    random weights) through `asa-train` on a generated asa-synth set: every epoch's loss finite, the last
    epoch's below the first's.
(c) DDP with nccl: `torchrun` one process, and two where two GPUs are visible, one epoch each.
(d) `asa-serve` with ASA_DEVICE=cuda on a generated region: throughput at concurrency 16 with
    micro-batching (max_batch_size 16) vs one forward per request (max_batch_size 1); goal ratio > 1.
(e) `asa-export onnx` and its descriptors on onnxruntime's CUDA execution provider when present (else the
    CPU one, saying so) vs torch: max |difference| <= --onnx-tolerance (1e-4 on the CPU provider; the CUDA
    provider gets 2e-3, for TF32 as in (a)).

Without CUDA, (a)-(d) are skipped with the reason and (e) runs on the CPU. Exit 1 when a check fails.
Usage: python bench/device_check.py --json OUT.json [--onnx-tolerance 1e-4] [--work DIR]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_load import drive  # noqa: E402 - the load generator of the serving benchmark

from model.checkpoint import DEMO_CHECKPOINT, load_checkpoint  # noqa: E402
from model.export import nearest_other  # noqa: E402

Result = dict[str, Any]
PYTHON = sys.executable


def skipped(reason: str) -> Result:
    return {"status": "skipped", "reason": reason}


def verdict(ok: bool, **figures: Any) -> Result:
    return {"status": "passed" if ok else "failed", **figures}


def run(command: list[str], timeout: float, **kwargs: Any) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), **kwargs.pop("env", {})}
    return subprocess.run(
        command, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout, **kwargs
    )


def tail(process: subprocess.CompletedProcess) -> str:
    return (process.stderr or process.stdout)[-600:]


# --- (a) ---------------------------------------------------------------------------------------------------
def describe_parity() -> Result:
    model = load_checkpoint(DEMO_CHECKPOINT).eval()
    size = model.config.img_size
    images = torch.randn(8, 3, size, size, generator=torch.Generator().manual_seed(0))
    cpu = model.describe(images)
    cuda = model.to("cuda").describe(images.to("cuda")).cpu()
    cosine = (cpu * cuda).sum(dim=1) / (cpu.norm(dim=1) * cuda.norm(dim=1))
    same_nn = bool((nearest_other(cpu.numpy()) == nearest_other(cuda.numpy())).all())
    max_diff = float((cpu - cuda).abs().max())
    ok = bool(cosine.min() >= 0.999) and max_diff <= 2e-3 and same_nn
    return verdict(ok, max_abs_diff=max_diff, min_cosine=float(cosine.min()), same_nearest=same_nn)


# --- (b), (c) ----------------------------------------------------------------------------------------------
def synth_set(work: Path, name: str, size: int, train: int, test: int, distractors: int) -> Path:
    out = work / name
    if not (out / "geotags.csv").is_file():
        counts = [
            "--train-locations",
            str(train),
            "--test-locations",
            str(test),
            "--distractors",
            str(distractors),
        ]
        command = [PYTHON, "-m", "synth.cli.synth", "--out", str(out), "--seed", "3", *counts, "--views", "2",
                   "--size", str(size), "--quiet", "--overwrite"]  # fmt: skip
        done = run(command, 240)
        if done.returncode != 0:
            raise RuntimeError(f"asa-synth failed: {tail(done)}")
    return out


def paper_training(
    data: Path, out: Path, epochs: int, launcher: list[str], device: str = "cuda"
) -> subprocess.CompletedProcess:
    """`asa-train` with the paper's config on `data` (no pretrained weights), `epochs` epochs."""
    sets = ["optim.epochs=" + str(epochs), "data.workers=2", "run.eval_every=0", "run.device=" + device,
            "run.checkpoint_every=100", "optim.warmup_epochs=0"]  # fmt: skip
    command = [*launcher, "-m", "model.cli.train", "--config", "configs/asa-u1652-vits-256.yaml",
               "--data", str(data), "--out", str(out), *[a for s in sets for a in ("--set", s)]]  # fmt: skip
    return run(command, 300)


def amp_training(work: Path) -> Result:
    data = synth_set(work, "train-amp", 256, train=16, test=0, distractors=0)
    out = work / "run-amp"
    done = paper_training(data, out, epochs=5, launcher=[PYTHON])  # 16 places x 3 repeats / 8 = 6 steps each
    if done.returncode != 0:
        return verdict(False, error=tail(done))
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    losses = [row["loss"]["total"] for row in rows]
    steps = sum(row["steps"] for row in rows)
    ok = steps >= 30 and all(math.isfinite(x) for x in losses) and losses[-1] < losses[0]
    return verdict(ok, steps=steps, epoch_losses=losses, images_per_s=[row["images_per_s"] for row in rows])


def ddp(work: Path, device: str = "cuda") -> Result:
    data = synth_set(work, "train-amp", 256, train=16, test=0, distractors=0)
    result: Result = {}
    for processes in (1, 2):
        if device == "cuda" and processes > torch.cuda.device_count():
            result[f"{processes}_process"] = skipped(f"{torch.cuda.device_count()} GPU(s) visible")
            continue
        launcher = [PYTHON, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}"]
        out = work / f"run-ddp{processes}"
        done = paper_training(data, out, epochs=1, launcher=launcher, device=device)
        ok = done.returncode == 0 and (out / "log.jsonl").is_file()
        result[f"{processes}_process"] = verdict(ok, **({} if ok else {"error": tail(done)}))
    failed = any(part.get("status") == "failed" for part in result.values())
    return {"status": "failed" if failed else "passed", **result}


# --- (d) ---------------------------------------------------------------------------------------------------
def serve_batching(work: Path, seconds: float = 20.0, concurrency: int = 16, device: str = "cuda") -> Result:
    from tests.support.servers import start_serve

    region = synth_set(work, "region", 160, train=0, test=30, distractors=20)
    index = work / "index-satellite"
    if not (index / "manifest.json").is_file():
        command = [PYTHON, "-m", "index.cli.index", "build", "--view", "satellite", "--out", str(index),
                   "--device", device, "--images", str(region / "test" / "gallery_satellite"), "--geotags",
                   str(region / "geotags.csv")]  # fmt: skip
        done = run(command, 240)
        if done.returncode != 0:
            return verdict(False, error=tail(done))
    photos = sorted((region / "test" / "query_drone").rglob("*.jpeg"))[:64]
    bodies = [p.read_bytes() for p in photos]
    rates = {}
    for name, batch in (("micro_batched", "16"), ("one_per_request", "1")):
        env = {"ASA_DEVICE": device, "ASA_MAX_BATCH_SIZE": batch, "ASA_MAX_WAIT_MS": "5"}
        job, url = start_serve("--satellite-index", str(index), env=env)
        try:
            driven = asyncio.run(drive(url, bodies, concurrency, requests=0, seconds=seconds))
            if driven["errors"]:
                raise RuntimeError(f"{driven['errors']} failed requests of {driven['requests']}")
            rates[name] = driven["requests_per_s"]
        finally:
            job.terminate()
            job.wait(30)
    ratio = rates["micro_batched"] / rates["one_per_request"]
    return verdict(ratio > 1.0, requests_per_s=rates, ratio=ratio, concurrency=concurrency, seconds=seconds)


# --- (e) ---------------------------------------------------------------------------------------------------
def onnx_check(work: Path, tolerance: float | None) -> Result:
    import onnxruntime

    from model.export import export_onnx, well_conditioned_inputs

    path = export_onnx(DEMO_CHECKPOINT, work / "demo.onnx", dynamic_batch=True).path
    cuda = "CUDAExecutionProvider" in onnxruntime.get_available_providers()
    provider = "CUDAExecutionProvider" if cuda else "CPUExecutionProvider"
    limit = tolerance if tolerance is not None else (2e-3 if cuda else 1e-4)
    model = load_checkpoint(DEMO_CHECKPOINT).eval()
    # image-like inputs on which torch's own float32 and float64 agree: N(0,1) noise sits on ASA near-ties,
    # where float32 alone moves the descriptor by more than the limit (model.export)
    with torch.no_grad():
        images, expected = well_conditioned_inputs(model, flip=True, count=8, seed=1)
    session = onnxruntime.InferenceSession(str(path), providers=[provider])
    got = session.run(["descriptors"], {"images": images.numpy()})[0]
    max_diff = float(np.abs(got - expected).max())
    result = verdict(max_diff <= limit, provider=provider, max_abs_diff=max_diff, tolerance=limit)
    if not cuda:
        result["note"] = (
            "onnxruntime has no CUDA execution provider here (onnxruntime-gpu): checked on the CPU"
        )
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--onnx-tolerance", type=float, help="(e)'s limit (default: 1e-4 CPU, 2e-3 CUDA)")
    parser.add_argument("--work", type=Path, help="scratch folder (default: a temporary one)")
    args = parser.parse_args()
    cuda = torch.cuda.is_available()
    no_cuda = skipped("no CUDA device visible (torch.cuda.is_available() is False)")
    results: Result = {
        "machine": {
            "torch": torch.__version__,
            "cuda": torch.version.cuda,
            "gpus": torch.cuda.device_count(),
            "gpu": torch.cuda.get_device_name(0) if cuda else None,
        },
    }
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        checks: dict[str, Callable[[], Result]] = {
            "a_describe_cuda_vs_cpu": describe_parity,
            "b_amp_training": lambda: amp_training(work),
            "c_ddp_nccl": lambda: ddp(work),
            "d_serve_batching": lambda: serve_batching(work),
        }
        checks["e_onnx"] = lambda: onnx_check(work, args.onnx_tolerance)
        for name, check in checks.items():
            results[name] = timed(check) if cuda or name == "e_onnx" else no_cuda
            print(f"{name}: {results[name]['status']}", flush=True)
            write(args.json, results)  # after every part: a run stopped at its time limit keeps what it has
    failed = [
        name for name, part in results.items() if isinstance(part, dict) and part.get("status") == "failed"
    ]
    print(f"{args.json}: {'failed: ' + ', '.join(failed) if failed else 'every check that ran passed'}")
    return 1 if failed else 0


def write(path: Path, results: Result) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2) + "\n")


def timed(check: Callable[[], Result]) -> Result:
    start = time.perf_counter()
    try:
        result = check()
    except Exception as exc:  # a check that crashes is a failed check, and the others still run
        result = verdict(False, error=f"{type(exc).__name__}: {exc}"[-600:])
    return result | {"seconds": round(time.perf_counter() - start, 1)}


if __name__ == "__main__":
    raise SystemExit(main())
