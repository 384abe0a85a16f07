"""The label schema: every label quantity declared once, with its shape, dtype, unit and sparse rule.

The label file's writer and reader, the dense empty arrays, the validation (`formats.labels`),
the device scatter of the exact path and the learner's data reader take their keys, shapes,
dtypes and fills from `QUANTITIES`. A new quantity is one `Quantity` here plus the stage that
computes it.

On disk (sparse layout) the per-vertex quantities of one `group` share a flat index over
(F, V): `<group>_shape (2,)`, `<group>_index (K,)`, and `<group>_<field>_values (K, *tail)` per
quantity. A vertex is stored where any quantity of its group differs from its fill (a group
with `index_by` is indexed by that one quantity alone). Per-frame quantities (`mesh` None) are
stored dense, `(F, *tail)`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egophi.sim.formats.sequence import SIDES

SCHEMA_VERSION = 2  # 2 = 1 + the optional equilibrium quantities (`egophi-sim balance`)
SCHEMA = f"egophi-labels/{SCHEMA_VERSION}"
READ_SCHEMAS = tuple(f"egophi-labels/{v}" for v in range(1, SCHEMA_VERSION + 1))
SPARSE_LAYOUT = "egophi-labels-sparse/2"
READ_LAYOUTS = ("egophi-labels-sparse/1", SPARSE_LAYOUT)
MESHES = (*SIDES, "object")


@dataclass(frozen=True)
class Quantity:
    """One label array of a sequence.

    Attributes:
      key: dense name (`Labels` attribute, or `Labels.extra` key when `optional`).
      mesh: whose vertices: "left" | "right" | "object" -> `(F, V, *tail)`; None: per frame,
        `(F, *tail)`.
      field: name inside its sparse group (`<group>_<field>_values` on disk).
      tail: trailing shape.
      dtype: stored dtype.
      unit: SI unit ("" for masks, flags and counts).
      fill: value of a vertex that is not stored (far from the object).
      since: schema version that added it.
      optional: written only by some commands (`Labels.extra`).
      group: sparse group on disk (default: `mesh`).
      index_by: the group's index is the rows where this field differs from its fill.
      doc: one line.
    """

    key: str
    mesh: str | None
    field: str
    tail: tuple[int, ...]
    dtype: type
    unit: str
    fill: float | bool
    since: int = 1
    optional: bool = False
    group: str | None = None
    index_by: str | None = None
    doc: str = ""

    @property
    def sparse_group(self) -> str | None:
        return self.group or self.mesh


def _hand(field, tail, dtype, unit, fill, doc):
    return tuple(Quantity(f"{s}_{field}", s, field, tail, dtype, unit, fill, doc=doc)
                 for s in SIDES)


def _eq_hand(field, tail, doc):
    return tuple(Quantity(f"{s}_force_eq{field and '_' + field}", s, field or "force", tail,
                          np.float32, "N", 0.0, since=2, optional=True, group=f"{s}_eq",
                          index_by="force", doc=doc) for s in SIDES)


QUANTITIES: tuple[Quantity, ...] = (
    *_hand("force", (3,), np.float32, "N", 0.0, "masked penalty force on each hand vertex"),
    *_hand("contact", (), bool, "", False, "hand contact mask (s < tau)"),
    *_hand("dist", (), np.float32, "m", np.inf, "signed distance where below delta, else +inf"),
    Quantity("object_force", "object", "force", (3,), np.float32, "N", 0.0,
             doc="reaction forces on the object vertices (Newton's third law)"),
    Quantity("object_contact", "object", "contact", (), bool, "", False,
             doc="object contact mask"),
    # schema 2: equilibrium labels (`egophi-sim balance`, docs/EQUILIBRIUM.md)
    *_eq_hand("", (3,), "equilibrium force on each hand vertex"),
    *_eq_hand("normal", (), "its normal component"),
    *_eq_hand("tangent", (), "its tangential magnitude"),
    Quantity("support_force_eq", "object", "force", (3,), np.float32, "N", 0.0, since=2,
             optional=True, group="support_eq", index_by="force",
             doc="table support force on the object vertices"),
    Quantity("eq_scale", None, "eq_scale", (), np.float32, "", 0.0, since=2, optional=True,
             doc="per frame: scale of the penalty forces the solver kept"),
    Quantity("eq_residual", None, "eq_residual", (6,), np.float32, "N, N m", 0.0, since=2,
             optional=True, doc="per frame: wrench left unbalanced"),
    Quantity("eq_wrench", None, "eq_wrench", (6,), np.float32, "N, N m", 0.0, since=2,
             optional=True, doc="per frame: wrench the object's motion needs"),
    Quantity("eq_com", None, "eq_com", (3,), np.float32, "m", 0.0, since=2, optional=True,
             doc="per frame: the object's centre of mass"),
    Quantity("eq_feasible", None, "eq_feasible", (), bool, "", False, since=2, optional=True,
             doc="per frame: the solver balanced the wrench"),
    Quantity("eq_status", None, "eq_status", (), np.int8, "", 0, since=2, optional=True,
             doc="per frame: solver status code"),
)

BY_KEY: dict[str, Quantity] = {q.key: q for q in QUANTITIES}
# the arrays every label file holds, in the order `Labels` lists them
ARRAY_KEYS: tuple[str, ...] = tuple(q.key for q in QUANTITIES if not q.optional)


# the per-frame equilibrium arrays a reader looks up by name
EQ_STATUS, EQ_WRENCH = BY_KEY["eq_status"].key, BY_KEY["eq_wrench"].key
EQ_SCALE, EQ_RESIDUAL, EQ_COM, EQ_FEASIBLE = (BY_KEY[k].key for k in (
    "eq_scale", "eq_residual", "eq_com", "eq_feasible"))


def key_of(mesh: str | None, field: str, optional: bool = False) -> str:
    """The dense key of `mesh`'s quantity `field` (per-frame quantities: `mesh` None)."""
    for q in QUANTITIES:
        if q.mesh == mesh and q.field == field and q.optional == optional:
            return q.key
    raise KeyError(f"no label quantity {field!r} of {mesh!r} (optional={optional})")


def of_mesh(mesh: str, optional: bool = False) -> tuple[Quantity, ...]:
    """The required (or the optional) per-vertex quantities of one mesh, in declaration order."""
    return tuple(q for q in QUANTITIES if q.mesh == mesh and q.optional == optional)


def groups(optional: bool) -> dict[str, tuple[Quantity, ...]]:
    """Sparse group -> its quantities (required groups: one per mesh, in `MESHES` order)."""
    out: dict[str, list[Quantity]] = {}
    order = [q for m in MESHES for q in of_mesh(m, optional)]
    for q in order:
        out.setdefault(q.sparse_group, []).append(q)
    return {g: tuple(qs) for g, qs in out.items()}


def per_frame() -> tuple[Quantity, ...]:
    return tuple(q for q in QUANTITIES if q.mesh is None)


def stored(q: Quantity, values: np.ndarray) -> np.ndarray:
    """(F, V) bool: where `values` of quantity `q` differ from its fill (the sparse rule)."""
    if q.dtype is bool:
        keep = values.astype(bool)
    elif np.isinf(q.fill):
        keep = np.isfinite(values)
    else:
        keep = values != q.fill
    if not q.tail:
        return keep
    keep = keep.reshape(keep.shape[:2] + (int(np.prod(keep.shape[2:])),))
    out = keep[..., 0].copy()  # an OR over the few tail columns: numpy's `any` over a short
    for j in range(1, keep.shape[2]):  # last axis is ~10x slower (the label writer's hot spot)
        out |= keep[..., j]
    return out
