"""What installing the package depends on: the licence is declared the current way (an SPDX string and its
file: setuptools warned three times per install about the old table form), and what the README's commands
build stays out of git."""

from __future__ import annotations

import subprocess
import tomllib

from tests.support import REPO

PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def test_the_licence_is_an_spdx_string_with_its_file():
    project = PYPROJECT["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    assert (REPO / "LICENSE").read_text().startswith("MIT License")
    assert any(r.startswith("setuptools>=77") for r in PYPROJECT["build-system"]["requires"])  # PEP 639


def test_what_the_readme_builds_is_ignored():
    paths = ["indexes/flight/manifest.json", "data/flight/world.tif", "runs/demo-synth.onnx", ".venv-edge/x"]
    done = subprocess.run(["git", "check-ignore", *paths], cwd=REPO, capture_output=True, text=True)
    assert done.stdout.split() == paths
