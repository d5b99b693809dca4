"""Fixtures shared by the test modules (plain helpers are in tests/support/)."""

from __future__ import annotations

from pathlib import Path

import pytest

from index.embed import Embedder
from model.checkpoint import DEMO_CHECKPOINT
from tests.support.region import build_region


@pytest.fixture(scope="session")
def region(tmp_path_factory) -> Path:
    """A tiny asa-synth region with its satellite and drone indexes; read-only (tests copy what they edit)."""
    return build_region(tmp_path_factory.mktemp("region"))


@pytest.fixture(scope="session")
def embedder() -> Embedder:
    """The committed demo model, on the CPU."""
    return Embedder.from_checkpoint(DEMO_CHECKPOINT, "cpu")
