"""Start-up and shut-down: load the model and indexes, cross-check them, warm them up, and release them.

Everything heavy happens once, in the lifespan: the model and indexes are loaded, cross-checked, warmed up
with a real query, and only then is the service ready (`app.state.loaded.ready`). `asa-serve` runs the same
checks before starting uvicorn (`check_startup`), so a bad setting stops it with one line. A reload
(`service.reload`) reopens an index through the same `open_versioned` and warms it up with `warm_up_index`.
"""

from __future__ import annotations

import asyncio
import logging
import os
import warnings
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from PIL import Image
from pydantic import ValidationError

from index.describer import Describer
from index.errors import IndexConfigError, IndexFormatError
from index.gallery import GalleryIndex
from index.onnx_describer import OnnxDescriber
from index.torch_describer import TorchDescriber
from locate.matchers import matcher_named
from locate.references import References
from locate.states import MAX_STATES, GalleryStates, LargeGallery
from locate.verify import Matcher
from model.config import ModelConfig
from model.errors import CheckpointError, OnnxModelError, UserError
from service.batching import BatchSettings, MicroBatcher
from service.images import ImageLimits
from service.metrics import ServiceMetrics
from service.served import IndexVersion, ServedIndex, read_version
from service.settings import ServiceSettings

log = logging.getLogger("asa.service")
GAUGED_SETTINGS = (  # published as asa_setting{name}
    "max_batch_size",
    "max_wait_ms",
    "queue_size",
    "request_timeout_s",
    "max_body_bytes",
    "max_pixels",
    "torch_threads",
    "faiss_threads",
    "decode_threads",
)


class StartupError(RuntimeError):
    """The model and indexes do not fit together (or cannot be loaded); one line for the operator."""


@dataclass
class Loaded:
    describer: Describer
    served: dict[str, ServedIndex]  # by view: "satellite", and "drone" when configured; a reload swaps them
    batcher: MicroBatcher
    decoder: ThreadPoolExecutor
    limits: ImageLimits
    live: GalleryStates | LargeGallery | None = (
        None  # the satellite gallery as live tracks use it (None: off)
    )
    matcher: Matcher | None = None  # what verifies queries and frames (None: OpenCV missing, refine is 501)
    ready: bool = False
    reload_lock: asyncio.Lock = field(default_factory=asyncio.Lock)  # one reload at a time
    model_info: dict[str, Any] = field(init=False)  # the answers' `model` member, the same for every query

    def __post_init__(self) -> None:
        self.model_info = {
            "checkpoint_sha256": self.describer.checkpoint_sha256,
            "runtime": self.describer.runtime,
            **ModelConfig.model_validate(self.describer.model_config).model_dump(),
        }

    @property
    def satellite(self) -> GalleryIndex:
        """The satellite index now: for use before the next await; across one, take a `lease`."""
        return self.served["satellite"].index

    @property
    def drone(self) -> GalleryIndex | None:
        served = self.served.get("drone")
        return served.index if served is not None else None

    def indexes(self) -> list[tuple[str, GalleryIndex]]:
        """(view, index) of the indexes this server has."""
        return [(view, served.index) for view, served in self.served.items()]

    @contextmanager
    def lease(self, view: str) -> Iterator[GalleryIndex | None]:
        """The view's index now (None without one), kept open until the block ends even if a reload
        replaces it meanwhile: what a request holds across its awaits."""
        served = self.served.get(view)
        if served is None:
            yield None
            return
        with served.lease() as index:
            yield index


def index_paths(settings: ServiceSettings) -> list[tuple[str, Path]]:
    """(view, directory) of the configured indexes, satellite first."""
    pairs = (("satellite", settings.satellite_index), ("drone", settings.drone_index))
    return [(view, Path(path)) for view, path in pairs if path is not None]


def open_view(view: str, path: Path, describer: Describer, mmap: bool) -> GalleryIndex:
    """Open one index and check it against the model: view, descriptor dimension, checkpoint hash."""
    try:
        index = GalleryIndex.open(path, describer.checkpoint_sha256, mmap=mmap)
    except UserError as exc:
        raise StartupError(f"{view} index: {exc}") from exc
    problem = None
    if index.manifest.view != view:
        problem = f"{path} is a {index.manifest.view} index; --{view}-index needs a {view} one"
    elif index.dim != describer.dim:
        problem = f"{path}: {index.dim}-d descriptors, the model makes {describer.dim}-d"
    if problem is not None:
        index.close()
        raise StartupError(problem)
    return index


def open_checked(settings: ServiceSettings, describer: Describer) -> tuple[GalleryIndex, GalleryIndex | None]:
    """Open the configured indexes, each checked against the model (`open_view`)."""
    opened = {
        view: open_view(view, path, describer, settings.index_mmap) for view, path in index_paths(settings)
    }
    return opened["satellite"], opened.get("drone")


def current_version(view: str, path: Path) -> IndexVersion:
    try:
        return read_version(path)
    except IndexFormatError as exc:
        raise StartupError(f"{view} index: {exc}") from exc


def open_versioned(view: str, path: Path, describer: Describer, mmap: bool) -> ServedIndex:
    """`open_view` with the version of what was opened: read before and after opening, and refused when
    they differ (the directory was replaced while it was being opened: what opened may be either build)."""
    before = current_version(view, path)
    index = open_view(view, path, describer, mmap)
    if current_version(view, path) != before:
        index.close()
        raise StartupError(f"{view} index: {path} was replaced while it was being opened; try again")
    return ServedIndex(view, index, before)


