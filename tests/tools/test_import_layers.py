"""Import layers of the package: every module imports on its own, no cycles, geometry on the ground floor.

The static part reads the top-level imports of every ``atlas`` module with
:mod:`ast` (imports inside functions and under ``if TYPE_CHECKING:`` are not
executed at import time and do not count). Importing ``a.b.c`` also runs the
``__init__`` of the packages ``a`` and ``a.b``; those count as imported too,
except the importer's own parent packages, which are already initialising.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Optional, Set

ROOT = Path(__file__).resolve().parents[2]
PACKAGE = ROOT / "atlas"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _modules() -> Dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _all_imports(tree: ast.Module) -> List[ast.stmt]:
    """Every import statement of the module, those inside functions included."""
    return [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))]


def _top_level_imports(tree: ast.Module) -> List[ast.stmt]:
    """Import statements executed when the module is imported (not in functions, not under TYPE_CHECKING)."""
    out: List[ast.stmt] = []

    def visit(stmts) -> None:
        for s in stmts:
            if isinstance(s, (ast.Import, ast.ImportFrom)):
                out.append(s)
            elif isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            elif isinstance(s, ast.If):
                if not _is_type_checking(s.test):
                    visit(s.body)
                visit(s.orelse)
            elif isinstance(s, ast.ClassDef):
                visit(s.body)
            elif isinstance(s, (ast.Try, ast.With, ast.For, ast.While)):
                for field in ("body", "orelse", "finalbody"):
                    visit(getattr(s, field, []))
                for h in getattr(s, "handlers", []):
                    visit(h.body)

    visit(tree.body)
    return out


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> Optional[str]:
    if node.level == 0:
        return node.module
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def import_graph(function_level: bool = False) -> Dict[str, Set[str]]:
    """``{module: atlas modules it imports at import time}`` (see the module docstring).

    ``function_level``: count the imports inside functions too (as if they were at the top).
    """
    modules = _modules()
    graph: Dict[str, Set[str]] = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        targets: Set[str] = set()
        tree = ast.parse(path.read_text(), str(path))
        for node in (_all_imports(tree) if function_level else _top_level_imports(tree)):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                mod = _resolve(name, is_package, node)
                if mod is None:
                    continue
                names = [mod] + [f"{mod}.{a.name}" for a in node.names]  # `from pkg import submodule`
            targets.update(n for n in names if n in modules)
        own_parents = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
        if is_package:
            own_parents.add(name)
        edges: Set[str] = set()
        for t in targets:
            parts = t.split(".")
            edges.update(p for p in (".".join(parts[:i]) for i in range(1, len(parts) + 1))
                         if p in modules and p not in own_parents and p != name)
        graph[name] = edges
    return graph


def find_cycles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    out: List[List[str]] = []
    counter = [0]

    def strongconnect(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return out


def test_the_static_scan_sees_a_cycle():
    """The scanner itself: a made-up two-module cycle is found, a chain is not."""
    assert find_cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_no_import_cycle_among_atlas_modules():
    cycles = find_cycles(import_graph())
    assert not cycles, "import cycles among top-level imports of atlas modules: " + "; ".join(
        " <-> ".join(c) for c in cycles)


#: cycles that only imports inside functions keep apart, still being removed elsewhere (issue 13)
_PENDING_HIDDEN_CYCLES: List[List[str]] = []


def test_no_cycle_is_hidden_by_imports_inside_functions():
    """Moving every function-level import to the top would create no cycle either (none hides one),
    but for the pairs still being worked on."""
    cycles = [c for c in find_cycles(import_graph(function_level=True)) if c not in _PENDING_HIDDEN_CYCLES]
    assert not cycles, "cycles hidden by imports inside functions: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_geometry_imports_nothing_from_atlas_outside_geometry():
    graph = import_graph(function_level=True)
    bad = {m: sorted(t for t in deps if t != "atlas" and not t.startswith("atlas.geometry"))
           for m, deps in graph.items() if m.startswith("atlas.geometry")}
    bad = {m: d for m, d in bad.items() if d}
    assert not bad, f"atlas.geometry must stay on the ground floor; it imports {bad}"


def _reaches(graph: Dict[str, Set[str]], start: str) -> Set[str]:
    seen: Set[str] = set()
    todo = [start]
    while todo:
        for t in graph.get(todo.pop(), ()):
            if t not in seen:
                seen.add(t)
                todo.append(t)
    return seen


def test_evaluation_reads_files_without_importing_the_model():
    """No ``atlas.evaluation`` module loads the model at import time (the compare tool, which drives models, is
    :mod:`atlas.inference.compare`); ``evaluate.py ckpt=...`` reconstructs through :mod:`atlas.inference.run` first,
    imported only then."""
    graph = import_graph()
    bad = sorted(m for m in graph if m.startswith("atlas.evaluation")
                 and any(r.startswith(("atlas.model", "atlas.inference")) for r in _reaches(graph, m)))
    assert not bad, f"these evaluation modules import atlas.model.module at module level: {bad}"


def test_runnable_modules_are_not_imported_by_their_own_packages():
    """``python -m atlas.data.prepare`` and the like: a package ``__init__`` that imports the module first makes
    runpy warn and execute a second copy of it."""
    graph = import_graph()
    bad = []
    for name, path in _modules().items():
        if "__main__" not in path.read_text() or path.name == "__init__.py":
            continue
        parents = [".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)]
        bad += [f"{p} imports {name}" for p in parents if name in _reaches(graph, p)]
    assert not bad, "; ".join(bad)


def test_every_atlas_module_imports_in_a_fresh_interpreter():
    """Each module alone, in a new interpreter (no other module imported first), so import order cannot hide a cycle."""
    names = sorted(n for n in _modules() if not n.endswith("__main__"))
    code = (
        "import importlib, sys, traceback\n"
        "failed = []\n"
        "for name in sys.argv[1:]:\n"
        "    for m in [m for m in sys.modules if m == 'atlas' or m.startswith('atlas.')]:\n"
        "        del sys.modules[m]\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except Exception:\n"
        "        failed.append(name + ':\\n' + traceback.format_exc())\n"
        "print('\\n'.join(failed))\n"
        "sys.exit(1 if failed else 0)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, *names], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_package_root_holds_sub_packages_only():
    """Every module lives in a sub-package that says what it is (model, training, inference, plugins, runtime, ...)."""
    loose = sorted(p.name for p in PACKAGE.glob("*.py") if p.name != "__init__.py")
    assert not loose, f"loose modules in atlas/: {loose}"


def test_the_tests_mirror_the_package():
    """``tests/<part>/`` holds the tests of ``atlas/<part>/``; ``tests/tools/`` the package-wide checks (import layers,
    benchmarks)."""
    parts = {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").is_file()}
    folders = {p.name for p in (ROOT / "tests").iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders - {"tools"} <= parts, f"test folders that name no atlas sub-package: {sorted(folders - parts - {'tools'})}"


def test_runtime_and_semantics_are_on_the_ground_floor_too():
    """``atlas.runtime`` (the part registries, threads, precision, files, the command line) and ``atlas.semantics`` (the label sets) import
    nothing from atlas outside themselves, so every other part may use them."""
    graph = import_graph(function_level=True)
    for floor in ("atlas.runtime", "atlas.semantics"):
        bad = {m: sorted(t for t in deps if t != "atlas" and not t.startswith(floor))
               for m, deps in graph.items() if m.startswith(floor)}
        bad = {m: d for m, d in bad.items() if d}
        assert not bad, f"{floor} must stay on the ground floor; it imports {bad}"
