"""Per-vertex contact and force labels: the container, the label file and backend dispatch.

The label definition is the penalty rule of the paper (Sec. 3.2, "Physically Simulating Contact
and Force") as fixed in DESIGN.md: a hand vertex at signed distance `s` from the posed object
surface gets `f = k * max(0, delta - s) * n`, is in contact iff `s < tau`, and every in-contact
hand force acts back on the object (Newton's third law, spread by barycentric weights).

Backends (one function each, chosen from `BACKENDS`):
  * `mjx`: `jax.jit(jax.vmap(...))` of `mjx.kinematics` + `mjx.collision` as the broad phase and
    an exact point-triangle refinement against the true triangles (`egophi.sim.backend_mjx`);
  * `mujoco`: the same with C MuJoCo, one frame at a time (`egophi.sim.backend_mujoco`);
  * `reference`: exact float64 distance to the full, undecomposed mesh (`contact.reference_labels`).

On disk, labels are SPARSE (most vertices are far from the object): only the entries of
in-zone / in-contact / loaded vertices are stored, uncompressed, so writing never limits the
labelling speed; `read_labels` always returns dense arrays and also reads dense files.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from egophi.sim.errors import InputError
from egophi.sim.fileio import atomic_path

if TYPE_CHECKING:  # heavy or optional imports only for annotations
    from egophi.sim.contact import ContactParams
    from egophi.sim.scene import Scene
    from egophi.sim.sequence import Sequence

# Schema 2 = schema 1 plus the optional equilibrium arrays (`EQ_VERTEX_GROUPS`, `EQ_FRAME_KEYS`,
# written by `egophi.sim.balance`); readers accept both.
SCHEMA = "egophi-labels/2"
READ_SCHEMAS = ("egophi-labels/1", "egophi-labels/2")
SPARSE_LAYOUT = "egophi-labels-sparse/2"
READ_LAYOUTS = ("egophi-labels-sparse/1", SPARSE_LAYOUT)
SIDES = ("left", "right")
# Per-vertex equilibrium arrays, stored sparse per group: group -> (the label prefix whose
# (F, V) they share, {dense key: (field, trailing shape)}); the group's index is the rows where
# its force is non-zero.
EQ_VERTEX_GROUPS = {
    **{f"{side}_eq": (side, {f"{side}_force_eq": ("force", (3,)),
                             f"{side}_force_eq_normal": ("normal", ()),
                             f"{side}_force_eq_tangent": ("tangent", ())}) for side in SIDES},
    "support_eq": ("object", {"support_force_eq": ("force", (3,))}),
}
# Per-frame equilibrium arrays (stored dense): key -> (dtype, trailing shape).
EQ_FRAME_KEYS = {"eq_scale": (np.float32, ()), "eq_residual": (np.float32, (6,)),
                 "eq_wrench": (np.float32, (6,)), "eq_com": (np.float32, (3,)),
                 "eq_feasible": (bool, ()), "eq_status": (np.int8, ())}


@dataclass(frozen=True)
class Labels:
    """Contact and force labels of one sequence (DESIGN.md, "Label file").

    Attributes:
      left_force:     (F, V_L, 3) float32  N, masked force on each left-hand vertex.
      right_force:    (F, V_R, 3) float32  N, masked force on each right-hand vertex.
      left_contact:   (F, V_L) bool        left-hand contact mask (s < tau).
      right_contact:  (F, V_R) bool        right-hand contact mask.
      left_dist:      (F, V_L) float32     m, signed distance where below delta, else +inf.
      right_dist:     (F, V_R) float32     m, same for the right hand.
      object_force:   (F, V_O, 3) float32  N, reaction forces on the object vertices.
      object_contact: (F, V_O) bool        object contact mask.
      meta:           dict                 schema, units, k, delta, tau, backend, versions, timing.
      extra:          dict                 optional schema-2 arrays (`EQ_VERTEX_GROUPS`,
                                           `EQ_FRAME_KEYS`): equilibrium forces, per frame
                                           scale, residual wrench, feasible flag, status.
    """

    left_force: np.ndarray
    right_force: np.ndarray
    left_contact: np.ndarray
    right_contact: np.ndarray
    left_dist: np.ndarray
    right_dist: np.ndarray
    object_force: np.ndarray
    object_contact: np.ndarray
    meta: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.object_force.shape[0])

    def hand(self, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(force, contact, dist) of one hand."""
        return (getattr(self, f"{side}_force"), getattr(self, f"{side}_contact"),
                getattr(self, f"{side}_dist"))

    def replace(self, **changes) -> Labels:
        return dataclasses.replace(self, **changes)


