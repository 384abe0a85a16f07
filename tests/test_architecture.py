"""Architecture rules, checked statically: one-way imports, the sim/learn boundary, module size.

The import graph is read with `ast` from every module of `egophi.sim` and `egophi.learn`. Every
import of a project module counts, wherever it is written (module level, inside a function, under
`if TYPE_CHECKING:`): a function-level import hides a cycle from Python's import machinery but
not from a reader, and it still fails the moment the order of first calls changes. Importing
`a.b.c` is an edge to `a.b.c` only; the implicit initialization of the parent packages is not an
edge (package `__init__` modules re-export lazily, by name strings).

Run as a script (`python tests/test_architecture.py`) to print the cycles, the oversize modules
and functions, and the exemptions still in use.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"egophi.sim": ROOT / "sim", "egophi.learn": ROOT / "learn"}
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 100

# Import edges (importer, imported) that close cycles living only inside the label core, which is
# being restructured (issue #14: `labels.py` splits into `label_file.py` and `frame_inputs.py`,
# the ring table and `scene_object` move next to the scene). The cycle test ignores exactly these
# edges and fails on any other cycle; it also fails once an edge here no longer exists, so that
# the set is emptied as the split lands. Nothing may be added here.
ALLOWED_UNTIL_LABEL_SPLIT: frozenset[tuple[str, str]] = frozenset()  # emptied by the split

# Current offenders of the size rules, all in files of the label core and the scene side that
# are being restructured under issue #14. "path" is a module over MAX_MODULE_LINES lines,
# "path::qualname" a function over MAX_FUNCTION_LINES lines. The size test fails on any offender
# not listed here and on any entry here that no longer offends (remove it). Nothing may be added.
PENDING: frozenset[str] = frozenset({
})


# ----------------------------------------------------------------------------- the import graph

def project_modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the project packages."""
    out = {}
    for pkg, root in PACKAGES.items():
        for path in sorted(root.rglob("*.py")):
            rel = path.relative_to(root).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([pkg, *parts])] = path
    return out


def _resolve(importer: str, is_package: bool, node: ast.ImportFrom) -> str:
    """Absolute base module of a `from X import ...` statement."""
    if not node.level:
        return node.module or ""
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imported_names(importer: str, path: Path) -> set[str]:
    """Every absolute name a file imports, anywhere in it: `import a.b` gives "a.b", `from a
    import b` gives "a.b" (a module or an attribute of `a`), `from a import *` gives "a"."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_package = path.name == "__init__.py"
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(importer, is_package, node)
            names.update(base if alias.name == "*" else f"{base}.{alias.name}"
                         for alias in node.names)
    return names


def import_graph(modules: Mapping[str, Path] | None = None) -> dict[str, set[str]]:
    """Module -> the project modules it imports (`from pkg import mod` is an edge to `pkg.mod`)."""
    modules = project_modules() if modules is None else modules
    graph = {}
    for name, path in modules.items():
        targets = set()
        for imported in imported_names(name, path):
            if imported in modules:
                targets.add(imported)
            elif imported.rpartition(".")[0] in modules:  # `from pkg.mod import attribute`
                targets.add(imported.rpartition(".")[0])
        targets.discard(name)
        graph[name] = targets
    return graph


def cycles(graph: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """Strongly connected components with a cycle (two or more nodes, or a self-loop), sorted.

    Tarjan's algorithm, iterative (no recursion limit on deep graphs).
    """
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    found = []
    nodes = set(graph) | {t for ts in graph.values() for t in ts}
    for root in sorted(nodes):
        if root in index:
            continue
        work = [(root, iter(sorted(graph.get(root, ()))))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1 or node in graph.get(node, ()):
                    found.append(sorted(component))
    return sorted(found)


def without(graph: Mapping[str, Iterable[str]], edges: Iterable[tuple[str, str]]) -> dict:
    """A copy of `graph` without `edges`."""
    drop = set(edges)
    return {a: {b for b in bs if (a, b) not in drop} for a, bs in graph.items()}


# ----------------------------------------------------------------------------- sizes

def oversize(modules: Mapping[str, Path] | None = None, root: Path = ROOT) -> set[str]:
    """Modules over MAX_MODULE_LINES ("path") and functions over MAX_FUNCTION_LINES ("path::f")."""
    modules = project_modules() if modules is None else modules
    out = set()
    for path in modules.values():
        rel = path.relative_to(root).as_posix()
        text = path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            out.add(rel)
        out.update(f"{rel}::{q}" for q, n in _function_lengths(ast.parse(text))
                   if n > MAX_FUNCTION_LINES)
    return out


def _function_lengths(tree: ast.AST, prefix: str = ""):
    """(qualified name, lines from `def` to the last line) of every function, nested included."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            name = prefix + node.name
            yield name, node.end_lineno - node.lineno + 1
            yield from _function_lengths(node, name + ".")
        elif isinstance(node, ast.ClassDef):
            yield from _function_lengths(node, prefix + node.name + ".")
        else:
            yield from _function_lengths(node, prefix)


