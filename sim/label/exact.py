"""Device kernels of the exact `mjx` path (`candidates="grid"`) and their arrays.

The stages that compose these kernels into labels are in `frame_stages` (`label_batch`,
called by `label.backends.mjx.label_frames_jax`). What the kernels do:

1. Zone (`zone_of`, `tri_grid` guarantee (1)): a kept hand vertex is refined iff its leaf is
   active in some part's grid (in that part's template frame), or it lies within the zone
   radius of a face spanning both parts. This finds every vertex within `r_cap` of the object
   and every vertex inside it, whatever a broad phase would say.
2. The refined vertices get the exact nearest triangle of every part (`part_nearest`:
   `geometry.tri_grid_jax.query_part`; the rows the grid cannot certify, of the whole batch,
   brute-forced by `settle_rows`) and of the spanning faces (`span_nearest`).
3. Sign (`mesh_check`): "pseudonormal": inside iff some part's nearest feature (within r_cap)
   says so (`inside_part`); where an equally close triangle of a part says otherwise (folded or
   coincident sheets, parts welded at a seam) the winding number of the whole posed object
   decides, on the device (`winding_rows`); "winding": exact solid-angle sum over every
   triangle (`winding_all`), inside iff w > 1/2.
4. The scatter of refined rows back onto the hand vertices (`scatter_rows`); the exact
   object mask is `object_mask` (a batch-level stage).
Rows nearest to a face spanning the hinge raise the frame's `fallback` flag: the driver
recomputes those frames with the exact reference.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from egophi.sim.formats.label_schema import of_mesh
from egophi.sim.formats.sequence import SIDES
from egophi.sim.geometry import triangles as tg
from egophi.sim.geometry.tri_grid_jax import (
    active,
    brute_nearest,
    map_chunks,
    query_part,
    static_field,
    winding_numbers,
)
from egophi.sim.physics import surface_query

ROW_CHUNK = 256  # refined rows per sequential step (bounds the temporaries per frame)
SPAN_SLACK = 1e-5  # m beyond r_cap within which a spanning face puts a vertex in the zone


@dataclass(frozen=True)
class ZoneCover:
    """Host data of the zone's upper bound (`label.inputs.zone_row_counts`): per grid its
    `geometry.tri_grid.ActiveCover` and moving flag, and the spanning faces' zone radius."""

    covers: tuple
    moving: tuple
    r_span: float


@functools.partial(jax.tree_util.register_dataclass)
@dataclass(frozen=True)
class ExactArrays:
    """Device arrays of the exact path (template frame).

    Attributes:
      grids: one `GridArrays` per rigid part (static part first).
      tri: (T, 3, 3) template triangle corners.
      face_normal, edge_normal, vert_normal: template pseudo-normals (T,3), (T,3,3), (V,3),
        computed on the welded mesh.
      part_faces: per grid, (T_p,) int32 its non-degenerate faces (device brute force).
      span: (S,) int32 faces spanning both parts (tested directly), S >= 1 (-1 padded).
      hand_edge_bad, hand_vert_bad: per side (left, right), (T_H, 3) / (V_H,) bool open or
        non-manifold hand features (the object mask's winding-number test).
      r_cap: () zone radius of the grids, m.
      grid_moving: per grid, the part hangs on the hinge (static).
      winding: sign by winding number (static).
      num_span: spanning faces (static).
    """

    grids: tuple
    part_faces: tuple
    tri: jax.Array
    face_normal: jax.Array
    edge_normal: jax.Array
    vert_normal: jax.Array
    span: jax.Array
    hand_edge_bad: tuple
    hand_vert_bad: tuple
    r_cap: jax.Array
    grid_moving: tuple = static_field(default=())
    winding: bool = static_field(default=False)
    num_span: int = static_field(default=0)


def pseudo_normals(ex: ExactArrays) -> surface_query.PseudoNormals:
    return surface_query.PseudoNormals(face=ex.face_normal, edge=ex.edge_normal, vert=ex.vert_normal)


def span_tri(ex, sa, Ra):
    """(S, 3, 3) spanning faces posed in the object frame (corners move with their part)."""
    f = sa.object_faces[jnp.maximum(ex.span, 0)]
    v = sa.object_verts[f]  # (S, 3, 3)
    moved = (v - sa.pivot) @ Ra.T + sa.pivot
    return jnp.where(sa.vert_moving[f][..., None], moved, v)


