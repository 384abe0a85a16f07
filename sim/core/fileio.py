"""Atomic writes: every output is written to a temporary sibling, then renamed into place.

A crash or a user error therefore never leaves a half-written file or directory behind, and
resumable jobs can trust that any file they find is complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from functools import lru_cache
from pathlib import Path

import numpy as np


@lru_cache(maxsize=1)
def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to `path`; rename it onto `path` if the block succeeds.

    Args:
      path: final file path.
      suffix: suffix of the temporary file (defaults to the final suffix, so that writers that
        append extensions, like `np.savez`, keep the name they were given).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=path.suffix if suffix is None else suffix, dir=path.parent
    )
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp creates 0600 files; give the result the permissions a plain open() would.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary directory next to `path`; swap it in for `path` if the block succeeds.

    An existing `path` is replaced only after the new directory is complete.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if path.exists():
        old = path.parent / f".{path.name}.old-{os.getpid()}"
        os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def save_npz(path: str | os.PathLike, compress: bool = False, **arrays) -> None:
    """Write arrays to `path` (.npz) atomically."""
    with atomic_path(path, suffix=".npz") as tmp:
        (np.savez_compressed if compress else np.savez)(tmp, **arrays)


def json_default(o):
    """`json.dumps(default=...)` for numpy scalars and arrays; anything else as its str."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def save_json(path: str | os.PathLike, obj, indent: int = 2) -> None:
    """Write JSON to `path` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=indent, sort_keys=False) + "\n")


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a whole .npz into memory, turning unreadable files into `InputError`."""
    from egophi.sim.core.errors import InputError

    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError, OSError ...
        raise InputError(f"not a readable .npz file ({type(e).__name__}: {e})", path) from None


def load_json(path: str | os.PathLike, expect: type | None = dict, missing: str = "file not found"):
    """Read a JSON file, turning a missing or unreadable file into `InputError` naming it.

    Args:
      path: the file.
      expect: the type the top-level value must have (None: any).
      missing: the message for a file that does not exist.
    """
    from egophi.sim.core.errors import InputError

    path = Path(path)
    if not path.is_file():
        raise InputError(missing, path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"unreadable JSON ({e})", path) from None
    if expect is not None and not isinstance(raw, expect):
        raise InputError(f"expected a JSON {expect.__name__}, got {type(raw).__name__}", path)
    return raw
