"""Public stages of the exact `mjx` path, MJX style: pure functions over `FrameState`.

A batch of exact labels (`candidates="grid"`) is the composition

    label_batch = batched(scatter)(sa, ... batched(STAGES[0])(sa, initial_state(inputs)))

of the stages, in order (`STAGES`); all but the last are per frame (vmapped by `batched`):

1. `broad_phase`: hand vertices in the object frame, slot validity, the grid zone (`zone_of`:
   every kept vertex within the zone radius of the object or inside it), compaction of the
   zone to `max_zone` rows;
2. `candidates`: per part, the exact nearest triangle of each row from its grid
   (`part_nearest`), rows the grid cannot certify flagged;
3. `settle`: those rows of the whole batch brute-forced on the device (`settle_rows`; it runs
   on batched states);
4. `exact_query`: the nearest part, the sign by the object's rule, the outward normal, the
   closest point, face and barycentrics of each row, rows left unresolved, winding numbers;
5. `penalty`: the penalty law (`physics.contact.penalty_forces`) in the world frame;
6. `reactions`: Newton's third law onto the object vertices (`physics.contact.spread_reaction`);
7. `object_mask_stage`: the exact object contact masks of the whole batch, candidates packed
   across frames in tiles tested against every hand triangle (`label.object_mask.
   object_mask_batch`; it runs on batched states);

then `scatter` puts the rows back onto the hand vertices and adds the frame's flags. Each stage
takes the scene arrays and a state and returns a new state with its own part filled (pure, no
host round trip): `FrameInputs` -> `ZoneRows` -> `PartCandidates` -> `RowQuery` -> `RowForces`
-> `Reactions` -> `ObjectMask`, small pytrees whose fields say their shapes; the static sizes `max_zone` / `max_obj` are pytree metadata. `label_batch`
iterates over `STAGES` and `bench --breakdown` times the same tuple, so what is timed is what
labels. `label.backends.mjx.label_frames_jax` calls `label_batch`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from egophi.sim.core.rotation import axis_angle_to_matrix_jax
from egophi.sim.formats.label_schema import key_of
from egophi.sim.geometry import triangles as tg
from egophi.sim.geometry.mesh_check import AMBIGUOUS_BAND
from egophi.sim.geometry.tri_grid_jax import static_field
from egophi.sim.label.exact import (
    final_geometry,
    inside_part,
    part_nearest,
    pseudo_normals,
    scatter_rows,
    settle_rows,
    span_nearest,
    span_tri,
    to_part,
    winding_all,
    winding_rows,
    zone_of,
)
from egophi.sim.label.object_mask import object_mask_batch
from egophi.sim.physics import contact as _contact
from egophi.sim.physics import surface_query

_contact._register_pytrees()  # ContactParams (a FrameState field) is a pytree from here on


def _later():
    return dataclasses.field(default=None)


def _pytree(cls):
    return jax.tree_util.register_dataclass(dataclass(frozen=True)(cls))


@_pytree
class FrameInputs:
    """One frame's inputs (`label_batch`'s arguments; world frame)."""

    left_verts: jax.Array  # (V_L,3) left-hand vertices, m
    right_verts: jax.Array  # (V_R,3) right-hand vertices, m
    left_valid: jax.Array  # () bool, left hand present
    right_valid: jax.Array  # () bool, right hand present
    arti: jax.Array  # () hinge angle, rad
    rot: jax.Array  # (3,) object axis-angle
    trans: jax.Array  # (3,) object translation, m
    params: _contact.ContactParams  # the label law's k, delta, tau (leaves of shape ())


@_pytree
class ZoneRows:
    """`broad_phase`: the hands in the object frame and the zone rows (M = `zone_rows`)."""

    R: jax.Array  # (3,3) object rotation
    lv: jax.Array  # (V_L,3) left-hand vertices, object frame
    rv: jax.Array  # (V_R,3) right-hand vertices, object frame
    Ra: jax.Array  # (3,3) hinge rotation of the moving part
    idx: jax.Array  # (M,) int slot of each zone row (padding = num_slots)
    row_ok: jax.Array  # (M,) bool, a real row (not padding)
    p_zone: jax.Array  # (M,3) object-frame points of the rows
    num_zone: jax.Array  # () int32 vertices in the zone (> M: overflow)


@_pytree
class PartCandidates:
    """`candidates`: per part (tuples over parts, static part first) the exact nearest face."""

    p_stop: jax.Array  # (M,3) the rows, no gradient
    part_dist: tuple  # (M,) unsigned nearest distance per part
    part_face: tuple  # (M,) int nearest face per part
    part_tie: tuple  # (M,) bool, several faces of the part equally near
    part_deep: tuple  # (M,) bool, the row lies in an INSIDE leaf of the part's grid
    brute: jax.Array  # (M,) bool, the grid could not certify the row: `settle` brute-forces it


@_pytree
class RowQuery:
    """`exact_query`: the exact signed-distance query of each row (object frame)."""

    dist: jax.Array  # (M,) signed distance, m (+inf without a face)
    closest: jax.Array  # (M,3) closest surface point
    normal: jax.Array  # (M,3) outward object normal at it
    face: jax.Array  # (M,) int face holding it (-1: none)
    bary: jax.Array  # (M,3) its barycentrics (the reaction weights)
    unresolved: jax.Array  # (M,) bool, nearest to a face spanning the hinge (frame falls back)
    winding: jax.Array | None  # (M,) generalized winding number ("winding" rule only)


@_pytree
class RowForces:
    """`penalty`: the penalty law of each row (`physics.contact.penalty_forces`), world frame."""

    has_face: jax.Array  # (M,) bool, a real row with a face
    force: jax.Array  # (M,3) hand force, N
    contact: jax.Array  # (M,) bool, s < tau
    dist_out: jax.Array  # (M,) s where s < delta, else +inf


@_pytree
class Reactions:
    """`reactions`: Newton's third law on the object."""

    object_force: jax.Array  # (V_O,3) object vertex forces, N