def span_nearest(points, tri):
    """Nearest of a few triangles by brute force: (dist (M,), local index (M,))."""
    M = points.shape[0]
    p = jnp.broadcast_to(points[:, None], (M, tri.shape[0], 3))
    q, _ = tg.closest_point_project_xp(jnp, p, tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    d2 = tg._dot(jnp, p - q, p - q)
    j = jnp.argmin(d2, 1)
    return jnp.sqrt(jnp.take_along_axis(d2, j[:, None], 1)[:, 0]), j


def final_geometry(points_part, tri, face, pseudo, faces_np):
    """Closest point, barycentrics, feature pseudo-normal of each row's chosen triangle."""
    fc = jnp.maximum(face, 0)
    t = tri[fc]
    q, bary = tg.closest_point_project_xp(jnp, points_part, t[:, 0], t[:, 1], t[:, 2])
    pn = surface_query._feature_pseudonormal(jnp, bary, fc, pseudo, faces_np)
    return q, bary, pn


def to_part(sa, x, Ra, moving: bool):
    """Object frame -> template frame of a part (row vectors; the hinge inverted)."""
    return (x - sa.pivot) @ Ra + sa.pivot if moving else x


def part_nearest(sa, ex: ExactArrays, pstop, row_ok, Ra):
    """Per part: exact (dist, face, tie face) of each row by its grid; rows left uncertain.

    A row the grid cannot certify (certificate, OVERFLOW) is flagged uncertain; `settle_rows`
    brute-forces every such row of the batch afterwards.
    """
    found = [map_chunks(lambda x, ga=ga: query_part(ga, ex.tri, x), ROW_CHUNK,
                        to_part(sa, pstop, Ra, mv)) for ga, mv in zip(ex.grids, ex.grid_moving)]
    unc = row_ok & jnp.any(jnp.stack([r[2] for r in found]), 0)
    dists = [r[0] for r in found]
    faces = [r[1] for r in found]
    tied = [r[4] for r in found]
    deep = [r[5] for r in found]  # leaf entirely inside the part (deeper than r_cap: uncertain)
    return dists, faces, tied, deep, unc


BRUTE_CHUNK = 2048  # uncertain rows of a batch brute-forced per step of `settle_rows`


def settle_rows(sa, ex: ExactArrays, p, Ra, need, dists, faces, tied):
    """Every uncertain row of a batch, brute-forced over every face of every part (exact at
    any depth): the rows `need` of all frames packed into one list, `BRUTE_CHUNK` per step of a
    loop that runs until all are done. No budget and no second pass: the work is the number of
    uncertain rows times the faces.

    Args:
      p: (N, 3) rows of the batch in the object frame (stop-gradient); Ra: (N, 3, 3) each row's
        hinge rotation; need: (N,) bool; dists, faces, tied: per part (N,) grid results.

    Returns:
      (dists, faces, tied) per part, the rows `need` replaced by the brute force's.
    """
    N = p.shape[0]
    R = min(BRUTE_CHUNK, N)
    order, n = _packed(need)

    def body(carry):
        j, dists, faces, tied = carry
        idx = _chunk(order, n, j, R)
        ic = jnp.minimum(idx, N - 1)
        pts, Rr = p[ic], Ra[ic]

        def put(a, v):
            return a.at[idx].set(v, mode="drop")  # idx == N: no row (dropped, no copy)

        out = [], [], []
        for i, (ids, mv) in enumerate(zip(ex.part_faces, ex.grid_moving)):
            pp = jnp.einsum("mi,mij->mj", pts - sa.pivot, Rr) + sa.pivot if mv else pts
            for acc, old, new in zip(out, (dists[i], faces[i], tied[i]),
                                     brute_nearest(pp, ex.tri, ids)):
                acc.append(put(old, new))
        return (j + 1, *(tuple(a) for a in out))

    _, dists, faces, tied = jax.lax.while_loop(
        lambda c: c[0] * R < n, body, (jnp.zeros_like(n), tuple(dists), tuple(faces),
                                       tuple(tied)))
    return list(dists), list(faces), list(tied)


def inside_part(sa, ex, pp, d, f, tie, near, pseudo):
    """(inside, conflict): the part's closest feature says inside; an equally close triangle
    says otherwise (folded or coincident sheets: the reference's inside test decides)."""
    q, _, pn = final_geometry(pp, ex.tri, f, pseudo, sa.object_faces)
    inside = tg._dot(jnp, pp - q, pn) < 0
    q2, _, pn2 = final_geometry(pp, ex.tri, tie, pseudo, sa.object_faces)
    conflict = (tie >= 0) & ((tg._dot(jnp, pp - q2, pn2) < 0) != inside)
    return inside & near & (f >= 0), conflict & near


def winding_all(sa, ex, p, Ra):
    """Winding number of the whole object at the current articulation (part frames)."""
    faces = sa.object_faces
    moving_face = sa.face_moving
    pm = (p - sa.pivot) @ Ra + sa.pivot
    # static and moving faces, each in its own frame; spanning faces posed
    w_static = winding_numbers(p, jnp.where((~moving_face)[:, None, None], ex.tri, 0.0))
    w_moving = winding_numbers(pm, jnp.where(moving_face[:, None, None], ex.tri, 0.0))
    w = w_static + w_moving
    if ex.num_span:
        is_span = jnp.zeros(faces.shape[0], bool).at[jnp.maximum(ex.span, 0)].set(ex.span >= 0)
        # the spanning faces were counted as rigid above: replace them by their posed shape
        w = w - winding_numbers(p, jnp.where((is_span & ~moving_face)[:, None, None], ex.tri, 0.0))
        w = w - winding_numbers(pm, jnp.where((is_span & moving_face)[:, None, None], ex.tri, 0.0))
        w = w + winding_numbers(p, span_tri(ex, sa, Ra))
    return w


def _packed(need):
    """(order, n): the row ids with `need` first, in row order (one stable sort), and how many."""
    return jnp.argsort(~need, stable=True).astype(jnp.int32), jnp.sum(need, dtype=jnp.int32)


def _chunk(order, n, j, size: int):
    """Row ids of step `j` of a loop over the `n` packed rows, `size` per step; the row count
    (out of range: dropped by the scatters) past the end."""
    pos = j * size + jnp.arange(size, dtype=jnp.int32)
    N = order.shape[0]
    return jnp.where(pos < n, order[jnp.minimum(pos, N - 1)], N)


WIND_ROWS = 16  # rows per step of the on-device inside test of rows whose features disagree


def winding_rows(sa, ex, p, Ra, need):
    """(M,) winding number of the whole posed object (`winding_all`) at the rows `need`, 0
    elsewhere: the inside test of rows whose nearest features disagree on the side (the
    reference's inside test, on the device). `WIND_ROWS` compacted rows per step of a loop that
    runs until every such row is done: no budget, no host fallback. Discrete use only (the
    inputs are stop-gradient)."""
    p, Ra = jax.lax.stop_gradient(p), jax.lax.stop_gradient(Ra)
    M = p.shape[0]
    K = min(WIND_ROWS, M)
    order, n = _packed(need)

    def body(carry):
        j, w = carry
        idx = _chunk(order, n, j, K)
        wk = winding_all(sa, ex, p[jnp.minimum(idx, M - 1)], Ra)
        return j + 1, w.at[idx].set(wk, mode="drop")

    # the carry varies like the rows (shard_map types the loop's carry by that)
    _, w = jax.lax.while_loop(lambda c: c[0] * K < n, body, (jnp.zeros_like(n),
                                                             jnp.zeros_like(p[:, 0])))
    return w


def zone_of(sa, ex: ExactArrays, pts, Ra):
    """(N,) bool: kept vertices the grids (or spanning faces) put in the zone."""
    zone = jnp.zeros(pts.shape[:1], bool)
    for ga, mv in zip(ex.grids, ex.grid_moving):
        pp = (pts - sa.pivot) @ Ra + sa.pivot if mv else pts
        zone |= active(ga, pp)
    if ex.num_span:
        st = span_tri(ex, sa, Ra)
        zone |= span_nearest(pts, st)[0] <= ex.r_cap + SPAN_SLACK
    return zone


def scatter_rows(sa, idx, force, contact, dist, out: dict) -> dict:
    """Refined rows (slot ids `idx`, padding = num_slots) back onto both hands' vertices:
    `out` gains left_/right_ `force (V,3)`, `contact (V,)`, `dist (V,)` (+inf elsewhere)."""
    N, NL = sa.num_slots, sa.kept_left.shape[0]
    rows = {"force": force, "contact": contact, "dist": dist}

    def dtype(q):
        return bool if q.dtype is bool else rows[q.field].dtype

    slots = {q.field: jnp.full((N + 1, *q.tail), q.fill, dtype(q)).at[idx].set(rows[q.field])[:N]
             for q in of_mesh(SIDES[0])}
    for side, kept, sl, V in ((SIDES[0], sa.kept_left, slice(0, NL), sa.num_left_verts),
                              (SIDES[1], sa.kept_right, slice(NL, N), sa.num_right_verts)):
        for q in of_mesh(side):
            out[q.key] = jnp.full((V, *q.tail), q.fill, dtype(q)).at[kept].set(slots[q.field][sl])
    return out


# ---------------------------------------------------------------------------------------------
# Host-side preparation
# ---------------------------------------------------------------------------------------------

def _hand_arrays(faces, num_verts: int):
    """(edge_bad, vert_bad) of one hand's faces (placeholders without a hand)."""
    if faces is None or len(faces) == 0:
        return np.zeros((1, 3), bool), np.zeros(1, bool)
    faces = np.asarray(faces, np.int64)
    topo = tg.mesh_topology(faces, max(int(num_verts), int(faces.max()) + 1))
    edge_bad, vert_bad, _ = tg.ambiguous_features(faces, topo, np.ones(len(faces), bool))
    return edge_bad, vert_bad


def make_exact_arrays(obj, r_cap: float, hand_faces: dict, num_hand_verts: dict, device=None,
                      cache_dir=None, use_cache: bool = True) -> tuple[ExactArrays, dict]:
    """`ExactArrays` of an object and the sequence's hand topology, and a build report.

    Args:
      obj: `ArticulatedObject`.
      r_cap: zone radius the grids are exact for, m (the scene's delta).
      hand_faces: side -> (T, 3) faces or None; num_hand_verts: side -> V.
      device: `jax.Device`.
      cache_dir, use_cache: grid cache (`geometry.tri_grid.build_object_grids`).

    Returns:
      (arrays on `device`, {"sign_rule", "mesh_problems", "grids": [GridStats as dicts]}).
    """
    from egophi.sim.geometry import tri_grid_build
    from egophi.sim.geometry.mesh_check import analyze_object
    from egophi.sim.geometry.tri_grid import active_cover
    from egophi.sim.geometry.tri_grid_jax import put_grid

    report = analyze_object(obj)
    grids, stats = tri_grid_build.build_object_grids(obj, r_cap, report.rule, cache_dir=cache_dir,
                                               use_cache=use_cache)
    verts = np.asarray(obj.verts, np.float64)
    faces = np.asarray(obj.faces, np.int64)
    pseudo = surface_query.mesh_pseudonormals(verts, faces)
    span = np.flatnonzero(obj.spanning_faces)
    to = functools.partial(jax.device_put, device=device)
    f32 = lambda a: to(jnp.asarray(np.asarray(a, np.float32)))  # noqa: E731
    i32 = lambda a: to(jnp.asarray(np.asarray(a, np.int32)))  # noqa: E731
    hands = [_hand_arrays(hand_faces.get(s), num_hand_verts.get(s, 0)) for s in SIDES]
    part_faces = []
    for g in grids:
        ids = np.unique(g.groups[g.groups >= 0])
        part_faces.append(i32(ids if len(ids) else np.full(1, -1)))
    moving = [bool(g.part == 1) for g in grids]
    ex = ExactArrays(
        grids=tuple(put_grid(g, device=device) for g in grids), part_faces=tuple(part_faces),
        tri=f32(verts[faces]), face_normal=f32(pseudo.face), edge_normal=f32(pseudo.edge),
        vert_normal=f32(pseudo.vert), span=i32(span if len(span) else np.full(1, -1)),
        hand_edge_bad=tuple(to(jnp.asarray(h[0])) for h in hands),
        hand_vert_bad=tuple(to(jnp.asarray(h[1])) for h in hands), r_cap=f32(r_cap),
        grid_moving=tuple(moving), winding=report.rule == "winding",
        num_span=int(len(span)))
    info = {"sign_rule": report.rule, "mesh_problems": list(report.problems),
            "grids": [dataclasses.asdict(s) for s in stats],
            "zone_cover": ZoneCover(covers=tuple(active_cover(g) for g in grids),
                                    moving=tuple(moving), r_span=float(r_cap) + SPAN_SLACK)}
    return ex, info
