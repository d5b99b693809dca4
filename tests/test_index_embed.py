"""index.torch_describer: preprocessing as the checkpoint records it (size, mean, std); so does the build."""

from __future__ import annotations

from pathlib import Path

import faiss
import numpy as np
import pytest
import torch
from PIL import Image

from index.build.options import BuildOptions
from index.build.runner import build_index
from index.sources import Sources
from index.torch_describer import TorchDescriber
from model.checkpoint import save_checkpoint
from model.config import ModelConfig
from model.images import open_rgb
from model.network import ASANet
from model.transforms import EvalTransform

SIZE = 32
CONFIG = ModelConfig(backbone="vit_micro", img_size=SIZE, num_parts=2, num_classes=4)
CUSTOM = CONFIG.model_copy(update={"mean": (0.2, 0.3, 0.4), "std": (0.5, 0.4, 0.3)})


def checkpoint(path: Path, config: ModelConfig) -> Path:
    torch.manual_seed(0)  # the same weights for both configs: only the preprocessing differs
    return save_checkpoint(path, ASANet(config).eval())


@pytest.fixture(scope="module")
def describers(tmp_path_factory) -> tuple[TorchDescriber, TorchDescriber]:
    folder = tmp_path_factory.mktemp("checkpoints")
    default = TorchDescriber.from_checkpoint(checkpoint(folder / "default.safetensors", CONFIG))
    custom = TorchDescriber.from_checkpoint(checkpoint(folder / "custom.safetensors", CUSTOM))
    return default, custom


def noise(seed: int, size: tuple[int, int] = (45, 37)) -> Image.Image:
    rng = np.random.default_rng(seed)
    return Image.fromarray(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))


def test_preprocess_uses_the_checkpoints_normalisation(describers):
    default, custom = describers
    image = noise(0)
    assert (custom.config.mean, custom.config.std) == (CUSTOM.mean, CUSTOM.std)
    assert torch.equal(default.preprocess(image), EvalTransform(SIZE)(image))
    assert torch.equal(custom.preprocess(image), EvalTransform(SIZE, CUSTOM.mean, CUSTOM.std)(image))
    assert not torch.allclose(custom.preprocess(image), default.preprocess(image))
    assert custom.preprocess(image).shape == (3, SIZE, SIZE)
    decoded = image.resize((SIZE, SIZE), Image.Resampling.BICUBIC)  # as open_rgb(path, SIZE) decodes
    assert torch.equal(custom.preprocess(decoded), custom.preprocess(image))  # no second resampling


def test_descriptors_follow_the_preprocessing(describers):
    default, custom = describers
    images = [noise(1), noise(2)]
    expected = custom.describe_batch(torch.stack([custom.preprocess(i) for i in images]))
    np.testing.assert_array_equal(custom.describe_images(images), expected)
    assert not np.allclose(custom.describe_images(images), default.describe_images(images))


def test_index_build_embeds_with_the_checkpoints_normalisation(describers, tmp_path):
    _, custom = describers
    gallery = tmp_path / "gallery"
    for n in range(3):
        (gallery / f"{n:04d}").mkdir(parents=True)
        noise(10 + n, (40, 40)).save(gallery / f"{n:04d}" / f"{n:04d}.png")
    table = tmp_path / "geotags.csv"
    table.write_text("id,lat,lon\n" + "".join(f"{n:04d},1.{n},2.{n}\n" for n in range(3)))
    path = tmp_path / "custom.safetensors"
    checkpoint(path, CUSTOM)
    options = BuildOptions(view="satellite", workers=0, batch_size=4)  # one batch, as describe_images below
    build_index(
        tmp_path / "index", Sources(images=[(gallery, table)]), path, options, device="cpu", progress=False
    )
    stored = faiss.read_index(str(tmp_path / "index" / "index.faiss"))
    vectors = stored.reconstruct_n(0, stored.ntotal)
    files = sorted(gallery.glob("*/*.png"))
    expected = custom.describe_images([open_rgb(f, SIZE) for f in files])
    np.testing.assert_allclose(vectors, expected, atol=1e-5)
