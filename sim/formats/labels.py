"""Label container and the label file: `Labels`, the sparse on-disk layout, writer and reader.

On disk, labels are SPARSE (most vertices are far from the object): only the entries of
in-zone / in-contact / loaded vertices are stored, uncompressed, so writing never limits the
labelling speed; `read_labels` always returns dense arrays and also reads dense files.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.core.fileio import atomic_path, json_default
from egophi.sim.formats.label_schema import (
    ARRAY_KEYS,
    BY_KEY,
    MESHES,
    READ_LAYOUTS,
    READ_SCHEMAS,
    SCHEMA,
    SPARSE_LAYOUT,
    groups,
    of_mesh,
    per_frame,
    stored,
)

# Compatibility views of the schema for the equilibrium writer and `show`: sparse group ->
# (mesh, {key: (field, tail)}), and per-frame key -> (dtype, tail).
EQ_VERTEX_GROUPS = {g: (qs[0].mesh, {q.key: (q.field, q.tail) for q in qs})
                    for g, qs in groups(optional=True).items()}
EQ_FRAME_KEYS = {q.key: (q.dtype, q.tail) for q in per_frame()}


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
        return tuple(getattr(self, q.key) for q in of_mesh(side))

    def replace(self, **changes) -> Labels:
        return dataclasses.replace(self, **changes)


def empty_hand(num_frames: int, num_verts: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Labels of a hand that never touches: zero force, no contact, +inf distance."""
    return (np.zeros((num_frames, num_verts, 3), np.float32),
            np.zeros((num_frames, num_verts), bool),
            np.full((num_frames, num_verts), np.inf, np.float32))


def empty_outputs(F: int, nv: dict, V_O: int) -> dict:
    """Dense label arrays of F frames (`nv`: side -> hand vertices, `V_O` object vertices):
    every quantity at its fill (no force, no contact, +inf distance)."""
    sizes = {**nv, "object": V_O}
    return {q.key: np.full((F, sizes[q.mesh], *q.tail), q.fill, q.dtype)
            for q in (BY_KEY[k] for k in ARRAY_KEYS)}


# ---------------------------------------------------------------------------------------------
# Label file
# ---------------------------------------------------------------------------------------------

def _flat_index_dtype(size: int):
    return np.int32 if size < 2**31 - 1 else np.int64


def _sparse_group(group: str, quantities, arrays: dict) -> dict[str, np.ndarray]:
    """The on-disk arrays of one sparse group: shape, flat index, values of each quantity."""
    values = {q.field: np.asarray(arrays[q.key]) for q in quantities}
    F, V = next(iter(values.values())).shape[:2]
    index_by = quantities[0].index_by
    keep = np.zeros((F, V), bool)
    for q in quantities:
        if index_by is None or q.field == index_by:
            keep |= stored(q, values[q.field])
    idx = np.flatnonzero(keep).astype(_flat_index_dtype(F * V))
    out = {f"{group}_shape": np.array([F, V], np.int64), f"{group}_index": idx}
    for q in quantities:
        out[f"{group}_{q.field}_values"] = values[q.field].reshape(-1, *q.tail)[idx].astype(q.dtype)
    return out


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
                                     "meta": np.array(json.dumps(labels.meta, default=json_default))}
    dense = {k: getattr(labels, k) for k in ARRAY_KEYS}
    for group, quantities in groups(optional=False).items():
        arrays.update(_sparse_group(group, quantities, dense))
    arrays.update(_sparse_extra(labels.extra))
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as fh:  # a file handle keeps np.savez from appending ".npz"
            np.savez(fh, **arrays)
    return path


