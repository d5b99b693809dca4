"""`asa-eval` end to end on a small University-1652-shaped tree with a tiny model."""

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from model.checkpoint import load_checkpoint, save_checkpoint
from model.cli.evaluate import main
from model.config import ModelConfig
from model.evaluate import METRIC_KEYS, retrieval_metrics
from model.network import ASANet
from model.transforms import EvalTransform
from tests.support.models import give_trained_like_final_norm

BUILDINGS = ["0003", "0017", "0420"]
DISTRACTORS = ["0500", "0777"]


def write_image(path: Path, seed: int, size: int = 40) -> None:
    rng = np.random.default_rng(seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(rng.integers(0, 255, (size, size, 3), dtype=np.uint8)).save(path)


@pytest.fixture(scope="module")
def test_tree(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("u1652")
    for n, b in enumerate(BUILDINGS + DISTRACTORS):
        write_image(root / "test" / "gallery_satellite" / b / f"{b}.jpg", seed=100 + n)
        for v in range(3):
            write_image(
                root / "test" / "gallery_drone" / b / f"image-{v + 1:02d}.jpeg", seed=200 + 10 * n + v
            )
    for n, b in enumerate(BUILDINGS):
        write_image(root / "test" / "query_satellite" / b / f"{b}.jpg", seed=100 + n)
        for v in range(3):
            write_image(root / "test" / "query_drone" / b / f"image-{v + 1:02d}.jpeg", seed=200 + 10 * n + v)
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = give_trained_like_final_norm(
        ASANet(ModelConfig(backbone="vit_micro", img_size=64, num_classes=3))
    )
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.safetensors", model.eval())


def direct_metrics(
    checkpoint_model: ASANet, root: Path, query: str, gallery: str, buildings: list[str] | None = None
) -> dict[str, float]:
    """The same numbers computed without the CLI: one batch per folder straight through describe(); with
    `buildings`, the gallery folder as if it held only those."""
    transform = EvalTransform(64)

    def folder(split, only=None):
        paths = sorted(
            p for p in (root / "test" / split).glob("*/*") if only is None or p.parent.name in only
        )
        images = torch.stack([transform(Image.open(p).convert("RGB")) for p in paths])
        return checkpoint_model.describe(images), [int(p.parent.name) for p in paths]

    return retrieval_metrics(*folder(query), *folder(gallery, buildings))


def metrics_of(direction: dict) -> dict[str, float]:
    return {k: direction[k] for k in METRIC_KEYS}


def test_asa_eval_prints_both_directions_and_writes_json(test_tree, checkpoint, tmp_path, capsys):
    out = tmp_path / "metrics.json"
    code = main(
        [
            "--checkpoint",
            str(checkpoint),
            "--data",
            str(test_tree),
            "--batch-size",
            "4",
            "--workers",
            "0",
            "--json",
            str(out),
        ]
    )
    assert code == 0
    table = capsys.readouterr().out
    assert "drone->satellite" in table and "satellite->drone" in table and "R@top1" in table
    assert "gallery full: every gallery class ranked" in table
    results = json.loads(out.read_text())
    assert set(results) == {"drone->satellite", "satellite->drone"}
    model = load_checkpoint(checkpoint)
    expected = direct_metrics(model, test_tree, "query_drone", "gallery_satellite")
    assert metrics_of(results["drone->satellite"]) == pytest.approx(expected, abs=1e-6)
    expected = direct_metrics(model, test_tree, "query_satellite", "gallery_drone")
    assert metrics_of(results["satellite->drone"]) == pytest.approx(expected, abs=1e-6)
    # The protocol and the sizes ranked: the distractor buildings are in both galleries.
    sizes = {name: (d["gallery"], d["queries"], d["gallery_size"]) for name, d in results.items()}
    assert sizes == {"drone->satellite": ("full", 9, 5), "satellite->drone": ("full", 3, 15)}
    # The test folder itself is accepted as --data too.
    assert main(["--checkpoint", str(checkpoint), "--data", str(test_tree / "test"), "--workers", "0"]) == 0


def test_asa_eval_query_only_drops_the_distractor_buildings(test_tree, checkpoint, tmp_path, capsys):
    out = tmp_path / "metrics.json"
    args = ["--checkpoint", str(checkpoint), "--data", str(test_tree), "--workers", "0", "--json", str(out)]
    assert main([*args, "--gallery", "query-only"]) == 0
    table = capsys.readouterr().out
    assert "gallery query-only: gallery classes without a query dropped" in table and "Sample4Geo" in table
    results = json.loads(out.read_text())
    model = load_checkpoint(checkpoint)
    for name, query, gallery, sizes in (
        ("drone->satellite", "query_drone", "gallery_satellite", (9, 3)),
        ("satellite->drone", "query_satellite", "gallery_drone", (3, 9)),
    ):
        expected = direct_metrics(model, test_tree, query, gallery, buildings=BUILDINGS)
        assert metrics_of(results[name]) == pytest.approx(expected, abs=1e-6), name
        assert (results[name]["gallery"], results[name]["queries"], results[name]["gallery_size"]) == (
            "query-only",
            *sizes,
        )
    with pytest.raises(SystemExit):
        main([*args, "--gallery", "no-distractors"])  # argparse refuses an unknown protocol


def test_asa_eval_query_only_without_shared_buildings_is_a_one_line_error(tmp_path, checkpoint, capsys):
    for split, building in (("query_drone", "0001"), ("gallery_satellite", "0002")):
        write_image(tmp_path / "test" / split / building / "a.jpg", seed=1)
    for split, building in (("query_satellite", "0001"), ("gallery_drone", "0001")):
        write_image(tmp_path / "test" / split / building / "a.jpg", seed=2)
    args = ["--checkpoint", str(checkpoint), "--data", str(tmp_path), "--workers", "0"]
    assert main([*args, "--gallery", "query-only"]) == 2
    assert "no gallery_satellite building is among the query_drone buildings" in capsys.readouterr().err
    assert main(args) == 0  # the full gallery still ranks (every query a miss)


def test_asa_eval_reports_user_errors_without_traceback(test_tree, checkpoint, tmp_path):
    def run(*args):
        return subprocess.run(
            [sys.executable, "-m", "model.cli.evaluate", *args], capture_output=True, text=True
        )

    missing = run("--checkpoint", str(checkpoint), "--data", str(tmp_path))
    assert missing.returncode == 2 and "query_drone" in missing.stderr and "Traceback" not in missing.stderr
    (tmp_path / "bad.safetensors").write_bytes(b"nope")
    bad = run("--checkpoint", str(tmp_path / "bad.safetensors"), "--data", str(test_tree))
    assert bad.returncode == 2 and "not a safetensors file" in bad.stderr and "Traceback" not in bad.stderr


def test_asa_eval_with_geotags_reports_metres(test_tree, checkpoint, tmp_path, capsys):
    table = tmp_path / "geotags.csv"
    rows = [f"{b},test,{47.0 + 0.01 * n:.4f},8.0," for n, b in enumerate(BUILDINGS + DISTRACTORS)]
    table.write_text("id,split,lat,lon,footprint\n" + "\n".join(rows) + "\n")
    out = tmp_path / "m.json"
    args = ["--checkpoint", str(checkpoint), "--data", str(test_tree), "--workers", "0", "--json", str(out)]
    assert main([*args, "--geotags", str(table)]) == 0
    assert "top-1 error" in capsys.readouterr().out
    d2s = json.loads(out.read_text())["drone->satellite"]
    assert {"mean_m", "median_m", "MA@5m", "MA@25m", "MA@100m"} <= set(d2s)
    # A wrong top-1 is at least 0.01 degrees of latitude (~1.1 km) away, a right one 0 m.
    assert d2s["MA@100m"] == pytest.approx(d2s["R@1"])
    assert main([*args, "--geotags", str(tmp_path / "absent.csv")]) == 2


def test_training_evaluates_with_the_configured_gallery_protocol(monkeypatch):
    from model.train import ConfigError, evaluate_during_training, load_config

    assert load_config(None).data.test_gallery == "full"  # the paper's protocol unless asked
    with pytest.raises(ConfigError, match="test_gallery"):
        load_config(None, ["data.test_gallery=no-distractors"])
    config = load_config(None, ["data.test_root=somewhere", "data.test_gallery=query-only"])
    seen = {}
    monkeypatch.setattr("model.evaluate.evaluate_model", lambda *args, **kwargs: seen.update(kwargs) or {})
    trainer = SimpleNamespace(
        config=config,
        saved_model=None,
        processes=SimpleNamespace(is_main=True, barrier=lambda: None),
        wrapped=SimpleNamespace(train=lambda: None),
    )
    evaluate_during_training(trainer)
    assert seen["gallery"] == "query-only"
