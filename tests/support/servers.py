"""Real servers on free loopback ports: `asa-serve` as a subprocess, ready once /readyz answers 200."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

from tests.support import REPO


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_ready(url: str, job: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if job.poll() is not None:
            raise AssertionError(f"asa-serve exited with {job.returncode}")
        try:
            if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise AssertionError("asa-serve never became ready")


def start_serve(*args: str, env: dict[str, str] | None = None) -> tuple[subprocess.Popen, str]:
    """`asa-serve ARGS` on a free loopback port (stderr piped for inspection), once /readyz says ready."""
    port = free_port()
    environ = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    job = subprocess.Popen(
        [sys.executable, "-m", "service.cli.serve", "--port", str(port), "--log-level", "warning", *args],
        env=environ,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, job)
    except AssertionError:
        job.kill()
        raise
    return job, url


def start_server(root: Path, *extra: str, env: dict[str, str] | None = None) -> tuple[subprocess.Popen, str]:
    """asa-serve over the region's satellite and drone indexes, one torch thread."""
    return start_serve(
        "--satellite-index",
        str(root / "satellite"),
        "--drone-index",
        str(root / "drone"),
        *extra,
        env={"ASA_TORCH_THREADS": "1", **(env or {})},
    )
