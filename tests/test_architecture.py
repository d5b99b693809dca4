"""The package map of docs/architecture.md holds: dependencies point one way (service -> index -> model,
edge -> index -> model), the generator depends only on the geotag contract, and nothing in the product
imports the tests. (That edge stays torch-free is tested by running it without torch: tests/test_edge.py.)"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.support import REPO

PACKAGES = ("model", "index", "service", "synth", "edge")
# What each package may import from the others (its own modules always).
ALLOWED = {
    "model": set(),
    "index": {"model"},
    "service": {"index", "model"},
    "synth": {"model.geotags"},
    "edge": {"index", "model"},
}


def project_imports(path: Path) -> set[str]:
    """The project modules a file imports (top-level or inside functions), as dotted names."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return {n for n in names if n.split(".")[0] in (*PACKAGES, "tests", "conftest")}


def allowed(package: str, module: str) -> bool:
    if module.split(".")[0] == package:
        return True
    return any(module == a or module.startswith(a + ".") for a in ALLOWED[package])


@pytest.mark.parametrize("package", PACKAGES)
def test_dependencies_point_one_way(package):
    wrong = {
        f"{path.relative_to(REPO)} imports {module}"
        for path in (REPO / package).rglob("*.py")
        for module in project_imports(path)
        if not allowed(package, module)
    }
    assert not wrong, sorted(wrong)


def test_the_map_names_every_package_and_module():
    text = (REPO / "docs" / "architecture.md").read_text()
    missing = [
        str(path.relative_to(REPO).with_suffix(""))
        for package in PACKAGES
        for path in (REPO / package).rglob("*.py")
        if path.name != "__init__.py" and path.relative_to(REPO).with_suffix("").as_posix() not in text
    ]
    assert not missing, f"docs/architecture.md does not mention {missing}"


def test_no_test_module_imports_another():
    offenders = {
        f"{path.name} imports {module}"
        for path in (REPO / "tests").glob("test_*.py")
        for module in project_imports(path)
        if module == "conftest" or (module.startswith("tests.") and not module.startswith("tests.support"))
    }
    assert not offenders, sorted(offenders)
