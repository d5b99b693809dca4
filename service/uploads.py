"""Reading the image of a request: the body under a size cap, as multipart field `image` or the raw body;
and the OpenAPI description of that body, from the one table of accepted media types."""

from __future__ import annotations

from typing import Any

from fastapi import Request
from starlette.requests import ClientDisconnect

from service.contract import problems
from service.images import MEDIA_TYPES
from service.problems import Problem

BINARY = {"type": "string", "format": "binary"}
IMAGE_BODY = {  # openapi_extra of the upload endpoints: the body is read by image_bytes, not by FastAPI
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {"type": "object", "properties": {"image": BINARY}, "required": ["image"]}
            },
            **{media_type: {"schema": BINARY} for media_type in MEDIA_TYPES},
        },
    }
}


UPLOAD_PROBLEMS = problems(400, 413, 415)  # not an image, too large, an unsupported type


async def read_capped_body(request: Request, limit: int) -> bytes:
    """The body, refused with 413 as soon as it exceeds `limit` (never buffered whole beyond it)."""
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > limit:
        raise Problem(413, "Body too large", f"{declared} bytes; the limit is {limit}")
    chunks, total = [], 0
    try:
        async for chunk in request.stream():
            total += len(chunk)
            if total > limit:
                raise Problem(413, "Body too large", f"more than {limit} bytes")
            chunks.append(chunk)
    except ClientDisconnect as exc:  # nobody left to answer; logged as a 400, not a server error
        raise Problem(400, "Client disconnected", "the upload ended before its body was complete") from exc
    return b"".join(chunks)


async def image_bytes(request: Request, limit: int) -> bytes:
    """The image of a request: multipart field `image`, or the raw body (any content type)."""
    body = await read_capped_body(request, limit)
    if not request.headers.get("content-type", "").lower().startswith("multipart/form-data"):
        return body

    async def replay() -> dict[str, Any]:
        return {"type": "http.request", "body": body, "more_body": False}

    try:
        form = await Request(request.scope, replay).form(max_files=1, max_fields=16)
    except Exception as exc:
        detail = getattr(exc, "detail", None) or str(exc) or type(exc).__name__
        raise Problem(400, "Malformed multipart body", str(detail)) from exc
    try:
        upload = form.get("image")
        if upload is None or isinstance(upload, str):
            raise Problem(422, "Missing image", "multipart requests need a file field named 'image'")
        return await upload.read()
    finally:
        await form.close()  # spooled temporary files go now, not at garbage collection
