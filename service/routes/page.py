"""The web page (`/`) and its static files (`/static/*`): plain HTML/JS, public (they hold no data)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).resolve().parents[1] / "static"

router = APIRouter(include_in_schema=False)


@router.get("/")
async def page() -> FileResponse:
    return FileResponse(STATIC / "index.html", media_type="text/html")


def static_files() -> StaticFiles:
    """Mounted at /static by create_app (a mount belongs to the app, not to a router)."""
    return StaticFiles(directory=STATIC)
