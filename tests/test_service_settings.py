"""ServiceSettings (service/settings.py): ASA_* variables through pydantic-settings, empty means unset, the
hand-over to `--workers` processes through the environment, and the README's configuration table."""

from __future__ import annotations

import os
import re

import pytest

from service.app import app_from_environment
from service.cli.serve import export
from service.settings import ServiceSettings, env_reference
from tests.support import REPO
from tests.support.service import settings


@pytest.fixture
def environ(monkeypatch) -> dict[str, str]:
    """A private copy of os.environ for the test to write (as `export` does)."""
    copy = {k: v for k, v in os.environ.items() if not k.startswith("ASA_")}
    monkeypatch.setattr(os, "environ", copy)
    return copy


def test_an_empty_variable_counts_as_unset(region, environ):
    environ.update(ASA_SATELLITE_INDEX=str(region / "satellite"), ASA_PORT="", ASA_DRONE_INDEX="")
    loaded = ServiceSettings()
    assert loaded.port == 8000 and loaded.drone_index is None


def test_workers_get_the_settings_through_the_environment(region, environ, tmp_path):
    keys = tmp_path / "keys"
    keys.write_text("k\n")
    given = settings(region, max_batch_size=3, index_mmap=False, api_keys_file=keys, cors_origins="https://x")
    export(given)
    assert environ["ASA_MAX_BATCH_SIZE"] == "3"
    assert ServiceSettings() == given
    assert app_from_environment().state.settings == given


def test_readme_table_is_the_settings_reference():
    readme = (REPO / "README.md").read_text()
    rows = re.findall(r"^\| `(ASA_[A-Z0-9_]+)` \| (.*?) \| (.*?) \|$", readme, flags=re.M)
    assert rows == env_reference()
