"""bench/descriptor_variants.py: test-time variants of the descriptor (input size, multi-scale gallery)."""

import pytest
import torch

from model.checkpoint import DEMO_CHECKPOINT, load_checkpoint
from tests.support.bench import load_bench_script


@pytest.fixture(scope="module")
def script():
    return load_bench_script("descriptor_variants")


@pytest.fixture(scope="module")
def demo():
    return load_checkpoint(DEMO_CHECKPOINT)


def test_the_model_at_its_own_size_describes_identically_and_other_sizes_take_their_grid(script, demo):
    images = torch.rand(2, 3, demo.config.img_size, demo.config.img_size)
    same = script.at_input_size(demo, demo.config.img_size)
    assert torch.equal(script.describe_batched(same, images), script.describe_batched(demo, images))
    larger = script.at_input_size(demo, demo.config.img_size + 32)
    assert larger.backbone.grid == demo.backbone.grid + 2
    assert script.describe_batched(larger, torch.rand(1, 3, 352, 352)).shape == (1, 1536)


def test_centre_crop_keeps_the_centre_and_the_size(script):
    images = torch.zeros(1, 3, 40, 40)
    images[..., 10:30, 10:30] = 1.0  # the central half of each side is white, the border black
    crop = script.centre_crop(images, 0.5)
    assert crop.shape == images.shape
    assert torch.allclose(crop, torch.ones_like(crop), atol=1e-6)
    assert script.centre_crop(images, 0.9).min() == 0.0  # a larger window still holds the black border


def test_variants_partition_rings_and_the_base_row_without_crops_is_the_plain_descriptor(script, synth, demo):
    rows = script.variant_metrics(DEMO_CHECKPOINT, synth, sizes=[], crops=[0.6])
    size = load_checkpoint(DEMO_CHECKPOINT).config.img_size
    base, zoomed = rows[f"{size} px"], rows[f"{size} px + gallery crop 0.6"]
    assert set(base) == {"150 m", "70 m", "all"}
    expected = load_bench_script("per_altitude").per_ring_metrics(DEMO_CHECKPOINT, synth, "full")
    for ring in base:
        assert base[ring]["R@1"] == pytest.approx(expected[ring]["R@1"])
        assert base[ring]["AP"] == pytest.approx(expected[ring]["AP"], abs=1e-6)
    assert set(zoomed) == set(base)
    # the crop row's gallery: each tile's descriptor summed with its centre crop's (a tiny split's ranks may
    # not move, so this checks the descriptors themselves)
    images = torch.rand(2, 3, size, size)
    plain = script.describe_batched(demo, images)
    crop = script.describe_batched(demo, script.centre_crop(images, 0.6))
    summed = script.zoomed_gallery(demo, images, (0.6,))
    assert torch.allclose(summed, torch.nn.functional.normalize(plain + crop, dim=1), atol=1e-6)
    assert not torch.allclose(summed, plain, atol=1e-3)
