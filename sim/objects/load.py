"""Reading objects: built-ins, ARCTIC-layout templates, mesh files (DESIGN.md, "Articulated objects").

The container, `ArticulatedObject` (a mesh split into a static base and at most one hinged
part, and its posing), lives in `egophi.sim.objects.model` and is re-exported here.

Template directories (the ARCTIC layout, `arctic/common/object_tensors.py`):

- `mesh.obj`: both parts in one mesh; the vertex order is the order of the `v` lines (if
  `parts.json` instead counts the vertices trimesh makes by splitting texture seams, as ARCTIC's
  own loader `trimesh.load(mesh.obj, process=False)` does, trimesh's order is used).
- `parts.json`: one integer per vertex (optional: without it the object is rigid; an ARCTIC
  template whose parts.json holds a single id is rigid too, with a one-line note).
- `object.json` (our built-ins, optional elsewhere): `units` ("mm" | "m"), `mass` (kg; without
  object.json an ARCTIC object gets `ARCTIC_MASSES[name]`, others `DEFAULT_MASS`), `axis`,
  `pivot` (mesh units), `moving_part` (raw part id that moves, or null), `arti_range` (rad),
  `description`.

A directory without `object.json` is an ARCTIC template and follows ARCTIC's code: vertices in
millimetres, the vertices whose raw `parts.json` value is 0 ("top") rotate by `arti` about -z
through the template origin (ARCTIC: `quat_arti = axis_angle_to_quaternion([0, 0, -1] * angle)`
applied to the top part before the global rotation), the others ("bottom") are static.
ARCTIC meshes need not be closed; `check_watertight` is for the scene builder to call.

A plain mesh file (.obj .stl .ply .glb .gltf .off) is a rigid object: `egophi.sim.objects.mesh_file`.
"""

from __future__ import annotations

import logging
import math
import os
from pathlib import Path

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.objects import zoo as mesh_zoo
from egophi.sim.objects.mesh_file import (
    DEFAULT_MASS,
    MESH_SUFFIXES,
    UNITS,
    check_mesh,
    is_mesh_file,
    load_mesh_file,
    meta_mass,
    meta_units,
    read_obj,
)
from egophi.sim.objects.mesh_file import read_json as _read_json
from egophi.sim.objects.model import ArticulatedObject, check_watertight

__all__ = ["ArticulatedObject", "check_watertight", "read_obj", "load_template", "load_mesh_file",
           "builtin_objects_dir", "list_builtin_objects", "load_object", "DEFAULT_MASS", "UNITS"]
log = logging.getLogger(__name__)

ARCTIC_AXIS = (0.0, 0.0, -1.0)
ARCTIC_ARTI_RANGE = (0.0, math.pi)  # nominal; ARCTIC ships no per-object limits
ARTI_RANGE_RIGID = (0.0, 0.0)
# Masses of the ARCTIC objects (kg), as the reference simulation of EgoPHI uses them; an ARCTIC
# template directory (no object.json) named after one of these gets its mass.
ARCTIC_MASSES = {"laptop": 0.8, "phone": 0.1, "ketchup": 0.05, "mixer": 0.85, "waffleiron": 0.8,
                 "scissors": 0.09, "capsulemachine": 0.4, "box": 0.75, "notebook": 0.5,
                 "espressomachine": 0.8, "microwave": 1.1}
BUILTIN_PREFIX = "builtin:"


