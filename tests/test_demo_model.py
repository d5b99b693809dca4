"""The committed demo model: it loads, has the documented shape, and localises unseen synthetic places."""

import json

import torch

from model.checkpoint import DEMO_CHECKPOINT, load_checkpoint
from model.cli.evaluate import main as eval_main
from synth.cli.synth import main as synth_main


def test_demo_checkpoint_loads_with_the_documented_config():
    model = load_checkpoint(DEMO_CHECKPOINT)
    config = model.config
    assert (config.backbone, config.stem, config.img_size, config.num_parts, config.strategy) == (
        "vit_micro",
        "conv",
        320,
        2,
        "soft",
    )
    assert DEMO_CHECKPOINT.stat().st_size < 25 * 2**20
    assert model.inference_only  # committed without the training-only classifier layers
    descriptors = model.describe(torch.randn(2, 3, 320, 320))
    assert descriptors.shape == (2, 1536)


def test_demo_model_beats_chance_by_far_on_an_unseen_world(tmp_path):
    # A world from a seed that neither training (1) nor the documented test split (2) used.
    root = tmp_path / "unseen"
    assert (
        synth_main(
            [
                "--out",
                str(root),
                "--seed",
                "99",
                "--train-locations",
                "0",
                "--test-locations",
                "20",
                "--distractors",
                "10",
                "--views",
                "4",
                "--size",
                "160",
                "--workers",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    out = tmp_path / "metrics.json"
    assert (
        eval_main(["--data", str(root), "--workers", "0", "--json", str(out)]) == 0
    )  # the default checkpoint
    d2s = json.loads(out.read_text())["drone->satellite"]
    # 30 gallery tiles: chance is 3.3%. Measured with the committed model: 97.50% (earlier: 91.25%, 82.5%).
    assert d2s["R@1"] > 85, d2s
