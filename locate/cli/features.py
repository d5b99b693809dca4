"""`asa-features INDEX`: store a matcher's local features of every gallery item in the index directory.

Verification (`/localize?refine=true`, `/tracks`, `asa-track`) then reads each candidate's features instead of
reading its pixels and extracting them: a query costs its own extraction and the matches. The features are
the matcher's with its current settings; a server or `asa-track` with another matcher or other settings
ignores them. Resumable: run it again after a stop and it picks up after the last saved part. Items without
a reference (no footprint, flight records) are stored as empty.

Example:
    asa-features data/demo-index --matcher aliked
Bad arguments end with one `asa-features: error: ...` line and exit 2.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from model.errors import exit_code_of

PROG = "asa-features"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0].split(": ", 1)[1])
    parser.add_argument("index", type=Path, help="an index directory (asa-index build)")
    parser.add_argument(
        "--matcher",
        help="sift, aliked or disk (default: $ASA_MATCHER, else aliked where installed, else sift)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def run(args: argparse.Namespace) -> int:
    from locate.features import extract_gallery_features
    from locate.matchers import matcher_named

    matcher = matcher_named(args.matcher)  # first: a missing extra or bad name says so before any work
    report = extract_gallery_features(args.index, matcher, progress=not args.no_progress)
    resumed = f", {report.resumed_items} from an earlier run" if report.resumed_items else ""
    items = f"{report.items} items ({report.with_reference} with a reference{resumed})"
    print(
        f"{report.name} features of {items}: "
        f"{report.keypoints} keypoints, {report.bytes / 2**20:.1f} MiB, {report.seconds:.1f} s -> "
        f"{args.index / report.directory}"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return exit_code_of(PROG, lambda: run(args))


if __name__ == "__main__":
    raise SystemExit(main())
