"""The checkpoint format: a round trip rebuilds the same network; anything else is a clear error."""

import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from model.checkpoint import (
    DEMO_CHECKPOINT,
    CheckpointError,
    file_sha256,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
)
from model.config import ModelConfig
from model.network import ASANet
from model.transforms import IMAGENET_MEAN, IMAGENET_STD

CONFIG = ModelConfig(backbone="vit_micro", img_size=32, num_parts=3, strategy="kmeans-hard", num_classes=4)


def trained_like_model() -> ASANet:
    torch.manual_seed(0)
    model = ASANet(CONFIG)
    model.train()
    model(torch.randn(4, 3, 32, 32), torch.randn(4, 3, 32, 32))  # moves BatchNorm running statistics
    return model.eval()


def test_round_trip_gives_identical_descriptors(tmp_path):
    model = trained_like_model()
    path = save_checkpoint(tmp_path / "ckpt.safetensors", model, extra={"epoch": 7})
    loaded = load_checkpoint(path)
    assert loaded.config == CONFIG and not loaded.training
    images = torch.randn(2, 3, 32, 32)
    assert torch.equal(loaded.describe(images), model.describe(images))
    config, extra = read_metadata(path)
    assert config == CONFIG and extra == {"epoch": 7}
    assert len(file_sha256(path)) == 64
    assert not list(tmp_path.glob("*.tmp"))


def test_rejects_files_that_are_not_checkpoints(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"definitely not safetensors")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(tmp_path / "junk.safetensors")
    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(CheckpointError, match="not an asa-geoloc checkpoint"):
        load_checkpoint(tmp_path / "plain.safetensors")


def test_rejects_weights_that_do_not_match_the_config(tmp_path):
    model = trained_like_model()
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    metadata = {
        "format": "asa-geoloc-checkpoint",
        "format_version": "1",
        "model_config": CONFIG.model_copy(update={"num_classes": 9}).model_dump_json(),
        "extra": "{}",
    }
    save_file(state, str(tmp_path / "mismatch.safetensors"), metadata=metadata)
    with pytest.raises(CheckpointError, match=r"classifier\.weight"):
        load_checkpoint(tmp_path / "mismatch.safetensors")
    metadata["model_config"] = json.dumps({"backbone": "vit_micro", "img_size": 30})
    save_file(state, str(tmp_path / "badconfig.safetensors"), metadata=metadata)
    with pytest.raises(CheckpointError, match="invalid model config"):
        load_checkpoint(tmp_path / "badconfig.safetensors")
    metadata["format_version"] = "99"
    save_file(state, str(tmp_path / "future.safetensors"), metadata=metadata)
    with pytest.raises(CheckpointError, match="version"):
        load_checkpoint(tmp_path / "future.safetensors")


def test_input_normalisation_travels_with_the_checkpoint(tmp_path):
    config = CONFIG.model_copy(update={"mean": (0.5, 0.4, 0.3), "std": (0.2, 0.3, 0.4)})
    path = save_checkpoint(tmp_path / "custom.safetensors", ASANet(config))
    read, _ = read_metadata(path)
    assert (read.mean, read.std, read.resize) == ((0.5, 0.4, 0.3), (0.2, 0.3, 0.4), "squash-bicubic")
    assert load_checkpoint(path).config == config
    with safe_open(str(path), framework="pt") as f:
        assert json.loads(f.metadata()["model_config"])["mean"] == [0.5, 0.4, 0.3]


def test_checkpoint_saved_before_normalisation_was_recorded_reads_todays_values(tmp_path):
    model = trained_like_model()
    older = {
        k: v for k, v in json.loads(CONFIG.model_dump_json()).items() if k not in ("mean", "std", "resize")
    }
    metadata = {"format": "asa-geoloc-checkpoint", "format_version": "1", "model_config": json.dumps(older)}
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    save_file(state, str(tmp_path / "older.safetensors"), metadata=metadata)
    config, _ = read_metadata(tmp_path / "older.safetensors")
    assert (config.mean, config.std) == (IMAGENET_MEAN, IMAGENET_STD) and config.resize == "squash-bicubic"
    demo, _ = read_metadata(DEMO_CHECKPOINT)  # trained with the default normalisation, which it records
    assert (demo.mean, demo.std) == (IMAGENET_MEAN, IMAGENET_STD)