# ---------------------------------------------------------------------- reading
def _trimesh_order_if_it_matches(mesh_path: Path, count: int, verts: np.ndarray,
                                 faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """trimesh's (seam-split) reading of an OBJ when it has `count` vertices, else the input."""
    if "vt" not in mesh_path.read_text(errors="replace"):
        return verts, faces
    import trimesh

    try:
        mesh = trimesh.load(mesh_path, process=False, force="mesh")
    except Exception:  # a malformed file was already diagnosed by read_obj
        return verts, faces
    if len(mesh.vertices) != count:
        return verts, faces
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


def _vector(meta: dict, key: str, n: int, path: Path, default=None) -> np.ndarray:
    value = meta.get(key, default)
    try:
        arr = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (n,) or not np.isfinite(arr).all():
        raise InputError(f"'{key}' must be a list of {n} finite numbers, got {value!r}", path)
    return arr


def _read_parts(path: Path, num_verts: int) -> np.ndarray:
    raw = _read_json(path)
    if not isinstance(raw, list) or not all(isinstance(x, int | bool) for x in raw):
        raise InputError("expected a JSON list of integers (one part id per vertex)", path)
    if len(raw) != num_verts:
        raise InputError(f"has {len(raw)} part ids but mesh.obj has {num_verts} vertices", path)
    return np.asarray(raw, np.int64).reshape(num_verts)


def load_template(directory: str | os.PathLike, name: str | None = None,
                  source: str | None = None) -> ArticulatedObject:
    """Read an object template directory (see the module docstring for the layout).

    Args:
      directory: folder holding `mesh.obj` (+ `parts.json`, `object.json`).
      name: object name (default: the folder name).
      source: recorded source (default: the resolved folder path).

    Returns:
      The object, vertices and pivot in metres.

    Raises:
      InputError: naming the file: missing mesh, malformed OBJ/JSON, parts.json length not the
        vertex count, non-finite vertices, no faces, out-of-range face indices, an empty part,
        bad object.json values.
    """
    directory = Path(directory)
    mesh_path, parts_path, meta_path = (directory / n for n in ("mesh.obj", "parts.json", "object.json"))
    if not directory.is_dir():
        raise InputError("no such object template directory", directory)
    if not mesh_path.is_file():
        raise InputError("missing mesh.obj (an object template holds mesh.obj and parts.json)",
                         mesh_path)
    verts, faces = read_obj(mesh_path)
    check_mesh(verts, faces, mesh_path)
    raw = None
    if parts_path.is_file():
        raw_list = _read_json(parts_path)
        if isinstance(raw_list, list) and len(raw_list) != len(verts):
            # ARCTIC reads mesh.obj with trimesh (process=False), which splits vertices on
            # texture seams; its parts.json then counts trimesh's vertices.
            verts, faces = _trimesh_order_if_it_matches(mesh_path, len(raw_list), verts, faces)
        raw = _read_parts(parts_path, len(verts))

    if meta_path.is_file():
        meta = _read_json(meta_path)
        if not isinstance(meta, dict):
            raise InputError("expected a JSON object", meta_path)
        units = meta_units(meta, meta_path)
        if units is None:
            raise InputError(f"'units' must be one of {sorted(UNITS)}, got None", meta_path)
        scale = UNITS[units]
        moving = meta.get("moving_part")
        if moving is not None and (not isinstance(moving, int) or isinstance(moving, bool)):
            raise InputError(f"'moving_part' must be an integer part id or null, got {moving!r}",
                             meta_path)
        if moving is not None and raw is None:
            raise InputError("'moving_part' is set but parts.json is missing", meta_path)
        axis = _vector(meta, "axis", 3, meta_path, (0.0, 0.0, 1.0))
        pivot = _vector(meta, "pivot", 3, meta_path, (0.0, 0.0, 0.0)) * scale
        default_range = ARTI_RANGE_RIGID if moving is None else ARCTIC_ARTI_RANGE
        arti_range = _vector(meta, "arti_range", 2, meta_path, default_range)
        mass = meta_mass(meta, meta_path) or DEFAULT_MASS
        if not np.linalg.norm(axis) > 0:
            raise InputError("'axis' must be non-zero", meta_path)
        if arti_range[0] > arti_range[1]:
            raise InputError(f"'arti_range' must be [low, high] with low <= high, got "
                             f"{arti_range.tolist()}", meta_path)
        description = str(meta.get("description", ""))
        parts = np.zeros(len(verts), np.int64) if moving is None else (raw == moving).astype(np.int64)
        labels = {0: f"static (raw ids other than {moving})", 1: f"moving (raw id {moving})"}
    else:  # ARCTIC template: mm, raw 0 = top rotates about -z through the origin
        hinged = raw is not None and len(np.unique(raw)) > 1
        if raw is not None and not hinged:
            log.info("%s: every vertex has part id %d (one part): a rigid object", parts_path,
                     int(raw[0]))
        scale, axis, pivot, description = 1e-3, np.array(ARCTIC_AXIS), np.zeros(3), ""
        mass = ARCTIC_MASSES.get(name or directory.name, DEFAULT_MASS)
        arti_range = np.array(ARCTIC_ARTI_RANGE if hinged else ARTI_RANGE_RIGID)
        parts = (raw == 0).astype(np.int64) if hinged else np.zeros(len(verts), np.int64)
        labels = {0: "bottom (raw ids other than 0)", 1: "top (raw id 0)"}
        moving = 0 if hinged else None
    if moving is not None:
        for p in (0, 1):
            if not (parts == p).any():
                raise InputError(f"part {labels[p]} has no vertices", parts_path)
    return ArticulatedObject(
        name=name or directory.name, verts=verts * scale, faces=faces, parts=parts, axis=axis,
        pivot=pivot, arti_range=arti_range, mass=mass,
        source=source or str(directory.resolve()),
        raw_parts=np.zeros(len(verts), np.int64) if raw is None else raw, description=description)



def builtin_objects_dir() -> Path:
    """Folder of the built-in templates (`egophi/assets/objects`)."""
    from importlib.resources import files

    return Path(str(files("egophi.assets"))) / "objects"


def list_builtin_objects() -> list[str]:
    """Sorted names of the built-in objects."""
    root = builtin_objects_dir()
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / "mesh.obj").is_file())


