"""The package map of docs/architecture.md holds: dependencies point one way (service -> locate -> index ->
model, edge -> index -> model), the generator depends only on the file contracts it writes, no package has
an import cycle inside it (imports inside functions count), the torch-free modules stay torch-free, and
nothing in the product imports the tests. (That edge runs without torch at all is tests/test_edge.py.)"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import REPO

PACKAGES = ("model", "index", "locate", "service", "synth", "edge")
# What each package may import from the others (its own modules always).
ALLOWED = {
    "model": set(),
    "index": {"model"},
    "locate": {"index", "model"},
    "service": {"locate", "index", "model"},
    "synth": {"model.geotags", "model.poses"},  # the contracts of the geotags.csv and poses.csv it writes
    "edge": {"index", "model"},
}


def module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def type_checking_only(tree: ast.AST) -> set[ast.AST]:
    """The import statements under `if TYPE_CHECKING:`: annotations only, never executed."""
    guarded = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            guarded |= {n for stmt in node.body for n in ast.walk(stmt)}
    return guarded


def imported_names(path: Path) -> set[str]:
    """Every dotted name a file imports (top level or inside functions; `from a import b` gives both `a`
    and `a.b`, so a submodule imported by name counts), TYPE_CHECKING imports left out."""
    tree = ast.parse(path.read_text())
    skipped = type_checking_only(tree)
    names = set()
    for node in ast.walk(tree):
        if node in skipped:
            continue
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names |= {node.module} | {f"{node.module}.{alias.name}" for alias in node.names}
    return names


def project_imports(path: Path) -> set[str]:
    """The project modules a file imports, as dotted names."""
    return {n for n in imported_names(path) if n.split(".")[0] in (*PACKAGES, "tests", "conftest")}


def allowed(package: str, module: str) -> bool:
    if module.split(".")[0] == package:
        return True
    return any(module == a or module.startswith(a + ".") for a in ALLOWED[package])


def module_graph(root: Path, package: str) -> dict[str, set[str]]:
    """Module -> the modules of the same package it imports. `from pkg import name` counts as importing
    the submodule `pkg.name` when there is one, else `pkg` itself (its `__init__`)."""
    paths = {module_name(p, root): p for p in (root / package).rglob("*.py")}
    graph = {}
    for name, path in paths.items():
        targets = set()
        for imported in imported_names(path):
            if imported in paths:
                targets.add(imported)
            elif imported.rpartition(".")[0] in paths and not any(m.startswith(imported) for m in paths):
                targets.add(imported.rpartition(".")[0])  # `from pkg.mod import function`
        graph[name] = targets - {name}
    for name in graph:  # `from pkg import submodule` names both: only the submodule is meant
        graph[name] -= {p for p in graph[name] if any(t.startswith(p + ".") for t in graph[name])}
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    order: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(node: str) -> None:
        order[node] = low[node] = len(order)
        stack.append(node)
        for target in sorted(graph.get(node, ())):
            if target not in order:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in stack:
                low[node] = min(low[node], order[target])
        if low[node] == order[node]:
            component = []
            while (member := stack.pop()) != node:
                component.append(member)
            if component:
                cycles.append(sorted([node, *component]))

    for node in sorted(graph):
        if node not in order:
            visit(node)
    return cycles


@pytest.mark.parametrize("package", PACKAGES)
def test_dependencies_point_one_way(package):
    wrong = {
        f"{path.relative_to(REPO)} imports {module}"
        for path in (REPO / package).rglob("*.py")
        for module in project_imports(path)
        if not allowed(package, module)
    }
    assert not wrong, sorted(wrong)


@pytest.mark.parametrize("package", PACKAGES)
def test_no_package_has_an_import_cycle(package):
    assert import_cycles(module_graph(REPO, package)) == []


def test_a_cycle_through_an_import_inside_a_function_is_found(tmp_path):
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "__init__.py").write_text("")
    (tmp_path / "pkg" / "a.py").write_text("from pkg.b import helper\n")
    (tmp_path / "pkg" / "b.py").write_text("def helper():\n    from pkg import a\n    return a\n")
    guarded = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import pkg.a\n"
    (tmp_path / "pkg" / "c.py").write_text(guarded)
    (tmp_path / "pkg" / "d.py").write_text("import pkg.c\n")
    graph = module_graph(tmp_path, "pkg")
    assert graph["pkg.a"] == {"pkg.b"} and graph["pkg.b"] == {"pkg.a"} and graph["pkg.c"] == set()
    assert import_cycles(graph) == [["pkg.a", "pkg.b"]]
    (tmp_path / "pkg" / "b.py").write_text("def helper():\n    return 1\n")
    assert import_cycles(module_graph(tmp_path, "pkg")) == []


@pytest.mark.parametrize(
    "code",
    [
        "import locate.verify",
        "import index.errors, model.errors, model.poses, model.metres, index.describer",
        "from edge.cli.edge import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass",
    ],
)
def test_torch_free_modules_load_no_torch(code):
    check = f"import sys\n{code}\nprint('torch' in sys.modules)"
    run = subprocess.run([sys.executable, "-c", check], capture_output=True, text=True, cwd=REPO, check=True)
    assert run.stdout.splitlines()[-1] == "False", run.stdout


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
