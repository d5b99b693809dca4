"""For operators: `POST /admin/reload`, index updates without downtime (`service.reload`)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.auth import API_KEY_REQUIRED
from service.contract import problems
from service.dependencies import LoadedDep, MetricsDep, SettingsDep
from service.reload import reload_indexes
from service.schemas import ReloadAnswer

router = APIRouter(prefix="/admin", tags=["admin"], dependencies=[API_KEY_REQUIRED], responses=problems(503))
REFUSAL = {"description": "a new build failed a check; the old one is still served"}  # problem details


@router.post(
    "/reload",
    summary="Reopen the indexes whose directory holds a new build: checked, warmed up, swapped in",
    response_model=ReloadAnswer,
    responses={409: REFUSAL},
)
async def reload(
    request: Request, loaded: LoadedDep, settings: SettingsDep, metrics: MetricsDep
) -> ReloadAnswer:
    return await reload_indexes(loaded, settings, metrics, request.app.state.tracks)
