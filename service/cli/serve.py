"""`asa-serve`: check the model and indexes, then serve the API with uvicorn."""

from __future__ import annotations

import argparse
import errno
import logging
import os
import socket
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
        help_text = f"{field.description} [{_variable(name, field)}]"
        parser.add_argument(flag, dest=name, default=None, help=help_text)
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    return parser


def _variable(name: str, field) -> str:
    """The option's variable and its default, unless the description already says what the default does."""
    variable = f"{ENV_PREFIX}{name.upper()}"
    if field.is_required():
        return f"{variable}; required"
    if "default" in (field.description or "").lower():
        return variable
    unset = field.default is None or field.default == "" or field.default == ()
    return f"{variable}; default: {'unset' if unset else field.default}"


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


def port_problem(host: str, port: int) -> str | None:
    """Why uvicorn could not listen on (host, port), found before the model loads: None when it can."""
    if port == 0:
        return None
    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0]
    except socket.gaierror as exc:
        return f"--host {host}: {exc.strerror}"
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            probe.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return f"{host}:{port} is already in use (another server?): stop it or choose another --port"
            return f"cannot listen on {host}:{port}: {exc.strerror}"
    return None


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
    if (problem := port_problem(settings.host, settings.port)) is not None:
        print(f"{PROG}: error: {problem}", file=sys.stderr)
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
