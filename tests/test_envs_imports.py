"""envs/ imports in one direction: its modules' imports of each other (module level and inside functions) form no
circle, and envs.base imports nothing else of the project."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "envs"


def imports_of(path: Path) -> set[str]:
    """The envs modules that ``path`` imports anywhere in it (``envs`` alone: the package, i.e. its __init__)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names if alias.name.split(".")[0] == "envs"}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "envs":
            found.add(node.module)
    return {name if name == "envs" else name.split(".")[1] for name in found}


def graph() -> dict[str, set[str]]:
    modules = {p.stem: p for p in PACKAGE.glob("*.py")}
    return {("envs" if name == "__init__" else name): imports_of(path) for name, path in modules.items()}


def test_envs_modules_import_each_other_without_a_circle():
    edges = graph()
    assert set(edges) >= {"envs", "base", "params", "protocol", "results", "checkpoints", "training"}
    state: dict[str, str] = {}

    def visit(node, path):
        if state.get(node) == "done":
            return
        assert state.get(node) != "open", f"import circle in envs/: {' -> '.join(path + [node])}"
        state[node] = "open"
        for nxt in sorted(edges.get(node, ())):
            visit(nxt, path + [node])
        state[node] = "done"

    for node in sorted(edges):
        visit(node, [])


def test_only_the_package_imports_the_package():
    """A module that imports ``envs`` itself imports every module (the package's __init__): that is a circle."""
    assert [name for name, deps in graph().items() if "envs" in deps and name != "envs"] == []


def test_base_imports_nothing_of_the_project():
    assert graph()["base"] == set()
