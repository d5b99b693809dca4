"""Turning images into gallery/query descriptors with a checkpoint: the one place the index and the service
call the model. Preprocessing is the evaluation transform of the model core as the checkpoint records it
(resize to its input size, its mean / std); the descriptor is `ASANet.describe` (unit norm, flip-summed by
default). `OnnxEmbedder` is the same interface on an exported model run by onnxruntime."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from PIL import Image
from pydantic import ValidationError

from index.onnx_model import OnnxDescriber
from model.checkpoint import file_sha256, load_checkpoint
from model.config import ModelConfig
from model.network import ASANet
from model.onnx_format import OnnxModelError
from model.runtime import resolve_device
from model.transforms import EvalTransform

Runtime = Literal["torch", "onnxruntime"]


class DescriptorModel:
    """What the index build and the service need of a model: its config, the checkpoint hash indexes are
    checked against, the preprocessing, and descriptors. `Embedder` (torch) and `OnnxEmbedder`
    (onnxruntime) are the two kinds; subclasses set the attributes and `describe_tensors`."""

    config: ModelConfig
    checkpoint_sha256: str
    device: torch.device
    flip: bool
    runtime: Runtime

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

    def describe_tensors(self, batch: torch.Tensor) -> np.ndarray:
        """[B, 3, S, S] normalised images -> [B, dim] float32 descriptors."""
        raise NotImplementedError

    def describe_images(self, images: Sequence[Image.Image]) -> np.ndarray:
        transform = self.transform
        return self.describe_tensors(torch.stack([transform(image) for image in images]))


@dataclass
class Embedder(DescriptorModel):
    """A checkpoint on a torch device."""

    model: ASANet
    checkpoint_sha256: str
    device: torch.device
    flip: bool = True
    runtime: Runtime = "torch"

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, device: str | torch.device = "cpu", flip: bool = True
    ) -> Embedder:
        """Load a checkpoint (CheckpointError on a bad file) in eval mode on `device` ("auto" allowed)."""
        resolved = resolve_device(device)
        return cls(load_checkpoint(path, resolved), file_sha256(path), resolved, flip)

    @property
    def config(self) -> ModelConfig:  # type: ignore[override] - read from the model
        return self.model.config

    def describe_tensors(self, batch: torch.Tensor) -> np.ndarray:
        return self.model.describe(batch.to(self.device, non_blocking=True), flip=self.flip).cpu().numpy()


class OnnxEmbedder(DescriptorModel):
    """An exported model run by onnxruntime on the CPU (`asa-serve --runtime onnxruntime`): the same
    preprocessing; `checkpoint_sha256` is the exported checkpoint's (from the ONNX metadata), so indexes
    built with that checkpoint match. It has no torch network: what needs one (`/explain`) is unavailable."""

    runtime: Runtime = "onnxruntime"

    def __init__(self, describer: OnnxDescriber) -> None:
        info = describer.info
        self.describer = describer
        self.checkpoint_sha256, self.flip, self.device = (
            info.checkpoint_sha256,
            info.flip,
            torch.device("cpu"),
        )
        try:
            self.config = ModelConfig.model_validate(info.model_config)
        except ValidationError as exc:  # e.g. exported by a newer asa-geoloc with other config keys
            raise OnnxModelError(
                f"{describer.path}: its model config does not validate here ({exc})"
            ) from exc

    @classmethod
    def from_onnx(cls, path: str | Path, allow_int8: bool = False, threads: int = 0) -> OnnxEmbedder:
        """Open an exported model (OnnxModelError on a bad file, or an int8 one without `allow_int8`)."""
        return cls(OnnxDescriber(path, allow_int8, threads))

    def describe_tensors(self, batch: torch.Tensor) -> np.ndarray:
        return self.describer.describe_arrays(batch.numpy())