class SparseLabelWriter:
    """A label file written from batches of frames (streamed labelling: `label.driver.drive`'s
    sink): each batch is reduced to its sparse entries at once (`_sparse_group`, the schema's
    sparse rule), so memory grows with the entries kept, never with dense arrays of every
    frame. `close(meta)` writes the same file as `write_labels` of the dense labels, atomically.
    """

    def __init__(self, path: str | os.PathLike, num_frames: int, nv: dict, num_object_verts: int):
        self.path = Path(path)
        self.F, self.sizes = int(num_frames), {**dict(nv), "object": int(num_object_verts)}
        self.next = 0
        self.parts: dict[str, list[np.ndarray]] = {}

    def __call__(self, lo: int, hi: int, arrays: dict) -> None:
        """Add frames [lo, hi) (dense arrays of those frames), in frame order."""
        if lo != self.next or hi > self.F:
            raise ValueError(f"frames [{lo}, {hi}) out of order (next {self.next} of {self.F})")
        self.next = hi
        for group, quantities in groups(optional=False).items():
            V = self.sizes[quantities[0].mesh]
            for key, a in _sparse_group(group, quantities, arrays).items():
                if key == f"{group}_index":
                    a = a.astype(np.int64) + lo * V
                if key != f"{group}_shape":
                    self.parts.setdefault(key, []).append(a)

    def close(self, meta: dict) -> Path:
        """Write the file (every frame must have been added)."""
        if self.next != self.F:
            raise ValueError(f"only {self.next} of {self.F} frames were added")
        arrays: dict[str, np.ndarray] = {"layout": np.array(SPARSE_LAYOUT),
                                         "meta": np.array(json.dumps(meta, default=json_default))}
        for group, quantities in groups(optional=False).items():
            V = self.sizes[quantities[0].mesh]
            arrays[f"{group}_shape"] = np.array([self.F, V], np.int64)
            index = self.parts.get(f"{group}_index", [])
            arrays[f"{group}_index"] = (np.concatenate(index) if index else
                                        np.zeros(0, np.int64)).astype(_flat_index_dtype(self.F * V))
            for q in quantities:
                chunks = self.parts.get(f"{group}_{q.field}_values", [])
                arrays[f"{group}_{q.field}_values"] = (
                    np.concatenate(chunks) if chunks else np.zeros((0, *q.tail), q.dtype))
        with atomic_path(self.path, suffix=".npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        return self.path


def _sparse_extra(extra: dict) -> dict[str, np.ndarray]:
    """The on-disk keys of the optional (equilibrium) arrays."""
    unknown = sorted(k for k in extra if k not in BY_KEY or not BY_KEY[k].optional)
    if unknown:
        raise ValueError(f"unknown extra label arrays {unknown}")
    out = {q.key: np.asarray(extra[q.key]).astype(q.dtype) for q in per_frame() if q.key in extra}
    for group, quantities in groups(optional=True).items():
        if quantities[0].key in extra:
            out.update(_sparse_group(group, quantities, extra))
    return out


def _dense_extra(z: dict, arrays: dict, path) -> dict[str, np.ndarray]:
    """Read the optional arrays back (checking them against the labels' shapes)."""
    F = arrays[ARRAY_KEYS[0]].shape[0]
    out = {}
    for q in per_frame():
        if q.key in z:
            a = np.asarray(z[q.key])
            if a.shape != (F, *q.tail):
                raise InputError(f"key {q.key}: shape {a.shape}, expected {(F, *q.tail)}", path)
            out[q.key] = a.astype(q.dtype)
    for group, quantities in groups(optional=True).items():
        if f"{group}_shape" not in z:
            continue
        dense = _densify(z, group, path, quantities)
        want = arrays[of_mesh(quantities[0].mesh)[0].key].shape[:2]
        for q in quantities:
            if dense[q.field].shape[:2] != want:
                raise InputError(f"key {group}_shape: {dense[q.field].shape[:2]}, expected {want}",
                                 path)
            if not np.all(np.isfinite(dense[q.field])):
                raise InputError(f"key {group}_{q.field}_values: non-finite values", path)
            out[q.key] = dense[q.field]
    return out


def _need(z: dict, key: str, path) -> np.ndarray:
    if key not in z:
        raise InputError(f"not a label file: missing key {key!r}", path)
    return z[key]


def _densify(z: dict, prefix: str, path, quantities) -> dict[str, np.ndarray]:
    shape = _need(z, f"{prefix}_shape", path)
    idx = _need(z, f"{prefix}_index", path)
    if shape.shape != (2,) or not np.issubdtype(shape.dtype, np.integer) or np.any(shape < 0):
        raise InputError(f"key {prefix}_shape: expected 2 non-negative integers, got {shape!r}", path)
    F, V = (int(s) for s in shape)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer) or (
            idx.size and (idx.min() < 0 or idx.max() >= F * V)):
        raise InputError(f"key {prefix}_index: expected flat indices in [0, {F * V})", path)
    out = {}
    for q in quantities:
        vals = _need(z, f"{prefix}_{q.field}_values", path)
        if vals.shape != (idx.size, *q.tail):
            raise InputError(f"key {prefix}_{q.field}_values: shape {vals.shape}, expected "
                             f"{(idx.size, *q.tail)}", path)
        dense = np.full((F * V, *q.tail), q.fill, q.dtype)
        dense[idx] = vals
        out[q.field] = dense.reshape(F, V, *q.tail)
    return out


def _dense_from_sparse(z: dict, path) -> dict[str, np.ndarray]:
    out = {}
    for group, quantities in groups(optional=False).items():
        dense = _densify(z, group, path, quantities)
        out.update({q.key: dense[q.field] for q in quantities})
    return out


def validate_label_arrays(arrays: dict[str, np.ndarray], path=None) -> None:
    """Check the keys, shapes, dtypes and values of dense label arrays (against the schema).

    Raises:
      InputError: naming `path` and the offending key.
    """
    F = None
    for key in ARRAY_KEYS:
        q, a = BY_KEY[key], _need(arrays, key, path)
        want = "(F,V" + "".join(f",{n}" for n in q.tail) + ")"
        if a.ndim != 2 + len(q.tail) or a.shape[2:] != q.tail:
            raise InputError(f"key {key}: shape {a.shape}, expected {want}", path)
        if q.dtype is bool and a.dtype != bool:
            raise InputError(f"key {key}: dtype {a.dtype}, expected bool", path)
        if q.dtype is not bool and not np.issubdtype(a.dtype, np.floating):
            raise InputError(f"key {key}: dtype {a.dtype}, expected float", path)
        if F is None:
            F = a.shape[0]
        elif a.shape[0] != F:
            raise InputError(f"key {key}: {a.shape[0]} frames, expected {F}", path)
        if q.dtype is not bool and np.isinf(q.fill):
            if np.any(np.isnan(a)):
                raise InputError(f"key {key}: NaN values", path)
        elif q.dtype is not bool and not np.all(np.isfinite(a)):
            raise InputError(f"key {key}: non-finite {q.field}s", path)
    for mesh in MESHES:
        first, *rest = of_mesh(mesh)
        for q in rest:
            if arrays[q.key].shape[:2] != arrays[first.key].shape[:2]:
                raise InputError(f"key {q.key}: shape {arrays[q.key].shape} does not match "
                                 f"{first.key} {arrays[first.key].shape}", path)


def read_labels(path: str | os.PathLike) -> Labels:
    """Read a label file (sparse or dense layout) into dense arrays.

    Args:
      path: a `.npz` written by `write_labels`, or a dense `.npz` with the DESIGN.md keys.

    Returns:
      `Labels` with float32 forces/distances and bool masks.

    Raises:
      InputError: unreadable file, missing key, bad shape/dtype or non-finite force.
    """
    from egophi.sim.core.fileio import load_npz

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
