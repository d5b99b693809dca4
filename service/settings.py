"""Service settings: every option of `asa-serve` also settable as an `ASA_*` environment variable.

Precedence: command-line option (given to the constructor) > environment variable > default; an empty
variable counts as unset. Values are validated up front (pydantic) so that a bad setting stops the start
with one line naming it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from locate.posterior import DEFAULT_TEMPERATURE
from model.checkpoint import DEMO_CHECKPOINT

ENV_PREFIX = "ASA_"
WATCH_WITH_WORKERS_S = 2.0  # how often each of several workers looks for a new build (reload everywhere)


class ServiceSettings(BaseSettings):
    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, env_ignore_empty=True, extra="forbid", frozen=True
    )

    checkpoint: Path = Field(DEMO_CHECKPOINT, description="asa-geoloc checkpoint (.safetensors)")
    runtime: Literal["torch", "onnxruntime"] = Field(
        "torch", description="torch (the checkpoint), or onnxruntime (the exported --onnx-model, CPU)"
    )
    onnx_model: Path | None = Field(
        None, description="runtime onnxruntime: the model from asa-export onnx (export with --dynamic-batch)"
    )
    allow_int8: bool = Field(False, description="runtime onnxruntime: accept an int8-quantised model")
    satellite_index: Path = Field(..., description="index directory of the satellite gallery (/localize)")
    drone_index: Path | None = Field(None, description="index directory of UAV flight records (/navigate)")
    host: str = Field("127.0.0.1", description="interface to listen on")
    port: int = Field(8000, ge=0, le=65535, description="TCP port")
    workers: int = Field(1, ge=1, description="uvicorn worker processes (each loads the model)")
    watch_indexes_s: float | None = Field(
        None,
        ge=0,
        description="look at the index directories every so many seconds and reload a new build (0: only "
        "on POST /admin/reload; default: 2 with several workers, so that every worker swaps, else 0)",
    )
    device: str = Field(
        "cpu",
        description="torch device for inference: cpu, cuda, cuda:1 ..., auto (cuda when a GPU is visible)",
    )
    max_body_bytes: int = Field(20 * 2**20, ge=1024, description="largest accepted request body (bytes)")
    max_pixels: int = Field(50_000_000, ge=1, description="largest accepted image (width x height)")
    min_side: int = Field(16, ge=1, description="smallest accepted image side (pixels)")
    max_batch_size: int = Field(16, ge=1, description="micro-batch: most images per inference")
    max_wait_ms: float = Field(5.0, ge=0, description="micro-batch: longest wait for more requests")
    queue_size: int = Field(64, ge=1, description="requests that may wait for inference; beyond: 503")
    request_timeout_s: float = Field(
        30.0, gt=0, description="longest wait for inference after decoding; beyond: 503, work dropped"
    )
    torch_threads: int = Field(
        0, ge=0, description="intra-op threads of the model (torch or onnxruntime; 0: the CPU count)"
    )
    faiss_threads: int = Field(1, ge=1, description="OpenMP threads per FAISS search")
    index_mmap: bool = Field(
        True, description="memory-map the indexes' vectors (workers share one copy); false: read into RAM"
    )
    decode_threads: int = Field(2, ge=1, description="threads decoding uploaded images")
    thumbnail_max: int = Field(1024, ge=16, description="largest tile thumbnail side (pixels)")
    api_keys: str = Field(
        "",
        description="comma-separated API keys; when set, all but /healthz, /readyz, the page and the API "
        "docs need one",
    )
    api_keys_file: Path | None = Field(None, description="file of API keys, one per line (# comments)")
    cors_origins: str = Field("", description="comma-separated origins allowed by CORS (default: CORS off)")
    temperature: float = Field(
        DEFAULT_TEMPERATURE,
        gt=0,
        le=1,
        description="softmax temperature of the scores (refined positions and tracks; the demo model's, "
        "fitted on flights of a training world)",
    )
    matcher: Literal["sift", "aliked", "disk"] | None = Field(
        None,
        description="refine and tracks: the local-feature matcher (default: aliked where the [match] extra "
        "and its weights are installed, else sift)",
    )
    candidates: Literal["model", "vlad"] = Field(
        "model",
        description="refine: the candidates verified: the model's retrieval, or the gallery's stored VLAD of "
        "the matcher's features (asa-features; for real imagery the model was not trained on)",
    )
    verify_max_side: int = Field(
        1024, ge=64, le=8192, description="refine and tracks: longest side an upload is verified at (pixels)"
    )
    prior_verify_max: int = Field(
        30, ge=1, le=1000,
        description="refine with a prior (lat, lon, radius_m): candidates inside it verified at most",
    )  # fmt: skip
    max_tracks: int = Field(100, ge=1, description="live tracks kept at once; beyond: 429")
    track_max_frames: int = Field(1000, ge=1, description="frames a live track keeps (older ones drop)")
    track_ttl_s: float = Field(600.0, gt=0, description="a live track idle this long is deleted (then 410)")
    track_max_speed_m_s: float = Field(30.0, gt=0, description="live tracks: the motion model's top speed")

    @property
    def watch_interval_s(self) -> float:
        """`watch_indexes_s` resolved: 0 means not watched."""
        if self.watch_indexes_s is not None:
            return self.watch_indexes_s
        return WATCH_WITH_WORKERS_S if self.workers > 1 else 0.0

    @model_validator(mode="after")
    def _paths_exist(self) -> ServiceSettings:
        if self.runtime == "torch" and not self.checkpoint.is_file():
            raise ValueError(f"checkpoint not found: {self.checkpoint}")
        if self.runtime == "torch" and (self.onnx_model is not None or self.allow_int8):
            raise ValueError("onnx_model / allow_int8 are for runtime onnxruntime: add --runtime onnxruntime")
        if self.runtime == "onnxruntime":
            if self.onnx_model is None:
                raise ValueError("runtime onnxruntime needs onnx_model (from asa-export onnx)")
            if not self.onnx_model.is_file():
                raise ValueError(f"onnx_model not found: {self.onnx_model}")
            if self.device != "cpu":
                raise ValueError(f"runtime onnxruntime runs on the CPU; device {self.device!r} needs torch")
        for name in ("satellite_index", "drone_index"):
            path = getattr(self, name)
            if path is not None and not path.is_dir():
                raise ValueError(f"{name}: index directory not found: {path}")
        if self.api_keys_file is not None and not self.api_keys_file.is_file():
            raise ValueError(f"api_keys_file not found: {self.api_keys_file}")
        return self

    def keys(self) -> tuple[str, ...]:
        """The accepted API keys (empty: no authentication)."""
        keys = [k.strip() for k in self.api_keys.split(",")]
        if self.api_keys_file is not None:
            lines = self.api_keys_file.read_text().splitlines()
            keys += [line.strip() for line in lines if not line.lstrip().startswith("#")]
        return tuple(k for k in keys if k)

    def origins(self) -> list[str]:
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]


def env_reference() -> list[tuple[str, str, str]]:
    """(variable, default, description) of every setting: the README's configuration table."""
    rows = []
    for name, field in ServiceSettings.model_fields.items():
        if field.is_required():
            default = "required"
        elif name == "checkpoint":  # the committed demo model, relative to the repository
            default = "weights/demo-synth.safetensors"
        else:
            default = "''" if field.default == "" else str(field.default)
        rows.append((ENV_PREFIX + name.upper(), default, field.description or ""))
    return rows
