"""The asa-geoloc checkpoint: one `.safetensors` file holding the weights, with the model config (JSON) and a
format tag in the safetensors header, so a checkpoint alone rebuilds its network."""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from pydantic import ValidationError
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from model.config import ModelConfig
from model.errors import CheckpointError
from model.network import ASANet

FORMAT = "asa-geoloc-checkpoint"
FORMAT_VERSION = "1"
# The committed demo model (docs/models/demo-synth.md): the default checkpoint of the command-line tools.
DEMO_CHECKPOINT = Path(__file__).resolve().parents[1] / "weights" / "demo-synth.safetensors"


# Header flag of a checkpoint saved without the classifier layers (`save_checkpoint(..., heads=False)`).
INFERENCE_ONLY = "inference_only"


def is_classifier_key(key: str) -> bool:
    """`heads.N.classifier.*`: the C-way layers only training needs (the descriptor stops before them)."""
    parts = key.split(".")
    return len(parts) == 4 and parts[0] == "heads" and parts[2] == "classifier"


def save_checkpoint(
    path: str | Path, model: ASANet, extra: dict[str, Any] | None = None, heads: bool = True
) -> Path:
    """Write the model's weights and config (plus JSON-serialisable `extra`, e.g. epoch or metrics).
    `heads=False` leaves out the classifier layers: an inference checkpoint (describe, index, service,
    evaluation), marked as such in its header; it cannot resume training."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        k: v.detach().contiguous().cpu()
        for k, v in model.state_dict().items()
        if heads or not is_classifier_key(k)
    }
    metadata = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_config": model.config.model_dump_json(),
        "extra": json.dumps(extra or {}),
    }
    if not heads or model.inference_only:
        metadata[INFERENCE_ONLY] = "true"
    tmp = path.with_name(path.name + ".tmp")
    save_file(state, str(tmp), metadata=metadata)
    tmp.replace(path)  # never leave a half-written checkpoint under the real name
    return path


def read_metadata(path: str | Path) -> tuple[ModelConfig, dict[str, Any]]:
    """The config and `extra` of a checkpoint, without loading its weights."""
    config, extra, _ = read_header(path)
    return config, extra


def is_inference_only(path: str | Path) -> bool:
    """Whether a checkpoint was saved without its classifier layers."""
    return read_header(path)[2]


def read_header(path: str | Path) -> tuple[ModelConfig, dict[str, Any], bool]:
    """(config, extra, inference_only) of a checkpoint, without loading its weights."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{path}: not a safetensors file ({exc})") from exc
    if metadata.get("format") != FORMAT:
        raise CheckpointError(
            f"{path}: a safetensors file but not an asa-geoloc checkpoint (no '{FORMAT}' tag)"
        )
    if metadata.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format version {metadata.get('format_version')!r}, "
            f"this code reads {FORMAT_VERSION!r}"
        )
    try:
        config = ModelConfig.model_validate_json(metadata["model_config"])
    except (KeyError, ValidationError) as exc:
        raise CheckpointError(f"{path}: invalid model config in checkpoint: {exc}") from exc
    return config, json.loads(metadata.get("extra", "{}")), metadata.get(INFERENCE_ONLY) == "true"


_INITIALISERS = (
    "uniform_", "normal_", "trunc_normal_", "constant_", "ones_", "zeros_",
    "kaiming_uniform_", "kaiming_normal_", "xavier_uniform_", "xavier_normal_", "orthogonal_",
)  # fmt: skip


@contextlib.contextmanager
def initialisation_skipped() -> Iterator[None]:
    """torch.nn.init's initialisers do nothing while a network whose weights are about to be loaded is
    built: initialising ViT-L/14's 300M parameters took 14 s, for values the checkpoint replaces."""
    saved = {name: getattr(torch.nn.init, name) for name in _INITIALISERS}
    try:
        for name in saved:
            setattr(torch.nn.init, name, _unchanged)
        yield
    finally:
        for name, function in saved.items():
            setattr(torch.nn.init, name, function)


def _unchanged(tensor: torch.Tensor, *args: Any, **kwargs: Any) -> torch.Tensor:
    return tensor


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> ASANet:
    """Rebuild the network from a checkpoint, in eval mode. Any missing, unexpected or mis-shaped tensor is
    a CheckpointError naming it. An inference checkpoint gives a model without classifier layers
    (`model.inference_only`): `describe` works, a training forward raises."""
    from safetensors.torch import load_file

    config, _, inference_only = read_header(path)
    with initialisation_skipped():  # every parameter is loaded below (a missing one is an error)
        model = ASANet(config, classifiers=not inference_only)
    state = load_file(str(path))
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [
        f"{k}: {tuple(state[k].shape)} vs {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and state[k].shape != v.shape
    ]
    if missing or unexpected or shapes:
        raise CheckpointError(
            f"{path}: weights do not match its config ({config.backbone}, K={config.num_parts}): "
            f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}, "
            f"shape mismatches {shapes[:5]}"
        )
    model.load_state_dict(state)
    return model.to(device).eval()


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file (identifies the checkpoint an index was built with)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
