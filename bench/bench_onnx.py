"""ONNX runtimes vs torch (issue 16): descriptor throughput, int8's accuracy change, the edge's memory.

- speed: images/s of the whole descriptor (`describe`, flip-summed) on torch, onnxruntime fp32 and
  onnxruntime int8 (dynamic quantization), for the demo model and `vit_small_fsra` at 256 px (random
  weights with a trained-like final norm, exported the same way), batch 1 and 16. Rounds alternate the
  three runtimes so machine noise hits all alike; figures are medians and ratios to torch.
- accuracy (`--eval-root`): drone->satellite and satellite->drone R@1 / AP of the demo model on a test
  root (the model card's seed-2 split, `data/demo-test`) with each runtime.
- memory (`--memory-index`): peak resident memory (VmHWM) of `asa-edge localize` and of `asa-serve`
  (torch, then onnxruntime) answering one query, each in its own process.

- operators (`--profile`): onnxruntime's kernel time per operator type at batch 16, fp32 and int8, and
  the GEMMs' share of it, which bounds what int8 weights can gain.
- GEMM (`--gemm`): one MatMul of each Linear shape of a ViT block at batch 16, onnxruntime vs torch: the
  two GEMM libraries' ratio, which bounds the whole graph's where the GEMMs are most of the work.

Usage: python bench/bench_onnx.py --json bench/results/onnx.json [--models ...] [--gemm]
       [--eval-root data/demo-test]
       [--memory-index data/demo/index-satellite --memory-image PHOTO]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import onnxruntime
import torch
from bench_descriptor import trained_like
from common import machine, proc_memory_mb, report

from index.onnx_describer import OnnxDescriber
from model.checkpoint import DEMO_CHECKPOINT, load_checkpoint, save_checkpoint
from model.config import ModelConfig
from model.export import export_onnx
from model.network import ASANet
from model.onnx_format import INPUT_NAME

REPO = Path(__file__).resolve().parents[1]
RUNTIMES = ("torch", "onnxruntime fp32", "onnxruntime int8")
MODELS = ("demo-synth", "vit_small_fsra")


def paper_checkpoint(folder: Path) -> Path:
    """`vit_small_fsra` at 256 px as the paper's config builds it, random weights, as an inference file."""
    torch.manual_seed(0)
    model = trained_like(ASANet(ModelConfig(backbone="vit_small_fsra", img_size=256), classifiers=False))
    return save_checkpoint(folder / "vit_small_fsra-256.safetensors", model.eval(), heads=False)


def exported(checkpoint: Path, folder: Path, precision: str) -> Path:
    """`checkpoint` exported to `folder` (any batch) at `precision` ("fp32" / "int8"), once per run."""
    path = folder / f"{checkpoint.stem}.{precision}.onnx"
    if not path.is_file():
        export_onnx(checkpoint, path, dynamic_batch=True, int8=precision == "int8")
    return path


def runners(checkpoint: Path, folder: Path, threads: int) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    """A describe function per runtime over one checkpoint (fp32 and int8 exports)."""
    model = load_checkpoint(checkpoint).eval()
    fp32_model = OnnxDescriber(exported(checkpoint, folder, "fp32"), threads=threads)
    int8_model = OnnxDescriber(exported(checkpoint, folder, "int8"), allow_int8=True, threads=threads)
    return {
        "torch": lambda x: model.describe(torch.from_numpy(x)).numpy(),
        "onnxruntime fp32": fp32_model.describe_batch,
        "onnxruntime int8": int8_model.describe_batch,
    }


def speed(
    name: str, checkpoint: Path, folder: Path, batches: list[int], rounds: int, threads: int
) -> list[dict]:
    run = runners(checkpoint, folder, threads)
    size = load_checkpoint(checkpoint).config.img_size
    rows = []
    for batch in batches:
        images = np.random.default_rng(0).standard_normal((batch, 3, size, size), dtype=np.float32)
        calls = {runtime: partial(describe, images) for runtime, describe in run.items()}
        times = _alternate(calls, rounds)
        rates = {runtime: batch / statistics.median(t) for runtime, t in times.items()}
        for runtime, rate in rates.items():
            row = {"model": name, "img_size": size, "batch": batch, "runtime": runtime}
            rows.append(
                row | {"images_per_s": rate, "vs_torch": rate / rates["torch"], "seconds": times[runtime]}
            )
            print(f"{name:<16} {size}px batch {batch:>2}  {runtime:<17} {rate:7.2f} img/s  "
                  f"x{rate / rates['torch']:.2f} torch", flush=True)  # fmt: skip
    return rows


GEMM_OPERATORS = {
    "MatMul",
    "Gemm",
    "FusedMatMul",
    "DynamicQuantizeMatMul",
    "MatMulIntegerToFloat",
    "MatMulInteger",
}


