"""Fixtures shared by the test modules (plain helpers are in tests/support/)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from index.torch_describer import TorchDescriber
from model.checkpoint import DEMO_CHECKPOINT
from service.settings import ENV_PREFIX, ServiceSettings
from synth.writer import SynthConfig, generate
from tests.support.index import build, gallery_sources
from tests.support.region import build_region


@pytest.fixture(scope="session", autouse=True)
def no_service_settings_from_the_shell() -> Iterator[None]:
    """ServiceSettings reads ASA_* variables: a developer's shell (say ASA_API_KEYS) must not change what
    the tests see, from the first (session- or module-scoped) fixture on. Tests that mean to set one do."""
    with pytest.MonkeyPatch.context() as patch:
        for name in ServiceSettings.model_fields:
            patch.delenv(ENV_PREFIX + name.upper(), raising=False)
        yield


@pytest.fixture(scope="session", autouse=True)
def sift_unless_a_test_names_a_matcher(no_service_settings_from_the_shell) -> Iterator[None]:
    """Verification defaults to a learned matcher where one is installed (the dev install has them). The
    suite verifies many small generated tiles, in seconds with SIFT and in minutes with a learned one, so
    it runs SIFT by default; the tests of the learned matchers name them (`ASA_MATCHER` or a matcher
    argument: tests/test_matchers.py, tests/test_verify.py, the real-imagery tests)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("ASA_MATCHER", "sift")
        yield


@pytest.fixture(scope="session")
def region(tmp_path_factory) -> Path:
    """A tiny asa-synth region with its satellite and drone indexes; read-only (tests copy what they edit)."""
    return build_region(tmp_path_factory.mktemp("region"))


@pytest.fixture(scope="session")
def describer() -> TorchDescriber:
    """The committed demo model, on the CPU."""
    return TorchDescriber.from_checkpoint(DEMO_CHECKPOINT, "cpu")


@pytest.fixture(scope="session")
def onnx_model(tmp_path_factory) -> Path:
    """The demo model exported to ONNX (fp32, any batch size); read-only."""
    from model.export import export_onnx

    out = tmp_path_factory.mktemp("onnx") / "demo.onnx"
    return export_onnx(DEMO_CHECKPOINT, out, dynamic_batch=True).path


@pytest.fixture(scope="session")
def synth(tmp_path_factory) -> Path:
    """A tiny asa-synth data set (8 test locations, 4 distractors, 2 drone views each) for the index tests;
    read-only."""
    root = tmp_path_factory.mktemp("synth")
    generate(
        SynthConfig(root, seed=11, train_locations=0, test_locations=8, distractors=4, views=2, size=64),
        progress=False,
    )
    return root


@pytest.fixture(scope="session")
def satellite_index(synth, tmp_path_factory) -> Path:
    """The satellite index of `synth` (Flat); read-only (tests copy what they edit)."""
    out = tmp_path_factory.mktemp("indexes") / "satellite"
    build(out, gallery_sources(synth))
    return out
