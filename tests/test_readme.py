"""Every command in the README's bash blocks is one the project really accepts: project commands parse with
their own argument parsers (so a renamed or removed option fails here), make targets exist, and any other
program is on a short list of tools the README may mention. The demo flow itself runs in test_e2e_demo.py."""

from __future__ import annotations

import re
import shlex

import pytest

from edge.cli.edge import build_parser as edge_parser
from index.cli.index import build_parser as index_parser
from locate.cli.features import build_parser as features_parser
from locate.cli.match import build_parser as match_parser
from locate.cli.track import build_parser as track_parser
from model.cli.evaluate import build_parser as eval_parser
from model.cli.export import build_parser as export_parser
from model.cli.train import build_parser as train_parser
from service.cli.serve import build_parser as serve_parser
from service.schemas import FeatureCollection, RefinedPosition
from synth.cli.synth import build_parser as synth_parser
from tests.support import REPO

PARSERS = {
    "asa-index": index_parser,
    "asa-eval": eval_parser,
    "asa-synth": synth_parser,
    "asa-train": train_parser,
    "asa-serve": serve_parser,
    "asa-export": export_parser,
    "asa-edge": edge_parser,
    "asa-track": track_parser,
    "asa-match": match_parser,
    "asa-features": features_parser,
}
MODULES = {"index.cli.index": "asa-index", "model.cli.train": "asa-train", "service.cli.serve": "asa-serve"}
OTHER_TOOLS = {".", "curl", "pip", "python", "python3", "docker", "cp"}


def readme_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" # ")[0].strip()
            if line and not line.startswith("#"):
                commands += [part.strip() for part in line.split("&&")]
    return commands


def make_targets() -> set[str]:
    return set(re.findall(r"^([a-z][a-z-]*):", (REPO / "Makefile").read_text(), flags=re.M))


def check(words: list[str]) -> None:
    program, args = words[0], words[1:]
    if program == "torchrun":  # torchrun [options] -m MODULE args...
        module_at = args.index("-m")
        check([MODULES[args[module_at + 1]], *args[module_at + 2 :]])
    elif program in PARSERS:
        PARSERS[program]().parse_args(args)  # argparse exits (SystemExit) on an unknown option
    elif program == "make":
        assert set(a for a in args if "=" not in a) <= make_targets(), args
    else:
        assert program in OTHER_TOOLS, f"README runs {program!r}: test it or add it to OTHER_TOOLS"


COMMANDS = readme_commands()


def test_readme_has_the_two_commands():
    assert "make demo" in COMMANDS[:3] and any(c.startswith("make test") for c in COMMANDS[:3])
    assert len(COMMANDS) > 20


@pytest.mark.parametrize("command", COMMANDS)
def test_readme_command_is_accepted(command):
    words = shlex.split(command)
    try:
        check(words)
    except SystemExit as exc:
        pytest.fail(f"{words[0]} rejects the README's arguments (exit {exc.code}): {command}")


def members_listed(after: str) -> set[str]:
    """The backticked names of the README sentence that starts at `after` (up to its full stop)."""
    text = " ".join((REPO / "README.md").read_text().split())
    sentence = re.split(r"\.(?:\s|$)", text[text.index(after) + len(after) :])[0]
    return set(re.findall(r"`([a-z_]+)`", sentence))


def test_the_readme_lists_the_answer_members_the_schema_has():
    top_level = members_listed("The answer's members (the schema `FeatureCollection` of `/openapi.json`):")
    assert top_level == set(FeatureCollection.model_fields) - {"position", "query_footprint"}
    assert members_listed("(the schema `RefinedPosition`), whose members are:") == set(
        RefinedPosition.model_fields
    )
