"""The packages' layers point one way: no import cycle among ``pipeline`` and ``tasks`` modules,
imports inside functions included, and perception knows neither the task nor the episode loop.

Imports are read from the source (``ast``), so an import hidden in a function counts as much as one
at the top of the file."""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "tasks")


def module_name(path: Path) -> str:
    parts = path.relative_to(REPO).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for package in PACKAGES for p in (REPO / package).rglob("*.py")}


def imported(path: Path, known: set[str]) -> set[str]:
    """The project modules ``path`` imports anywhere in its body (``from a.b import c``: ``a.b.c`` if
    that is a module, else ``a.b``), except under ``if TYPE_CHECKING:``, which never runs."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            node.body = []
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found |= {f"{node.module}.{alias.name}" if f"{node.module}.{alias.name}" in known else node.module
                      for alias in node.names}
    return {name for name in found if name in known}


def import_graph() -> dict[str, set[str]]:
    found = modules()
    return {name: imported(path, set(found)) - {name} for name, path in found.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle through each strongly connected component of more than one module (Tarjan)."""
    index, low, stack, on_stack, components = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph[node]):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                components.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return components


def test_the_cycle_finder_finds_a_planted_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_imports_inside_functions(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("def f():\n    from pipeline.rollout import run_episode\n    import tasks.ur5e\n"
                      "if TYPE_CHECKING:\n    from pipeline.viz import x\n")
    assert imported(source, {"pipeline.rollout", "tasks.ur5e", "tasks", "pipeline.viz"}) == {"pipeline.rollout",
                                                                                           "tasks.ur5e"}


def test_no_import_cycle_among_the_project_modules():
    assert cycles(import_graph()) == []


PERCEPTION_MAY_IMPORT = ("pipeline.perception", "pipeline.viz", "pipeline.stats")
"""Perception's own modules and the leaf helpers for pictures and intervals: no task, no episode loop."""


def test_perception_imports_neither_the_task_nor_the_episode_loop():
    graph = import_graph()
    outside = {name: sorted(t for t in targets if not t.startswith(PERCEPTION_MAY_IMPORT))
               for name, targets in graph.items() if name.startswith("pipeline.perception")}
    assert {name: targets for name, targets in outside.items() if targets} == {}


def test_tasks_import_nothing_of_the_pipeline():
    graph = import_graph()
    assert {name: sorted(targets) for name, targets in graph.items()
            if name.startswith("tasks") and any(t.startswith("pipeline") for t in targets)} == {}
