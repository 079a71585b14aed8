"""The library's imports form a DAG: no cycle between trajectory_lib modules, nor between its
packages (the folders read as the data flow, each importing only those before it)."""

from __future__ import annotations

import ast
from pathlib import Path

import trajectory_lib

LIBRARY = Path(trajectory_lib.__file__).parent


def import_graph(root: Path) -> dict[str, set[str]]:
    """module -> the modules of the same library it imports (anywhere: module level or inside a
    function, absolute imports; ``from package import module`` counts as that module)."""
    top = root.name

    def name(path: Path) -> str:
        parts = list(path.relative_to(root.parent).with_suffix("").parts)
        return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)

    sources = {name(p): p for p in root.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for module, path in sources.items():
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").split(".")[0] == top:
                found.add(node.module)
                found.update(f"{node.module}.{a.name}" for a in node.names)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names if a.name.split(".")[0] == top)
        graph[module] = {m for m in found if m in sources and m != module}
    return graph


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """trajectory_lib.<package> -> the other packages its modules import (the root excluded: it
    holds only the version)."""
    def package(module: str) -> str:
        return ".".join(module.split(".")[:2])

    out: dict[str, set[str]] = {}
    for module, deps in graph.items():
        for d in deps:
            a, b = package(module), package(d)
            if a != b and "." in b and "." in a:
                out.setdefault(a, set()).add(b)
    return out


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle (as a path a -> ... -> a), or None: depth-first search with colours."""
    colour: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        colour[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if colour.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if colour.get(nxt, 0) == 0 and (found := visit(nxt)):
                return found
        colour[node] = 2
        stack.pop()
        return None

    for node in sorted(graph):
        if colour.get(node, 0) == 0 and (found := visit(node)):
            return found
    return None


def test_no_import_cycle_between_library_modules_or_packages():
    graph = import_graph(LIBRARY)
    assert len(graph) > 50 and "trajectory_lib.model.promotion" in graph
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph))
    packages = package_graph(graph)
    assert find_cycle(packages) is None, " -> ".join(find_cycle(packages))
    assert "trajectory_lib.evaluation" not in packages["trajectory_lib.model"]  # the circle this test was written for


def test_a_planted_cycle_is_found(tmp_path):
    pkg = tmp_path / "trajectory_lib"
    for folder in ("a", "b"):
        (pkg / folder).mkdir(parents=True)
        (pkg / folder / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "a" / "first.py").write_text("from trajectory_lib.b.second import g\n")
    (pkg / "b" / "second.py").write_text("def g():\n    from trajectory_lib.a import first\n")
    graph = import_graph(pkg)
    assert find_cycle(graph) == ["trajectory_lib.a.first", "trajectory_lib.b.second", "trajectory_lib.a.first"]
    assert find_cycle(package_graph(graph)) == ["trajectory_lib.a", "trajectory_lib.b", "trajectory_lib.a"]
    (pkg / "b" / "second.py").write_text("def g():\n    return 1\n")
    assert find_cycle(import_graph(pkg)) is None


def private_imports_across_packages(root: Path) -> list[str]:
    """``from trajectory_lib.<a>.m import _name`` in a module of another package <b>."""
    top, out = root.name, []
    for path in root.rglob("*.py"):
        own = ".".join(path.relative_to(root.parent).parts[:2])
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith(f"{top}."):
                other = ".".join(node.module.split(".")[:2])
                out += [f"{path.relative_to(root.parent)}: {node.module}.{a.name}" for a in node.names
                        if a.name.startswith("_") and other != own]
    return out


def test_no_private_helper_crosses_a_package(tmp_path):
    assert private_imports_across_packages(LIBRARY) == []
    planted = tmp_path / "lib"
    (planted / "a").mkdir(parents=True)
    (planted / "b").mkdir()
    (planted / "a" / "m.py").write_text("def _helper():\n    return 1\n")
    (planted / "b" / "n.py").write_text("from lib.a.m import _helper\n")
    assert private_imports_across_packages(planted) == ["lib/b/n.py: lib.a.m._helper"]
