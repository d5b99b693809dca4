"""Every command's --help (and each subcommand's): a whole description, no doubled, empty or unset
defaults. The commands are the console scripts of pyproject.toml and the `python -m` ones."""

from __future__ import annotations

import argparse
import importlib
import re
import tomllib

import pytest

from tests.support import REPO

SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
MODULES = sorted({t.split(":")[0] for t in SCRIPTS.values()} | {"model.cli.strip", "model.cli.recalibrate"})
EMPTY_DEFAULT = re.compile(r"default:\s*(None|[)\]]|$)")


def parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The parser and each of its subcommands' parsers."""
    found = [parser]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                found += parsers(sub)
    return found


def help_problems(parser: argparse.ArgumentParser) -> list[str]:
    formatter = parser._get_formatter()
    problems = []
    description = parser.description or ""
    if description.count("(") != description.count(")") or not description.strip():
        problems.append(f"{parser.prog}: description {description!r}")
    for action in parser._actions:
        if not action.help or action.help == argparse.SUPPRESS:
            continue
        text = " ".join(formatter._expand_help(action).split())
        if text.lower().count("default") > 1 or EMPTY_DEFAULT.search(text):
            problems.append(f"{parser.prog} {'/'.join(action.option_strings) or action.dest}: {text!r}")
    return problems


@pytest.mark.parametrize("module", MODULES)
def test_help_has_whole_descriptions_and_one_default_each(module):
    root = importlib.import_module(module).build_parser()
    problems = [p for parser in parsers(root) for p in help_problems(parser)]
    assert not problems, problems


def test_the_checker_sees_a_doubled_and_an_empty_default():
    formatter = argparse.ArgumentDefaultsHelpFormatter
    parser = argparse.ArgumentParser(description="cut (mid", formatter_class=formatter)
    parser.add_argument("--size", default=0, help="side (default: --size)")
    parser.add_argument("--out", required=True, help="a folder")
    assert len(help_problems(parser)) == 3
