"""The descriptor as one ONNX graph (`asa-export onnx`): backbone, ASA, heads, flip-sum and normalisation,
with the model config, checkpoint hash and input normalisation in the file's metadata (`model.onnx_format`).

ASA's k-means runs a fixed number of rounds in the graph (`kmeans_1d(..., until_converged=False)`): an
assignment that has converged is a fixed point, so with at least as many rounds as the torch model takes the
descriptors are the same. Each ViT attention is exported as onnxruntime's fused `MultiHeadAttention`
(com.microsoft domain) unless `standard_ops` asks for standard ONNX operators only (MatMul, Softmax, MatMul
over a materialised N x N matrix: portable to other runtimes, slower on onnxruntime). Needs the `[export]`
extra (onnx, onnxruntime).
"""

from __future__ import annotations

import copy
import logging
import os
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.checkpoint import file_sha256, load_checkpoint
from model.lora import merge_lora
from model.network import ASANet
from model.onnx_format import FUSED_ATTENTION, INPUT_NAME, OUTPUT_NAME, ExportedModel
from model.vit import Attention

DEFAULT_OPSET = 17
OPSETS = range(14, 21)  # scaled dot-product attention needs 14; the TorchScript exporter stops at 20
# onnxruntime's fp32 kernels differ from torch's in summation order; the descriptors are unit vectors.
PARITY_TOLERANCE = 1e-4
FIXED_BATCH = 1  # the input batch of a graph exported without --dynamic-batch


class ExportError(RuntimeError):
    """The export cannot run here (a missing package) or its result does not match the checkpoint."""


