"""The layers of semvps, checked from the source: no module imports a higher layer, and no
import cycle between modules at import time.

Layers, lowest first (a module may import its own layer or a lower one):

* core: classes, frames, camera, geo, errors, io, metrics, likelihood, local_accuracy, projection
* L1:   citymodel, cluster, render, search, db, query, priors,
        rectify, segment, uncertainty, viz
* L2:   api, localize, pipeline, track, update (the engine; ``api`` holds the public ``Localizer``)
* L3:   cli, service, evaluate, demo, batch, __main__ (front ends)

Two more rules: the front ends stand on the engine, not on one another (only the command
line, ``cli``, and ``python -m semvps`` import the others, to run their commands), and
nothing imports ``semvps.database`` (removed: it was a second name of ``semvps.db``).

Every ``import`` and ``from ... import`` counts, at module level and inside functions,
relative and absolute (``if TYPE_CHECKING:`` imports too: a type is a dependency).  The
cycle check uses only the imports that run when a module is imported (module and class
bodies, not functions nor ``if TYPE_CHECKING:`` blocks).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "semvps"

LAYERS: dict[str, set[str]] = {
    "core": {"classes", "frames", "camera", "geo", "errors", "io", "metrics", "likelihood", "local_accuracy", "projection"},
    "L1": {"citymodel", "classcompat", "cluster", "render", "search", "db", "query", "priors", "rectify", "segment", "uncertainty", "viz"},
    "L2": {"api", "localize", "pipeline", "track", "update"},
    "L3": {"cli", "service", "evaluate", "demo", "batch", "__main__"},
}
RANK = {name: i for i, layer in enumerate(LAYERS) for name in LAYERS[layer]}
LAYER_OF = {name: layer for layer, names in LAYERS.items() for name in names}
#: The front ends that may import other front ends (to run their commands).
DISPATCHERS = {"cli", "__main__"}
#: Second names of modules, kept for old importers: import the module they name.
ALIASES = {"semvps.database": "semvps.db"}



# ----------------------------------------------------------------------------- the import graph


def _module_files() -> dict[str, Path]:
    """Module name -> file of every module of the package (``pkg/__init__.py`` is ``pkg``)."""
    out = {}
    for f in sorted((SRC / PACKAGE).rglob("*.py")):
        parts = list(f.relative_to(SRC).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


MODULES = _module_files()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.Module):
    """(node, at_import_time) of every import statement in a module."""
    out = []

    def visit(node: ast.AST, runtime: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                out.append((child, runtime))
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                visit(child, False)
            elif isinstance(child, ast.If) and _is_type_checking(child.test):
                for n in child.body:
                    visit_stmt(n, False)
                for n in child.orelse:
                    visit_stmt(n, runtime)
            else:
                visit(child, runtime)

    def visit_stmt(n: ast.AST, runtime: bool) -> None:
        if isinstance(n, (ast.Import, ast.ImportFrom)):
            out.append((n, runtime))
        else:
            visit(n, runtime)

    visit(tree, True)
    return out


def _targets(module: str, node: ast.Import | ast.ImportFrom) -> set[str]:
    """The package's modules an import statement loads (``from pkg import sub`` is pkg.sub)."""
    if isinstance(node, ast.Import):
        names = {a.name for a in node.names}
    else:
        if node.level:
            base = module.split(".") if _is_package(module) else module.split(".")[:-1]
            base = base[: len(base) - (node.level - 1)]
            stem = ".".join(base + ([node.module] if node.module else []))
        else:
            stem = node.module or ""
        names = set()
        for a in node.names:
            sub = f"{stem}.{a.name}"
            names.add(sub if sub in MODULES else stem)
    out = set()
    for n in names:
        while n and n not in MODULES:  # `import semvps.a.b` names a module; an attribute path maps to its module
            n = n.rpartition(".")[0]
        if n == PACKAGE or n.startswith(PACKAGE + "."):
            out.add(n)
    return out


def import_graph() -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """(every import, imports that run at import time): module -> modules of the package it imports."""
    every: dict[str, set[str]] = {m: set() for m in MODULES}
    runtime: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, f in MODULES.items():
        for node, at_import in _imports(ast.parse(f.read_text(encoding="utf-8"), str(f))):
            t = _targets(m, node) - {m}
            every[m] |= t
            if at_import:
                runtime[m] |= t
    return every, runtime


def component(module: str) -> str:
    """``semvps.search.fast.cascade`` -> ``search``; the package root itself -> ``""``."""
    return module.split(".")[1] if "." in module else ""


