"""The gallery index: ingestion (image folders, GeoTIFF tiles, flight records), the build job, and the
FAISS + SQLite store that the service searches. Depends on `model`, never on `locate` or `service`
(positioning from its answers is `locate`)."""

from index.errors import IndexFormatError
from index.gallery import GalleryIndex, Near, SearchHit
from index.records import GalleryRecord, Window
from index.store import Manifest

__all__ = ["GalleryIndex", "GalleryRecord", "IndexFormatError", "Manifest", "Near", "SearchHit", "Window"]
