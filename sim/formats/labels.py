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
from egophi.sim.formats.sequence import SIDES

# Schema 2 = schema 1 plus the optional equilibrium arrays (`EQ_VERTEX_GROUPS`, `EQ_FRAME_KEYS`,
# written by `egophi.sim.equilibrium.balance`); readers accept both.
SCHEMA = "egophi-labels/2"
READ_SCHEMAS = ("egophi-labels/1", "egophi-labels/2")
SPARSE_LAYOUT = "egophi-labels-sparse/2"
READ_LAYOUTS = ("egophi-labels-sparse/1", SPARSE_LAYOUT)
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


def empty_outputs(F: int, nv: dict, V_O: int) -> dict:
    """Dense label arrays of F frames (`nv`: side -> hand vertices, `V_O` object vertices):
    no force, no contact, +inf distance."""
    out = {}
    for s in SIDES:
        out.update(zip((f"{s}_force", f"{s}_contact", f"{s}_dist"), empty_hand(F, nv[s])))
    out["object_force"] = np.zeros((F, V_O, 3), np.float32)
    out["object_contact"] = np.zeros((F, V_O), bool)
    return out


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
                                     "meta": np.array(json.dumps(labels.meta, default=json_default))}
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
