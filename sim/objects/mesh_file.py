"""Plain mesh files as rigid objects, and the checks every object mesh must pass.

`load_mesh_file("mug.stl")` reads a .obj, .stl, .ply, .glb/.gltf or .off file as a rigid
`ArticulatedObject` (one part, no hinge). OBJ is read by `read_obj` in file order; the other
formats through trimesh without processing, except STL, whose triangle soup is welded at
bit-identical positions (first occurrence order), so that labels live on shared vertices.

Units: metres unless the caller says `units="mm"` or an `object.json` in the mesh's folder
says so. That file may give `units` ("m" | "mm"), `mass` (kg; default `DEFAULT_MASS`, with a
note), `name` (default: the file stem) and `description`; articulation keys are refused (a
hinged object needs a template directory with parts.json). Units given by the caller that
differ from object.json are an error, and units given only by the caller are recorded in the
object's `source` as `PATH#units=mm`, which `egophi.sim.objects.load.load_object` reads back.
"""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.objects.model import ArticulatedObject

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")
UNITS = {"m": 1.0, "mm": 1e-3}
DEFAULT_MASS = 0.5  # kg, when a template or mesh file states none
_ARTICULATION_KEYS = ("moving_part", "axis", "pivot", "arti_range")
_NOTED: set[str] = set()
_UNITS_SUFFIX = re.compile(r"^(?P<path>.+)#units=(?P<units>m|mm)$")