@_pytree
class ObjectMask:
    """`object_mask_stage`: the exact object contact masks (batched states: leading B)."""

    object_contact: jax.Array  # (V_O,) bool
    num_obj: jax.Array  # () int mask slots used (candidates in whole tiles), summed over the hands
    obj_overflow: jax.Array  # () bool, the frame's candidates did not fit


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FrameState:
    """One frame on its way through the stages: `(scene arrays, state) -> state`, MJX style.

    `inputs` is given; each stage fills its own part (None = not computed yet): `broad_phase`
    -> `zone`, `candidates` -> `candidates`, `exact_query` -> `query`, `penalty` -> `forces`,
    `reactions` -> `reactions`, `object_mask_stage` -> `object_mask`. Static (pytree metadata):
    `max_zone` (zone rows), `max_obj` (object-mask tests per frame and hand, on average over the
    batch).
    """

    inputs: FrameInputs
    zone: ZoneRows | None = _later()
    candidates: PartCandidates | None = _later()
    query: RowQuery | None = _later()
    forces: RowForces | None = _later()
    reactions: Reactions | None = _later()
    object_mask: ObjectMask | None = _later()
    max_zone: int = static_field(default=1)
    max_obj: int = static_field(default=1)


def zone_rows(sa, max_zone: int) -> int:
    """M, the zone rows of a frame: `max_zone` clipped to [1, kept vertices]."""
    return max(1, min(int(max_zone), sa.num_slots))


def broad_phase(sa, st: FrameState) -> FrameState:
    """Object-frame points, slot validity, the grid zone, compaction to `max_zone` rows."""
    x = st.inputs
    R = axis_angle_to_matrix_jax(x.rot)
    lv = (x.left_verts - x.trans) @ R  # object frame, row vectors
    rv = (x.right_verts - x.trans) @ R
    pts = jnp.concatenate([lv[sa.kept_left], rv[sa.kept_right]], 0)  # (N,3)
    NL, N = sa.kept_left.shape[0], sa.num_slots
    slot_valid = jnp.concatenate([jnp.broadcast_to(x.left_valid, (NL,)),
                                  jnp.broadcast_to(x.right_valid, (N - NL,))])
    Ra = axis_angle_to_matrix_jax(sa.axis * x.arti)
    zone = slot_valid & zone_of(sa, sa.exact, jax.lax.stop_gradient(pts),
                                jax.lax.stop_gradient(Ra))
    num_zone = jnp.sum(zone).astype(jnp.int32)
    idx = jnp.nonzero(zone, size=zone_rows(sa, st.max_zone), fill_value=N)[0]
    return dataclasses.replace(st, zone=ZoneRows(
        R=R, lv=lv, rv=rv, Ra=Ra, idx=idx, row_ok=idx < N, p_zone=pts[jnp.minimum(idx, N - 1)],
        num_zone=num_zone))


