"""`POST /explain`: what each ASA part of the model looks at in an image, as a PNG of heat-map overlays
(the image, then one panel per part: the paper's Figure 1(d)) or the raw grids as JSON (`model.explain`).

The forward runs on the inference thread, between the micro-batches of /localize and /navigate.
"""

from __future__ import annotations

import asyncio
import io
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse
from PIL import Image

from index.torch_describer import TorchDescriber
from model.explain import as_json, explain, panels
from service.auth import API_KEY_REQUIRED
from service.contract import problems
from service.dependencies import LoadedDep, SettingsDep
from service.problems import Problem
from service.routes.queries import prepare
from service.uploads import IMAGE_BODY, UPLOAD_PROBLEMS, image_bytes

PANEL_SIDE = 512  # longest side of each panel of the PNG
Part = Annotated[str, Query(pattern=r"^(all|[0-9]{1,2})$", description="all, or one part: 0..K-1")]
Format = Annotated[Literal["png", "json"], Query(description="png: overlays; json: the raw grids")]

router = APIRouter(tags=["explain"], dependencies=[API_KEY_REQUIRED], responses=problems(503))


@router.post(
    "/explain",
    summary="What the model looks at: ASA part heat-maps of an image (PNG or JSON)",
    response_class=Response,
    responses={200: {"content": {"image/png": {}, "application/json": {}}}} | UPLOAD_PROBLEMS | problems(501),
    openapi_extra=IMAGE_BODY,
)
async def explain_image(
    request: Request, loaded: LoadedDep, settings: SettingsDep, part: Part = "all", format: Format = "png"
) -> Response:
    if not isinstance(loaded.describer, TorchDescriber):
        raise Problem(501, "Not available", "heat-maps need the network itself: serve with --runtime torch")
    parts = loaded.describer.config.num_parts
    chosen = None if part == "all" else int(part)
    if chosen is not None and chosen >= parts:
        raise Problem(422, "Invalid request", f"part must be all or in 0..{parts - 1}, got {chosen}")
    data = await image_bytes(request, settings.max_body_bytes)
    tensor, pixels, _, _ = await prepare(loaded, loaded.satellite, data, None, PANEL_SIDE)
    model, device = loaded.describer.model, loaded.describer.device
    loop = asyncio.get_running_loop()
    explained = await loop.run_in_executor(
        loaded.batcher.executor, explain, model, tensor.unsqueeze(0).to(device)
    )
    if format == "json":
        body = as_json(explained) | {"parts": parts, "strategy": loaded.describer.config.strategy}
        if chosen is not None:
            body["weights"] = [body["weights"][chosen]]
        return JSONResponse(body)
    sheet = await loop.run_in_executor(loaded.decoder, panels, Image.fromarray(pixels), explained, 0, chosen)
    buffer = io.BytesIO()
    sheet.save(buffer, format="PNG")
    return Response(buffer.getvalue(), media_type="image/png")
