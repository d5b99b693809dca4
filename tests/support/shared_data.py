"""Where the tests find the real imagery of `../shared/data` (or $ASA_SHARED_DATA); absent -> skip."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.support import REPO

SHARED_DATA = Path(os.environ.get("ASA_SHARED_DATA") or REPO.parent / "shared" / "data")


def shared_path(relative: str) -> Path:
    """`SHARED_DATA / relative`, or skip the test with the reason when it is not there."""
    path = SHARED_DATA / relative
    if not path.exists():
        pytest.skip(f"shared test data not found: {path} (set ASA_SHARED_DATA to the shared data folder)")
    return path
