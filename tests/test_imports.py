"""The package's import graph, lazy imports inside functions included, has no cycles."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def import_graph(src: Path = SRC) -> dict[str, set[str]]:
    """``{module: {robustemg modules it imports}}`` from every import statement in ``src/robustemg``.

    ``from pkg import name`` depends on ``pkg.name`` when that is a module,
    else on ``pkg``; ``import a.b.c`` on the longest prefix that is a module.
    """
    files = {}
    for path in (src / "robustemg").rglob("*.py"):
        parts = list(path.relative_to(src).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        files[".".join(parts)] = path

    def module_of(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {name: set() for name in files}
    for name, path in files.items():
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        for node in ast.walk(ast.parse(path.read_text())):  # ast.walk reaches function bodies too
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            for target in targets:
                found = module_of(target) if target.startswith("robustemg") else None
                if found is not None and found != name:
                    graph[name].add(found)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle ``[a, b, ..., a]`` of ``graph``, or None (depth-first search)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)):
            return cycle
    return None


def test_find_cycle_finds_a_lazy_import_cycle(tmp_path):
    package = tmp_path / "robustemg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from .b import x\n")
    (package / "b.py").write_text("def f():\n    from robustemg import a\n")
    (package / "c.py").write_text("from . import a\n")
    graph = import_graph(tmp_path)
    assert graph["robustemg.c"] == {"robustemg.a"} and graph["robustemg"] == set()
    assert find_cycle(graph) == ["robustemg.a", "robustemg.b", "robustemg.a"]


def test_package_import_graph_has_no_cycles():
    graph = import_graph()
    assert "robustemg.orchestration.runs" in graph["robustemg.orchestration.local"]
    assert "robustemg.orchestration.runs" in graph["robustemg.orchestration.cluster"]
    assert find_cycle(graph) is None, f"import cycle: {' -> '.join(find_cycle(graph))}"


def test_drivers_share_runs_and_nothing_imports_them_back():
    graph = import_graph()
    drivers = {"robustemg.orchestration.local", "robustemg.orchestration.cluster"}
    importers = {name for name, deps in graph.items() if deps & drivers}
    assert importers <= {"robustemg.cli"}, importers
