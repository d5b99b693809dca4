"""The opt-in viewpoint augmentations (data.augment): off by default, deterministic per sample seed, each one
changes the image when on, shape and normalisation unchanged."""

import numpy as np
import pytest
import torch
from PIL import Image
from pydantic import ValidationError

from model.config import DataConfig
from model.transforms import IMAGENET_MEAN, IMAGENET_STD, Augment, TrainTransform

SIZE = 32
OPTIONS = {
    "drone_rotation": {"drone_rotation": 45.0},
    "crop": {"crop_scale": 0.4, "crop_p": 1.0},
    "perspective": {"perspective": 0.4, "perspective_p": 1.0},
    "blur": {"blur_sigma": 2.0, "blur_p": 1.0},
    "haze": {"haze": 0.6, "haze_p": 1.0},
}


def noise(seed: int = 0) -> Image.Image:
    return Image.fromarray(np.random.default_rng(seed).integers(0, 256, (45, 37, 3), dtype=np.uint8))


def run(view: str, augment: Augment | None, seed: int, **kwargs) -> torch.Tensor:
    return TrainTransform(SIZE, view, augment=augment, **kwargs)(noise(), torch.Generator().manual_seed(seed))


def test_defaults_are_off_and_reproduce_todays_transform_draw_for_draw():
    assert DataConfig().augment == Augment()
    for view in ("satellite", "drone"):
        for seed in range(5):
            today = run(view, None, seed, pad=4, color_jitter=0.3)
            assert torch.equal(run(view, Augment(), seed, pad=4, color_jitter=0.3), today)
            # An option with probability 0 draws nothing either.
            assert torch.equal(
                run(view, Augment(crop_scale=0.5, crop_p=0.0), seed, pad=4, color_jitter=0.3), today
            )


@pytest.mark.parametrize("name", OPTIONS)
@pytest.mark.parametrize("view", ["satellite", "drone"])
def test_each_option_changes_the_image_only_when_on_and_is_deterministic(name, view):
    augment = Augment(**OPTIONS[name])
    for seed in range(3):
        plain = run(view, None, seed, hflip=False, rotate_degrees=0.0 if view == "satellite" else None)
        kwargs = {"hflip": False, "rotate_degrees": 0.0} if view == "satellite" else {"hflip": False}
        on = run(view, augment, seed, **kwargs)
        assert on.shape == plain.shape == (3, SIZE, SIZE) and on.dtype == torch.float32
        assert torch.equal(on, run(view, augment, seed, **kwargs))  # same seed, same image
        if name == "drone_rotation" and view == "satellite":
            assert torch.equal(on, plain)  # drone views only
        else:
            assert (on - plain).abs().max() > 0.1
    if name != "drone_rotation" or view == "drone":
        assert not torch.equal(run(view, augment, 0), run(view, augment, 1))  # another seed, another draw


def test_normalisation_is_unchanged():
    low = (torch.zeros(3) - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    high = (torch.ones(3) - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
    everything = Augment(**{k: v for option in OPTIONS.values() for k, v in option.items()})
    out = run("drone", everything, 0)
    assert ((out >= low.view(3, 1, 1) - 1e-6) & (out <= high.view(3, 1, 1) + 1e-6)).all()
    mean, std = (0.5, 0.5, 0.5), (0.25, 0.25, 0.25)
    solid = Image.new("RGB", (40, 40), (128, 128, 128))
    blurred = TrainTransform(
        SIZE, "drone", hflip=False, mean=mean, std=std, augment=Augment(blur_sigma=2, blur_p=1)
    )
    expected = (128 / 255 - 0.5) / 0.25  # a blurred solid image stays solid: only the normalisation acts
    assert torch.allclose(
        blurred(solid, torch.Generator().manual_seed(0)), torch.full((3, SIZE, SIZE), expected), atol=1e-5
    )


def test_probability_is_respected_and_values_are_validated():
    augment = Augment(haze=0.6, haze_p=0.5)
    changed = sum(not torch.equal(run("drone", augment, s, hflip=False), run("drone", None, s, hflip=False))
                  for s in range(40))  # fmt: skip
    assert 8 < changed < 32
    for bad in ({"crop_scale": 0}, {"haze_p": 1.5}, {"perspective": 1.0}, {"drone_rotation": -1}, {"fog": 1}):
        with pytest.raises(ValidationError):
            Augment(**bad)
    assert DataConfig.model_validate({"augment": {"blur_sigma": 1.5}}).augment.blur_sigma == 1.5
