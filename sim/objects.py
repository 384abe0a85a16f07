"""Articulated rigid objects in the ARCTIC template layout (DESIGN.md, "Articulated objects").

An object is one triangle mesh whose vertices are split into a static base (part 0) and at most
one moving part (part 1) that turns about a hinge. The posed vertex of frame f is

    v = R(rot_f) · A(arti_f) · v_template + trans_f,

where `A` rotates the moving part by `arti_f` radians about `axis` through `pivot`.

Template directories (the ARCTIC layout, `arctic/common/object_tensors.py`):

- `mesh.obj`: both parts in one mesh; the vertex order is the order of the `v` lines (if
  `parts.json` instead counts the vertices trimesh makes by splitting texture seams, as ARCTIC's
  own loader `trimesh.load(mesh.obj, process=False)` does, trimesh's order is used).
- `parts.json`: one integer per vertex (optional: without it the object is rigid).
- `object.json` (our built-ins, optional elsewhere): `units` ("mm" | "m"), `mass` (kg; without
  object.json an ARCTIC object gets `ARCTIC_MASSES[name]`, others `DEFAULT_MASS`), `axis`,
  `pivot` (mesh units), `moving_part` (raw part id that moves, or null), `arti_range` (rad),
  `description`.

A directory without `object.json` is an ARCTIC template and follows ARCTIC's code: vertices in
millimetres, the vertices whose raw `parts.json` value is 0 ("top") rotate by `arti` about -z
through the template origin (ARCTIC: `quat_arti = axis_angle_to_quaternion([0, 0, -1] * angle)`
applied to the top part before the global rotation), the others ("bottom") are static.
ARCTIC meshes need not be closed; `check_watertight` is for the scene builder to call.
"""

from __future__ import annotations

import functools
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from egophi.sim.errors import InputError

ARCTIC_AXIS = (0.0, 0.0, -1.0)
ARCTIC_ARTI_RANGE = (0.0, math.pi)  # nominal; ARCTIC ships no per-object limits
ARTI_RANGE_RIGID = (0.0, 0.0)
DEFAULT_MASS = 0.5  # kg, when a template states none
# Masses of the ARCTIC objects (kg), as the reference simulation of EgoPHI uses them; an ARCTIC
# template directory (no object.json) named after one of these gets its mass.
ARCTIC_MASSES = {"laptop": 0.8, "phone": 0.1, "ketchup": 0.05, "mixer": 0.85, "waffleiron": 0.8,
                 "scissors": 0.09, "capsulemachine": 0.4, "box": 0.75, "notebook": 0.5,
                 "espressomachine": 0.8, "microwave": 1.1}
UNITS = {"m": 1.0, "mm": 1e-3}
BUILTIN_PREFIX = "builtin:"


def _rotation_np(aa: np.ndarray) -> np.ndarray:
    from egophi.sim.rotation import axis_angle_to_matrix

    return axis_angle_to_matrix(aa)