class _MultiHeadAttention(torch.autograd.Function):
    """Scaled dot-product attention of [B, N, D] queries, keys and values split into `heads`; exported as
    one onnxruntime MultiHeadAttention node (same head split: head h owns channels h*D/heads ...)."""

    @staticmethod
    def forward(ctx, q: Tensor, k: Tensor, v: Tensor, heads: int, scale: float | None) -> Tensor:
        b, n, d = q.shape

        def split(t: Tensor) -> Tensor:
            return t.reshape(b, n, heads, d // heads).transpose(1, 2)

        out = F.scaled_dot_product_attention(split(q), split(k), split(v), scale=scale)
        return out.transpose(1, 2).reshape(b, n, d)

    @staticmethod
    def symbolic(g: Any, q: Any, k: Any, v: Any, heads: int, scale: float | None) -> Any:  # exporter values
        attributes = {"num_heads_i": heads} | ({} if scale is None else {"scale_f": scale})
        out = g.op(FUSED_ATTENTION, q, k, v, **attributes)
        out.setType(q.type())  # [B, N, D] like the queries: the exporter cannot infer a contrib op's shape
        return out


class FusedAttention(nn.Module):
    """A ViT `Attention` (its own weights) whose attention is `_MultiHeadAttention`: what export swaps in.
    The qkv layer becomes three [D, D] projections, so the graph has three MatMuls and no Slices of a
    [B, N, 3D] tensor (the [q | k | v] channel order of `Attention`'s reshape)."""

    def __init__(self, attention: Attention) -> None:
        super().__init__()
        self.heads, self.scale, self.proj = attention.num_heads, attention.scale, attention.proj
        qkv = attention.qkv
        biases = qkv.bias.detach().chunk(3) if qkv.bias is not None else (None,) * 3
        self.q, self.k, self.v = (
            _linear(weight, bias) for weight, bias in zip(qkv.weight.detach().chunk(3), biases, strict=True)
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(_MultiHeadAttention.apply(self.q(x), self.k(x), self.v(x), self.heads, self.scale))


def _linear(weight: Tensor, bias: Tensor | None) -> nn.Linear:
    layer = nn.Linear(weight.shape[1], weight.shape[0], bias=bias is not None)
    layer.weight.data.copy_(weight)
    if bias is not None:
        layer.bias.data.copy_(bias)
    return layer


class DescriptorGraph(nn.Module):
    """`ASANet.descriptors` as a module with a fixed k-means length (and fused attention unless
    `standard_ops`): the module `torch.onnx.export` traces."""

    def __init__(self, model: ASANet, flip: bool, kmeans_rounds: int, standard_ops: bool = False) -> None:
        super().__init__()
        self.model = copy.deepcopy(model).eval()
        merge_lora(self.model)  # LoRA adapters folded into plain layers: the same function, fewer nodes
        self.model.asa.iters, self.model.asa.until_converged = kmeans_rounds, False
        if not standard_ops:
            for block in self.model.backbone.blocks:
                block.attn = FusedAttention(block.attn)
        self.flip = flip

    def forward(self, images: Tensor) -> Tensor:
        return self.model.descriptors(images, self.flip)


@dataclass(frozen=True)
class ExportResult:
    path: Path
    info: ExportedModel
    max_abs_diff: float  # onnxruntime vs torch on the check batch
    same_top1: bool  # the check batch ranks itself the same way in both runtimes


def export_onnx(
    checkpoint: str | Path,
    out: str | Path,
    opset: int = DEFAULT_OPSET,
    dynamic_batch: bool = False,
    int8: bool = False,
    kmeans_rounds: int | None = None,
    flip: bool = True,
    standard_ops: bool = False,
) -> ExportResult:
    """Export `checkpoint` to `out` (written atomically) and check it against torch with onnxruntime."""
    _require_export_packages()
    model = load_checkpoint(checkpoint).eval()
    config = model.config
    rounds = config.kmeans_iters if kmeans_rounds is None else kmeans_rounds
    info = ExportedModel(
        checkpoint_sha256=file_sha256(checkpoint),
        model_config=config.model_dump(mode="json"),
        img_size=config.img_size,
        mean=config.mean,
        std=config.std,
        descriptor_dim=config.descriptor_dim,
        flip=flip,
        kmeans_rounds=rounds,
        batch_size=None if dynamic_batch else FIXED_BATCH,
        opset=opset,
        attention="standard" if standard_ops else FUSED_ATTENTION,
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fp32_path, int8_path = out.with_name(out.name + ".fp32.tmp"), out.with_name(out.name + ".int8.tmp")
    try:
        graph_path = _build_graph(DescriptorGraph(model, flip, rounds, standard_ops), fp32_path, info)
        if int8:
            info = replace(info, precision="int8")
            graph_path = _quantize(graph_path, int8_path)
        _write_metadata(graph_path, info)
        max_diff, same_top1 = check_parity(model, graph_path, flip)
        if not int8 and max_diff > PARITY_TOLERANCE:
            raise ExportError(
                f"onnxruntime's descriptors differ from torch's by {max_diff:.2e} "
                f"(> {PARITY_TOLERANCE:g}): the export is not faithful, {out} not written"
            )
        os.replace(graph_path, out)  # only a checked model reaches `out`
    finally:
        fp32_path.unlink(missing_ok=True)
        int8_path.unlink(missing_ok=True)
    return ExportResult(out, info, max_diff, same_top1)


def _build_graph(graph: DescriptorGraph, path: Path, info: ExportedModel) -> Path:
    """Trace `graph` into `path`; a failure of the exporter is an ExportError (one line for the CLI)."""
    try:
        _trace(graph, path, info)
    except Exception as exc:  # the exporter raises many types; none is the user's to debug
        raise ExportError(
            f"the ONNX exporter failed at opset {info.opset}: {type(exc).__name__}: {exc}"
        ) from exc
    return path


def _require_export_packages() -> None:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401 - the parity check and the quantizer
    except ImportError as exc:
        raise ExportError(
            f"the ONNX export needs onnx and onnxruntime ({exc.name} is missing): "
            "pip install 'asa-geoloc[export]'"
        ) from exc


def _trace(graph: DescriptorGraph, path: Path, info: ExportedModel) -> None:
    size = info.img_size
    example = torch.zeros(info.batch_size or 2, 3, size, size)
    dynamic = {INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}} if info.batch_size is None else None
    with torch.no_grad(), warnings.catch_warnings():
        # Python ints read off shapes become constants: intended, the graph's shapes are fixed but the batch.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        # torch calls the TorchScript exporter legacy; it is the one that needs no onnxscript and exports
        # this graph in seconds (torch.export's gives the same descriptors, 5e-8, in about a minute).
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            graph,
            (example,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes=dynamic,
            opset_version=info.opset,
            custom_opsets={FUSED_ATTENTION.split("::")[0]: 1},
            dynamo=False,  # the TorchScript exporter: ASA's fixed-round loop unrolls into plain ops
        )


# Only the backbone's MatMuls get int8 weights. Convolutions stay fp32 (onnxruntime's ConvInteger ran the
# demo's patch embedding 5x slower than its Conv), and so do the heads: int8 in their bottleneck layers (over
# the pooled part features) took a conv-stem demo candidate whose heads' inputs barely varied (an EMA copy
# with averaged BatchNorm statistics, model/batchnorm.py) from 86.08 to 52.00 drone -> satellite R@1
# (descriptor cosine to fp32 0.93, against 0.9994 with the heads in fp32); they are small anyway.
INT8_OPERATORS = ("MatMul",)


def quantized_products(graph_path: Path) -> list[str]:
    """The nodes int8 quantizes: the backbone's MatMuls with a constant weight."""
    import onnx

    graph = onnx.load(str(graph_path)).graph
    weights = {tensor.name for tensor in graph.initializer}
    return [
        n.name
        for n in graph.node
        if n.op_type in INT8_OPERATORS and n.name.startswith("/backbone/") and n.input[1] in weights
    ]


def _quantize(graph_path: Path, out: Path) -> Path:
    """Dynamic 8-bit quantization of `quantized_products` (weights stored as uint8, activations quantized
    per call); the float graph is removed. Unsigned weights: onnxruntime's u8 x s8 kernels on AVX2 CPUs
    without VNNI sum pairs of products in 16 bits and saturate (the demo model's descriptors fell to cosine
    0.85-0.91 of fp32 on such a CPU), while u8 x u8 runs exact everywhere (0.985-0.994 there)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quiet = logging.getLogger()  # the quantizer logs advice at WARNING on the root logger
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        quantize_dynamic(
            graph_path,
            out,
            weight_type=QuantType.QUInt8,
            op_types_to_quantize=list(INT8_OPERATORS),
            nodes_to_quantize=quantized_products(graph_path),
        )
    finally:
        quiet.setLevel(level)
    graph_path.unlink()
    return out


def _write_metadata(path: Path, info: ExportedModel) -> None:
    import onnx

    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    for key, value in info.metadata().items():
        proto.metadata_props.add(key=key, value=value)
    proto.producer_name = "asa-geoloc"
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def check_parity(model: ASANet, path: Path, flip: bool, count: int = 4, seed: int = 0) -> tuple[float, bool]:
    """Max |onnxruntime - torch| over the descriptors of `count` random image-like inputs on which torch's
    own float32 and float64 agree, and whether both runtimes agree on each input's nearest neighbour among
    the others."""
    import onnxruntime

    images, expected = well_conditioned_inputs(model, flip, count, seed)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    fixed = session.get_inputs()[0].shape[0]
    step = fixed if isinstance(fixed, int) else len(images)
    batches = [images[i : i + step].numpy() for i in range(0, len(images), step)]
    got = np.concatenate([session.run([OUTPUT_NAME], {INPUT_NAME: batch})[0] for batch in batches])
    return float(np.abs(got - expected).max()), bool((nearest_other(got) == nearest_other(expected)).all())


CONDITIONING_TOLERANCE = 1e-5  # torch float32 vs float64 on an ordinary input: ~1e-6


@torch.no_grad()
def well_conditioned_inputs(
    model: ASANet, flip: bool, count: int, seed: int = 0
) -> tuple[Tensor, np.ndarray]:
    """`count` of 3 x `count` random smooth colour fields (8 x 8 values, bilinear to the model's size,
    normalised) on which torch's float32 descriptor is within `CONDITIONING_TOLERANCE` of its float64 one,
    with those float32 descriptors.
    Some inputs, noise or smooth, sit on a near-tie inside ASA (two k-means centres, an attention argmax)
    where float32 itself moves the descriptor by up to 2e-3: a parity check on them measures the input,
    not the export."""
    config = model.config
    coarse = torch.rand(3 * count, 3, 8, 8, generator=torch.Generator().manual_seed(seed))
    fields = F.interpolate(coarse, size=(config.img_size,) * 2, mode="bilinear", align_corners=False)
    images = (fields - torch.tensor(config.mean).view(1, 3, 1, 1)) / torch.tensor(config.std).view(1, 3, 1, 1)
    single = model.describe(images, flip=flip)
    double = copy.deepcopy(model).double().describe(images.double(), flip=flip).float()
    stable = ((single - double).abs().amax(dim=1) <= CONDITIONING_TOLERANCE).nonzero().flatten()
    if len(stable) == 0:
        raise ExportError("every parity input is ill-conditioned for this checkpoint (float32 != float64)")
    chosen = stable[:count]
    return images[chosen], single[chosen].numpy()


def nearest_other(descriptors: np.ndarray) -> np.ndarray:
    """Index of each descriptor's nearest other descriptor: the ranking check of two runtimes."""
    scores = descriptors @ descriptors.T
    np.fill_diagonal(scores, -np.inf)
    return scores.argmax(axis=1)
