"""The user errors of the gallery index and of positioning (torch-free; `model.errors.UserError` is their
base, which every command line and the service report in one line)."""

from __future__ import annotations

from model.errors import UserError


class FlightRecordError(UserError):
    """A flight folder, pose table or frame time that cannot be used."""


class GeoTiffError(UserError):
    """A raster that cannot be tiled or read, or bad tiling parameters."""


class IndexConfigError(UserError):
    """A factory string, memory budget, search or tracking parameter, or a missing optional extra."""


class IndexFormatError(UserError):
    """An index directory that cannot be used; the message names the file and the mismatch."""


class SourceError(UserError):
    """A gallery source that cannot be read; the message names the file and the problem."""