def load_object(name_or_dir: str | os.PathLike, units: str | None = None) -> ArticulatedObject:
    """Load a built-in, a generated test object, a template directory or a plain mesh file.

    Resolution: `builtin:NAME` is always a built-in; `zoo:NAME` is a generated test object
    (`egophi.sim.objects.zoo`); a bare name (no path separator) that is a built-in is the
    built-in; a path ending in a mesh suffix (.obj .stl .ply .glb .gltf .off, optionally with
    `#units=mm`) is a rigid object read by `load_mesh_file`; anything else is a template
    directory.

    Args:
      name_or_dir: `NAME`, `builtin:NAME`, `zoo:NAME`, a template directory or a mesh file.
      units: "m" or "mm" for a mesh file (None: its object.json's, else metres); templates give
        their units in object.json.

    Raises:
      InputError: unknown name (listing the built-ins), `units` for something that is not a
        mesh file, or any template / mesh problem (`load_template`, `load_mesh_file`).
    """
    spec = os.fspath(name_or_dir)
    if is_mesh_file(spec) and not Path(spec).is_dir():
        return load_mesh_file(spec, units=units)
    if units is not None:
        raise InputError(f"units {units!r} apply to plain mesh files ({' '.join(MESH_SUFFIXES)}); "
                         "built-ins and templates give theirs in object.json", spec)
    if spec.startswith(mesh_zoo.ZOO_PREFIX):
        try:
            return mesh_zoo.zoo_object(spec)
        except KeyError as e:
            raise InputError(str(e.args[0]), spec) from None
    builtins = list_builtin_objects()
    name = spec.removeprefix(BUILTIN_PREFIX)
    is_bare = os.sep not in spec and "/" not in spec and not spec.startswith(".")
    if spec.startswith(BUILTIN_PREFIX) or (is_bare and name in builtins):
        if name not in builtins:
            raise InputError(f"unknown built-in object; available: {', '.join(builtins)}", spec)
        return load_template(builtin_objects_dir() / name, name=name, source=BUILTIN_PREFIX + name)
    if Path(spec).is_file():
        raise InputError(f"unknown mesh format {Path(spec).suffix!r}; expected one of "
                         f"{' '.join(MESH_SUFFIXES)}", spec)
    if not Path(spec).is_dir():
        raise InputError("neither a built-in object, zoo:NAME, a template directory nor a mesh "
                         f"file ({' '.join(MESH_SUFFIXES)}); built-ins: " + ", ".join(builtins),
                         spec)
    return load_template(spec)
