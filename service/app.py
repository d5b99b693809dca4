"""The FastAPI application, wired from its parts: lifecycle (load, check, warm up), middleware, error
handlers and one router per concern (service/routes/)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from fastapi import FastAPI

from service.contract import install_contract
from service.lifespan import lifespan
from service.metrics import ServiceMetrics
from service.middleware import install_middleware
from service.problems import install_error_handlers
from service.routes import admin, explain, gallery, operations, page, queries, tracks
from service.settings import ServiceSettings


def package_version() -> str:
    try:
        return version("asa-geoloc")
    except PackageNotFoundError:
        return "0+unknown"


def create_app(settings: ServiceSettings) -> FastAPI:
    app = FastAPI(
        title="asa-geoloc",
        version=package_version(),
        summary="UAV visual geo-localization: drone photo -> satellite tiles; tile -> flight photos",
        lifespan=lifespan,
    )
    app.state.settings, app.state.metrics = settings, ServiceMetrics()
    app.state.api_keys = settings.keys()  # read once (the key file too); empty: no authentication
    install_middleware(app, settings)
    install_error_handlers(app)
    for module in (queries, tracks, explain, gallery, operations, admin, page):
        app.include_router(module.router)
    app.mount("/static", page.static_files(), name="static")
    install_contract(app)
    return app


def app_from_environment() -> FastAPI:
    """uvicorn factory (`asa-serve --workers N`): settings from the ASA_* variables `asa-serve` exported."""
    return create_app(ServiceSettings())
