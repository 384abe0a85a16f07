"""Every third-party package the code imports is declared in pyproject.toml.

A static check (no imports of the packages themselves): it parses each module of `sim/` and
`learn/` for `import X` / `from X import ...` and each test module likewise, maps the top-level
import name to its distribution name, and requires that name among the declared dependencies
(the learner's and simulator's `dependencies`; tests may also use the `test` extra). A missing
declaration would otherwise pass on a development machine that happens to have the package and
fail in a fresh virtual environment.
"""

from __future__ import annotations

import ast
import functools
import importlib.metadata as md
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Import names whose distribution is named differently (or ships inside another one).
IMPORT_TO_DIST = {
    "PIL": "pillow",
    "mpl_toolkits": "matplotlib",
    "yaml": "pyyaml",
    "sklearn": "scikit-learn",
    "cv2": "opencv-python",
    "skimage": "scikit-image",
    "google": "protobuf",
}
FIRST_PARTY = {"egophi", "tests"}  # the package and its own test helpers


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _requirement_name(req: str) -> str:
    return _norm(re.split(r"[\s<>=!~;\[(@]", req.strip(), maxsplit=1)[0])


def declared() -> tuple[set[str], dict[str, set[str]]]:
    """(runtime distribution names, extra -> distribution names) from pyproject.toml."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    runtime = {_requirement_name(r) for r in project.get("dependencies", [])}
    extras = {k: {_requirement_name(r) for r in v}
              for k, v in project.get("optional-dependencies", {}).items()}
    return runtime, extras


def top_level_imports(path: Path) -> set[str]:
    """Absolute top-level module names imported anywhere in a Python file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def third_party(names: set[str], local: set[str]) -> set[str]:
    return {n for n in names if n not in sys.stdlib_module_names and n not in FIRST_PARTY
            and n not in local and n != "__future__"}


@functools.cache
def _installed() -> dict[str, list[str]]:
    return md.packages_distributions()


def dists_of(module: str) -> set[str]:
    """Distribution names that may provide a top-level import (installed metadata + the table).

    A name several installed distributions provide (mujoco: mujoco, mujoco-core, ...) is
    declared when any of them is.
    """
    names = {_norm(d) for d in _installed().get(module, [])}
    names.add(IMPORT_TO_DIST.get(module, _norm(module)))
    return names


def _undeclared(folders: list[str], allowed: set[str]) -> list[str]:
    problems = []
    for folder in folders:
        files = sorted((ROOT / folder).rglob("*.py"))
        local = {f.stem for f in files}  # sibling test helpers imported by name
        for f in files:
            for module in sorted(third_party(top_level_imports(f), local)):
                dists = dists_of(module)
                if not dists & allowed:
                    problems.append(f"{f.relative_to(ROOT)}: imports {module!r} (distribution "
                                    f"{' or '.join(sorted(dists))}), not declared in "
                                    "pyproject.toml")
    return problems


def test_code_imports_are_declared():
    runtime, extras = declared()
    # Optional features (ray) may live in an extra; the code imports them lazily.
    allowed = runtime | set().union(*extras.values())
    problems = _undeclared(["sim", "learn"], allowed)
    assert not problems, "\n".join(problems)


def test_test_imports_are_declared():
    runtime, extras = declared()
    problems = _undeclared(["tests"], runtime | extras.get("test", set()))
    assert not problems, "\n".join(problems)


def test_the_check_can_fail(tmp_path):
    """A module importing an undeclared package is reported (the check is not vacuous)."""
    f = tmp_path / "mod.py"
    f.write_text("import numpy\nfrom PIL import Image\nimport some_undeclared_pkg.sub\n"
                 "from . import sibling\nimport json\n")
    found = third_party(top_level_imports(f), local=set())
    assert found == {"numpy", "PIL", "some_undeclared_pkg"}
    runtime, _ = declared()
    assert dists_of("PIL") & runtime and dists_of("numpy") & runtime
    assert not dists_of("some_undeclared_pkg") & runtime


@pytest.mark.parametrize("req, name", [("numpy==2.4.6", "numpy"), ("mujoco-mjx==3.17.0", "mujoco-mjx"),
                                       ("tqdm>=4.60", "tqdm"), ("Foo_Bar[x] ; python_version>'3'",
                                                                "foo-bar")])
def test_requirement_names(req, name):
    assert _requirement_name(req) == name
