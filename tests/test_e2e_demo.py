"""End to end, as `make demo` does it: generate a small region, index it with the committed demo model,
start asa-serve on a free loopback port, and localize held-out drone views of known locations.

On this region (seed 99, 12 query locations + 6 distractors, 3 views each) the demo model places all 36
views at rank 1 (`asa-eval`); the test requires at least five in six, so it checks the system, not one
lucky image."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx

from tests.support import REPO
from tests.support.servers import start_serve


def run(*args: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-m", *args], cwd=REPO, env=env, check=True, stderr=subprocess.DEVNULL)


def test_demo_localizes_held_out_views(tmp_path):
    region = tmp_path / "region"
    run(
        "synth.cli.synth",
        "--out",
        str(region),
        "--seed",
        "99",
        "--train-locations",
        "0",
        "--test-locations",
        "12",
        "--distractors",
        "6",
        "--views",
        "3",
        "--size",
        "160",
        "--quiet",
    )
    run(
        "index.cli.index",
        "build",
        "--view",
        "satellite",
        "--out",
        str(tmp_path / "index"),
        "--no-progress",
        "--images",
        str(region / "test" / "gallery_satellite"),
        "--geotags",
        str(region / "geotags.csv"),
    )
    server, url = start_serve("--satellite-index", str(tmp_path / "index"))
    try:
        views = sorted((region / "test" / "query_drone").glob("*/*"))
        assert len(views) == 36
        right = 0
        for view in views:
            response = httpx.post(url + "/localize?top_k=1", files={"image": view.open("rb")}, timeout=60)
            assert response.status_code == 200
            top = response.json()["features"][0]["properties"]
            right += top["name"] == view.parent.name
        assert right >= 30, f"only {right} of 36 held-out views localized at rank 1"
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_makefile_demo_uses_the_same_commands():
    makefile = (REPO / "Makefile").read_text()
    for command in ("asa-synth --out $(REGION) --seed 99", "asa-index build --view satellite", "asa-serve"):
        assert command in makefile
    assert Path(REPO / "weights" / "demo-synth.safetensors").is_file()
