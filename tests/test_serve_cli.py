"""`asa-serve`: options and ASA_* variables, one-line start-up errors, and a real uvicorn run."""

from __future__ import annotations

import shutil

import httpx
import pytest
import torch

from model.checkpoint import DEMO_CHECKPOINT, save_checkpoint
from model.config import ModelConfig
from model.network import ASANet
from service.cli.serve import build_parser, main, settings_from
from service.settings import env_reference
from tests.support import REPO
from tests.support.region import drone_photo
from tests.support.servers import start_serve


def set_environment(monkeypatch, environ: dict[str, str]) -> None:
    for name, value in environ.items():
        monkeypatch.setenv(name, value)


def test_command_line_beats_environment(region, monkeypatch):
    environ = {
        "ASA_SATELLITE_INDEX": str(region / "satellite"),
        "ASA_PORT": "9001",
        "ASA_MAX_BATCH_SIZE": "4",
    }
    set_environment(monkeypatch, environ)
    args = build_parser().parse_args(["--port", "9002"])
    settings = settings_from(args)
    assert settings.satellite_index == region / "satellite" and settings.port == 9002
    assert settings.max_batch_size == 4 and settings.checkpoint == DEMO_CHECKPOINT


def test_index_mmap_is_on_by_default_and_can_be_switched_off(region, monkeypatch):
    environ = {"ASA_SATELLITE_INDEX": str(region / "satellite")}
    set_environment(monkeypatch, environ)
    assert settings_from(build_parser().parse_args([])).index_mmap is True
    off = settings_from(build_parser().parse_args(["--index-mmap", "false"]))
    assert off.index_mmap is False
    set_environment(monkeypatch, {**environ, "ASA_INDEX_MMAP": "0"})
    from_environment = settings_from(build_parser().parse_args([]))
    assert from_environment.index_mmap is False


def test_every_setting_has_a_documented_variable():
    names = [row[0] for row in env_reference()]
    assert "ASA_SATELLITE_INDEX" in names and "ASA_MAX_WAIT_MS" in names
    readme = (REPO / "README.md").read_text()
    missing = [n for n in names if n not in readme]
    assert not missing, f"README lacks {missing}"


def run_main(argv: list[str], capsys) -> tuple[int, str]:
    code = main(argv)
    return code, capsys.readouterr().err


def test_bad_paths_stop_with_one_line(region, tmp_path, capsys):
    cases = [
        (["--satellite-index", str(tmp_path / "none")], "index directory not found"),
        (
            ["--satellite-index", str(region / "satellite"), "--checkpoint", str(tmp_path / "x.safetensors")],
            "checkpoint not found",
        ),
        (["--satellite-index", str(region / "drone")], "is a drone index"),
        (
            ["--satellite-index", str(region / "satellite"), "--drone-index", str(region / "satellite")],
            "is a satellite index",
        ),
        ([], "satellite_index: Field required"),
        (["--satellite-index", str(region / "satellite"), "--max-batch-size", "0"], "max_batch_size"),
    ]
    for argv, message in cases:
        code, err = run_main(argv, capsys)
        assert code == 2 and message in err and err.count("\n") == 1 and "Traceback" not in err, (argv, err)


def test_index_from_another_checkpoint_is_refused(region, tmp_path, capsys):
    torch.manual_seed(1)
    other = save_checkpoint(
        tmp_path / "other.safetensors", ASANet(ModelConfig(backbone="vit_micro", img_size=64))
    )
    code, err = run_main(["--satellite-index", str(region / "satellite"), "--checkpoint", str(other)], capsys)
    assert code == 2 and "built with checkpoint" in err
    corrupt = tmp_path / "corrupt"
    shutil.copytree(region / "satellite", corrupt)
    (corrupt / "manifest.json").write_text("{")
    code, err = run_main(["--satellite-index", str(corrupt)], capsys)
    assert code == 2 and "unreadable manifest" in err


@pytest.mark.parametrize("workers", [1, 2])
def test_real_server_answers(region, workers):
    env = {"ASA_SATELLITE_INDEX": str(region / "satellite"), "ASA_TORCH_THREADS": "1"}
    job, url = start_serve("--workers", str(workers), "--drone-index", str(region / "drone"), env=env)
    try:
        photo = drone_photo(region)
        response = httpx.post(url + "/localize?top_k=2", files={"image": photo.open("rb")}, timeout=30)
        assert response.status_code == 200 and len(response.json()["features"]) == 2
        assert httpx.post(url + "/localize", content=b"junk", timeout=30).status_code == 415
    finally:
        job.terminate()
        job.wait(timeout=30)


def test_a_taken_port_is_one_line_before_anything_loads(region, capsys, monkeypatch):
    import socket

    import service.lifecycle

    def must_not_load(settings):
        raise AssertionError("the model and indexes were loaded before the port was checked")

    monkeypatch.setattr(service.lifecycle, "check_startup", must_not_load)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        argv = ["--satellite-index", str(region / "satellite"), "--host", "127.0.0.1", "--port", str(port)]
        code, err = run_main(argv, capsys)
    assert (
        code == 2
        and err
        == f"asa-serve: error: 127.0.0.1:{port} is already in use (another server?): "
        "stop it or choose another --port\n"
    )