def load_describer(settings: ServiceSettings) -> Describer:
    """The model of `settings.runtime`: the checkpoint on torch, or the exported model on onnxruntime."""
    try:
        if settings.runtime == "onnxruntime":
            threads = settings.torch_threads or os.cpu_count() or 1
            return with_valid_config(OnnxDescriber(settings.onnx_model, settings.allow_int8, threads))
        return TorchDescriber.from_checkpoint(settings.checkpoint, settings.device)
    except OnnxModelError as exc:
        raise StartupError(f"onnx_model: {exc}") from exc
    except (CheckpointError, RuntimeError) as exc:  # RuntimeError: e.g. an unavailable CUDA device
        raise StartupError(f"checkpoint: {exc}") from exc


def with_valid_config(describer: OnnxDescriber) -> OnnxDescriber:
    """The exported model, once its recorded model config validates here (the answers' `model` member
    repeats it; a model exported by a newer asa-geoloc may have other keys)."""
    try:
        ModelConfig.model_validate(describer.model_config)
    except ValidationError as exc:
        raise OnnxModelError(f"{describer.path}: its model config does not validate here ({exc})") from exc
    return describer


def check_startup(settings: ServiceSettings) -> None:
    """Everything the lifespan will load, loaded and checked once: a StartupError names what is wrong."""
    for index in open_checked(settings, load_describer(settings)):
        if index is not None:
            index.close()


def batch_settings(settings: ServiceSettings) -> BatchSettings:
    return BatchSettings(
        settings.max_batch_size,
        settings.max_wait_ms,
        settings.queue_size,
        settings.request_timeout_s,
        settings.faiss_threads,
    )


def load_everything(settings: ServiceSettings, metrics: ServiceMetrics) -> Loaded:
    torch.set_num_threads(settings.torch_threads or os.cpu_count() or 1)
    Image.MAX_IMAGE_PIXELS = settings.max_pixels  # Pillow's own bomb check agrees with ours (413 above it)
    warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # check_dimensions answers those
    describer = load_describer(settings)
    served = {
        view: open_versioned(view, path, describer, settings.index_mmap)
        for view, path in index_paths(settings)
    }
    batcher = MicroBatcher(describer, batch_settings(settings), metrics)
    decoder = ThreadPoolExecutor(settings.decode_threads, thread_name_prefix="decode")
    limits = ImageLimits(settings.max_pixels, settings.min_side)
    live = live_gallery(served["satellite"].index)
    loaded = Loaded(describer, served, batcher, decoder, limits, live, load_matcher(settings.matcher))
    log_references(served["satellite"].index, loaded.matcher)
    check_candidates(settings, served["satellite"].index, loaded.matcher)
    for view, one in served.items():
        metrics.show_index(view, one.version.name, len(one.index))
    for name in GAUGED_SETTINGS:
        metrics.setting.labels(name).set(float(getattr(settings, name)))
    return loaded


def load_matcher(name: str | None) -> Matcher | None:
    """The verification matcher, loaded once: the one named (a `StartupError` when it cannot load), else
    the default; None when none can load (no OpenCV): refine and verified tracks then answer 501."""
    try:
        matcher = matcher_named(name)
    except IndexConfigError as exc:
        if name is not None:
            raise StartupError(f"matcher {name}: {exc}") from exc
        log.warning("verification is off: %s", exc)
        return None
    log.info("verification: the %s matcher", matcher.name)
    return matcher


def log_references(satellite: GalleryIndex, matcher: Matcher | None) -> None:
    """Say whether verification reads the index's stored features (`asa-features`) or extracts them."""
    if matcher is None:
        return
    references = References(matcher, satellite.local_features.get(matcher.name))
    if references.stored:
        log.info("verification reads the index's stored %s features", matcher.name)
    elif references.mismatch:
        log.warning("stored features unused (%s): run asa-features again", references.mismatch)


def check_candidates(settings: ServiceSettings, satellite: GalleryIndex, matcher: Matcher | None) -> None:
    """`ASA_CANDIDATES=vlad` needs a matcher and the satellite index's stored VLADs for it (StartupError)."""
    if settings.candidates != "vlad":
        return
    if matcher is None:
        raise StartupError("candidates vlad: no matcher loaded (install the [match] extra)")
    references = References(matcher, satellite.local_features.get(matcher.name))
    if not references.has_vlad:
        why = f" ({references.mismatch})" if references.mismatch else ""
        raise StartupError(
            f"candidates vlad: {satellite.path} has no stored {matcher.name} VLADs{why}: "
            f"run asa-features {satellite.path} --matcher {matcher.name}"
        )


def live_gallery(satellite: GalleryIndex) -> GalleryStates | LargeGallery | None:
    """What the live tracks track over: every positioned satellite item, loaded once, or for a gallery
    larger than the grid filter holds (`MAX_STATES`) the gallery itself, looked up frame by frame; None (and
    /tracks answers 501) when no item has a position."""
    try:
        if len(satellite) > MAX_STATES:
            return LargeGallery(satellite)
        return GalleryStates.of(satellite)
    except IndexConfigError as exc:
        log.warning("live tracks are off: %s", exc)
        return None


async def warm_up(loaded: Loaded) -> None:
    for _, index in loaded.indexes():
        await warm_up_index(loaded, index)


async def warm_up_index(loaded: Loaded, index: GalleryIndex) -> None:
    """One real query through the batcher (first oneDNN kernels, FAISS and SQLite paths)."""
    size = loaded.describer.img_size
    tensor = loaded.describer.preprocess(Image.new("RGB", (size, size), (128, 128, 128)))
    await loaded.batcher.submit(tensor, index, 1, None)


async def release(loaded: Loaded) -> None:
    await loaded.batcher.stop()
    loaded.decoder.shutdown(wait=False)
    for _, index in loaded.indexes():
        index.close()
