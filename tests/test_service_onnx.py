"""`asa-serve --runtime onnxruntime`: the exported model serves the same answers as the checkpoint; its
recorded checkpoint hash is checked against the indexes; what needs the network itself says so."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from service.app import create_app
from service.lifecycle import StartupError, check_startup
from tests.support.exported import with_checkpoint_hash
from tests.support.region import drone_photo, satellite_tile
from tests.support.service import assert_problem, settings


@pytest.fixture(scope="module")
def clients(region, onnx_model):
    torch_app = create_app(settings(region))
    onnx_app = create_app(settings(region, runtime="onnxruntime", onnx_model=onnx_model))
    with TestClient(torch_app) as on_torch, TestClient(onnx_app, raise_server_exceptions=False) as on_onnx:
        yield on_torch, on_onnx


def test_same_answers_as_the_torch_runtime(clients, region):
    on_torch, on_onnx = clients
    for path, upload in (
        ("/localize", drone_photo(region, "0002")),
        ("/navigate", satellite_tile(region, 1)),
    ):
        a = on_onnx.post(f"{path}?top_k=5", files={"image": upload.open("rb")})
        b = on_torch.post(f"{path}?top_k=5", files={"image": upload.open("rb")})
        assert a.status_code == b.status_code == 200, a.text
        ours, theirs = a.json(), b.json()
        assert [f["id"] for f in ours["features"]] == [f["id"] for f in theirs["features"]]
        for fa, fb in zip(ours["features"], theirs["features"], strict=True):
            assert fa["properties"]["score"] == pytest.approx(fb["properties"]["score"], abs=1e-4)
        assert ours["model"]["runtime"] == "onnxruntime" and theirs["model"]["runtime"] == "torch"
        assert ours["model"]["checkpoint_sha256"] == theirs["model"]["checkpoint_sha256"]


def test_explain_needs_the_torch_runtime(clients, region):
    _, on_onnx = clients
    response = on_onnx.post("/explain", files={"image": drone_photo(region).open("rb")})
    assert "--runtime torch" in assert_problem(response, 501)["detail"]


def test_an_exported_model_of_another_checkpoint_does_not_start(region, onnx_model, tmp_path):
    other = with_checkpoint_hash(onnx_model, tmp_path / "other.onnx", "f" * 64)
    with pytest.raises(StartupError, match="checkpoint"):
        check_startup(settings(region, runtime="onnxruntime", onnx_model=other))
    (tmp_path / "junk.onnx").write_bytes(b"junk")
    with pytest.raises(StartupError, match=r"onnx_model: .*not a loadable ONNX model"):
        check_startup(settings(region, runtime="onnxruntime", onnx_model=tmp_path / "junk.onnx"))


def test_runtime_settings_are_validated_up_front(region, onnx_model, tmp_path):
    with pytest.raises(ValidationError, match="needs onnx_model"):
        settings(region, runtime="onnxruntime")
    with pytest.raises(ValidationError, match="onnx_model not found"):
        settings(region, runtime="onnxruntime", onnx_model=tmp_path / "none.onnx")
    with pytest.raises(ValidationError, match="runs on the CPU"):
        settings(region, runtime="onnxruntime", onnx_model=onnx_model, device="cuda")
    with pytest.raises(ValidationError):
        settings(region, runtime="tensorrt")
    with pytest.raises(ValidationError, match="for runtime onnxruntime"):
        settings(region, onnx_model=onnx_model)  # would silently serve the checkpoint