def read_json(path: Path):
    """A JSON file's value; `InputError` naming the file if it is missing or malformed."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"not a readable JSON file ({e})", path) from None


def read_obj(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and triangles of a Wavefront OBJ file, in file order.

    Polygons are split into fans; `f` tokens may be `v`, `v/vt`, `v//vn` or `v/vt/vn`, and
    negative (relative) indices are resolved. Other records are ignored.

    Returns:
      verts (V,3) float64 (file units) and faces (T,3) int64 (0-based, unchecked range).

    Raises:
      InputError: unreadable file or malformed `v`/`f` line.
    """
    verts, faces = [], []
    try:
        text = Path(path).read_text(errors="replace")
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror or e})", path) from None
    for lineno, line in enumerate(text.splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        try:
            if tok[0] == "v":
                verts.append([float(t) for t in tok[1:4]])
                if len(verts[-1]) != 3:
                    raise ValueError("fewer than 3 coordinates")
            elif tok[0] == "f":
                idx = [int(t.split("/")[0]) for t in tok[1:]]
                if len(idx) < 3:
                    raise ValueError("face with fewer than 3 vertices")
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                faces.extend([idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1))
        except ValueError as e:
            raise InputError(f"line {lineno}: malformed '{tok[0]}' record ({e})", path) from None
    return np.asarray(verts, np.float64).reshape(-1, 3), np.asarray(faces, np.int64).reshape(-1, 3)


def check_mesh(verts: np.ndarray, faces: np.ndarray, path) -> None:
    """Refuse meshes no object can be made of.

    Raises:
      InputError: naming `path`: no vertices, no faces, a non-finite vertex, a face index out
        of range, or every face of zero area.
    """
    if len(verts) == 0:
        raise InputError("mesh has no vertices", path)
    if len(faces) == 0:
        raise InputError("mesh has no faces (degenerate mesh)", path)
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise InputError(f"vertex {int(np.flatnonzero(bad)[0]) + 1} is not finite "
                         f"({int(bad.sum())} non-finite vertices)", path)
    if faces.min() < 0 or faces.max() >= len(verts):
        worst = int(faces.max() + 1 if faces.max() >= len(verts) else faces.min() + 1)
        raise InputError(f"face index {worst} out of range 1..{len(verts)}", path)
    tri = verts[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not (area > 0).any():
        raise InputError(f"all {len(faces)} faces have zero area (degenerate mesh)", path)


def meta_units(meta: dict, path) -> str | None:
    """`units` of an object.json ("m" | "mm"), None if absent."""
    units = meta.get("units")
    if units is not None and units not in UNITS:
        raise InputError(f"'units' must be one of {sorted(UNITS)}, got {units!r}", path)
    return units


def meta_mass(meta: dict, path) -> float | None:
    """`mass` of an object.json in kg, None if absent."""
    if "mass" not in meta:
        return None
    mass = meta["mass"]
    if isinstance(mass, bool) or not isinstance(mass, int | float) or not mass > 0:
        raise InputError(f"'mass' must be a positive number (kg), got {mass!r}", path)
    return float(mass)


def split_units(spec: str) -> tuple[str, str | None]:
    """`PATH#units=mm` -> (PATH, "mm"); any other spec -> (spec, None)."""
    m = _UNITS_SUFFIX.match(spec)
    return (m["path"], m["units"]) if m else (spec, None)


def is_mesh_file(spec: str | os.PathLike) -> bool:
    """Whether `spec` (optionally with a `#units=` suffix) names a mesh file by its suffix."""
    return Path(split_units(os.fspath(spec))[0]).suffix.lower() in MESH_SUFFIXES


def read_mesh(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (file units) and triangles of a mesh file, checked by `check_mesh`.

    Raises:
      InputError: missing, empty, unreadable or unknown-format file, or a bad mesh.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise InputError(f"unknown mesh format {path.suffix!r}; expected one of "
                         f"{' '.join(MESH_SUFFIXES)}", path)
    if not path.is_file():
        raise InputError("no such mesh file", path)
    if path.stat().st_size == 0:
        raise InputError("empty file", path)
    if suffix == ".obj":
        verts, faces = read_obj(path)
    else:
        verts, faces = _read_with_trimesh(path, suffix)
    check_mesh(verts, faces, path)
    return verts, faces


def _read_with_trimesh(path: Path, suffix: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=False)
        verts = np.asarray(mesh.vertices, np.float64).reshape(-1, 3)
        faces = np.asarray(mesh.faces, np.int64).reshape(-1, 3)
    except Exception as e:  # trimesh raises anything from ValueError to IndexError on junk
        raise InputError(f"not a readable {suffix[1:].upper()} file ({type(e).__name__}: "
                         f"{str(e).splitlines()[0] if str(e) else 'no detail'})", path) from None
    if suffix == ".stl" and len(verts) and np.isfinite(verts).all():
        _, first, inverse = np.unique(verts, axis=0, return_index=True, return_inverse=True)
        order = np.argsort(first)  # welded vertices in order of first use
        rank = np.empty_like(order)
        rank[order] = np.arange(len(order))
        verts, faces = verts[first[order]], rank[inverse.reshape(-1)][faces]
    return verts, faces


def load_mesh_file(path: str | os.PathLike, units: str | None = None) -> ArticulatedObject:
    """A mesh file as a rigid object (see the module docstring for units and object.json).

    Args:
      path: .obj/.stl/.ply/.glb/.gltf/.off file; a `#units=m|mm` suffix sets `units`.
      units: "m" or "mm" (None: object.json's, else metres).

    Raises:
      InputError: naming the file: bad mesh (`read_mesh`), bad object.json, conflicting units.
    """
    spec, suffix_units = split_units(os.fspath(path))
    if units is not None and suffix_units is not None and units != suffix_units:
        raise InputError(f"units {units!r} conflict with the '#units={suffix_units}' suffix", path)
    units = units or suffix_units
    if units is not None and units not in UNITS:
        raise InputError(f"units must be one of {sorted(UNITS)}, got {units!r}", spec)
    mesh_path = Path(spec)
    verts, faces = read_mesh(mesh_path)
    meta_path = mesh_path.parent / "object.json"
    meta = read_json(meta_path) if meta_path.is_file() else {}
    if not isinstance(meta, dict):
        raise InputError("expected a JSON object", meta_path)
    hinged = [k for k in _ARTICULATION_KEYS if meta.get(k) is not None]
    if hinged:
        raise InputError(f"{', '.join(hinged)} given, but a plain mesh file is rigid (a hinged "
                         "object is a template directory with mesh.obj and parts.json)", meta_path)
    file_units = meta_units(meta, meta_path)
    if units is not None and file_units is not None and units != file_units:
        raise InputError(f"units {units!r} requested, but object.json says {file_units!r}",
                         meta_path)
    chosen = units or file_units or "m"
    mass = meta_mass(meta, meta_path)
    if mass is None:
        mass = DEFAULT_MASS
        if str(mesh_path) not in _NOTED:  # once per file, not on every reload
            _NOTED.add(str(mesh_path))
            log.info("%s: no mass given (object.json 'mass', kg); %g kg assumed", mesh_path, mass)
    source = str(mesh_path.resolve())
    if units is not None and file_units is None and units != "m":
        source += f"#units={units}"
    name = meta.get("name", mesh_path.stem)
    if not isinstance(name, str) or not name:
        raise InputError(f"'name' must be a non-empty string, got {name!r}", meta_path)
    return ArticulatedObject(
        name=name, verts=verts * UNITS[chosen], faces=faces, parts=np.zeros(len(verts), np.int64),
        axis=(0.0, 0.0, 1.0), pivot=(0.0, 0.0, 0.0), arti_range=(0.0, 0.0), mass=mass,
        source=source, description=str(meta.get("description", "")))
