"""model.explain: ASA's part maps of the committed demo model, their heat-map overlays and asa-explain."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from index.torch_describer import TorchDescriber
from model.asa import aggregate_parts
from model.checkpoint import DEMO_CHECKPOINT
from model.explain import CAPTION_PX, LEGEND_PX, as_json, colour, explain, panels


@pytest.fixture(scope="module")
def describer() -> TorchDescriber:
    return TorchDescriber.from_checkpoint(DEMO_CHECKPOINT, "cpu")


def photo(seed: int, size: int = 200) -> Image.Image:
    rng = np.random.default_rng(seed)
    base = np.zeros((size, size, 3), np.uint8)
    base[: size // 2] = (40, 120, 40)  # a field above, a road below, some noise
    base[size // 2 :] = (150, 150, 150)
    return Image.fromarray(np.clip(base + rng.normal(0, 20, base.shape), 0, 255).astype(np.uint8))


def test_the_part_maps_are_the_weights_asa_aggregates_with(describer):
    model, images = describer.model, torch.stack([describer.preprocess(photo(s)) for s in (1, 2, 3)])
    explained = explain(model, images)
    k, grid = model.config.num_parts, model.backbone.grid
    assert explained.weights.shape == (3, k, grid, grid) and explained.grid == (grid, grid)
    assert explained.weights.sum(dim=(2, 3)) == pytest.approx(torch.ones(3, k), abs=1e-5)
    with torch.inference_mode():
        _, patches = model.backbone(images)
        parts = aggregate_parts(patches, k, model.config.strategy, model.config.alpha, model.config.beta)
    flat = explained.weights.flatten(2)  # [B, K, N]: weighting the patches by them gives ASA's parts
    torch.testing.assert_close(torch.einsum("bkn,bnd->bkd", flat, patches.float()), parts.float())
    anchors = explained.anchors
    assert anchors.shape == (3, k)
    for b in range(3):  # each part's anchor patch carries its largest weight (cos(0) = 1 is the maximum)
        for part in range(k):
            assert flat[b, part, anchors[b, part]] == pytest.approx(float(flat[b, part].max()))
    assert set(explained.assignment.unique().tolist()) <= set(range(k))


def test_panels_and_json_of_one_image(describer):
    image = photo(4, 180)
    explained = explain(describer.model, describer.preprocess(image).unsqueeze(0))
    k = describer.config.num_parts
    sheet = panels(image, explained)
    assert sheet.size == (180 * (k + 1) + LEGEND_PX, 180 + CAPTION_PX)  # captions and the colour scale
    pixels = np.asarray(sheet)
    assert np.array_equal(pixels[:180, :180], np.asarray(image))  # the photo itself first
    assert not np.array_equal(pixels[:180, 180:360], np.asarray(image))
    assert (pixels[180:, : 180 * (k + 1)] < 128).any()  # each panel's caption is written under it
    scale = pixels[CAPTION_PX : 180 - CAPTION_PX, 180 * (k + 1) + LEGEND_PX // 2]  # high at the top
    assert np.abs(scale[0].astype(int) - colour(np.array([1.0]))[0]).max() <= 8
    assert np.abs(scale[-1].astype(int) - colour(np.array([0.0]))[0]).max() <= 8
    assert panels(image, explained, part=k - 1).size == (360 + LEGEND_PX, 180 + CAPTION_PX)
    with pytest.raises(ValueError, match="part must be"):
        panels(image, explained, part=k)
    data = json.loads(json.dumps(as_json(explained)))
    assert data["grid"] == list(explained.grid) and len(data["weights"]) == k
    assert colour(np.array([0.0, 1.0])).tolist() == [[0, 0, 4], [252, 255, 164]]


def test_asa_explain_writes_a_panel_per_image_and_refuses_bad_input(tmp_path, capsys):
    from model.cli.explain import main

    for name in ("a", "b"):
        photo(ord(name), 150).save(tmp_path / f"{name}.png")
    out = tmp_path / "out"
    assert main([str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--out", str(out), "--json"]) == 0
    k = 2  # the demo model's parts
    for name in ("a", "b"):
        assert Image.open(out / f"{name}.explain.png").size == (150 * (k + 1) + LEGEND_PX, 150 + CAPTION_PX)
        assert json.loads((out / f"{name}.explain.json").read_text())["grid"] == [20, 20]  # 320 px / 16
    (tmp_path / "bad.png").write_bytes(b"not an image")
    assert main([str(tmp_path / "bad.png"), "--out", str(tmp_path / "o2")]) == 2
    assert main([str(tmp_path / "a.png"), "--out", str(tmp_path / "o3"), "--part", "5"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-2].startswith("asa-explain: error: ") and "not a readable image" in err[-2]
    assert "--part must be in 0..1" in err[-1] and not (tmp_path / "o2").exists()
