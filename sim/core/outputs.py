"""Who owns an output path: the rule every command's output option follows (docs/DESIGN.md,
"Bad input and faults").

A command never deletes or overwrites what it did not write. So before any work, each output
option a command declares (`Output`) is checked against what is already there:

- nothing there, or an empty directory: accepted (the command creates what it writes);
- a file where a directory is expected, or a directory where a file is expected: refused;
- one of our own outputs of an accepted kind: the command's own rule applies (resume, or
  replace atomically; `--overwrite` never widens this to anything else);
- anything else (a non-empty directory that is not ours, a file that is not ours): refused
  with one line, whatever the options.

What is "ours": a directory holding the marker `.egophi-output.json` (`{"kind": "scene",
"command": "egophi-sim build-scene"}`), written once a command has written into it; or, for outputs
written before markers existed or by the library directly, the files its kind always holds
(`SIGNATURES`: a scene has scene.xml and manifest.json, a dataset dataset.json, ...). A file is
ours when the ledger `.egophi-outputs.json` in its folder lists it under the same kind; a
command adds the entry once the file is written (`finish`).
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from egophi.sim.core.errors import InputError

MARKER = ".egophi-output.json"
LEDGER = ".egophi-outputs.json"


@dataclass(frozen=True)
class Output:
    """One output option of a command.

    Attributes:
      dest: the argparse destination of the option (e.g. "out").
      shape: "dir" or "file".
      kind: what the command writes there ("scene", "dataset", "labels", "run", ...).
      accepts: other kinds of our outputs the command may write into (labels into a dataset).
    """

    dest: str
    shape: str
    kind: str
    accepts: tuple[str, ...] = ()

    @property
    def kinds(self) -> tuple[str, ...]:
        return (self.kind, *self.accepts)


def _only_npz(path: Path) -> bool:
    return path.is_dir() and all(f.suffix == ".npz" or f.name.startswith(".")
                                 for f in path.iterdir())


def _files(*names: str) -> Callable[[Path], bool]:
    return lambda p: all((p / n).exists() for n in names)


# Outputs written before markers existed: the files each kind always holds.
SIGNATURES: dict[str, Callable[[Path], bool]] = {
    "scene": _files("scene.xml", "manifest.json"),
    "dataset": lambda p: (p / "dataset.json").is_file() or (
        (p / "sequences").is_dir() and _only_npz(p / "sequences")),
    "labels": lambda p: (p / "labels").is_dir() and _only_npz(p / "labels"),
    "run": lambda p: (p / "config.json").is_file() and (
        (p / "checkpoint.pt").is_file() or (p / "tb").is_dir()),
    "predictions": lambda p: any(p.glob("*.npz")) and all(
        f.suffix in (".npz", ".png", ".json") or f.name.startswith(".") for f in p.iterdir()),
    "bench": _files("bench.json"),
    "bench-zoo": _files("zoo.json"),
}


def dir_kinds(path: Path) -> set[str]:
    """The kinds of our output that directory `path` is (empty: not ours)."""
    kinds = {k for k, test in SIGNATURES.items() if test(path)}
    marker = path / MARKER
    if marker.is_file():
        try:
            kinds.add(str(json.loads(marker.read_text())["kind"]))
        except (OSError, ValueError, KeyError, TypeError):
            pass
    return kinds


def _ledger(folder: Path) -> dict[str, str]:
    try:
        files = json.loads((folder / LEDGER).read_text()).get("files", {})
        return files if isinstance(files, dict) else {}
    except (OSError, ValueError, AttributeError):
        return {}


def file_kind(path: Path) -> str | None:
    """The kind the ledger beside `path` records for it (None: not ours)."""
    return _ledger(path.parent).get(path.name)


def _what(o: Output) -> str:
    return {"scene": "scene", "dataset": "dataset", "labels": "label output",
            "run": "training run", "predictions": "prediction output"}.get(o.kind, o.kind + " output")


def check(path: str | os.PathLike, o: Output, flag: str = "--out") -> Path:
    """Refuse `path` for output `o` unless it is absent, empty, or ours (see the module
    docstring); returns the absolute path. Writes nothing.

    Raises:
      InputError: one line naming the path, what is there, and what to do.
    """
    path = Path(os.path.abspath(path))
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"{flag}: {parent} is a file, not a folder; nothing was written",
                                 path)
            break
    if o.shape == "dir":
        if path.exists() and not path.is_dir():
            raise InputError(f"{flag} names a directory here ({_what(o)}), but this is a file; "
                             "choose a new or empty directory (nothing was written)", path)
        if path.is_dir() and any(f.name != MARKER for f in path.iterdir()) \
                and not dir_kinds(path) & set(o.kinds):
            raise InputError(f"{flag}: not empty and not an egophi {_what(o)} (no {MARKER}); "
                             "choose a new or empty directory (nothing was written)", path)
        return path
    if path.is_dir():
        raise InputError(f"{flag} names a file here, but this is a directory; give a file "
                         "name (nothing was written)", path)
    if path.exists() and file_kind(path) not in o.kinds:
        raise InputError(f"{flag}: the file exists and was not written by this command (not "
                         f"listed in {LEDGER} beside it); choose another name or remove it "
                         "(nothing was written)", path)
    return path


def mark(path: Path, kind: str, command: str) -> None:
    """Write the marker of directory `path` unless it already has one."""
    from egophi.sim.core.fileio import save_json

    if path.is_dir() and not (path / MARKER).is_file():
        save_json(path / MARKER, {"kind": kind, "command": command})


def record_file(path: Path, kind: str) -> None:
    """Add written file `path` to the ledger of its folder."""
    from egophi.sim.core.fileio import save_json

    if path.is_file() and file_kind(path) != kind:
        save_json(path.parent / LEDGER, {"files": {**_ledger(path.parent), path.name: kind}})


def declared(args: argparse.Namespace, outputs: tuple[Output, ...]):
    """(output, value) of the declared outputs the parsed arguments set."""
    for o in outputs:
        value = getattr(args, o.dest, None)
        if value is not None:
            yield o, value


def claim(args: argparse.Namespace, outputs: tuple[Output, ...], command: str) -> None:
    """Check every declared output before any work; writes nothing (a command that then fails
    on bad input leaves no folder behind: each creates its own outputs)."""
    for o, value in declared(args, outputs):
        check(value, o, _flag(o))


def finish(args: argparse.Namespace, outputs: tuple[Output, ...], command: str) -> None:
    """After a command ran (finished, failed on some inputs, or interrupted): mark the output
    directories it wrote into and record its files in their ledgers."""
    for o, value in declared(args, outputs):
        path = Path(os.path.abspath(value))
        if o.shape == "dir":
            if path.is_dir() and any(f.name != MARKER for f in path.iterdir()):
                mark(path, o.kind, command)
        else:
            record_file(path, o.kind)


def _flag(o: Output) -> str:
    return "--" + o.dest.replace("_", "-")