def candidates(sa, st: FrameState) -> FrameState:
    """Per part the exact nearest triangle of each row (grid queries); rows the grid cannot
    certify flagged for `settle`."""
    z = st.zone
    p_stop = jax.lax.stop_gradient(z.p_zone)
    dists, faces, tied, deep, unc = part_nearest(sa, sa.exact, p_stop, z.row_ok, z.Ra)
    return dataclasses.replace(st, candidates=PartCandidates(
        p_stop=p_stop, part_dist=tuple(dists), part_face=tuple(faces), part_tie=tuple(tied),
        part_deep=tuple(deep), brute=unc))


def settle(sa, st: FrameState) -> FrameState:
    """The uncertain rows of the whole batch brute-forced on the device (`exact.settle_rows`:
    packed across frames, a loop until all are done; exact at any depth)."""
    c, z = st.candidates, st.zone
    B, M = c.brute.shape
    flat = lambda a: a.reshape((B * M,) + a.shape[2:])  # noqa: E731
    Ra = jnp.broadcast_to(jax.lax.stop_gradient(z.Ra)[:, None], (B, M, 3, 3))
    d, f, t = settle_rows(sa, sa.exact, flat(c.p_stop), flat(Ra), flat(c.brute),
                          [flat(a) for a in c.part_dist], [flat(a) for a in c.part_face],
                          [flat(a) for a in c.part_tie])
    back = lambda xs: tuple(a.reshape(B, M) for a in xs)  # noqa: E731
    return dataclasses.replace(st, candidates=dataclasses.replace(
        c, part_dist=back(d), part_face=back(f), part_tie=back(t)))


settle.on_batch = True  # `batched` runs it on the whole batch


