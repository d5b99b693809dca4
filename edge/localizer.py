"""An exported model and an index, opened once, cross-checked, and queried with image files."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from index.errors import IndexConfigError
from index.gallery import GalleryIndex, Near, SearchHit
from index.onnx_describer import OnnxDescriber
from index.query import localize_files


class EdgeLocalizer:
    """`asa-index query` without torch: the ONNX model's descriptors searched in the index directory."""

    def __init__(
        self, model: str | Path, index: str | Path, allow_int8: bool = False, threads: int = 0
    ) -> None:
        """Open both; the index must have been built with the checkpoint the model was exported from
        (IndexFormatError otherwise) and hold descriptors of the model's dimension."""
        self.describer = OnnxDescriber(model, allow_int8, threads)
        self.index = GalleryIndex.open(index, self.describer.info.checkpoint_sha256)
        if self.index.dim != self.describer.dim:
            self.index.close()
            raise IndexConfigError(
                f"{index}: {self.index.dim}-d descriptors, the model makes {self.describer.dim}-d"
            )

    def localize(
        self, paths: Sequence[str | Path], k: int, near: Near | None = None
    ) -> list[list[SearchHit]]:
        """The top-k gallery items of each image file (SourceError names an unreadable one)."""
        return localize_files(self.describer, self.index, paths, k, near)

    def close(self) -> None:
        self.index.close()
