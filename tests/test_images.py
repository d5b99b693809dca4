"""model.images: the image suffix table and the one open -> EXIF orientation -> RGB (-> resize) path."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.images import (
    IMAGE_SUFFIXES,
    PIL_FORMATS,
    is_image_name,
    open_rgb,
    resize_square,
    to_rgb,
    upright_rgb,
    use_draft,
)


def test_one_table_of_image_suffixes() -> None:
    assert {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".webp", ".bmp"} == IMAGE_SUFFIXES
    assert set(PIL_FORMATS) == {"JPEG", "PNG", "TIFF", "WEBP", "BMP"}
    for name in ("a.jpg", "B.JPEG", "c.Png", "d.tif", "e.TIFF", "f.webp", "g.BMP"):
        assert is_image_name(name), name
    for name in ("._a.jpg", ".hidden.png", "notes.txt", "geotags.csv", "jpg", "a.jpg.tmp"):
        assert not is_image_name(name), name


@pytest.mark.parametrize("suffix", sorted(IMAGE_SUFFIXES))
def test_every_listed_suffix_opens(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"x{suffix}"
    Image.new("RGB", (6, 4), (10, 200, 30)).save(path)
    image = open_rgb(path)
    assert (image.mode, image.size) == ("RGB", (6, 4))


def test_open_rgb_converts_mode(tmp_path: Path) -> None:
    path = tmp_path / "rgba.png"
    Image.new("RGBA", (6, 4), (1, 2, 3, 100)).save(path)
    image = open_rgb(path)
    assert image.mode == "RGB"
    assert image.size == (6, 4)
    assert image.getpixel((0, 0)) == (1, 2, 3)


def test_open_rgb_applies_exif_orientation(tmp_path: Path) -> None:
    path = tmp_path / "rotated.jpg"
    exif = Image.Exif()
    exif[0x0112] = 6  # Orientation: rotate 90 degrees clockwise to display.
    Image.new("RGB", (20, 10), (200, 10, 10)).save(path, exif=exif)
    assert open_rgb(path).size == (10, 20)


def test_open_rgb_closes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "x.png"
    Image.new("RGB", (3, 3), (5, 5, 5)).save(path)
    image = open_rgb(path)
    path.unlink()  # pixels must already be in memory
    assert image.getpixel((1, 1)) == (5, 5, 5)
    assert getattr(image, "fp", None) is None


def test_open_rgb_with_size_is_the_bicubic_square_resize(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    path = tmp_path / "noise.png"
    Image.fromarray(rng.integers(0, 256, (37, 45, 3), dtype=np.uint8)).save(path)
    resized = open_rgb(path, 24)
    assert resized.size == (24, 24)
    assert np.array_equal(np.asarray(resized), np.asarray(resize_square(open_rgb(path), 24)))
    bicubic = Image.open(path).convert("RGB").resize((24, 24), Image.Resampling.BICUBIC)
    assert np.array_equal(np.asarray(resized), np.asarray(bicubic))


def test_draft_only_for_jpegs_much_larger_than_the_target() -> None:
    def jpeg(side: int) -> Image.Image:
        buffer = io.BytesIO()
        Image.new("RGB", (side, side), (90, 90, 90)).save(buffer, "JPEG")
        return Image.open(io.BytesIO(buffer.getvalue()))

    large = jpeg(1024)
    use_draft(large, 64)  # 16x the target: decoded at a reduced scale, still >= 4x the target
    assert 4 * 64 <= large.size[0] < 1024
    small = jpeg(256)
    use_draft(small, 64)  # only 4x the target: decoded exactly as asa-eval decodes it
    assert small.size == (256, 256)
    unsized = jpeg(1024)
    use_draft(unsized, None)
    assert unsized.size == (1024, 1024)


def test_upright_rgb_keeps_an_open_image_usable_after_close() -> None:
    buffer = io.BytesIO()
    Image.new("LA", (5, 7), (200, 255)).save(buffer, "PNG")
    with Image.open(io.BytesIO(buffer.getvalue())) as opened:
        image = upright_rgb(opened)
    assert (image.mode, image.size, image.getpixel((0, 0))) == ("RGB", (5, 7), (200, 200, 200))
    assert upright_rgb(image, 3).size == (3, 3)


def test_to_rgb_scales_16_bit_and_stretches_float() -> None:
    sixteen = Image.fromarray(np.array([[0, 65535]], dtype=np.uint16))
    assert sixteen.mode.startswith("I;16")
    assert [to_rgb(sixteen).getpixel((x, 0)) for x in (0, 1)] == [(0, 0, 0), (255, 255, 255)]
    floats = Image.fromarray(np.array([[-2.0, 0.0, 2.0]], dtype=np.float32))
    assert [to_rgb(floats).getpixel((x, 0))[0] for x in (0, 1, 2)] == [0, 128, 255]
    rgb = Image.new("RGB", (2, 2))
    assert to_rgb(rgb) is rgb
