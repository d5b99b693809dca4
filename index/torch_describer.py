"""`TorchDescriber`: a checkpoint on a torch device, the `index.describer.Describer` of the index build,
`asa-index query`, `asa-track` and `asa-serve --runtime torch`. Preprocessing is the evaluation transform
of the model core as the checkpoint records it (resize to its input size, its mean / std); the descriptor
is `ASANet.describe` (unit norm, flip-summed by default)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from index.describer import Runtime
from model.checkpoint import file_sha256, load_checkpoint
from model.config import ModelConfig
from model.network import ASANet
from model.runtime import resolve_device
from model.transforms import EvalTransform


@dataclass
class TorchDescriber:
    model: ASANet
    checkpoint_sha256: str
    device: torch.device
    flip: bool = True
    runtime: Runtime = "torch"

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, device: str | torch.device = "cpu", flip: bool = True
    ) -> TorchDescriber:
        """Load a checkpoint (CheckpointError on a bad file) in eval mode on `device` ("auto" allowed)."""
        resolved = resolve_device(device)
        return cls(load_checkpoint(path, resolved), file_sha256(path), resolved, flip)

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    @property
    def model_config(self) -> dict[str, Any]:
        return self.config.model_dump()

    @property
    def dim(self) -> int:
        return self.config.descriptor_dim

    @property
    def img_size(self) -> int:
        return self.config.img_size

    @cached_property
    def transform(self) -> EvalTransform:
        """The model's input preprocessing, made once (picklable: DataLoader workers use it)."""
        return EvalTransform.for_model(self.config)

    def preprocess(self, image: Image.Image) -> torch.Tensor:
        """One RGB image (any size) as a [3, S, S] model input: resized and normalised as the model was
        trained. An image already decoded at S x S (`model.images.open_rgb(..., size)`) is not resampled."""
        return self.transform(image)

    def describe_batch(self, inputs: torch.Tensor | Sequence[torch.Tensor]) -> np.ndarray:
        """[B, 3, S, S] normalised images (or a sequence of [3, S, S]) -> [B, dim] float32 descriptors."""
        batch = inputs if isinstance(inputs, torch.Tensor) else torch.stack(list(inputs))
        return self.model.describe(batch.to(self.device, non_blocking=True), flip=self.flip).cpu().numpy()

    def describe_images(self, images: Sequence[Image.Image]) -> np.ndarray:
        return self.describe_batch([self.preprocess(image) for image in images])