# ----------------------------------------------------------------------------- tests

def test_cycle_finder_on_a_synthetic_graph():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": {"e"}, "e": set(), "f": {"f"},
             "g": {"h"}, "h": {"g"}}
    assert cycles(graph) == [["a", "b", "c"], ["f"], ["g", "h"]]
    assert cycles(without(graph, {("c", "a"), ("f", "f")})) == [["g", "h"]]
    assert cycles({"x": {"y"}, "y": {"z"}, "z": set()}) == []
    # a long chain closed at the end (no recursion limit)
    chain = {f"n{i}": {f"n{i + 1}"} for i in range(5000)}
    chain["n5000"] = {"n0"}
    assert len(cycles(chain)) == 1 and len(cycles(chain)[0]) == 5001


def test_import_resolution(tmp_path):
    pkg = tmp_path / "p"
    (pkg / "sub").mkdir(parents=True)
    files = {
        "p/__init__.py": "",
        "p/a.py": "def f():\n    from .b import thing\n    from . import sub\n",
        "p/b.py": "from p.sub import c\nimport p.a\n",
        "p/sub/__init__.py": "from .. import b\n",
        "p/sub/c.py": "from ..a import f\n",
    }
    for rel, text in files.items():
        (tmp_path / rel).write_text(text)
    modules = {"p": pkg / "__init__.py", "p.a": pkg / "a.py", "p.b": pkg / "b.py",
               "p.sub": pkg / "sub" / "__init__.py", "p.sub.c": pkg / "sub" / "c.py"}
    graph = import_graph(modules)
    assert graph == {"p": set(), "p.a": {"p.b", "p.sub"}, "p.b": {"p.sub.c", "p.a"},
                     "p.sub": {"p.b"}, "p.sub.c": {"p.a"}}
    assert cycles(graph) == [["p.a", "p.b", "p.sub", "p.sub.c"]]


def test_no_import_cycles():
    graph = import_graph()
    stale = sorted(e for e in ALLOWED_UNTIL_LABEL_SPLIT if e[1] not in graph.get(e[0], ()))
    assert not stale, f"edges gone, remove them from ALLOWED_UNTIL_LABEL_SPLIT: {stale}"
    found = cycles(without(graph, ALLOWED_UNTIL_LABEL_SPLIT))
    assert not found, "import cycles among project modules:\n" + "\n".join(
        " <-> ".join(c) for c in found)


def test_sim_never_imports_learn_or_torch():
    modules = project_modules()
    bad = []
    for name, path in modules.items():
        if not name.startswith("egophi.sim"):
            continue
        for imported in imported_names(name, path):
            top = imported.split(".")
            if top[0] == "torch" or top[:2] == ["egophi", "learn"]:
                bad.append(f"{path.relative_to(ROOT)}: {imported}")
    assert not bad, "egophi.sim must not import egophi.learn or torch:\n" + "\n".join(sorted(bad))


def test_module_and_function_sizes():
    found = oversize()
    new = sorted(found - PENDING)
    stale = sorted(PENDING - found)
    assert not new, (f"over {MAX_MODULE_LINES} lines per module / {MAX_FUNCTION_LINES} per "
                     "function:\n" + "\n".join(new))
    assert not stale, "no longer oversize, remove from PENDING:\n" + "\n".join(stale)


@pytest.mark.parametrize("bad, expect", [
    ("x = 1\n" * (MAX_MODULE_LINES + 1), {"m.py"}),
    ("class C:\n    def f(self):\n" + "        x = 1\n" * MAX_FUNCTION_LINES, {"m.py::C.f"}),
    ("def f():\n    def g():\n" + "        x = 1\n" * 50 + "    return g\n", set()),
])
def test_oversize_finder(tmp_path, bad, expect):
    (tmp_path / "m.py").write_text(bad)
    assert oversize({"m": tmp_path / "m.py"}, tmp_path) == expect


if __name__ == "__main__":
    g = import_graph()
    print("cycles (all edges):")
    for c in cycles(g):
        print("  " + " <-> ".join(c))
    print("cycles outside ALLOWED_UNTIL_LABEL_SPLIT:", cycles(without(g, ALLOWED_UNTIL_LABEL_SPLIT)))
    print("oversize:")
    for o in sorted(oversize()):
        print("  " + o + ("  (PENDING)" if o in PENDING else ""))


def test_c_mujoco_backend_imports_no_jax():
    """Labelling with C MuJoCo (and reading labels) must not load JAX (a fresh process)."""
    import subprocess
    import sys

    code = ("import sys, egophi.sim.label.backends.mujoco, egophi.sim.formats.labels, egophi.sim.geometry.tri_grid; "
            "print(sorted(m for m in sys.modules if m == 'jax' or m.startswith('jax.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
