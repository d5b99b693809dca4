"""The errors a user's input can cause (bad paths, tables, rasters, options): the CLIs and the service report
them as one line, never as a traceback."""

from __future__ import annotations

from index.faiss_index import IndexConfigError
from index.flights import FlightRecordError
from index.geotiff import GeoTiffError
from index.sources import SourceError
from index.store import IndexFormatError
from model.checkpoint import CheckpointError
from model.geotags import GeotagError

USER_ERRORS: tuple[type[Exception], ...] = (
    CheckpointError,
    FlightRecordError,
    GeotagError,
    GeoTiffError,
    IndexConfigError,
    IndexFormatError,
    SourceError,
)
