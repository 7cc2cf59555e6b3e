"""The import graph follows the layers of docs/architecture.md.

Every import in the project's packages, module level or inside a function,
goes down the layer list or stays inside its own package; packages of one
layer never import each other; and no modules import each other in a circle,
not even through a function-local import. A change that breaks this fails
here, with the offending file and line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent

# Lowest first: a package may import only packages of a lower layer.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("acq_common",),
    ("formats",),
    ("acq_wire",),
    ("importers", "acq_synthetic"),
    ("acq_clients", "acq_server", "acq_models"),
    ("replay",),
    ("acq_console",),
    ("bench",),
)
RANK = {pkg: rank for rank, layer in enumerate(LAYERS) for pkg in layer}


def project_modules() -> dict[str, Path]:
    """Module name -> file, for every module of the layered packages."""
    found = {}
    for pkg in RANK:
        for path in sorted((REPO / pkg).rglob("*.py")):
            parts = path.relative_to(REPO).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            found[name] = path
    return found


def imports_of(name: str, path: Path) -> list[tuple[str, int]]:
    """(imported module, line) for every import statement in the file, at any depth."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((target, node.lineno))
            # ``from pkg import submodule`` imports the submodule too
            out += [(f"{target}.{alias.name}", node.lineno) for alias in node.names]
    return out


def project_graph() -> dict[str, set[str]]:
    modules = project_modules()
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        graph[name] = {target for target, _ in imports_of(name, path) if target in modules and target != name}
    return graph


def test_every_import_goes_down_the_layers():
    wrong = []
    for name, path in project_modules().items():
        here = name.split(".")[0]
        for target, line in imports_of(name, path):
            there = target.split(".")[0]
            if there in RANK and there != here and RANK[there] >= RANK[here]:
                wrong.append(f"{path.relative_to(REPO)}:{line}: {here} (layer {RANK[here]}) imports {target} (layer {RANK[there]})")
    assert not wrong, "imports that do not go down the layers:\n" + "\n".join(wrong)


def test_no_modules_import_each_other_in_a_circle():
    graph = project_graph()
    cycles = _cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_tests_and_benchmarks_are_not_imported_by_the_project():
    wrong = [f"{path.relative_to(REPO)}:{line}: imports {target}"
             for name, path in project_modules().items()
             for target, line in imports_of(name, path) if target.split(".")[0] == "tests"]
    assert not wrong, "\n".join(wrong)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Each strongly connected component of more than one module, as a list (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


@pytest.mark.parametrize("graph, expected", [
    ({"a": {"b"}, "b": {"a"}, "c": set()}, [["a", "b"]]),
    ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
])
def test_the_cycle_finder_finds_circles_and_only_circles(graph, expected):
    assert _cycles(graph) == expected


def test_the_checker_sees_function_local_and_relative_imports(tmp_path):
    mod = tmp_path / "m.py"
    mod.write_text("from . import sib\ndef f():\n    from replay.lab import LocalLab\n")
    targets = {t for t, _ in imports_of("formats.m", mod)}
    assert {"formats.sib", "replay.lab"} <= targets