def operator_shares(name: str, checkpoint: Path, folder: Path, batch: int, threads: int) -> list[dict]:
    """Where onnxruntime's time goes (its profiler's kernel times per operator type, 3 calls at `batch`),
    fp32 and int8: the share of the GEMMs bounds what int8 weights can gain (Amdahl)."""
    rows = []
    for precision in ("fp32", "int8"):
        path = exported(checkpoint, folder, precision)
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads, options.enable_profiling = threads, True
        options.profile_file_prefix = str(folder / f"profile-{precision}")
        session = onnxruntime.InferenceSession(str(path), options)
        size = session.get_inputs()[0].shape[2]
        images = np.random.default_rng(0).standard_normal((batch, 3, size, size), dtype=np.float32)
        for _ in range(4):  # the first is a warm-up, in the profile too: the shares below drop nothing
            session.run(None, {INPUT_NAME: images})
        per_type: dict[str, float] = {}
        for event in json.loads(Path(session.end_profiling()).read_text()):
            if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
                op = event["args"]["op_name"]
                per_type[op] = per_type.get(op, 0.0) + event["dur"] / 1e6
        total = sum(per_type.values())
        gemm = sum(t for op, t in per_type.items() if op in GEMM_OPERATORS) / total
        top = sorted(per_type.items(), key=lambda item: -item[1])[:6]
        rows.append({"model": name, "precision": precision, "batch": batch, "gemm_share": gemm,
                     "shares": {op: t / total for op, t in per_type.items()}})  # fmt: skip
        print(f"{name:<16} {precision} batch {batch}: GEMMs {100 * gemm:.0f}% of kernel time; "
              + ", ".join(f"{op} {100 * t / total:.0f}%" for op, t in top), flush=True)  # fmt: skip
    return rows


def gemm_speed(name: str, checkpoint: Path, batch: int, rounds: int, threads: int) -> list[dict]:
    """onnxruntime's MatMul vs torch's on each Linear shape of a ViT block, at `batch` flip-summed images
    (2 x batch x tokens rows): how far the whole-graph ratio is bound by the two GEMM libraries."""
    model = load_checkpoint(checkpoint)
    block, tokens = model.backbone.blocks[0], model.backbone.pos_embed.shape[1]
    rng = np.random.default_rng(0)
    rows = []
    for layer in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2"):
        weight = block.get_submodule(layer).weight.detach().t().contiguous().numpy()  # [in, out]
        x = rng.standard_normal((2 * batch, tokens, weight.shape[0]), dtype=np.float32)
        times = _alternate(_matmuls(x, weight, threads), rounds)
        ratio = statistics.median(times["torch"]) / statistics.median(times["onnxruntime"])
        shape = f"[{x.shape[0] * x.shape[1]} x {weight.shape[0]}] x [{weight.shape[0]} x {weight.shape[1]}]"
        rows.append({"model": name, "layer": layer, "shape": shape, "onnxruntime_vs_torch": ratio} | times)
        print(f"{name:<16} {layer:<10} {shape:<28} onnxruntime x{ratio:.2f} torch", flush=True)
    return rows


def _matmuls(x: np.ndarray, weight: np.ndarray, threads: int) -> dict[str, Callable[[], object]]:
    """x @ weight in torch and as a one-node onnxruntime graph (the weight a constant, as in the export)."""
    from onnx import TensorProto, helper, numpy_helper

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["y"])],
        "gemm",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(x.shape))],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, None)],
        [numpy_helper.from_array(weight, "w")],
    )
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    session = onnxruntime.InferenceSession(model.SerializeToString(), options)
    x_torch, w_torch = torch.from_numpy(x), torch.from_numpy(weight)
    return {
        "torch": partial(torch.matmul, x_torch, w_torch),
        "onnxruntime": partial(session.run, None, {"x": x}),
    }


def _alternate(run: dict[str, Callable[[], object]], rounds: int) -> dict[str, list[float]]:
    """Seconds per call of each function, the functions alternating within each round (after a warm-up)."""
    for call in run.values():
        call()
    times: dict[str, list[float]] = {name: [] for name in run}
    for _ in range(rounds):
        for name, call in run.items():
            start = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - start)
    return times


class RuntimeModel(torch.nn.Module):
    """Just what `model.evaluate.evaluate_model` calls (`describe`, `config`, a parameter's device), over
    one runtime's describe function."""

    def __init__(self, config: ModelConfig, describe: Callable[[np.ndarray], np.ndarray]) -> None:
        super().__init__()
        self.config, self._describe = config, describe
        self.anchor = torch.nn.Parameter(torch.zeros(1), requires_grad=False)

    def describe(self, images: torch.Tensor, flip: bool = True) -> torch.Tensor:
        return torch.from_numpy(self._describe(images.numpy()))


