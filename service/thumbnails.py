"""Gallery images for the browser: a record's pixels (file or raster window) as a JPEG thumbnail."""

from __future__ import annotations

import io

from PIL import Image

from index.records import GalleryRecord
from model.images import upright_rgb, use_draft


def thumbnail_jpeg(record: GalleryRecord, size: int) -> bytes:
    """The item at most `size` pixels on its longest side, aspect kept, as JPEG bytes. Only ids reach this:
    the path comes from the index's own table, never from a request."""
    if record.source == "geotiff":
        from index.geotiff import read_tile

        image = read_tile(record.path, record.window, size)
    else:
        with Image.open(record.path) as opened:
            use_draft(opened, size // 2)  # draft keeps >= 4x this: enough for the thumbnail
            image = upright_rgb(opened)
        image.thumbnail((size, size), Image.Resampling.LANCZOS)
    buffer = io.BytesIO()
    image.save(buffer, "JPEG", quality=85)
    return buffer.getvalue()
