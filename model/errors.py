"""The errors a user's input can cause, torch-free: every command line reports a `UserError` as one
`PROG: error: ...` line (exit 2) and the service as a problem, never as a traceback. The model's own kinds
are here; the index's and the locator's are in `index.errors`. Each message names the file or option and
what is wrong with it."""

from __future__ import annotations

import sys
import warnings
from collections.abc import Callable


class UserError(ValueError):
    """Bad input from the user (a path, a table, a file, an option), as opposed to a bug."""


class CheckpointError(UserError):
    """A file that is not a loadable asa-geoloc checkpoint; the message says why."""


class ConfigError(UserError):
    """A training configuration that cannot be used; the message says which key and why."""


class DatasetError(UserError):
    """The dataset folder does not look like University-1652; says where and why."""


class GeotagError(UserError):
    """A geotag table that cannot be read; the message names the file, row and problem."""


class OnnxModelError(UserError):
    """An ONNX file that is not an asa-geoloc descriptor model, or one the caller did not ask for."""


class PosesError(UserError):
    """A flight's `poses.csv` that cannot be read; the message names the file, row and problem."""


def warnings_in_one_line(prog: str) -> None:
    """Show this command's warnings as `PROG: warning: ...` lines on stderr, without source lines."""
    warnings.formatwarning = lambda message, *_, **__: f"{prog}: warning: {message}\n"


def exit_code_of(prog: str, run: Callable[[], int], also: tuple[type[Exception], ...] = ()) -> int:
    """`run()`'s exit code, with a `UserError` (or one of `also`, e.g. an unwritable output's OSError)
    reported as one `PROG: error: ...` line on stderr and exit code 2: how every command line ends on bad
    input."""
    try:
        return run()
    except (UserError, *also) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