def _rotation_jax(aa):
    from egophi.sim.rotation import axis_angle_to_matrix_jax

    return axis_angle_to_matrix_jax(aa)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a)  # own copy: the object is immutable, callers may keep theirs
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class ArticulatedObject:
    """Template of a rigid or one-hinge articulated object (arrays are read-only).

    Attributes:
      name: object name (built-in name or template directory name).
      verts: (V_O,3) float64 template vertices, metres, object frame.
      faces: (T,3) int64 triangles, outward-oriented (as given by the template).
      parts: (V_O,) int64, 0 = static base, 1 = moving part (normalized from the raw ids).
      axis: (3,) float64 unit hinge axis, object frame.
      pivot: (3,) float64 a point on the hinge axis, metres.
      arti_range: (2,) float64 articulation limits, radians.
      mass: total mass, kg.
      source: template directory, or `builtin:NAME`.
      raw_parts: (V_O,) int64 part ids as read from parts.json (zeros without one).
      description: free text from object.json.
    """

    name: str
    verts: np.ndarray
    faces: np.ndarray
    parts: np.ndarray
    axis: np.ndarray
    pivot: np.ndarray
    arti_range: np.ndarray
    mass: float
    source: str
    raw_parts: np.ndarray | None = None
    description: str = ""

    def __post_init__(self):
        verts = np.asarray(self.verts, np.float64)
        faces = np.asarray(self.faces, np.int64)
        parts = np.asarray(self.parts, np.int64)
        axis = np.asarray(self.axis, np.float64)
        if verts.ndim != 2 or verts.shape[1] != 3:
            raise ValueError(f"verts must be (V,3), got {verts.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces must be (T,3), got {faces.shape}")
        if parts.shape != (len(verts),) or not np.isin(parts, (0, 1)).all():
            raise ValueError(f"parts must be (V,) = ({len(verts)},) of 0/1, got shape {parts.shape}")
        norm = np.linalg.norm(axis)
        if axis.shape != (3,) or not norm > 0:
            raise ValueError(f"axis must be a non-zero (3,) vector, got {axis}")
        raw = parts if self.raw_parts is None else np.asarray(self.raw_parts, np.int64)
        for name, value in (("verts", verts), ("faces", faces), ("parts", parts),
                            ("axis", axis / norm), ("pivot", np.asarray(self.pivot, np.float64).reshape(3)),
                            ("arti_range", np.asarray(self.arti_range, np.float64).reshape(2)),
                            ("raw_parts", raw)):
            object.__setattr__(self, name, _readonly(value))
        object.__setattr__(self, "mass", float(self.mass))

    # ------------------------------------------------------------------ structure
    @property
    def num_verts(self) -> int:
        """V_O."""
        return len(self.verts)

    @property
    def num_parts(self) -> int:
        """P: 1 for a rigid object, 2 with a moving part."""
        return 2 if self.parts.any() else 1

    @functools.cached_property
    def moving_mask(self) -> np.ndarray:
        """(V_O,) bool: vertices of the moving part."""
        return _readonly(self.parts == 1)

    @functools.cached_property
    def face_parts(self) -> np.ndarray:
        """(T,) int64 part of each face: the part of the majority of its three vertices.

        ARCTIC meshes may hold a few triangles that connect the two parts; they are given to the
        part holding two of their vertices (and stretch when the object articulates).
        """
        return _readonly((self.parts[self.faces].sum(axis=1) >= 2).astype(np.int64))

    @property
    def spanning_faces(self) -> np.ndarray:
        """(T,) bool: faces with vertices in both parts."""
        p = self.parts[self.faces]
        return p.min(axis=1) != p.max(axis=1)

    def part_mesh(self, part: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One part as its own mesh.

        Args:
          part: 0 (static) or 1 (moving).

        Returns:
          verts (V_p,3) template vertices, faces (T_p,3) indexing them, and vertex_ids (V_p,)
          the template index of each vertex (faces by `face_parts`).
        """
        faces = self.faces[self.face_parts == part]
        ids = np.unique(faces)
        remap = np.full(self.num_verts, -1, np.int64)
        remap[ids] = np.arange(len(ids))
        return self.verts[ids], remap[faces], ids

    # ------------------------------------------------------------------ posing
    def articulation(self, arti) -> np.ndarray:
        """(F,4,4) transforms of the moving part in the object frame, `A(arti)`."""
        arti = np.asarray(arti, np.float64).reshape(-1)
        out = np.broadcast_to(np.eye(4), (len(arti), 4, 4)).copy()
        ra = _rotation_np(self.axis[None] * arti[:, None])
        out[:, :3, :3] = ra
        out[:, :3, 3] = self.pivot - ra @ self.pivot
        return out

    def pose(self, arti, rot, trans) -> np.ndarray:
        """Posed vertices, `R(rot) · A(arti) · v + trans` (numpy float64).

        Args:
          arti: (F,) articulation angles, radians (a scalar broadcasts).
          rot: (F,3) axis-angle object rotations (or (3,)).
          trans: (F,3) object translations, metres (or (3,)).

        Returns:
          (F,V_O,3) float64 vertices.
        """
        tf = self.part_transforms(arti, rot, trans)
        out = np.empty((tf.shape[0],) + self.verts.shape)
        for p, idx in enumerate(self._part_index):
            out[:, idx] = self.verts[idx] @ tf[:, p, :3, :3].transpose(0, 2, 1) + tf[:, p, None, :3, 3]
        return out

    @functools.cached_property
    def _part_index(self) -> list[slice | np.ndarray]:
        """Vertices of each part: a slice where they are contiguous (faster to scatter)."""
        out = []
        for p in range(self.num_parts):
            idx = np.flatnonzero(self.parts == p)
            contiguous = idx.size and idx[-1] - idx[0] + 1 == idx.size
            out.append(slice(int(idx[0]), int(idx[-1]) + 1) if contiguous else idx)
        return out

    def pose_jax(self, arti, rot, trans):
        """JAX twin of `pose`: jit-able and differentiable in arti, rot and trans.

        Args:
          arti: (F,) radians; rot: (F,3) axis-angle; trans: (F,3) metres (jax or numpy).

        Returns:
          (F,V_O,3) jax array in the dtype of the inputs (float32 unless x64 is enabled).
        """
        import jax.numpy as jnp

        arti = jnp.reshape(jnp.asarray(arti), (-1,))
        rot = jnp.reshape(jnp.asarray(rot), (-1, 3))
        trans = jnp.reshape(jnp.asarray(trans), (-1, 3))
        dtype = jnp.result_type(arti, rot, trans, jnp.float32)
        verts = jnp.asarray(self.verts, dtype)
        pivot = jnp.asarray(self.pivot, dtype)
        ra = _rotation_jax(jnp.asarray(self.axis, dtype)[None] * arti[:, None].astype(dtype))
        moved = jnp.einsum("fij,vj->fvi", ra, verts - pivot) + pivot
        local = jnp.where(jnp.asarray(self.moving_mask)[None, :, None], moved, verts[None])
        return jnp.einsum("fij,fvj->fvi", _rotation_jax(rot.astype(dtype)), local) + trans[:, None]

    def part_transforms(self, arti, rot, trans) -> np.ndarray:
        """World ← template transform of each part (numpy float64).

        Args:
          arti: (F,) radians; rot: (F,3) axis-angle; trans: (F,3) metres (scalars/(3,) broadcast).

        Returns:
          (F,P,4,4): `[:, 0]` the static part (`[R | t]`), `[:, 1]` the moving part
          (`[R | t] · A(arti)`) when P = 2. Applying `[:, p]` to the template vertices of part p
          gives `pose`.
        """
        arti, rot, trans = _pose_args(arti, rot, trans)
        base = np.broadcast_to(np.eye(4), (len(arti), 4, 4)).copy()
        base[:, :3, :3] = _rotation_np(rot)
        base[:, :3, 3] = trans
        if self.num_parts == 1:
            return base[:, None]
        return np.stack([base, base @ self.articulation(arti)], axis=1)


def _pose_args(arti, rot, trans) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    arti = np.asarray(arti, np.float64)
    rot = np.asarray(rot, np.float64)
    trans = np.asarray(trans, np.float64)
    if arti.ndim > 1 or rot.shape[-1:] != (3,) or rot.ndim > 2 or trans.shape[-1:] != (3,) or trans.ndim > 2:
        raise ValueError(f"expected arti (F,), rot (F,3), trans (F,3); got {arti.shape}, "
                         f"{rot.shape}, {trans.shape}")
    F = np.broadcast_shapes(arti.shape, rot.shape[:-1], trans.shape[:-1])
    F = F[0] if F else 1
    return (np.broadcast_to(arti, (F,)), np.broadcast_to(rot, (F, 3)),
            np.broadcast_to(trans, (F, 3)))


# ---------------------------------------------------------------------- mesh checks
def check_watertight(obj: ArticulatedObject) -> None:
    """Require every part to be a closed, consistently wound, outward-facing surface.

    Every undirected edge of a part's faces must be used by exactly two faces, in opposite
    directions, and the part's signed volume must be positive.

    Raises:
      InputError: naming the template (`obj.source`), the part and the problem.
    """
    label = {0: "static part", 1: "moving part"}
    for p in range(obj.num_parts):
        verts, faces, _ = obj.part_mesh(p)
        what = f"{label[p]} ({len(faces)} faces)"
        if len(faces) == 0:
            raise InputError(f"{what} has no faces", obj.source)
        directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        undirected = np.sort(directed, axis=1)
        _, counts = np.unique(undirected, axis=0, return_counts=True)
        open_edges, nonmanifold = int((counts == 1).sum()), int((counts > 2).sum())
        if open_edges or nonmanifold:
            raise InputError(f"{what} is not watertight: {open_edges} open edges, "
                             f"{nonmanifold} edges shared by more than two faces", obj.source)
        _, dcounts = np.unique(directed, axis=0, return_counts=True)
        if (dcounts > 1).any():
            raise InputError(f"{what} has inconsistent winding ({int((dcounts > 1).sum())} edges "
                             "run the same way in both of their faces)", obj.source)
        a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
        volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)
        if not volume > 0:
            raise InputError(f"{what} has non-positive volume {volume:.3g} m^3 (inward normals?)",
                             obj.source)
    n_span = int(obj.spanning_faces.sum())
    if n_span:
        raise InputError(f"{n_span} faces connect the static and the moving part", obj.source)


# ---------------------------------------------------------------------- reading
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


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"not a readable JSON file ({e})", path) from None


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
    if len(verts) == 0:
        raise InputError("mesh has no vertices", mesh_path)
    if len(faces) == 0:
        raise InputError("mesh has no faces (degenerate mesh)", mesh_path)
    bad = ~np.isfinite(verts).all(axis=1)
    if bad.any():
        raise InputError(f"vertex {int(np.flatnonzero(bad)[0]) + 1} is not finite "
                         f"({int(bad.sum())} non-finite vertices)", mesh_path)
    if faces.min() < 0 or faces.max() >= len(verts):
        worst = int(faces.max() + 1 if faces.max() >= len(verts) else faces.min() + 1)
        raise InputError(f"face index {worst} out of range 1..{len(verts)}", mesh_path)
    degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
    if degenerate.all():
        raise InputError("every face repeats a vertex (degenerate mesh)", mesh_path)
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
        units = meta.get("units")
        if units not in UNITS:
            raise InputError(f"'units' must be one of {sorted(UNITS)}, got {units!r}", meta_path)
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
        mass = meta.get("mass", DEFAULT_MASS)
        if isinstance(mass, bool) or not isinstance(mass, int | float) or not mass > 0:
            raise InputError(f"'mass' must be a positive number (kg), got {mass!r}", meta_path)
        if not np.linalg.norm(axis) > 0:
            raise InputError("'axis' must be non-zero", meta_path)
        if arti_range[0] > arti_range[1]:
            raise InputError(f"'arti_range' must be [low, high] with low <= high, got "
                             f"{arti_range.tolist()}", meta_path)
        description = str(meta.get("description", ""))
        parts = np.zeros(len(verts), np.int64) if moving is None else (raw == moving).astype(np.int64)
        labels = {0: f"static (raw ids other than {moving})", 1: f"moving (raw id {moving})"}
    else:  # ARCTIC template: mm, raw 0 = top rotates about -z through the origin
        scale, axis, pivot, description = 1e-3, np.array(ARCTIC_AXIS), np.zeros(3), ""
        mass = ARCTIC_MASSES.get(name or directory.name, DEFAULT_MASS)
        arti_range = np.array(ARCTIC_ARTI_RANGE if raw is not None else ARTI_RANGE_RIGID)
        parts = np.zeros(len(verts), np.int64) if raw is None else (raw == 0).astype(np.int64)
        labels = {0: "bottom (raw ids other than 0)", 1: "top (raw id 0)"}
        moving = None if raw is None else 0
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


def load_object(name_or_dir: str | os.PathLike) -> ArticulatedObject:
    """Load a built-in object by name, or an object template directory.

    Resolution: `builtin:NAME` is always a built-in; a bare name (no path separator) that is a
    built-in is the built-in; anything else is a template directory.

    Args:
      name_or_dir: `NAME`, `builtin:NAME`, or a path to a template directory.

    Raises:
      InputError: unknown name (listing the built-ins), or any template problem (see
        `load_template`).
    """
    spec = os.fspath(name_or_dir)
    builtins = list_builtin_objects()
    name = spec.removeprefix(BUILTIN_PREFIX)
    is_bare = os.sep not in spec and "/" not in spec and not spec.startswith(".")
    if spec.startswith(BUILTIN_PREFIX) or (is_bare and name in builtins):
        if name not in builtins:
            raise InputError(f"unknown built-in object; available: {', '.join(builtins)}", spec)
        return load_template(builtin_objects_dir() / name, name=name, source=BUILTIN_PREFIX + name)
    if not Path(spec).is_dir():
        raise InputError("neither a built-in object nor a template directory; built-ins: "
                         + ", ".join(builtins), spec)
    return load_template(spec)
