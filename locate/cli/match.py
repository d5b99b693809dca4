"""`asa-match QUERY REFERENCE...`: verify a photo against reference images by local features and a homography.

For each reference, in argument order: `verified`, `inliers`, `confidence`, `centre_px` (the query's
image centre in the reference's pixels, [x, y]; null unless verified) and, for a georeferenced reference
(a GeoTIFF tile), `centre_lonlat` ([lon, lat]; else null). References are north-up. The heading (the
direction the query's top points, degrees clockwise from north) is `--heading`, else the photo's own EXIF
or XMP yaw (`index.flights.photo_heading`), else unknown: a learned matcher then searches the rotation.

Example:
    asa-match drone.jpg tile-0041.tif tile-0042.tif --matcher aliked --heading 95 --json
Bad arguments end with one `asa-match: error: ...` line and exit 2.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from index.errors import SourceError
from model.errors import exit_code_of

if TYPE_CHECKING:
    from locate.verify import Matcher

PROG = "asa-match"
QUERY_MAX_SIDE = 1024  # pixels: larger photos are verified at this long side (the service's default)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0].split(": ", 1)[1])
    parser.add_argument("query", type=Path, help="the photo to place")
    parser.add_argument("references", type=Path, nargs="+", help="north-up reference images or GeoTIFF tiles")
    parser.add_argument(
        "--matcher",
        help="sift, aliked or disk (default: $ASA_MATCHER, else aliked where installed, else sift)",
    )
    parser.add_argument("--heading", type=float, help="the query's heading, degrees clockwise from north")
    parser.add_argument("--json", action="store_true", help="print one JSON list instead of a table")
    return parser


def run(args: argparse.Namespace) -> int:
    from locate.matchers import matcher_named

    matcher = matcher_named(args.matcher)  # first: a missing extra or bad name says so before any work
    query, heading = read_query(args.query)
    heading = args.heading if args.heading is not None else heading
    results = match(query, [read_reference(p) for p in args.references], matcher, heading)
    rows = [{"reference": str(p), **r} for p, r in zip(args.references, results, strict=True)]
    print(json.dumps(rows, indent=2) if args.json else table(rows, matcher.name, heading))
    return 0


def match(
    query: np.ndarray, references: list[tuple[np.ndarray, Any]], matcher: Matcher, heading: float | None
) -> list[dict[str, Any]]:
    """One result per (pixels, ground patch or None) reference: see the module docstring."""
    from locate.verify import query_features, verify

    features = query_features(query, matcher, heading)  # once for every reference
    rows = []
    for pixels, ground in references:
        result = verify(features, pixels, matcher)
        centre = result.map((query.shape[1] - 1) / 2, (query.shape[0] - 1) / 2) if result.succeeded else None
        rows.append(
            {
                "verified": result.succeeded,
                "inliers": result.inliers,
                "confidence": round(result.confidence, 4),
                "centre_px": None if centre is None else [round(c, 2) for c in centre],
                "centre_lonlat": None if centre is None or ground is None else list(ground.lonlat(*centre)),
                "rotation_deg": result.rotation_deg,
                "matcher": matcher.name,
            }
        )
    return rows


def read_query(path: Path) -> tuple[np.ndarray, float | None]:
    """The photo upright (EXIF orientation), its long side at most `QUERY_MAX_SIDE`, and its heading."""
    from index.flights import photo_heading
    from model.images import upright_rgb

    with _opened(path) as image:
        heading = photo_heading(image)
        rgb = upright_rgb(image)
    scale = QUERY_MAX_SIDE / max(rgb.size)
    if scale < 1:
        rgb = rgb.resize((round(rgb.width * scale), round(rgb.height * scale)), Image.Resampling.LANCZOS)
    return np.asarray(rgb), heading


def read_reference(path: Path) -> tuple[np.ndarray, Any]:
    """A reference's pixels and, when it is a georeferenced raster, where they lie (else None)."""
    from index.geotiff import read_whole
    from model.images import upright_rgb

    tiff = path.suffix.lower() in (".tif", ".tiff") and path.is_file()
    if tiff and (ground := read_whole(path)) is not None:
        return ground.image, ground
    with _opened(path) as image:
        return np.asarray(upright_rgb(image)), None


def _opened(path: Path) -> Image.Image:
    if not path.is_file():
        raise SourceError(f"{path}: no such file")
    try:
        return Image.open(path)
    except (UnidentifiedImageError, OSError) as exc:
        raise SourceError(f"{path}: not an image Pillow reads ({exc})") from exc


def table(rows: list[dict[str, Any]], matcher: str, heading: float | None) -> str:
    how = f"heading {heading:g} deg" if heading is not None else "heading unknown"
    lines = [f"matcher {matcher}, {how}", f"{'verified':<9}{'inliers':>8}{'conf':>7}  centre  reference"]
    for r in rows:
        where = "-"
        if r["centre_lonlat"] is not None:
            where = "lon {:.7f} lat {:.7f}".format(*r["centre_lonlat"])
        elif r["centre_px"] is not None:
            where = "px ({:.1f}, {:.1f})".format(*r["centre_px"])
        verified = "yes" if r["verified"] else "no"
        lines.append(f"{verified:<9}{r['inliers']:>8}{r['confidence']:>7.2f}  {where}  {r['reference']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.heading is not None and not np.isfinite(args.heading):
        parser.error(f"--heading must be a number of degrees, got {args.heading}")
    return exit_code_of(PROG, lambda: run(args))


if __name__ == "__main__":
    raise SystemExit(main())
