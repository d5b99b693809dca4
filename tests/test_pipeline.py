"""The whole offline pipeline on a tiny generated set: asa-synth -> asa-train -> asa-eval."""

import json

from model.cli.evaluate import main as eval_main
from model.cli.train import main as train_main
from synth.cli.synth import main as synth_main
from tests.support import REPO


def test_synth_train_eval(tmp_path):
    train_root, test_root = tmp_path / "train", tmp_path / "test"
    common = ["--views", "3", "--size", "64", "--workers", "1", "--quiet"]
    assert (
        synth_main(
            [
                "--out",
                str(train_root),
                "--seed",
                "7",
                "--train-locations",
                "6",
                "--test-locations",
                "0",
                "--distractors",
                "0",
                *common,
            ]
        )
        == 0
    )
    assert (
        synth_main(
            [
                "--out",
                str(test_root),
                "--seed",
                "8",
                "--train-locations",
                "0",
                "--test-locations",
                "3",
                "--distractors",
                "2",
                *common,
            ]
        )
        == 0
    )
    run = tmp_path / "run"
    overrides = [
        "model.backbone=vit_micro",
        "model.img_size=64",
        "optim.batch_size=6",
        "optim.epochs=3",
        "data.workers=0",
        "optim.optimizer=adamw",
        "optim.lr_heads=0.003",
        "optim.lr_backbone=0.003",
        "optim.weight_decay=0.05",
    ]
    args = [
        "--config",
        str(REPO / "configs" / "demo-synth.yaml"),
        "--data",
        str(train_root),
        "--out",
        str(run),
    ]
    assert train_main([*args, *[a for o in overrides for a in ("--set", o)]]) == 0
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert len(log) == 3 and log[-1]["loss"]["total"] < log[0]["loss"]["total"]
    metrics = tmp_path / "metrics.json"
    assert (
        eval_main(
            [
                "--checkpoint",
                str(run / "last.safetensors"),
                "--data",
                str(test_root),
                "--workers",
                "0",
                "--geotags",
                str(test_root / "geotags.csv"),
                "--json",
                str(metrics),
            ]
        )
        == 0
    )
    results = json.loads(metrics.read_text())
    assert {"R@1", "AP", "median_m", "MA@25m"} <= set(results["drone->satellite"])
    assert results["satellite->drone"]["AP"] > 0
