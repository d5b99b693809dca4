"""The exported descriptor model's contract: what `model.export` writes into an ONNX file's metadata and what
every ONNX reader (`index.onnx_describer`, `asa-edge`) reads back. Torch-free, so the edge runtime can
import it.

The graph has one input, `images` (float32 [B, 3, S, S], resized to S and normalised with the recorded mean
and std, exactly as `model.transforms.EvalTransform` does), and one output, `descriptors` (float32
[B, dim], unit norm: `ASANet.describe`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any, Literal

from model.errors import OnnxModelError

FORMAT = "asa-geoloc.descriptor.onnx/1"
INPUT_NAME = "images"
OUTPUT_NAME = "descriptors"
PREFIX = "asa."  # metadata keys are PREFIX + field name
FUSED_ATTENTION = "com.microsoft::MultiHeadAttention"  # onnxruntime's fused attention (contrib operator)
Precision = Literal["fp32", "int8"]


@dataclass(frozen=True)
class ExportedModel:
    """What an exported descriptor model is: the model it came from and how to feed it."""

    checkpoint_sha256: str  # of the checkpoint exported: indexes built with it match this model
    model_config: dict[str, Any]  # ModelConfig.model_dump() of that checkpoint
    img_size: int
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    descriptor_dim: int
    flip: bool  # the graph sums the flipped image's features (as `describe(flip=True)`)
    kmeans_rounds: int  # ASA's k-means runs exactly this many rounds in the graph
    precision: Precision = "fp32"
    batch_size: int | None = None  # None: any batch size (exported with --dynamic-batch)
    opset: int = 17
    attention: str = FUSED_ATTENTION  # or "standard": MatMul / Softmax / MatMul, any ONNX runtime
    format: str = FORMAT

    def metadata(self) -> dict[str, str]:
        """Each field as a JSON string under `asa.<field>` (ONNX metadata values are strings)."""
        return {PREFIX + key: json.dumps(value) for key, value in asdict(self).items()}

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, str], source: str = "the model") -> ExportedModel:
        if metadata.get(PREFIX + "format") != json.dumps(FORMAT):
            raise OnnxModelError(
                f"{source} is not an asa-geoloc descriptor model (no {FORMAT!r} metadata): "
                "export one with `asa-export onnx CHECKPOINT --out model.onnx`"
            )
        try:
            values = {
                key[len(PREFIX) :]: json.loads(value)
                for key, value in metadata.items()
                if key.startswith(PREFIX)
            }
            values["mean"], values["std"] = tuple(values["mean"]), tuple(values["std"])
            return cls(**values)
        except (TypeError, KeyError, json.JSONDecodeError) as exc:
            raise OnnxModelError(f"{source}: damaged asa-geoloc metadata ({exc})") from exc

    def check_precision(self, allow_int8: bool, source: str = "the model") -> None:
        """Refuse a quantised model unless the caller opted in: its ranking differs from the checkpoint's."""
        if self.precision == "int8" and not allow_int8:
            raise OnnxModelError(
                f"{source} is int8-quantised (its descriptors differ from the checkpoint's, see "
                "docs/benchmarks.md); pass --allow-int8 (ASA_ALLOW_INT8=true) to use it anyway"
            )
