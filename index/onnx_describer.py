"""`OnnxDescriber`: an exported descriptor model (`asa-export onnx`) run by onnxruntime, the
`index.describer.Describer` of `asa-edge` and `asa-serve --runtime onnxruntime`: images in, descriptors
out, with the preprocessing its metadata records. Torch-free. `checkpoint_sha256` is the exported
checkpoint's (from the ONNX metadata), so indexes built with that checkpoint match."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from PIL import Image

from index.describer import Runtime
from model.errors import OnnxModelError
from model.images import model_input
from model.onnx_format import INPUT_NAME, OUTPUT_NAME, ExportedModel


class OnnxDescriber:
    """One onnxruntime session over an exported model; safe to call from one thread at a time per batch."""

    runtime: Runtime = "onnxruntime"

    def __init__(
        self,
        path: str | Path,
        allow_int8: bool = False,
        threads: int = 0,
        providers: Sequence[str] = ("CPUExecutionProvider",),
    ) -> None:
        """Open `path` (OnnxModelError when it is missing, not ONNX, not ours, or int8 without
        `allow_int8`). `threads`: onnxruntime's intra-op threads (0: its default, one per core)."""
        ort = _onnxruntime()
        self.path = Path(path)
        if not self.path.is_file():
            raise OnnxModelError(f"model not found: {self.path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=list(providers))
        except Exception as exc:  # onnxruntime raises its own types for an unreadable or invalid file
            raise OnnxModelError(f"{self.path}: not a loadable ONNX model ({exc})") from exc
        metadata = self.session.get_modelmeta().custom_metadata_map
        self.info = ExportedModel.from_metadata(metadata, str(self.path))
        self.info.check_precision(allow_int8, str(self.path))
        if self.info.batch_size not in (None, 1):
            raise OnnxModelError(
                f"{self.path}: a fixed batch of {self.info.batch_size} (export with --dynamic-batch)"
            )

    @property
    def checkpoint_sha256(self) -> str:
        return self.info.checkpoint_sha256

    @property
    def flip(self) -> bool:
        return self.info.flip

    @property
    def model_config(self) -> dict[str, Any]:
        return dict(self.info.model_config)

    @property
    def dim(self) -> int:
        return self.info.descriptor_dim

    @property
    def img_size(self) -> int:
        return self.info.img_size

    def preprocess(self, image: Image.Image) -> np.ndarray:
        """One image as the model's input [3, S, S] (the preprocessing of `EvalTransform`, bit for bit)."""
        return model_input(image, self.info.img_size, self.info.mean, self.info.std)

    def describe_batch(self, inputs: np.ndarray | Sequence[np.ndarray]) -> np.ndarray:
        """[B, 3, S, S] inputs (or a sequence of [3, S, S]) -> [B, dim] float32 descriptors; a model
        exported without --dynamic-batch (batch 1) runs image by image."""
        if isinstance(inputs, list | tuple):
            inputs = np.stack(inputs) if inputs else np.zeros((0, 3, self.img_size, self.img_size))
        batch = np.ascontiguousarray(inputs, dtype=np.float32)
        if self.info.batch_size is None:
            return self._run(batch)
        if not len(batch):
            return np.zeros((0, self.dim), np.float32)
        return np.concatenate([self._run(batch[i : i + 1]) for i in range(len(batch))])

    def describe_images(self, images: Sequence[Image.Image]) -> np.ndarray:
        if not images:
            return np.zeros((0, self.dim), np.float32)
        return self.describe_batch([self.preprocess(image) for image in images])

    def _run(self, batch: np.ndarray) -> np.ndarray:
        return self.session.run([OUTPUT_NAME], {INPUT_NAME: batch})[0]


def _onnxruntime() -> ModuleType:  # imported when a model is opened
    try:
        import onnxruntime
    except ImportError as exc:
        raise OnnxModelError(
            "running an exported model needs onnxruntime: pip install 'asa-geoloc[edge]'"
        ) from exc
    return onnxruntime
