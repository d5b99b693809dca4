"""`asa-eval` end to end on a small University-1652-shaped tree with a tiny model."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from model.checkpoint import load_checkpoint, save_checkpoint
from model.cli.evaluate import main
from model.config import ModelConfig
from model.evaluate import retrieval_metrics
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


def direct_metrics(checkpoint_model: ASANet, root: Path, query: str, gallery: str) -> dict[str, float]:
    """The same numbers computed without the CLI: one batch per folder straight through describe()."""
    transform = EvalTransform(64)

    def folder(split):
        paths = sorted((root / "test" / split).glob("*/*"))
        images = torch.stack([transform(Image.open(p).convert("RGB")) for p in paths])
        return checkpoint_model.describe(images), [int(p.parent.name) for p in paths]

    return retrieval_metrics(*folder(query), *folder(gallery))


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
    results = json.loads(out.read_text())
    assert set(results) == {"drone->satellite", "satellite->drone"}
    model = load_checkpoint(checkpoint)
    expected = direct_metrics(model, test_tree, "query_drone", "gallery_satellite")
    assert results["drone->satellite"] == pytest.approx(expected, abs=1e-6)
    expected = direct_metrics(model, test_tree, "query_satellite", "gallery_drone")
    assert results["satellite->drone"] == pytest.approx(expected, abs=1e-6)
    # The test folder itself is accepted as --data too.
    assert main(["--checkpoint", str(checkpoint), "--data", str(test_tree / "test"), "--workers", "0"]) == 0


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
