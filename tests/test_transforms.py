"""Tests for model.transforms (CPU, tiny images)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from PIL import Image

from model.config import ModelConfig
from model.transforms import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    EvalTransform,
    TrainTransform,
    to_normalized_tensor,
)

SIZE = 32


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _normalized(rgb: tuple[int, int, int]) -> torch.Tensor:
    """Expected normalised value of one 8-bit RGB pixel, shape (3,)."""
    values = [(c / 255.0 - m) / s for c, m, s in zip(rgb, IMAGENET_MEAN, IMAGENET_STD, strict=True)]
    return torch.tensor(values, dtype=torch.float32)


def _solid(rgb: tuple[int, int, int], size: tuple[int, int] = (SIZE, SIZE)) -> Image.Image:
    return Image.new("RGB", size, rgb)


def _two_halves(size: int = SIZE) -> Image.Image:
    """Left half red, right half blue: a horizontal flip swaps them."""
    array = np.zeros((size, size, 3), dtype=np.uint8)
    array[:, : size // 2] = (255, 0, 0)
    array[:, size // 2 :] = (0, 0, 255)
    return Image.fromarray(array)


def _noise(width: int = 45, height: int = 37, seed: int = 0) -> Image.Image:
    rng = np.random.default_rng(seed)
    return Image.fromarray(rng.integers(0, 256, (height, width, 3), dtype=np.uint8))


def test_imagenet_constants() -> None:
    assert IMAGENET_MEAN == (0.485, 0.456, 0.406)
    assert IMAGENET_STD == (0.229, 0.224, 0.225)


def test_to_normalized_tensor_exact_values() -> None:
    tensor = to_normalized_tensor(_solid((255, 0, 128), (5, 3)))
    assert tensor.shape == (3, 3, 5)
    assert tensor.dtype == torch.float32
    expected = torch.tensor([(1.0 - 0.485) / 0.229, (0.0 - 0.456) / 0.224, (128 / 255 - 0.406) / 0.225])
    assert torch.allclose(tensor[:, 1, 2], expected, atol=1e-6)
    assert torch.allclose(tensor, expected.view(3, 1, 1).expand(3, 3, 5), atol=1e-6)


def test_to_normalized_tensor_converts_grayscale() -> None:
    tensor = to_normalized_tensor(Image.new("L", (4, 4), 255))
    assert tensor.shape == (3, 4, 4)
    assert torch.allclose(tensor[:, 0, 0], _normalized((255, 255, 255)), atol=1e-6)


@pytest.mark.parametrize("view", ["satellite", "drone"])
def test_train_output_shape_and_dtype(view: str) -> None:
    out = TrainTransform(SIZE, view, pad=4, color_jitter=0.3)(_noise(), _gen(0))
    assert out.shape == (3, SIZE, SIZE)
    assert out.dtype == torch.float32
    assert out.is_contiguous()


def test_default_rotation_per_view() -> None:
    assert TrainTransform(SIZE, "satellite").rotate_degrees == 90.0
    assert TrainTransform(SIZE, "drone").rotate_degrees == 0.0
    assert TrainTransform(SIZE, "drone", rotate_degrees=15).rotate_degrees == 15.0


def test_invalid_arguments_raise() -> None:
    with pytest.raises(ValueError, match="view"):
        TrainTransform(SIZE, "street")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pad"):
        TrainTransform(SIZE, "drone", pad=-1)
    with pytest.raises(ValueError, match="rotate_degrees"):
        TrainTransform(SIZE, "satellite", rotate_degrees=-5)
    with pytest.raises(ValueError, match="size"):
        EvalTransform(0)


def _corners(tensor: torch.Tensor) -> list[torch.Tensor]:
    return [tensor[:, 0, 0], tensor[:, 0, -1], tensor[:, -1, 0], tensor[:, -1, -1]]


def test_rotation_leaves_black_corners() -> None:
    black, white = _normalized((0, 0, 0)), _normalized((255, 255, 255))
    transform = TrainTransform(SIZE, "satellite", rotate_degrees=90, hflip=False)
    fully_black = 0
    for seed in range(20):
        out = transform(_solid((255, 255, 255)), _gen(seed))
        # The centre is never moved by a rotation about the centre.
        assert torch.allclose(out[:, SIZE // 2, SIZE // 2], white, atol=1e-5)
        fully_black += all(torch.allclose(c, black, atol=1e-5) for c in _corners(out))
    # Angles in roughly 5..85 degrees (most of U(-90, 90)) blacken all corners.
    assert fully_black >= 10


def test_zero_rotation_keeps_corners() -> None:
    white = _normalized((255, 255, 255))
    transform = TrainTransform(SIZE, "satellite", rotate_degrees=0)
    for seed in range(10):
        out = transform(_solid((255, 255, 255)), _gen(seed))
        assert all(torch.allclose(c, white, atol=1e-5) for c in _corners(out))


def test_drone_view_is_not_rotated_by_default() -> None:
    white = _normalized((255, 255, 255))
    for seed in range(10):
        out = TrainTransform(SIZE, "drone")(_solid((255, 255, 255)), _gen(seed))
        assert all(torch.allclose(c, white, atol=1e-5) for c in _corners(out))


def test_hflip_mirrors_and_happens_both_ways() -> None:
    image = _two_halves()
    plain = EvalTransform(SIZE)(image)
    assert not torch.equal(plain, plain.flip(-1))  # the image is asymmetric
    transform = TrainTransform(SIZE, "drone")
    outcomes = set()
    for seed in range(20):
        out = transform(image, _gen(seed))
        if torch.equal(out, plain):
            outcomes.add("kept")
        elif torch.equal(out, plain.flip(-1)):
            outcomes.add("mirrored")
        else:
            pytest.fail("output is neither the image nor its mirror")
    assert outcomes == {"kept", "mirrored"}


def test_hflip_disabled_never_mirrors() -> None:
    image = _two_halves()
    plain = EvalTransform(SIZE)(image)
    transform = TrainTransform(SIZE, "drone", hflip=False)
    assert all(torch.equal(transform(image, _gen(s)), plain) for s in range(10))


@pytest.mark.parametrize("view", ["satellite", "drone"])
def test_same_seed_same_tensor_different_seed_differs(view: str) -> None:
    transform = TrainTransform(SIZE, view, pad=6, color_jitter=0.4)
    image = _noise()
    first = transform(image, _gen(123))
    assert torch.equal(first, transform(image, _gen(123)))
    assert not torch.equal(first, transform(image, _gen(124)))


def test_global_rng_does_not_matter() -> None:
    transform = TrainTransform(SIZE, "satellite", pad=4, color_jitter=0.2)
    image = _noise()
    torch.manual_seed(0)
    np.random.seed(0)
    first = transform(image, _gen(7))
    torch.manual_seed(99)
    np.random.seed(99)
    assert torch.equal(first, transform(image, _gen(7)))


def test_pad_and_crop_keeps_size_and_varies_the_window() -> None:
    transform = TrainTransform(SIZE, "drone", hflip=False, pad=8)
    image = _noise()
    outs = [transform(image, _gen(s)) for s in range(8)]
    assert all(out.shape == (3, SIZE, SIZE) for out in outs)
    assert len({out.numpy().tobytes() for out in outs}) > 1


def test_pad_uses_edge_mode_not_black() -> None:
    colour = (10, 200, 90)
    out = TrainTransform(SIZE, "drone", pad=10)(_solid(colour), _gen(3))
    # Edge padding of a solid image stays that colour everywhere.
    assert torch.allclose(out, _normalized(colour).view(3, 1, 1).expand_as(out), atol=1e-5)


def test_color_jitter_changes_pixels_and_is_off_by_default() -> None:
    image = _noise()
    plain = EvalTransform(SIZE)(image)
    assert TrainTransform(SIZE, "drone").color_jitter == 0.0
    jitter = TrainTransform(SIZE, "drone", hflip=False, color_jitter=0.5)
    assert not torch.equal(jitter(image, _gen(1)), plain)


def test_eval_transform_deterministic_and_bicubic() -> None:
    image = _noise()
    transform = EvalTransform(24)
    out = transform(image)
    assert out.shape == (3, 24, 24)
    assert torch.equal(out, transform(image))
    bicubic = to_normalized_tensor(image.resize((24, 24), Image.Resampling.BICUBIC))
    bilinear = to_normalized_tensor(image.resize((24, 24), Image.Resampling.BILINEAR))
    assert torch.equal(out, bicubic)
    assert not torch.equal(out, bilinear)


def test_train_transform_resizes_bicubic() -> None:
    image = _noise()
    out = TrainTransform(24, "drone", hflip=False)(image, _gen(0))
    assert torch.equal(out, to_normalized_tensor(image.resize((24, 24), Image.Resampling.BICUBIC)))


def test_transforms_are_picklable() -> None:
    train = pickle.loads(pickle.dumps(TrainTransform(SIZE, "satellite", pad=2)))
    image = _noise()
    assert torch.equal(train(image, _gen(5)), TrainTransform(SIZE, "satellite", pad=2)(image, _gen(5)))
    assert pickle.loads(pickle.dumps(EvalTransform(SIZE))).size == SIZE


def test_transforms_normalise_with_the_given_mean_and_std() -> None:
    mean, std = (0.5, 0.5, 0.5), (0.25, 0.5, 1.0)
    image = _solid((255, 0, 128))
    expected = torch.tensor([(c / 255.0 - m) / s for c, m, s in zip((255, 0, 128), mean, std, strict=True)])
    evaluated = EvalTransform(SIZE, mean, std)(image)
    assert torch.allclose(evaluated[:, 0, 0], expected, atol=1e-6)
    assert not torch.allclose(evaluated, EvalTransform(SIZE)(image))
    trained = TrainTransform(SIZE, "drone", hflip=False, mean=mean, std=std)(image, _gen(0))
    assert torch.equal(trained, evaluated)
    assert torch.equal(to_normalized_tensor(image, mean, std), evaluated)


def test_eval_transform_for_model_reads_the_config() -> None:
    config = ModelConfig(backbone="vit_micro", img_size=32, mean=(0.1, 0.2, 0.3), std=(0.3, 0.2, 0.1))
    transform = EvalTransform.for_model(config)
    assert (transform.size, transform.mean, transform.std) == (32, config.mean, config.std)
    default = EvalTransform.for_model(ModelConfig(backbone="vit_micro", img_size=32))
    assert (default.mean, default.std) == (IMAGENET_MEAN, IMAGENET_STD)
    image = _noise()
    assert not torch.equal(transform(image), default(image))
    assert torch.equal(default(image), EvalTransform(32)(image))
