"""`asa-edge localize` (edge/): the torch-free localizer ranks as `asa-index query` does, in a process where
importing torch (or the web stack) fails, and reports mistakes in one line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from index.cli.index import main as index_main
from index.store import haversine_m
from model.export import export_onnx
from tests.support import REPO
from tests.support.exported import with_checkpoint_hash
from tests.support.region import drone_photo

# Runs asa-edge with what the [edge] extra does not install made unimportable (None in sys.modules: `import`
# raises): torch and the rest of the training and serving stack.
BLOCKED = ("torch", "fastapi", "uvicorn", "safetensors", "pydantic_settings", "yaml", "tqdm", "rasterio",
           "pyproj", "cv2", "prometheus_client", "multipart")  # fmt: skip
NO_TORCH = (
    "import sys\n"
    f"sys.modules.update(dict.fromkeys({BLOCKED!r}))\n"
    "from edge.cli.edge import main\n"
    "raise SystemExit(main(sys.argv[1:]))\n"
)


def edge(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", NO_TORCH, *args], cwd=REPO, capture_output=True, text=True, timeout=120
    )


def queries(region: Path) -> list[str]:
    return [str(drone_photo(region, location)) for location in ("0001", "0002", "0004")]


def test_ranks_as_asa_index_query_without_torch(region, onnx_model, capsys):
    photos = queries(region)
    run = edge("localize", "--model", str(onnx_model), "--index", str(region / "satellite"), *photos,
               "--top-k", "4", "--json")  # fmt: skip
    assert run.returncode == 0, run.stderr
    ours = [json.loads(line) for line in run.stdout.splitlines()]
    assert index_main(["query", str(region / "satellite"), *photos, "--top-k", "4", "--json"]) == 0
    theirs = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(ours) == len(theirs) == 3
    for a, b in zip(ours, theirs, strict=True):
        assert a["query"] == b["query"] and a["best"] == b["best"]
        assert [f["id"] for f in a["features"]] == [f["id"] for f in b["features"]]
        for fa, fb in zip(a["features"], b["features"], strict=True):
            assert fa["geometry"] == fb["geometry"]
            assert fa["properties"]["score"] == pytest.approx(fb["properties"]["score"], abs=1e-4)


def test_near_keeps_the_search_inside_the_radius(region, onnx_model):
    run = edge("localize", "--model", str(onnx_model), "--index", str(region / "satellite"),
               str(drone_photo(region)), "--json")  # fmt: skip
    best = json.loads(run.stdout)["features"][0]["properties"]["center"]
    lon, lat = best
    narrow = edge("localize", "--model", str(onnx_model), "--index", str(region / "satellite"),
                  str(drone_photo(region)), "--near", f"{lat},{lon},30", "--json")  # fmt: skip
    assert narrow.returncode == 0, narrow.stderr
    features = json.loads(narrow.stdout)["features"]
    assert features and all(
        haversine_m(lat, lon, f["properties"]["center"][1], f["properties"]["center"][0]) <= 30 + 1e-6
        for f in features
    )
    text = edge("localize", "--model", str(onnx_model), "--index", str(region / "satellite"),
                str(drone_photo(region)), "--top-k", "2")  # fmt: skip
    assert text.returncode == 0 and text.stdout.count(" score ") == 2


def test_an_index_of_another_checkpoint_is_refused(region, onnx_model, tmp_path):
    other = with_checkpoint_hash(onnx_model, tmp_path / "other.onnx", "0" * 64)
    run = edge("localize", "--model", str(other), "--index", str(region / "satellite"),
               str(drone_photo(region)))  # fmt: skip
    assert run.returncode == 2 and run.stderr.startswith("asa-edge: error:")
    assert "checkpoint" in run.stderr and "Traceback" not in run.stderr


def test_user_mistakes_end_in_one_line(region, onnx_model, tmp_path):
    index = str(region / "satellite")
    missing = edge("localize", "--model", str(onnx_model), "--index", index, str(tmp_path / "none.jpg"))
    assert missing.returncode == 2 and "image(s) not found" in missing.stderr
    (tmp_path / "text.jpg").write_text("not an image")
    unreadable = edge("localize", "--model", str(onnx_model), "--index", index, str(tmp_path / "text.jpg"))
    assert unreadable.returncode == 2 and "not a readable image" in unreadable.stderr
    no_index = edge(
        "localize", "--model", str(onnx_model), "--index", str(tmp_path), str(drone_photo(region))
    )
    assert no_index.returncode == 2 and "asa-edge: error:" in no_index.stderr
    for run in (missing, unreadable, no_index):
        assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr


def test_int8_needs_allow_int8(region, tmp_path):
    quantised = export_onnx(REPO / "weights" / "demo-synth.safetensors", tmp_path / "q.onnx", int8=True).path
    args = (
        "localize",
        "--model",
        str(quantised),
        "--index",
        str(region / "satellite"),
        str(drone_photo(region)),
    )
    refused = edge(*args)
    assert refused.returncode == 2 and "int8" in refused.stderr and "--allow-int8" in refused.stderr
    accepted = edge(*args, "--allow-int8", "--json")
    assert accepted.returncode == 0, accepted.stderr
    assert len(json.loads(accepted.stdout)["features"]) == 5