def exact_query(sa, st: FrameState) -> FrameState:
    """Sign, normal, closest point, face, barycentrics of each row; unresolved rows; winding.

    A row whose nearest triangle is a face spanning both parts (it stretches with the hinge,
    so no template pseudo-normal holds for it) is unresolved (the frame falls back to the
    reference). A row where an equally close triangle of a part disagrees on the side
    (`inside_part` conflict) gets its side from the winding number of the whole posed object,
    on the device (`exact.winding_rows`), as the reference's inside test decides it. The
    chosen triangle is its part's nearest, the part by the coincident-surface tie rule
    (`physics.contact.tie_part`: the lowest part within TIE_BAND of the nearest distance; the distance
    stays the nearest's). Its geometry is differentiable in the rows and the hinge angle (the
    distance of a row whose part the tie switched is not).
    """
    ex, z, c = sa.exact, st.zone, st.candidates
    p, Ra, row_ok = z.p_zone, z.Ra, z.row_ok
    faces_np = sa.object_faces  # device copy: indexed by traced ids
    pseudo = pseudo_normals(ex)
    unresolved = jnp.zeros(row_ok.shape, bool)
    insides, conflicts = [], jnp.zeros(row_ok.shape, bool)
    if not ex.winding:
        for ga, mv, d, f, t, dp in zip(ex.grids, ex.grid_moving, c.part_dist, c.part_face,
                                       c.part_tie, c.part_deep):
            # the nearest triangle is exact within r_cap, in INSIDE leaves and when brute-forced;
            # elsewhere the part is farther than r_cap from p and p is outside it
            near = (d <= ga.r_cap) | c.brute | dp
            inside, conflict = inside_part(sa, ex, to_part(sa, c.p_stop, Ra, mv), d, f, t,
                                           near, pseudo)
            insides.append(inside)
            conflicts |= row_ok & conflict
    D = jnp.stack(c.part_dist)  # (P, M)
    bp, dmin = surface_query.tie_part(jnp, D)  # the coincident-surface tie rule (lowest part)
    switched = bp != jnp.argmin(D, 0)
    face = jnp.take_along_axis(jnp.stack(c.part_face), bp[None], 0)[0]
    face = jnp.where(jnp.isfinite(dmin), face, -1)
    if ex.num_span:
        d_span, _ = span_nearest(c.p_stop, span_tri(ex, sa, Ra))
        unresolved |= row_ok & (d_span <= dmin)
    moved = jnp.zeros(bp.shape, bool)
    for i, mv in enumerate(ex.grid_moving):
        if mv:
            moved |= bp == i
    pb = jnp.where(moved[:, None], to_part(sa, p, Ra, True), p)
    q, bary, _ = final_geometry(pb, ex.tri, face, pseudo, faces_np)
    u = pb - q
    r = tg.safe_norm(jnp, u)
    w = None
    if ex.winding:
        w = winding_all(sa, ex, c.p_stop, Ra)
        inside = w > 0.5
    else:
        inside = jnp.any(jnp.stack(insides), 0)
        inside = jnp.where(conflicts, winding_rows(sa, ex, c.p_stop, Ra, conflicts) > 0.5, inside)
    sign = jnp.where(inside, -1.0, 1.0).astype(p.dtype)
    fc = jnp.maximum(face, 0)
    t = ex.tri[fc]
    corners = (t[:, 0], t[:, 1], t[:, 2])
    normal = surface_query.outward_normal(jnp, u, r, sign, bary, fc, corners, pseudo, faces_np)
    bary = surface_query.reaction_bary(jnp, bary, *corners)
    normal = jnp.where(moved[:, None], normal @ Ra.T, normal)  # back to the object frame
    closest = jnp.where(moved[:, None], (q - sa.pivot) @ Ra.T + sa.pivot, q)
    found = (face >= 0) & row_ok
    r = jnp.where(switched, dmin, r)  # a tied part's face: the distance stays the nearest's
    dist = jnp.where(found, jnp.where(r <= surface_query.ON_SURFACE_EPS32, 0.0, sign * r), jnp.inf)
    zero3 = jnp.zeros_like(q)
    return dataclasses.replace(st, query=RowQuery(
        dist=dist, closest=jnp.where(found[:, None], closest, zero3),
        normal=jnp.where(found[:, None], normal, zero3), face=jnp.where(found, face, -1),
        bary=jnp.where(found[:, None], bary, zero3), unresolved=unresolved, winding=w))


def penalty(sa, st: FrameState) -> FrameState:
    """The penalty law of each row in the world frame (`physics.contact.penalty_forces`)."""
    del sa  # the law needs no scene arrays
    q = st.query
    normal_w = q.normal @ st.zone.R.T
    has_face = st.zone.row_ok & (q.face >= 0)
    force, contact, dist_out = _contact.penalty_forces(q.dist, normal_w, has_face,
                                                       st.inputs.params, jnp)
    return dataclasses.replace(st, forces=RowForces(
        has_face=has_face, force=jnp.where(has_face[:, None], force, 0.0),
        contact=contact & has_face, dist_out=jnp.where(has_face, dist_out, jnp.inf)))


def reactions(sa, st: FrameState) -> FrameState:
    """Newton's third law: in-contact hand forces onto the object vertices (barycentric)."""
    f, q = st.forces, st.query
    hand_force = jnp.where(f.contact[:, None], f.force, 0.0)
    obj_force = _contact.spread_reaction(hand_force[None], jnp.maximum(q.face, 0)[None],
                                         q.bary[None], sa.object_faces,
                                         sa.object_verts.shape[0], jnp)[0]
    return dataclasses.replace(st, reactions=Reactions(object_force=obj_force))


def object_mask_stage(sa, st: FrameState) -> FrameState:
    """The exact object contact masks of a batch of states (leading frame axis; not vmapped):
    `label.object_mask.object_mask_batch`, `max_obj` tests per frame and hand on average, each
    against every triangle of its hand (dense tiles, nothing left uncertain)."""
    faces_l, faces_r = sa.meshes.side_faces()
    x, z, q = st.inputs, st.zone, st.query
    hands = ((z.lv, x.left_valid, faces_l), (z.rv, x.right_valid, faces_r))
    obj_contact, num_obj, over = object_mask_batch(
        sa, sa.exact, hands, st.forces.contact, q.face, q.bary, x.params.tau, z.Ra, st.max_obj)
    return dataclasses.replace(st, object_mask=ObjectMask(
        object_contact=obj_contact, num_obj=num_obj, obj_overflow=over))