def accuracy(checkpoint: Path, folder: Path, root: Path, threads: int) -> dict[str, dict]:
    from model.evaluate import evaluate_model

    config = load_checkpoint(checkpoint).config
    results = {}
    for runtime, describe in runners(checkpoint, folder, threads).items():
        metrics = evaluate_model(RuntimeModel(config, describe), root, batch_size=16, workers=0)
        results[runtime] = metrics
        d, s = metrics["drone->satellite"], metrics["satellite->drone"]
        print(f"{runtime:<17} D->S R@1 {d['R@1']:.2f} / AP {d['AP']:.2f}   "
              f"S->D R@1 {s['R@1']:.2f} / AP {s['AP']:.2f}", flush=True)  # fmt: skip
    return results


# The child reads its own VmHWM (a forked child's ru_maxrss would count the parent's pages before exec),
# inline: `common.proc_memory_mb` comes with torch, which the edge must not load.
EDGE_PEAK = (
    "import sys\n"
    "from edge.cli.edge import main\n"
    "status = main(sys.argv[1:])\n"
    "hwm = [line for line in open('/proc/self/status') if line.startswith('VmHWM:')][0]\n"
    "print(int(hwm.split()[1]) / 1024, file=sys.stderr)\n"
    "raise SystemExit(status)\n"
)


def edge_memory(model: Path, index: Path, image: Path) -> float:
    """Peak RSS (VmHWM) of one `asa-edge localize` process."""
    command = [sys.executable, "-c", EDGE_PEAK, "localize", "--model", str(model), "--index", str(index)]
    done = subprocess.run([*command, str(image)], cwd=REPO, capture_output=True, text=True, check=True)
    return float(done.stderr.strip().splitlines()[-1])


def serve_memory(index: Path, image: Path, *runtime: str) -> float:
    """Peak RSS of an `asa-serve` process after start-up, warm-up and one /localize answer."""
    import httpx

    sys.path.insert(0, str(REPO))
    from tests.support.servers import start_serve

    job, url = start_serve("--satellite-index", str(index), *runtime)
    try:
        with image.open("rb") as f:
            httpx.post(url + "/localize", files={"image": f}, timeout=60).raise_for_status()
        return proc_memory_mb("VmHWM", job.pid)
    finally:
        job.terminate()
        job.wait(30)


def memory(folder: Path, index: Path, image: Path) -> dict[str, float]:
    model = exported(DEMO_CHECKPOINT, folder, "fp32")
    result = {
        "asa-edge localize": edge_memory(model, index, image),
        "asa-serve (torch)": serve_memory(index, image),
        "asa-serve (onnxruntime)": serve_memory(
            index, image, "--runtime", "onnxruntime", "--onnx-model", str(model)
        ),
    }
    for name, mb in result.items():
        print(f"peak RSS {name:<26} {mb:7.1f} MB", flush=True)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument(
        "--threads", type=int, default=os.cpu_count() or 1, help="torch and onnxruntime threads"
    )
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument(
        "--gemm", action="store_true", help="also time one MatMul per Linear shape of a block (batch 16)"
    )
    parser.add_argument("--profile", action="store_true", help="also onnxruntime's time per operator type")
    parser.add_argument("--eval-root", type=Path, help="a test root for the accuracy of each runtime")
    parser.add_argument("--memory-index", type=Path, help="an index of the demo model for the memory figures")
    parser.add_argument("--memory-image", type=Path, help="the query image of the memory figures")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    results = {"machine": machine() | {"onnxruntime": onnxruntime.__version__}, "threads": args.threads}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        checkpoints = {"demo-synth": DEMO_CHECKPOINT}
        if "vit_small_fsra" in args.models and not (args.skip_speed and not args.gemm and not args.profile):
            checkpoints["vit_small_fsra"] = paper_checkpoint(folder)
        if not args.skip_speed:
            results["speed"] = [
                row
                for name in args.models
                for row in speed(name, checkpoints[name], folder, args.batches, args.rounds, args.threads)
            ]
        if args.gemm:
            results["gemm"] = [
                row
                for name in args.models
                for row in gemm_speed(name, checkpoints[name], 16, args.rounds, args.threads)
            ]
        if args.profile:
            results["operators"] = [
                row
                for name in args.models
                for row in operator_shares(name, checkpoints[name], folder, 16, args.threads)
            ]
        if args.eval_root:
            results["accuracy"] = accuracy(DEMO_CHECKPOINT, folder, args.eval_root, args.threads)
        if args.memory_index:
            results["memory_mb"] = memory(folder, args.memory_index, args.memory_image)
    report(results, args.json)


if __name__ == "__main__":
    main()
