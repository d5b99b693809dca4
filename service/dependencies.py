"""What handlers need, declared once: the settings, the metrics and the loaded model and indexes (503 while
loading), all from `app.state`, which `create_app` and the lifespan fill."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.lifecycle import Loaded
from service.metrics import ServiceMetrics
from service.problems import Problem
from service.settings import ServiceSettings

RETRY_WHILE_LOADING_S = 5


def current_settings(request: Request) -> ServiceSettings:
    return request.app.state.settings


def current_metrics(request: Request) -> ServiceMetrics:
    return request.app.state.metrics


def loaded_or_503(request: Request) -> Loaded:
    """The loaded model and indexes, or 503 + Retry-After until the lifespan has warmed them up."""
    loaded: Loaded | None = getattr(request.app.state, "loaded", None)
    if loaded is None or not loaded.ready:
        retry = {"Retry-After": str(RETRY_WHILE_LOADING_S)}
        raise Problem(503, "Not ready", "the model and indexes are still loading", headers=retry)
    return loaded


SettingsDep = Annotated[ServiceSettings, Depends(current_settings)]
MetricsDep = Annotated[ServiceMetrics, Depends(current_metrics)]
LoadedDep = Annotated[Loaded, Depends(loaded_or_503)]