object_mask_stage.on_batch = True  # `batched` runs it on the whole batch

STAGES = (broad_phase, candidates, settle, exact_query, penalty, reactions, object_mask_stage)


def scatter(sa, st: FrameState) -> dict:
    """The labels of a finished state: rows back onto the hand vertices, and the frame flags.

    Returns:
      dict with left_/right_ `force (V,3)`, `contact (V,)`, `dist (V,)`, `object_force
      (V_O,3)`, `object_contact (V_O,)`, `overflow ()` (more zone rows or object candidates
      than the static sizes), `num_zone ()`, `num_obj ()`, `fallback ()` (recompute this
      frame with the exact reference), `ambiguous ()` (in-zone rows with |w - 1/2| < 0.3),
      `unresolved_rows ()` (why a frame falls back; the object mask never leaves one).
    """
    z, q, f, om = st.zone, st.query, st.forces, st.object_mask
    in_zone = f.has_face & jnp.isfinite(f.dist_out)
    ambiguous = (jnp.sum(in_zone & (jnp.abs(q.winding - 0.5) < AMBIGUOUS_BAND)).astype(jnp.int32)
                 if q.winding is not None else jnp.zeros((), jnp.int32))
    out = {key_of("object", "force"): st.reactions.object_force, key_of("object", "contact"): om.object_contact,
           "overflow": (z.num_zone > zone_rows(sa, st.max_zone)) | om.obj_overflow,
           "num_zone": z.num_zone, "num_obj": om.num_obj,
           "fallback": jnp.any(q.unresolved),
           "ambiguous": ambiguous,
           "unresolved_rows": jnp.sum(q.unresolved).astype(jnp.int32)}
    return scatter_rows(sa, z.idx, f.force, f.contact, f.dist_out, out)


def initial_state(left_verts, right_verts, left_valid, right_valid, arti, rot, trans,
                  params: _contact.ContactParams, max_zone: int, max_obj: int) -> FrameState:
    """The batched `FrameState` of B frames before the first stage: per-frame inputs with a
    leading axis B, `params` (scalar leaves) broadcast to (B,) so that `batched` vmaps it."""
    B = arti.shape[0]
    params = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (B,)), params)
    inputs = FrameInputs(left_verts=left_verts, right_verts=right_verts, left_valid=left_valid,
                         right_valid=right_valid, arti=arti, rot=rot, trans=trans, params=params)
    return FrameState(inputs=inputs, max_zone=int(max_zone), max_obj=int(max_obj))


def label_batch(sa, left_verts, right_verts, left_valid, right_valid, arti, rot, trans,
                params: _contact.ContactParams, max_zone: int, max_obj: int) -> dict:
    """Exact labels of B frames: `scatter` of the states after every stage of `STAGES`.

    Per-frame inputs have a leading axis B; `params` is a `ContactParams` of scalars (as
    `ContactParams.resolved()` gives). See `scatter` for the outputs (each with a leading B).
    """
    st = initial_state(left_verts, right_verts, left_valid, right_valid, arti, rot, trans,
                       params, max_zone, max_obj)
    with jax.named_scope("label_batch"):
        for stage in STAGES:
            st = batched(stage)(sa, st)
        return batched(scatter)(sa, st)


def batched(fn):
    """`fn(sa, state)` over a batch of states (vmapped, unless `fn.on_batch`; full float32
    matmuls, as `mjx.label_frames_jax` runs the stages), under `jax.named_scope(fn.__name__)`
    so that a profile reads as the list of stages. Not jitted."""

    def run(sa, st):
        with jax.named_scope(fn.__name__), jax.default_matmul_precision("highest"):
            if getattr(fn, "on_batch", False):
                return fn(sa, st)
            return jax.vmap(fn, in_axes=(None, 0))(sa, st)

    return run
