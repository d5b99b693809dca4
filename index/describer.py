"""Image -> descriptor: the one protocol every consumer of a model uses (the index build, queries, flights,
the service), and the file path shared by `asa-index query`, `asa-track` and `asa-edge`. Torch-free.

Two implementations, one per runtime:
- `index.torch_describer.TorchDescriber`: a checkpoint on a torch device (inputs are torch tensors);
- `index.onnx_describer.OnnxDescriber`: an exported model run by onnxruntime, without torch (inputs are
  numpy arrays).
Both preprocess exactly as the model was trained (`model.images.model_input`), so their descriptors of an
image agree to the export's parity tolerance.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from PIL import Image

from index.sources import open_queries

Runtime = Literal["torch", "onnxruntime"]
ModelInput = Any  # one preprocessed image [3, S, S]: a torch.Tensor (torch) or an np.ndarray (onnxruntime)


class Describer(Protocol):
    runtime: Runtime
    checkpoint_sha256: str  # of the checkpoint the weights come from: indexes are checked against it
    flip: bool  # whether descriptors sum the image and its mirror image

    @property
    def dim(self) -> int: ...

    @property
    def img_size(self) -> int: ...

    @property
    def model_config(self) -> dict[str, Any]:
        """The model's `ModelConfig` fields, as the checkpoint or the export recorded them."""
        ...

    def preprocess(self, image: Image.Image) -> ModelInput:
        """One RGB image as a [3, S, S] model input of this runtime's array type."""
        ...

    def describe_batch(self, inputs: Any) -> np.ndarray:
        """Preprocessed inputs (a sequence of them, or a stacked [B, 3, S, S] batch) -> [B, dim] float32
        unit descriptors."""
        ...

    def describe_images(self, images: Sequence[Image.Image]) -> np.ndarray: ...


def describe_files(describer: Describer, paths: Sequence[str | Path]) -> np.ndarray:
    """Descriptors of image files, decoded as the service decodes uploads."""
    return describer.describe_images(open_queries(paths, describer.img_size))
