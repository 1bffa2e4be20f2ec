"""Who may import whom (docs and README: "the data flows one way"), checked on the source with ``ast``.

The graph's nodes are the modules of the project's packages (server, guidance, models, benchmarks); an edge is an
``import`` / ``from ... import`` of another of them, at module level or inside a function alike: a late import inside
a function only defers a cycle to the first call, it does not remove the knot (it is still there for a reader and
for the next refactoring that moves the import up). ``from package import name`` is an edge to the submodule when
``name`` is one, else to the package's ``__init__``. Imports under ``if TYPE_CHECKING:`` are not edges (they never
run). Dynamic imports (``importlib``, ``python -m`` child processes) are not seen.

Checked: no cycle; ``guidance`` imports nothing from ``server``; ``server.pipeline`` imports neither ``server.app``
nor ``models`` (``models`` holds the training scripts and imports the pipeline).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("server", "guidance", "models", "benchmarks")


def project_modules(root: Path, packages=PACKAGES) -> dict[str, Path]:
    """Dotted module name -> source file, for every .py file of the packages under ``root``."""
    out = {}
    for pkg in packages:
        if not (root / pkg).is_dir():
            continue
        for f in sorted((root / pkg).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the import nodes inside ``if TYPE_CHECKING:`` blocks."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                for sub in ast.walk(child):
                    skip.add(id(sub))
    return skip


def _imports_of(name: str, path: Path, modules: dict[str, Path], packages) -> dict[str, int]:
    """{imported project module: line of the first such import} of one module."""

    def resolve(dotted: str) -> str | None:
        while dotted and dotted not in modules:
            dotted = dotted.rpartition(".")[0]
        return dotted or None

    tree = ast.parse(path.read_text(), str(path))
    skip = _type_checking_only(tree)
    here = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found: list[tuple[str | None, int]] = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            found += [(resolve(a.name), node.lineno) for a in node.names if a.name.split(".")[0] in packages]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] in packages:
                found += [
                    (f"{target}.{a.name}" if f"{target}.{a.name}" in modules else resolve(target), node.lineno)
                    for a in node.names
                ]
    edges: dict[str, int] = {}
    for target, line in sorted(found, key=lambda t: t[1]):
        if target is not None and target != name:
            edges.setdefault(target, line)
    return edges


def import_graph(root: Path, packages=PACKAGES) -> dict[str, dict[str, int]]:
    """module -> {imported project module: line of the first such import}."""
    modules = project_modules(root, packages)
    return {name: _imports_of(name, path, modules, packages) for name, path in modules.items()}


def find_cycles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """One cycle (a, b, ..., a) per strongly connected component of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[list[str]] = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in graph:
                    continue
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    component = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        component.append(w)
                        if w == v:
                            break
                    if len(component) > 1:
                        components.append(sorted(component))
    return [_cycle_through(graph, set(c), c[0]) for c in components]


def _cycle_through(graph: dict[str, dict[str, int]], component: set[str], start: str) -> list[str]:
    """The shortest path start -> ... -> start inside one strongly connected component (breadth first)."""
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v]):
                if w not in component:
                    continue
                if w == start:
                    path = [v]
                    while path[-1] != start:
                        path.append(previous[path[-1]])
                    return [start] + path[::-1][1:] + [start]
                if w not in previous:
                    previous[w] = v
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle through {start}")  # not reached for a real component


def _describe(graph: dict[str, dict[str, int]], root: Path, cycle: list[str]) -> str:
    """ "import cycle: a -> b (a's file:line), b -> a (b's file:line)"."""
    modules = project_modules(root)
    steps = [f"{a} -> {b} ({modules[a].relative_to(root).as_posix()}:{graph[a][b]})" for a, b in zip(cycle, cycle[1:])]
    return "import cycle: " + ", ".join(steps)


@pytest.fixture(scope="module")
def graph():
    return import_graph(REPO)


def test_no_import_cycles(graph):
    cycles = find_cycles(graph)
    assert not cycles, "\n".join(_describe(graph, REPO, c) for c in cycles)


def _violations(graph, importer_prefix: str, forbidden: tuple[str, ...]) -> list[str]:
    def within(module: str, prefix: str) -> bool:
        return module == prefix or module.startswith(prefix + ".")

    return [
        f"{a} imports {b} (line {line})"
        for a, edges in sorted(graph.items())
        if within(a, importer_prefix)
        for b, line in sorted(edges.items())
        if any(within(b, f) for f in forbidden)
    ]


def test_guidance_imports_nothing_from_server(graph):
    bad = _violations(graph, "guidance", ("server",))
    assert not bad, "\n".join(bad)


def test_pipeline_imports_neither_the_app_nor_the_training_scripts(graph):
    bad = _violations(graph, "server.pipeline", ("server.app", "models"))
    assert not bad, "\n".join(bad)


def test_the_checker_sees_cycles_and_late_imports(tmp_path):
    """The check itself: a two-module cycle closed by a late (function-level) relative import is found and named."""
    pkg = tmp_path / "server" / "pipeline"
    pkg.mkdir(parents=True)
    (tmp_path / "server" / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from server.pipeline import b\n")
    (pkg / "b.py").write_text("def f():\n    from . import a\n    return a\n")
    (pkg / "c.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from server.pipeline import a\n"
    )
    g = import_graph(tmp_path, ("server",))
    assert g["server.pipeline.b"] == {"server.pipeline.a": 2} and g["server.pipeline.c"] == {}
    assert find_cycles(g) == [["server.pipeline.a", "server.pipeline.b", "server.pipeline.a"]]
    message = _describe(g, tmp_path, find_cycles(g)[0])
    assert "server/pipeline/b.py:2" in message