def violation(a: str, b: str) -> str | None:
    """Why module ``a`` must not import module ``b`` (None: it may)."""
    if b in ALIASES:
        return f"{b} is a second name: import {ALIASES[b]}"
    ca, cb = component(a), component(b)
    # the package root is exempt: every module's parent (importing it runs only a lazy
    # PEP 562 table) and the facade over the engine
    if not ca or not cb or ca not in RANK or cb not in RANK or ca == cb:
        return None
    if RANK[cb] > RANK[ca]:
        return f"{LAYER_OF[ca]} imports {LAYER_OF[cb]}"
    if LAYER_OF[ca] == LAYER_OF[cb] == "L3" and ca not in DISPATCHERS:
        return f"front end {ca} imports front end {cb}"
    return None


def violations(graph: dict[str, set[str]]) -> dict[tuple[str, str], str]:
    return {(a, b): why for a, targets in graph.items() for b in targets if (why := violation(a, b))}


def _strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm (iterative): components with more than one module, or a self-import."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph.get(w, ())))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1 or v in graph.get(v, ()):
                        out.append(sorted(comp))
    return out


def _a_cycle(graph: dict[str, set[str]], comp: list[str]) -> list[str]:
    """One cycle through a strongly connected component's first module (breadth-first, shortest)."""
    members, start = set(comp), comp[0]
    prev, frontier = {start: None}, [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & members):
                if w == start:
                    path = [v]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return [*reversed(path), start]
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    return comp


# ----------------------------------------------------------------------------- the tests

EVERY, RUNTIME = import_graph()


def test_the_graph_sees_relative_absolute_and_function_level_imports():
    assert "semvps.geo" in EVERY["semvps.db.area"]  # from ..geo import ... (relative, module level)
    assert "semvps.db.layout" in EVERY["semvps.db.build"]  # from . import layout as L (a submodule)
    assert "semvps.search.candidates" in EVERY["semvps.db.reader"]  # inside a function
    assert "semvps.search.candidates" not in RUNTIME["semvps.db.reader"]
    assert "semvps.search.fast.levels" in EVERY["semvps.search.fast.bands"]  # if TYPE_CHECKING:
    assert "semvps.search.fast.levels" not in RUNTIME["semvps.search.fast.bands"]


def test_every_module_has_a_layer():
    missing = sorted({component(m) for m in MODULES if component(m) and component(m) not in RANK})
    assert not missing, f"modules of no layer (add them to LAYERS in {Path(__file__).name}): {missing}"


def test_no_upward_imports():
    found = violations(EVERY)
    new = sorted(found)
    lines = [f"  {a} -> {b}   ({found[a, b]})" for a, b in new]
    assert not new, "imports against the layers (a module may import its own layer or a lower one):\n" + "\n".join(lines)


def test_errors_is_a_leaf_of_value_errors():
    """semvps.errors imports nothing of the package; every error in it is a SemvpsError (a ValueError)."""
    from semvps import errors

    assert EVERY["semvps.errors"] == set()
    for name in errors.__all__:
        cls = getattr(errors, name)
        assert issubclass(cls, errors.SemvpsError) and issubclass(cls, ValueError), name


def test_no_import_cycles_at_import_time():
    cycles = [_a_cycle(RUNTIME, c) for c in _strongly_connected(RUNTIME)]
    assert not cycles, "import cycles (at import time):\n" + "\n".join("  " + " -> ".join(c) for c in cycles)


def test_violation_rules():
    assert violation("semvps.geo", "semvps.search.candidates") == "core imports L1"
    assert violation("semvps.search.fast.cascade", "semvps.localize") == "L1 imports L2"
    assert violation("semvps.localize", "semvps.search.fast") is None
    assert violation("semvps.service.app", "semvps.cli") == "front end service imports front end cli"
    assert violation("semvps.cli", "semvps.service.server") is None
    assert violation("semvps.cli", "semvps.database") == "semvps.database is a second name: import semvps.db"
    assert violation("semvps.db.build", "semvps") is None


@pytest.mark.parametrize("edges,expect", [
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, [["a", "b", "c"]]),
    ({"a": {"a"}, "b": set()}, [["a"]]),
    ({"a": {"b"}, "b": set()}, []),
])
def test_cycle_finder(edges, expect):
    """The cycle check itself, on small graphs."""
    comps = _strongly_connected(edges)
    assert comps == expect
    for c in comps:
        cyc = _a_cycle(edges, c)
        assert cyc[0] == cyc[-1] and all(b in edges[a] for a, b in zip(cyc, cyc[1:]))
