"""asa-train's command line (model/cli/train.py): bad configs and data are one line, exit 2, no traceback."""

import os
import subprocess
import sys

from tests.support import REPO
from tests.support.u1652 import write_train_root


def test_cli_reports_bad_configs_without_traceback(tmp_path):
    train_root = write_train_root(tmp_path / "u1652")

    def run(*args):
        env = os.environ | {"PYTHONPATH": str(REPO)}
        command = [sys.executable, "-m", "model.cli.train", *args]
        return subprocess.run(command, capture_output=True, text=True, cwd=tmp_path, env=env)

    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  backbone: resnet50\n")
    result = run("--config", str(bad), "--data", str(train_root))
    assert result.returncode == 2 and "unknown backbone" in result.stderr and "Traceback" not in result.stderr
    result = run("--config", str(REPO / "configs" / "asa-u1652-vits-256.yaml"))
    assert result.returncode == 2 and "no training data" in result.stderr
    result = run(
        "--config", str(REPO / "configs" / "asa-u1652-vits-256.yaml"), "--data", str(tmp_path / "nope")
    )
    assert result.returncode == 2 and "nope" in result.stderr and "Traceback" not in result.stderr
