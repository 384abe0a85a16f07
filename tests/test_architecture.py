"""Architecture rules, checked statically: one-way imports between modules and between the packages
of docs/INTERFACES.md's package maps, sim's and learn's (row order is layer order), the sim/learn
boundary, module, function and package sizes.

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
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"egophi.sim": ROOT / "sim", "egophi.learn": ROOT / "learn"}
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 100
MAX_PACKAGE_MODULES = 15  # modules at one package's top level (its subpackages count as one)
INTERFACES = ROOT / "docs" / "INTERFACES.md"

# Packages over MAX_PACKAGE_MODULES, to be split; the test fails once one no longer offends.
LARGE_PACKAGES: frozenset[str] = frozenset()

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


# ----------------------------------------------------------------------------- the package map

def package_map(path: Path = INTERFACES, heading: str = "## Package map") -> list[str]:
    """The layer order: first column of the table under `heading` in docs/INTERFACES.md
    ("## Package map": sim's, "## Learn package map": learn's)."""
    section = path.read_text().split(heading, 1)[1].split("\n## ", 1)[0]
    return re.findall(r"^\| `(\w+)`", section, re.M)


def learn_base(path: Path = INTERFACES) -> set[str]:
    """The `egophi.sim` packages `egophi.learn` may import (the "Public base" line)."""
    line = next(line for line in path.read_text().splitlines()
                if line.startswith("**Public base of `egophi.learn`**"))
    return set(re.findall(r"`(\w+)`", line.split("**:", 1)[1]))


def unit(module: str, top: str = "sim") -> str | None:
    """The package-map entry of an `egophi.<top>` module (`egophi.sim.label.backends.mjx` ->
    "label", `egophi.sim.cli` -> "cli"); None for `egophi.<top>` itself and for other modules."""
    parts = module.split(".")
    return parts[2] if parts[:2] == ["egophi", top] and len(parts) > 2 else None


def learn_unit(module: str) -> str | None:
    """The learn package-map entry of an `egophi.learn` module (`egophi.learn.train.fit` ->
    "train"); None for `egophi.learn` itself and for other modules."""
    return unit(module, "learn")


def layer_violations(graph: Mapping[str, Iterable[str]], order: list[str],
                     unit_of=unit) -> list[str]:
    """Imports from a package to one at or below it in `order` (another package); `unit_of` maps
    a module to its package-map entry (None: not checked)."""
    rank = {name: i for i, name in enumerate(order)}
    bad = []
    for a, targets in graph.items():
        ua = unit_of(a)
        for b in targets:
            ub = unit_of(b)
            if ua is None or ub is None or ua == ub:
                continue
            if ua not in rank or ub not in rank or rank[ub] > rank[ua]:
                bad.append(f"{a} -> {b}  ({ua} may not import {ub})")
    return sorted(bad)


def package_sizes(root: Path) -> dict[str, int]:
    """Package dir (relative to `root`'s parent) -> modules at its top level, subpackages too."""
    out = {}
    for init in sorted(root.rglob("__init__.py")):
        pkg = init.parent
        if "__pycache__" in pkg.parts:
            continue
        mods = [p for p in pkg.glob("*.py") if p.name != "__init__.py"]
        subs = [p for p in pkg.iterdir() if (p / "__init__.py").exists()]
        out[pkg.relative_to(root.parent).as_posix()] = len(mods) + len(subs)
    return out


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


def test_package_map_lists_every_package():
    order = package_map()
    assert len(order) == len(set(order)), f"a package appears twice in the map: {order}"
    present = {unit(m) for m in project_modules()} - {None}
    missing, stale = sorted(present - set(order)), sorted(set(order) - present)
    assert not missing, f"packages of sim/ missing from docs/INTERFACES.md's package map: {missing}"
    assert not stale, f"rows of the package map with no package in sim/: {stale}"
    assert learn_base() <= set(order)


def test_learn_package_map_lists_every_package():
    order = package_map(heading="## Learn package map")
    assert len(order) == len(set(order)), f"a package appears twice in the learn map: {order}"
    present = {learn_unit(m) for m in project_modules()} - {None}
    missing, stale = sorted(present - set(order)), sorted(set(order) - present)
    assert not missing, f"packages of learn/ missing from the learn package map: {missing}"
    assert not stale, f"rows of the learn package map with no package in learn/: {stale}"


def test_learn_packages_import_only_packages_above_them():
    """data -> model -> train -> evaluate -> commands: e.g. the model never imports training."""
    found = layer_violations(import_graph(), package_map(heading="## Learn package map"),
                             learn_unit)
    assert not found, ("imports against the layer order of docs/INTERFACES.md's learn package "
                       "map:\n" + "\n".join(found))


def test_layer_checker_on_a_synthetic_graph():
    graph = {"egophi.sim.core.a": {"egophi.sim.core.b"},
             "egophi.sim.label.x": {"egophi.sim.core.a", "egophi.sim.label.backends.y"},
             "egophi.sim.core.b": {"egophi.sim.label.x"},
             "egophi.sim": {"egophi.sim.label.x"}}
    assert layer_violations(graph, ["core", "label"]) == [
        "egophi.sim.core.b -> egophi.sim.label.x  (core may not import label)"]
    assert len(layer_violations(graph, ["label", "core"])) == 1
    assert len(layer_violations(graph, ["core"])) == 2  # a package missing from the order
    learn = {"egophi.learn.model.losses": {"egophi.learn.data.dataset", "egophi.learn.train.fit"}}
    assert layer_violations(learn, ["data", "model", "train"], learn_unit) == [
        "egophi.learn.model.losses -> egophi.learn.train.fit  (model may not import train)"]


def test_packages_import_only_packages_above_them():
    found = layer_violations(import_graph(), package_map())
    assert not found, ("imports against the layer order of docs/INTERFACES.md's package map:\n"
                       + "\n".join(found))


def test_learn_imports_only_the_public_base_of_sim():
    base, bad = learn_base(), []
    for name, targets in import_graph().items():
        if name.startswith("egophi.learn"):
            bad += [f"{name} -> {t}" for t in sorted(targets)
                    if t.startswith("egophi.sim") and unit(t) not in base]
    assert not bad, "egophi.learn imports outside the public base of egophi.sim:\n" + "\n".join(bad)


def test_package_sizes():
    sizes = {**package_sizes(ROOT / "sim"), **package_sizes(ROOT / "learn")}
    large = {pkg for pkg, n in sizes.items() if n > MAX_PACKAGE_MODULES}
    new, stale = sorted(large - LARGE_PACKAGES), sorted(LARGE_PACKAGES - large)
    assert not new, f"over {MAX_PACKAGE_MODULES} modules at the top level: " + ", ".join(
        f"{p} ({sizes[p]})" for p in new)
    assert not stale, f"no longer large, remove from LARGE_PACKAGES: {stale}"


REGISTRY = ROOT / "sim" / "label" / "backends" / "registry.py"


def backend_name_literals(path: Path, names: set[str], root: Path = ROOT) -> list[str]:
    """`path:line` of each tuple, list or set literal that spells two or more backend names."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            spelled = [e.value for e in node.elts
                       if isinstance(e, ast.Constant) and isinstance(e.value, str)]
            if len(set(spelled) & names) >= 2:
                out.append(f"{path.relative_to(root).as_posix()}:{node.lineno}")
    return out


def test_backend_names_come_from_the_registry(tmp_path):
    from egophi.sim.label.backends import registry

    names = {*registry.names(), *registry.bench_names()}
    probe = tmp_path / "probe.py"
    probe.write_text('A = ("mjx", "cpu")\nB = ["reference", "mjx-gpu", "x"]\nC = ("mjx",)\n')
    assert backend_name_literals(probe, names, tmp_path) == ["probe.py:1", "probe.py:2"]
    found = [hit for path in project_modules().values() if path != REGISTRY
             for hit in backend_name_literals(path, names)]
    assert not found, ("backend names spelled outside sim/label/backends/registry.py (take them "
                       "from registry.names() / bench_names()):\n" + "\n".join(found))


LABEL_SCHEMA = ROOT / "sim" / "formats" / "label_schema.py"

# Modules that still spell label keys (`"object_contact"`, `f"{side}_force"`) instead of taking
# them from `egophi.sim.formats.label_schema`. The test fails on any other module that spells
# one and on an entry here that no longer does (remove it). Nothing may be added.
SPELLS_LABEL_KEYS: frozenset[str] = frozenset({
    "learn/model/metrics.py",  # its metric names hand_/object_{contact,force} are no label keys
})


def label_key_spellings(path: Path, keys: set[str]) -> list[int]:
    """Lines of `path` with a string equal to a label key, or an f-string `f"{x}_<field>"`."""
    suffixes = {"_" + k.split("_", 1)[1] for k in keys if k.split("_", 1)[0] in ("left", "right")}
    lines = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in keys:
            lines.append(node.lineno)
        elif (isinstance(node, ast.JoinedStr) and len(node.values) == 2
              and isinstance(node.values[0], ast.FormattedValue)
              and isinstance(node.values[1], ast.Constant) and node.values[1].value in suffixes):
            lines.append(node.lineno)
    return sorted(set(lines))


def test_label_keys_are_spelled_only_by_the_schema(tmp_path):
    from egophi.sim.formats.label_schema import BY_KEY

    keys = set(BY_KEY)
    probe = tmp_path / "probe.py"
    probe.write_text('a = "object_contact"\nb = f"{side}_force"\nc = f"{s}_x"\n"left_forces"\n')
    assert label_key_spellings(probe, keys) == [1, 2]
    found = {path.relative_to(ROOT).as_posix() for path in project_modules().values()
             if path != LABEL_SCHEMA and label_key_spellings(path, keys)}
    new, stale = sorted(found - SPELLS_LABEL_KEYS), sorted(SPELLS_LABEL_KEYS - found)
    assert not new, ("label keys spelled outside sim/formats/label_schema.py (derive them from "
                     "the schema):\n" + "\n".join(new))
    assert not stale, "no longer spells label keys, remove from SPELLS_LABEL_KEYS:\n" + "\n".join(stale)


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


def test_host_labellers_import_no_jax():
    """Labelling on the host (the cpu and reference backends, the C MuJoCo bench peer) and
    reading labels must not load JAX (a fresh process)."""
    import subprocess
    import sys

    code = ("import sys, egophi.sim.label.backends.cpu, egophi.sim.label.backends.reference, "
            "egophi.sim.bench.c_mujoco, egophi.sim.label.backends.registry, "
            "egophi.sim.formats.labels, egophi.sim.geometry.tri_grid; "
            "print(sorted(m for m in sys.modules if m == 'jax' or m.startswith('jax.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
