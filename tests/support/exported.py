"""Exported (ONNX) models for tests: a copy that claims another checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import onnx


def with_checkpoint_hash(model: Path, out: Path, sha256: str) -> Path:
    """`model` saved as `out` with its recorded checkpoint hash replaced (an index of another checkpoint)."""
    proto = onnx.load(str(model))
    for prop in proto.metadata_props:
        if prop.key == "asa.checkpoint_sha256":
            prop.value = json.dumps(sha256)
    onnx.save(proto, str(out))
    return out
