"""Cells of the project's text tables (`poses.csv`, flight pose tables): the one rule for an optional
number, with the error naming the file, line and column. Torch-free."""

from __future__ import annotations

import math

from model.errors import UserError


def optional_number(text: str | None, where: str, column: str, error: type[UserError]) -> float | None:
    """The finite number in a cell, None for an empty one; `error` ("WHERE: COLUMN is not ...") else."""
    text = (text or "").strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        raise error(f"{where}: {column} is not a number: {text!r}") from None
    if not math.isfinite(value):
        raise error(f"{where}: {column} is not finite: {text!r}")
    return value
