"""Turning images into gallery/query descriptors with a checkpoint: the one place the index and the service
call the model. Preprocessing is the evaluation transform of the model core as the checkpoint records it
(resize to its input size, its mean / std); the descriptor is `ASANet.describe` (unit norm, flip-summed by
default)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from model.checkpoint import file_sha256, load_checkpoint
from model.config import ModelConfig
from model.network import ASANet
from model.runtime import resolve_device
from model.transforms import EvalTransform


@dataclass
class Embedder:
    model: ASANet
    checkpoint_sha256: str
    device: torch.device
    flip: bool = True

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, device: str | torch.device = "cpu", flip: bool = True
    ) -> Embedder:
        """Load a checkpoint (CheckpointError on a bad file) in eval mode on `device` ("auto" allowed)."""
        resolved = resolve_device(device)
        return cls(load_checkpoint(path, resolved), file_sha256(path), resolved, flip)

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    @property
    def dim(self) -> int:
        return self.config.descriptor_dim

    @cached_property
    def transform(self) -> EvalTransform:
        """The model's input preprocessing, made once (picklable: DataLoader workers use it)."""
        return EvalTransform.for_model(self.config)

    def preprocess(self, image: Image.Image) -> torch.Tensor:
        """One RGB image (any size) as a [3, S, S] model input: resized and normalised as the model was
        trained. An image already decoded at S x S (`model.images.open_rgb(..., size)`) is not resampled."""
        return self.transform(image)

    def describe_tensors(self, batch: torch.Tensor) -> np.ndarray:
        """[B, 3, S, S] normalised images -> [B, dim] float32 descriptors."""
        return self.model.describe(batch.to(self.device, non_blocking=True), flip=self.flip).cpu().numpy()

    def describe_images(self, images: Sequence[Image.Image]) -> np.ndarray:
        transform = self.transform
        return self.describe_tensors(torch.stack([transform(image) for image in images]))
