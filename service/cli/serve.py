"""`asa-serve`: check the model and indexes, then serve the API with uvicorn."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from pydantic import ValidationError

from service.settings import ENV_PREFIX, ServiceSettings

PROG = "asa-serve"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Serve /localize and /navigate. Every option can also be set as ASA_<OPTION> (e.g. "
        "ASA_SATELLITE_INDEX); the command line wins.",
    )
    for name, field in ServiceSettings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        default = "required" if field.is_required() else field.default
        parser.add_argument(
            flag,
            dest=name,
            default=None,
            help=f"{field.description} [{ENV_PREFIX}{name.upper()}; default: {default}]",
        )
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    return parser


def settings_from(args: argparse.Namespace) -> ServiceSettings:
    """The options given on the command line; ServiceSettings fills the rest from ASA_* and defaults."""
    given = {k: v for k, v in vars(args).items() if v is not None and k in ServiceSettings.model_fields}
    return ServiceSettings(**given)


def one_line(exc: ValidationError) -> str:
    parts = []
    for error in exc.errors():
        where = ".".join(str(x) for x in error["loc"]) or "settings"
        parts.append(f"{where}: {error['msg'].removeprefix('Value error, ')}")
    return "; ".join(parts)


def export(settings: ServiceSettings) -> None:
    """Hand the resolved settings to uvicorn's worker processes through the environment."""
    for name, value in settings.model_dump().items():
        if value is not None:
            os.environ[ENV_PREFIX + name.upper()] = str(value)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        settings = settings_from(args)
    except ValidationError as exc:
        print(f"{PROG}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    from service.app import create_app
    from service.lifecycle import StartupError, check_startup

    try:
        check_startup(settings)
    except StartupError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    import uvicorn

    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    if settings.workers == 1:
        uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level=args.log_level)
    else:
        export(settings)
        uvicorn.run(
            "service.app:app_from_environment",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=settings.workers,
            log_level=args.log_level,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