ARRAY_KEYS = ("left_force", "right_force", "left_contact", "right_contact", "left_dist",
              "right_dist", "object_force", "object_contact")


def empty_hand(num_frames: int, num_verts: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels of a hand that never touches: zero force, no contact, +inf distance."""
    return (np.zeros((num_frames, num_verts, 3), np.float32),
            np.zeros((num_frames, num_verts), bool),
            np.full((num_frames, num_verts), np.inf, np.float32))


# ---------------------------------------------------------------------------------------------
# Label file
# ---------------------------------------------------------------------------------------------

def _flat_index_dtype(size: int):
    return np.int32 if size < 2**31 - 1 else np.int64


def _sparse_hand(side: str, force, contact, dist) -> dict[str, np.ndarray]:
    F, V = contact.shape
    keep = np.isfinite(dist) | contact | np.any(force != 0, axis=-1)
    idx = np.flatnonzero(keep).astype(_flat_index_dtype(F * V))
    return {f"{side}_shape": np.array([F, V], np.int64),
            f"{side}_index": idx,
            f"{side}_force_values": force.reshape(-1, 3)[idx].astype(np.float32),
            f"{side}_contact_values": contact.reshape(-1)[idx].astype(bool),
            f"{side}_dist_values": dist.reshape(-1)[idx].astype(np.float32)}


def write_labels(path: str | os.PathLike, labels: Labels) -> Path:
    """Write a label file (sparse layout, uncompressed .npz) atomically.

    Args:
      path: destination `.npz`; its parent directory is created.
      labels: the labels; arrays are stored as float32 / bool.

    Returns:
      The path written.
    """
    path = Path(path)
    arrays: dict[str, np.ndarray] = {"layout": np.array(SPARSE_LAYOUT),
                                     "meta": np.array(json.dumps(labels.meta, default=_json_default))}
    for side in SIDES:
        arrays.update(_sparse_hand(side, *[np.asarray(a) for a in labels.hand(side)]))
    of, oc = np.asarray(labels.object_force), np.asarray(labels.object_contact)
    F, V = oc.shape
    idx = np.flatnonzero(oc | np.any(of != 0, axis=-1)).astype(_flat_index_dtype(F * V))
    arrays.update({"object_shape": np.array([F, V], np.int64), "object_index": idx,
                   "object_force_values": of.reshape(-1, 3)[idx].astype(np.float32),
                   "object_contact_values": oc.reshape(-1)[idx].astype(bool)})
    arrays.update(_sparse_extra(labels.extra))
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:  # a file handle keeps np.savez from appending ".npz"
            np.savez(fh, **arrays)
    return path


def _sparse_extra(extra: dict) -> dict[str, np.ndarray]:
    """The on-disk keys of the optional equilibrium arrays."""
    unknown = set(extra) - set(EQ_FRAME_KEYS) - {k for _, keys in EQ_VERTEX_GROUPS.values()
                                                 for k in keys}
    if unknown:
        raise ValueError(f"unknown extra label arrays {sorted(unknown)}")
    out = {k: np.asarray(extra[k]).astype(EQ_FRAME_KEYS[k][0]) for k in EQ_FRAME_KEYS if k in extra}
    for group, (_, keys) in EQ_VERTEX_GROUPS.items():
        first = next(iter(keys))
        if first not in extra:
            continue
        force = np.asarray(extra[first])
        F, V = force.shape[:2]
        idx = np.flatnonzero(np.any(force != 0, axis=-1)).astype(_flat_index_dtype(F * V))
        out.update({f"{group}_shape": np.array([F, V], np.int64), f"{group}_index": idx})
        for key, (name, tail) in keys.items():
            out[f"{group}_{name}_values"] = np.asarray(extra[key]).reshape(-1, *tail)[idx].astype(np.float32)
    return out


def _dense_extra(z: dict, arrays: dict, path) -> dict[str, np.ndarray]:
    """Read the optional equilibrium arrays back (checking them against the labels' shapes)."""
    F = arrays["object_force"].shape[0]
    out = {}
    for key, (dtype, tail) in EQ_FRAME_KEYS.items():
        if key in z:
            a = np.asarray(z[key])
            if a.shape != (F, *tail):
                raise InputError(f"key {key}: shape {a.shape}, expected {(F, *tail)}", path)
            out[key] = a.astype(dtype)
    for group, (prefix, keys) in EQ_VERTEX_GROUPS.items():
        if f"{group}_shape" not in z:
            continue
        fields = {name: (0.0, np.float32, tail) for name, tail in keys.values()}
        dense = _densify(z, group, path, fields)
        want = arrays[f"{prefix}_contact"].shape
        for key, (name, _) in keys.items():
            if dense[name].shape[:2] != want:
                raise InputError(f"key {group}_shape: {dense[name].shape[:2]}, expected {want}", path)
            if not np.all(np.isfinite(dense[name])):
                raise InputError(f"key {group}_{name}_values: non-finite values", path)
            out[key] = dense[name]
    return out


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _need(z: dict, key: str, path) -> np.ndarray:
    if key not in z:
        raise InputError(f"not a label file: missing key {key!r}", path)
    return z[key]


def _densify(z: dict, prefix: str, path, fields: dict[str, tuple]) -> dict[str, np.ndarray]:
    shape = _need(z, f"{prefix}_shape", path)
    idx = _need(z, f"{prefix}_index", path)
    if shape.shape != (2,) or not np.issubdtype(shape.dtype, np.integer) or np.any(shape < 0):
        raise InputError(f"key {prefix}_shape: expected 2 non-negative integers, got {shape!r}", path)
    F, V = (int(s) for s in shape)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer) or (
            idx.size and (idx.min() < 0 or idx.max() >= F * V)):
        raise InputError(f"key {prefix}_index: expected flat indices in [0, {F * V})", path)
    out = {}
    for name, (fill, dtype, tail) in fields.items():
        vals = _need(z, f"{prefix}_{name}_values", path)
        if vals.shape != (idx.size, *tail):
            raise InputError(f"key {prefix}_{name}_values: shape {vals.shape}, expected "
                             f"{(idx.size, *tail)}", path)
        dense = np.full((F * V, *tail), fill, dtype)
        dense[idx] = vals
        out[name] = dense.reshape(F, V, *tail)
    return out


def _dense_from_sparse(z: dict, path) -> dict[str, np.ndarray]:
    hand_fields = {"force": (0.0, np.float32, (3,)), "contact": (False, bool, ()),
                   "dist": (np.inf, np.float32, ())}
    out = {}
    for side in SIDES:
        for name, arr in _densify(z, side, path, hand_fields).items():
            out[f"{side}_{name}"] = arr
    obj = _densify(z, "object", path, {"force": (0.0, np.float32, (3,)),
                                       "contact": (False, bool, ())})
    out["object_force"], out["object_contact"] = obj["force"], obj["contact"]
    return out


def validate_label_arrays(arrays: dict[str, np.ndarray], path=None) -> None:
    """Check the keys, shapes, dtypes and values of dense label arrays.

    Raises:
      InputError: naming `path` and the offending key.
    """
    F = None
    for key in ARRAY_KEYS:
        a = _need(arrays, key, path)
        is_force, is_mask = key.endswith("_force"), key.endswith("_contact")
        ndim = 3 if is_force else 2
        if a.ndim != ndim or (is_force and a.shape[-1] != 3):
            raise InputError(f"key {key}: shape {a.shape}, expected "
                             f"{'(F,V,3)' if is_force else '(F,V)'}", path)
        if is_mask and a.dtype != bool:
            raise InputError(f"key {key}: dtype {a.dtype}, expected bool", path)
        if not is_mask and not np.issubdtype(a.dtype, np.floating):
            raise InputError(f"key {key}: dtype {a.dtype}, expected float", path)
        if F is None:
            F = a.shape[0]
        elif a.shape[0] != F:
            raise InputError(f"key {key}: {a.shape[0]} frames, expected {F}", path)
        if is_force and not np.all(np.isfinite(a)):
            raise InputError(f"key {key}: non-finite forces", path)
        if key.endswith("_dist") and np.any(np.isnan(a)):
            raise InputError(f"key {key}: NaN distances", path)
    for prefix in (*SIDES, "object"):
        f, c = arrays[f"{prefix}_force"], arrays[f"{prefix}_contact"]
        if f.shape[:2] != c.shape:
            raise InputError(f"key {prefix}_contact: shape {c.shape} does not match "
                             f"{prefix}_force {f.shape}", path)
    for side in SIDES:
        if arrays[f"{side}_dist"].shape != arrays[f"{side}_contact"].shape:
            raise InputError(f"key {side}_dist: shape {arrays[f'{side}_dist'].shape} does not "
                             f"match {side}_contact", path)


def read_labels(path: str | os.PathLike) -> Labels:
    """Read a label file (sparse or dense layout) into dense arrays.

    Args:
      path: a `.npz` written by `write_labels`, or a dense `.npz` with the DESIGN.md keys.

    Returns:
      `Labels` with float32 forces/distances and bool masks.

    Raises:
      InputError: unreadable file, missing key, bad shape/dtype or non-finite force.
    """
    from egophi.sim.fileio import load_npz

    z = load_npz(path)
    if "layout" in z:
        layout = str(z["layout"])
        if layout not in READ_LAYOUTS:
            raise InputError(f"key layout: unsupported label layout {layout!r} (this version "
                             f"reads {', '.join(READ_LAYOUTS)})", path)
        arrays = _dense_from_sparse(z, path)
    else:
        arrays = {k: z[k] for k in ARRAY_KEYS if k in z}
    validate_label_arrays({**z, **arrays}, path)
    meta: dict[str, Any] = {}
    if "meta" in z:
        try:
            meta = json.loads(str(z["meta"]))
        except json.JSONDecodeError as e:
            raise InputError(f"key meta: not JSON ({e})", path) from None
        if not isinstance(meta, dict):
            raise InputError("key meta: expected a JSON object", path)
    if meta.get("schema", SCHEMA) not in READ_SCHEMAS:
        raise InputError(f"meta schema {meta.get('schema')!r} is not one of {READ_SCHEMAS}", path)
    arrays = {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in arrays.items()}
    return Labels(**arrays, meta=meta, extra=_dense_extra(z, arrays, path))


# ---------------------------------------------------------------------------------------------
# Input checks shared by the backends
# ---------------------------------------------------------------------------------------------

def hand_inputs(seq: Sequence, side: str) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
    """(verts (F,V,3) float64 or None, faces (T,3) or None, valid (F,) bool) of one hand.

    Vertices of invalid frames are replaced by zeros so that garbage there never reaches a kernel.

    Raises:
      InputError: non-finite vertices in a valid frame.
    """
    F = len(np.asarray(seq.object_arti))
    verts = getattr(seq, f"{side}_verts", None)
    faces = getattr(seq, f"{side}_faces", None)
    valid = getattr(seq, f"{side}_valid", None)
    if verts is None:
        return None, None, np.zeros(F, bool)
    verts = np.asarray(verts, np.float64)
    if verts.ndim != 3 or verts.shape[0] != F or verts.shape[2] != 3:
        raise InputError(f"{side}_verts: shape {verts.shape}, expected ({F}, V, 3)",
                         getattr(seq, "path", None))
    valid = np.ones(F, bool) if valid is None else np.asarray(valid, bool).reshape(F)
    bad = valid & ~np.isfinite(verts).all(axis=(1, 2))
    if bad.any():
        raise InputError(f"{side}_verts: non-finite vertices in frame {int(np.flatnonzero(bad)[0])}",
                         getattr(seq, "path", None))
    verts = np.where(valid[:, None, None], verts, 0.0)
    return verts, (None if faces is None else np.asarray(faces, np.int64)), valid


def object_pose_inputs(seq: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arti (F,), rot (F,3), trans (F,3)) as float64; rejects non-finite poses."""
    arti = np.asarray(seq.object_arti, np.float64).reshape(-1)
    rot = np.asarray(seq.object_rot, np.float64).reshape(-1, 3)
    trans = np.asarray(seq.object_trans, np.float64).reshape(-1, 3)
    F = arti.shape[0]
    for name, a in (("object_rot", rot), ("object_trans", trans)):
        if a.shape[0] != F:
            raise InputError(f"{name}: {a.shape[0]} frames, expected {F}", getattr(seq, "path", None))
    for name, a in (("object_arti", arti), ("object_rot", rot), ("object_trans", trans)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"{name}: non-finite values", getattr(seq, "path", None))
    return arti, rot, trans


def check_scene_matches(seq: Sequence, scene: Scene) -> None:
    """Reject a sequence whose object or hand vertex counts differ from the scene's.

    Raises:
      InputError: naming the sequence file.
    """
    path = getattr(seq, "path", None)
    manifest = getattr(scene, "manifest", {}) or {}
    want = getattr(scene, "object_name", None) or manifest.get("object_name")
    have = str(seq.object)
    if want is not None and not _same_object(have, str(want), manifest):
        raise InputError(f"object {have!r} does not match the scene's object {want!r}", path)
    for side in SIDES:
        verts = getattr(seq, f"{side}_verts", None)
        n_scene = scene.num_hand_verts.get(side) if hasattr(scene, "num_hand_verts") else None
        if verts is None or n_scene is None:
            continue
        n = np.asarray(verts).shape[1]
        if int(n_scene) != n:
            raise InputError(f"{side}_verts: {n} vertices per frame, but the scene was built for "
                             f"{int(n_scene)}", path)


def _same_object(have: str, want: str, manifest: dict) -> bool:
    names = {want, want.removeprefix("builtin:")}
    src = manifest.get("object_source")
    if src:
        names |= {str(src), str(src).removeprefix("builtin:")}
    have_names = {have, have.removeprefix("builtin:"), Path(have).name}
    return bool(names & have_names)


# ---------------------------------------------------------------------------------------------
# compute_labels
# ---------------------------------------------------------------------------------------------

def _run_mjx(seq, scene, params, batch, device, progress, candidates="grid"):
    from egophi.sim import backend_mjx

    return backend_mjx.label_sequence(seq, scene, params=params, batch=batch, device=device,
                                      progress=progress, candidates=candidates)


def _run_mujoco(seq, scene, params, batch, device, progress, candidates="grid"):
    from egophi.sim import backend_mujoco

    return backend_mujoco.label_sequence(seq, scene, params=params, progress=progress,
                                         candidates=candidates)


def _run_reference(seq, scene, params, batch, device, progress, candidates="grid"):
    from egophi.sim import backend_mujoco

    obj = getattr(scene, "object", None) if scene is not None else None
    return backend_mujoco.label_sequence_reference(seq, params=params, progress=progress,
                                                   obj=obj)


# name -> (runner, needs a scene); runners return (dense arrays dict, backend meta dict)
BACKENDS: dict[str, tuple[Callable, bool]] = {
    "mjx": (_run_mjx, True),
    "mujoco": (_run_mujoco, True),
    "reference": (_run_reference, False),
}


def _default_params(scene):
    from egophi.sim.contact import ContactParams

    p = getattr(scene, "params", None) if scene is not None else None
    if p is None:
        return ContactParams()
    if isinstance(p, dict):
        names = {f.name for f in dataclasses.fields(ContactParams)}
        return ContactParams(**{k: v for k, v in p.items() if k in names})
    return p


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for pkg in ("egophi", "numpy", "jax", "mujoco", "mujoco-mjx"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    return out


def prepare_scene(seq: Sequence, scene: Scene | None, params: ContactParams | None = None,
                  needs_scene: bool = True, recull: bool = True,
                  progress: bool = False) -> tuple[Scene | None, ContactParams]:
    """The checks every labelling entry point runs before a backend; the scene and params to use.

    Checks that the sequence fits the scene (object, vertex counts), that `delta` does not
    exceed the scene's, that poses and valid hand vertices are finite, and that a culled scene
    covers the sequence (`egophi.sim.scene_guard`: else it is re-culled, or refused when
    `recull` is False).

    Returns:
      (scene, possibly the re-culled one; params, the given ones or the scene's).

    Raises:
      InputError: missing scene, a sequence that does not fit the scene, bad values.
    """
    if needs_scene and scene is None:
        raise InputError("labelling with a scene backend needs a scene (egophi-sim build-scene)")
    if scene is not None:
        check_scene_matches(seq, scene)
    if params is None:
        params = _default_params(scene)
    if needs_scene:
        scene_delta = float(_default_params(scene).delta)
        if float(params.delta) > scene_delta * (1 + 1e-9):
            raise InputError(f"delta {params.delta} m exceeds the scene's sphere radius "
                             f"{scene_delta} m: rebuild the scene")
    object_pose_inputs(seq)
    for side in SIDES:
        hand_inputs(seq, side)
    if needs_scene:
        from egophi.sim.scene_guard import scene_for_sequence

        scene = scene_for_sequence(seq, scene, recull=recull, progress=progress)
    return scene, params


def compute_labels(seq: Sequence, scene: Scene | None, backend: str = "mjx",
                   batch: int | None = None, device: str | None = None, progress: bool = True,
                   params: ContactParams | None = None, candidates: str = "grid",
                   recull: bool = True) -> Labels:
    """Label one sequence with the chosen backend.

    Hands that are absent from the scene, culled vertices and invalid frames get zero force, no
    contact and `+inf` distance.

    Args:
      seq: the sequence (DESIGN.md sequence file).
      scene: the scene built for `seq.object` (`load_scene`); may be None for `reference`.
      backend: "mjx", "mujoco" or "reference".
      batch: frames per jitted call (`mjx`); None chooses from free device memory.
      device: "cpu", "gpu" or "auto"/None (`mjx`).
      progress: show a tqdm bar with frames/s.
      params: contact parameters; default: the scene's (k, delta, tau), else `ContactParams()`.
        `delta` may not exceed the scene's delta (its grids are exact up to it).
      candidates: "grid" (exact candidate search, default) or "knn" (APPROXIMATE fast mode:
        MJX / C MuJoCo broad phase and the one-rings of the 8 nearest object vertices).
      recull: when `scene` was culled for other sequences and `seq` reaches hand vertices or
        pieces it dropped, re-cull it for `seq` (cached under `<scene>/recull/`, one log line);
        False: raise `InputError` instead. Never labels with a scene that does not cover `seq`.

    Returns:
      Dense `Labels` with `meta` filled in.

    Raises:
      InputError: unknown backend, missing scene, or a sequence that does not fit the scene.
    """
    if backend not in BACKENDS:
        raise InputError(f"unknown backend {backend!r} (choose from {', '.join(BACKENDS)})")
    runner, needs_scene = BACKENDS[backend]
    if needs_scene and scene is None:
        raise InputError(f"backend {backend!r} needs a scene (egophi-sim build-scene)")
    scene, params = prepare_scene(seq, scene, params, needs_scene=needs_scene, recull=recull,
                                  progress=progress)
    t0 = time.perf_counter()
    arrays, backend_meta = runner(seq, scene, params, batch, device, progress,
                                  candidates=candidates)
    seconds = time.perf_counter() - t0
    F = int(np.asarray(seq.object_arti).shape[0])
    manifest = getattr(scene, "manifest", {}) if scene is not None else {}
    meta = {
        "schema": SCHEMA,
        "units": {"force": "N", "dist": "m", "k": "N/m", "delta": "m", "tau": "m"},
        "k": float(params.spring_constant), "delta": float(params.delta),
        "tau": float(params.tau), "stiffness": float(getattr(params, "stiffness", np.nan)),
        "backend": backend,
        "object": str(seq.object),
        "num_frames": F,
        "decomposition": (manifest or {}).get("decomposition", (manifest or {}).get("coacd")),
        "versions": _versions(),
        "timing": {"seconds": round(seconds, 4), "frames_per_s": round(F / max(seconds, 1e-9), 2),
                   **backend_meta.pop("timing", {})},
        **backend_meta,
    }
    return Labels(**{k: arrays[k] for k in ARRAY_KEYS}, meta=meta)


# ---------------------------------------------------------------------------------------------
# Differentiable API (JAX; imported lazily so that this module stays light)
# ---------------------------------------------------------------------------------------------

def scene_arrays(scene: Scene, left_faces=None, right_faces=None, num_left_verts=None,
                 num_right_verts=None, num_near_verts: int = 8, device=None):
    """The scene on a JAX device, the first argument of `label_frames_jax`.

    See `egophi.sim.backend_mjx.make_scene_arrays`.
    """
    from egophi.sim.backend_mjx import make_scene_arrays

    return make_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                             num_near_verts=num_near_verts, device=device)


def label_frames_jax(scene_arrays, left_verts, right_verts, arti, rot, trans, k, delta,
                     tau: float = 0.0025, left_valid=None, right_valid=None,
                     max_zone: int | None = None) -> dict:
    """Differentiable labels of a batch of frames (JAX), usable under `jax.grad` / `jax.jit`.

    Gradients flow through the exact refinement: `*_force`, finite `*_dist` and
    `object_force` are differentiable in the hand vertices, `rot`, `trans`, `arti`, `k` and
    `delta`. The MJX broad phase and candidate selection are discrete, and so are the masks
    (`*_contact`, `object_contact`): no gradient. See `egophi.sim.backend_mjx.label_frames_jax`
    for shapes.
    """
    from egophi.sim import backend_mjx

    return backend_mjx.label_frames_jax(scene_arrays, left_verts, right_verts, arti, rot, trans,
                                        k, delta, tau, left_valid, right_valid, max_zone)
