"""`bench/device_check.sh`, the prepared GPU check: on a machine without CUDA it skips the CUDA parts, saying
so, runs the ONNX check on the CPU, writes one JSON, and exits non-zero when a check fails."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from tests.support import REPO

CUDA_PARTS = ("a_describe_cuda_vs_cpu", "b_amp_training", "c_ddp_nccl", "d_serve_batching")


def device_check(out, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "CUDA_VISIBLE_DEVICES": "", "PYTHON": sys.executable}
    return subprocess.run(["bash", "bench/device_check.sh", str(out), *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def test_runs_on_cpu_skipping_the_cuda_parts(tmp_path):
    run = device_check(tmp_path / "check.json")
    assert run.returncode == 0, run.stderr
    result = json.loads((tmp_path / "check.json").read_text())
    for part in CUDA_PARTS:
        assert result[part]["status"] == "skipped" and "CUDA" in result[part]["reason"]
    onnx = result["e_onnx"]
    assert onnx["status"] == "passed" and onnx["provider"] == "CPUExecutionProvider"
    assert onnx["max_abs_diff"] <= onnx["tolerance"] == 1e-4 and "CPU" in onnx["note"]
    assert "skipped" in run.stdout and "every check that ran passed" in run.stdout


def test_a_failed_check_fails_the_script(tmp_path):
    run = device_check(tmp_path / "check.json", "--onnx-tolerance", "0")  # no export is exact to 0
    assert run.returncode == 1
    result = json.loads((tmp_path / "check.json").read_text())
    assert result["e_onnx"]["status"] == "failed" and result["e_onnx"]["max_abs_diff"] > 0
    assert "failed: e_onnx" in run.stdout
