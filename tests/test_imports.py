"""The package's import graph, lazy imports inside functions included: no cycles, no upward import.

The stages are the folders of ``src/robustemg``, lowest first, in the order of the
layout tree in docs/design.md (the one place that order is written): a module may
import from its own stage and the stages before it, never from one after it.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
DESIGN = SRC.parent / "docs" / "design.md"
#: Top-level modules that belong to no stage: the package's face and ``python -m``.
UNSTAGED = {"robustemg", "robustemg.__main__"}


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
    assert all(name == "robustemg.cli" or name.startswith("robustemg.cli.") for name in importers), importers


def stage_order(design: Path = DESIGN) -> list[str]:
    """The stage folders, lowest first: the first-level folders of design.md's layout tree.

    The tree is the fenced block after the ``<!-- stages -->`` marker; a first-level
    entry is a line ``├── name/`` or ``└── name/``.
    """
    match = re.search(r"<!-- stages -->\s*```[a-z]*\n(.*?)```", design.read_text(), re.S)
    assert match, f"{design}: no layout tree after a <!-- stages --> marker"
    stages = re.findall(r"^[├└]── (\w+)/", match.group(1), re.M)
    assert len(stages) == len(set(stages)) >= 2, f"{design}: stage tree lists {stages}"
    return stages


def stage_violations(graph: dict[str, set[str]], stages: list[str]) -> tuple[list[str], list[str]]:
    """``(modules outside every stage, "a (s) imports b (t)" for every upward import)``."""
    rank = {stage: i for i, stage in enumerate(stages)}

    def stage_of(module: str) -> str | None:
        parts = module.split(".")
        return parts[1] if len(parts) > 1 and parts[1] in rank else None

    unstaged = sorted(m for m in graph if m not in UNSTAGED and stage_of(m) is None)
    upward = []
    for module, deps in sorted(graph.items()):
        own = stage_of(module)
        for dep in sorted(deps):
            theirs = stage_of(dep)
            if own is not None and theirs is not None and rank[theirs] > rank[own]:
                upward.append(f"{module} ({own}) imports {dep} ({theirs})")
    return unstaged, upward


def test_stage_check_finds_an_upward_lazy_import_and_an_unstaged_module(tmp_path):
    package = tmp_path / "robustemg"
    for folder in ("data", "models"):
        (package / folder).mkdir(parents=True)
        (package / folder / "__init__.py").write_text("")
    (package / "__init__.py").write_text("")
    (package / "data" / "loader.py").write_text("def f():\n    from ..models.net import Net\n")
    (package / "models" / "net.py").write_text("from robustemg.data import loader\n")
    (package / "helpers.py").write_text("")
    design = tmp_path / "design.md"
    design.write_text("<!-- stages -->\n```\nsrc/robustemg/\n├── data/   a\n│   └── x.py\n└── models/  b\n```\n")
    assert stage_order(design) == ["data", "models"]
    unstaged, upward = stage_violations(import_graph(tmp_path), stage_order(design))
    assert unstaged == ["robustemg.helpers"]
    assert upward == ["robustemg.data.loader (data) imports robustemg.models.net (models)"]


def test_no_module_imports_from_a_stage_above_its_own():
    stages = stage_order()
    graph = import_graph()
    top_level = sorted(m for m in graph if m.count(".") == 1 and m not in UNSTAGED and m.split(".")[1] not in stages)
    if top_level:
        pytest.skip(f"the stage layout is not applied yet ({len(top_level)} top-level modules, e.g. "
                    f"{top_level[0]}); the lead applies it with relayout.py (issue 23)")
    unstaged, upward = stage_violations(graph, stages)
    assert not unstaged, f"modules outside every stage folder of docs/design.md: {unstaged}"
    assert not upward, "imports from a stage above:\n" + "\n".join(upward)
