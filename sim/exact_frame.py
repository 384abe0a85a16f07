"""Exact labels of one frame on the device: grid zone, exact nearest triangles, sign, forces.

The `mjx` backend's default path (`candidates="grid"`), vmapped over frames by
`backend_mjx.label_frames_jax`. Per frame:

1. Zone (`tri_grid` guarantee (1)): a kept hand vertex is refined iff its leaf is active in
   some part's grid (in that part's template frame), or it lies within the zone radius of a
   face spanning both parts. This finds every vertex within `r_cap` of the object and every
   vertex inside it, whatever a broad phase would say.
2. The refined vertices (compacted to `max_zone` rows) get the exact nearest triangle of every
   part (`tri_grid_jax.query_part`) and of the spanning faces; the nearest overall is kept.
3. Sign (`mesh_check`): "pseudonormal": inside iff some part's nearest feature (within r_cap)
   says so; "winding": exact solid-angle sum over every triangle, inside iff w > 1/2.
4. Normal: outward face normal for a face-interior closest point, the feature's pseudo-normal
   on edges and corners while |s| <= FEATURE_EPS, else sign(s) (p - c) / |p - c|.
5. Penalty forces, Newton's third law, and the exact object mask (`hand_mask`).
Rows whose certificate fails, OVERFLOW leaves and uncertain object vertices raise the
frame's `fallback` flag: the driver recomputes those frames with the exact reference.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from egophi.sim import _trigeom as tg
from egophi.sim import contact as _contact
from egophi.sim.sequence import SIDES
from egophi.sim.tri_grid_jax import active, brute_nearest, map_chunks, query_part, winding_numbers

ROW_CHUNK = 256  # refined rows per sequential step (bounds the temporaries per frame)
MASK_CHUNK = 128  # object vertices per step of the exact mask
FAR_CHUNK = 256  # object vertices per step of the far-field test


def _static(**kw):
    return dataclasses.field(metadata={"static": True}, **kw)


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
      hand_clusters: per side (left, right), (K, S_H) int32 clusters of that hand's faces.
      hand_edge_bad, hand_vert_bad: per side, (T_H, 3) / (V_H,) bool open hand features.
      r_cap: () zone radius of the grids, m.
      hand_open: per side, the hand has open or non-manifold features (static).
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
    hand_clusters: tuple
    hand_edge_bad: tuple
    hand_vert_bad: tuple
    r_cap: jax.Array
    hand_open: tuple = _static(default=(True, True))
    grid_moving: tuple = _static(default=())
    winding: bool = _static(default=False)
    num_span: int = _static(default=0)


def _pseudo(ex: ExactArrays) -> _contact.PseudoNormals:
    return _contact.PseudoNormals(face=ex.face_normal, edge=ex.edge_normal, vert=ex.vert_normal)


def _span_tri(ex, sa, Ra):
    """(S, 3, 3) spanning faces posed in the object frame (corners move with their part)."""
    f = sa.object_faces[jnp.maximum(ex.span, 0)]
    v = sa.object_verts[f]  # (S, 3, 3)
    moved = (v - sa.pivot) @ Ra.T + sa.pivot
    return jnp.where(sa.vert_moving[f][..., None], moved, v)


def _span_nearest(points, tri):
    """Nearest of a few triangles by brute force: (dist (M,), local index (M,))."""
    M = points.shape[0]
    p = jnp.broadcast_to(points[:, None], (M, tri.shape[0], 3))
    q, _ = tg.closest_point_project_xp(jnp, p, tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    d2 = tg._dot(jnp, p - q, p - q)
    j = jnp.argmin(d2, 1)
    return jnp.sqrt(jnp.take_along_axis(d2, j[:, None], 1)[:, 0]), j


def _final(points_part, tri, face, pseudo, faces_np):
    """Closest point, barycentrics, feature pseudo-normal of each row's chosen triangle."""
    fc = jnp.maximum(face, 0)
    t = tri[fc]
    q, bary = tg.closest_point_project_xp(jnp, points_part, t[:, 0], t[:, 1], t[:, 2])
    pn = _contact._feature_pseudonormal(jnp, bary, fc, pseudo, faces_np)
    return q, bary, pn


def _to_part(sa, x, Ra, moving: bool):
    """Object frame -> template frame of a part (row vectors; the hinge inverted)."""
    return (x - sa.pivot) @ Ra + sa.pivot if moving else x


def _part_nearest(sa, ex: ExactArrays, pstop, row_ok, Ra, brute_rows: int):
    """Per part: exact (dist, face, tie face) of each row; rows brute-forced; rows unresolved.

    Rows the grid cannot certify (certificate, OVERFLOW) are recomputed on the device by
    brute force over every face of every part, up to `brute_rows` of them per frame; the rest
    are returned as unresolved.
    """
    M = pstop.shape[0]
    found = [map_chunks(lambda x, ga=ga: query_part(ga, ex.tri, x), ROW_CHUNK,
                        _to_part(sa, pstop, Ra, mv)) for ga, mv in zip(ex.grids, ex.grid_moving)]
    unc = row_ok & jnp.any(jnp.stack([r[2] for r in found]), 0)
    dists = [r[0] for r in found]
    faces = [r[1] for r in found]
    tied = [r[4] for r in found]
    deep = [r[5] for r in found]  # leaf entirely inside the part (deeper than r_cap: uncertain)
    brute = jnp.zeros((M,), bool)
    if brute_rows:
        idx = jnp.nonzero(unc, size=brute_rows, fill_value=M)[0]
        ic = jnp.minimum(idx, M - 1)

        def put(a, v):
            return jnp.concatenate([a, a[:1]]).at[idx].set(v)[:M]

        for i, (ids, mv) in enumerate(zip(ex.part_faces, ex.grid_moving)):
            du, fu, tu = brute_nearest(_to_part(sa, pstop[ic], Ra, mv), ex.tri, ids)
            dists[i], faces[i], tied[i] = put(dists[i], du), put(faces[i], fu), put(tied[i], tu)
        brute = jnp.zeros((M + 1,), bool).at[idx].set(True)[:M]
    return dists, faces, tied, deep, unc & ~brute, brute


def _inside_part(sa, ex, pp, d, f, tie, near, pseudo):
    """(inside, conflict): the part's closest feature says inside; an equally close triangle
    says otherwise (folded or coincident sheets: the reference's inside test decides)."""
    q, _, pn = _final(pp, ex.tri, f, pseudo, sa.object_faces)
    inside = tg._dot(jnp, pp - q, pn) < 0
    q2, _, pn2 = _final(pp, ex.tri, tie, pseudo, sa.object_faces)
    conflict = (tie >= 0) & ((tg._dot(jnp, pp - q2, pn2) < 0) != inside)
    return inside & near & (f >= 0), conflict & near


def surface_rows(sa, ex: ExactArrays, p, row_ok, Ra, brute_rows: int = 8):
    """Exact signed distance of the refined rows (object frame points `p`, (M, 3)).

    A row whose nearest triangle is a face spanning both parts (it stretches with the hinge,
    so no template pseudo-normal holds for it) is unresolved (brute force on the host).

    Returns:
      (dist (M,) signed, +inf without a face; closest (M,3); normal (M,3) outward unit, object
      frame; face (M,); bary (M,3); unresolved (M,) bool; winding (M,) or None).
    """
    faces_np = sa.object_faces  # device copy: indexed by traced ids
    pseudo = _pseudo(ex)
    pstop = jax.lax.stop_gradient(p)
    dists, faces, tied, deep, unresolved, brute = _part_nearest(sa, ex, pstop, row_ok, Ra,
                                                                brute_rows)
    insides = []
    if not ex.winding:
        for ga, mv, d, f, t, dp in zip(ex.grids, ex.grid_moving, dists, faces, tied, deep):
            # the nearest triangle is exact within r_cap, in INSIDE leaves and when brute-forced;
            # elsewhere the part is farther than r_cap from p and p is outside it
            near = (d <= ga.r_cap) | brute | dp
            inside, conflict = _inside_part(sa, ex, _to_part(sa, pstop, Ra, mv), d, f, t, near,
                                            pseudo)
            insides.append(inside)
            unresolved |= row_ok & conflict
    D = jnp.stack(dists)  # (P, M)
    bp = jnp.argmin(D, 0)
    dmin = jnp.min(D, 0)
    face = jnp.take_along_axis(jnp.stack(faces), bp[None], 0)[0]
    face = jnp.where(jnp.isfinite(dmin), face, -1)
    if ex.num_span:
        d_span, _ = _span_nearest(pstop, _span_tri(ex, sa, Ra))
        unresolved |= row_ok & (d_span <= dmin)
    # exact geometry of the chosen triangle, differentiable in p and arti
    moved = jnp.zeros(bp.shape, bool)
    for i, mv in enumerate(ex.grid_moving):
        if mv:
            moved |= bp == i
    pb = jnp.where(moved[:, None], _to_part(sa, p, Ra, True), p)
    q, bary, pn = _final(pb, ex.tri, face, pseudo, faces_np)
    u = pb - q
    r = tg.safe_norm(jnp, u)
    w = None
    if ex.winding:
        w = _winding_all(sa, ex, pstop, Ra)
        inside = w > 0.5
    else:
        inside = jnp.any(jnp.stack(insides), 0)
    sign = jnp.where(inside, -1.0, 1.0).astype(p.dtype)
    fc = jnp.maximum(face, 0)
    t = ex.tri[fc]
    corners = (t[:, 0], t[:, 1], t[:, 2])
    normal = _contact.outward_normal(jnp, u, r, sign, bary, fc, corners, pseudo, faces_np)
    bary = _contact.reaction_bary(jnp, bary, *corners)
    normal = jnp.where(moved[:, None], normal @ Ra.T, normal)  # back to the object frame
    closest = jnp.where(moved[:, None], (q - sa.pivot) @ Ra.T + sa.pivot, q)
    found = (face >= 0) & row_ok
    dist = jnp.where(found, jnp.where(r <= _contact.ON_SURFACE_EPS32, 0.0, sign * r), jnp.inf)
    zero3 = jnp.zeros_like(q)
    return (dist, jnp.where(found[:, None], closest, zero3),
            jnp.where(found[:, None], normal, zero3), jnp.where(found, face, -1),
            jnp.where(found[:, None], bary, zero3), unresolved, w)


def _winding_all(sa, ex, p, Ra):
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
        w = w + winding_numbers(p, _span_tri(ex, sa, Ra))
    return w


def zone_of(sa, ex: ExactArrays, pts, Ra):
    """(N,) bool: kept vertices the grids (or spanning faces) put in the zone."""
    zone = jnp.zeros(pts.shape[:1], bool)
    for ga, mv in zip(ex.grids, ex.grid_moving):
        pp = (pts - sa.pivot) @ Ra + sa.pivot if mv else pts
        zone |= active(ga, pp)
    if ex.num_span:
        st = _span_tri(ex, sa, Ra)
        zone |= _span_nearest(pts, st)[0] <= ex.r_cap + 1e-5
    return zone



def _posed_object_verts(sa, Ra):
    moved = (sa.object_verts - sa.pivot) @ Ra.T + sa.pivot
    return jnp.where(sa.vert_moving[:, None], moved, sa.object_verts)


def object_mask(sa, ex: ExactArrays, hands, contact_rows, face, bary, tau, Ra, max_obj: int,
                brute_points: int = 32):
    """Exact object contact mask (`hand_mask`) of one frame.

    Args:
      hands: per side (verts (V,3) object frame, valid (), faces (T,3) numpy or None).
      contact_rows, face, bary: in-contact refined rows and their triangles (receives force).
      max_obj: object vertices tested exactly against the hands (static): those in a hand's
        box that its far field does not already put outside, farther than tau.
      brute_points: uncertain vertices per hand recomputed by brute force on the device.

    Returns:
      (object_contact (V_O,), unresolved () vertices left uncertain, num_candidates ()).
    """
    from egophi.sim.hand_mask import cluster_bounds, far_field, hand_side, hand_side_brute

    V_O = sa.object_verts.shape[0]
    face_c = jnp.maximum(face, 0)
    out = jnp.zeros((V_O,), bool).at[sa.object_faces[face_c].reshape(-1)].max(
        jnp.repeat(contact_rows, 3) & (bary.reshape(-1) > 0))
    present = [(i, h) for i, h in enumerate(hands) if h[2] is not None and len(h[2])]
    if not sa.has_hand_faces or not present:
        return out, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32)
    ov = _posed_object_verts(sa, Ra)
    bounds = {i: cluster_bounds(hv, hf, ex.hand_clusters[i]) for i, (hv, _, hf) in present}
    cand = jnp.zeros((V_O,), bool)
    for i, (hv, valid, _) in present:
        lo, hi = jnp.min(hv, 0) - tau, jnp.max(hv, 0) + tau
        box = valid & jnp.all((ov >= lo) & (ov <= hi), -1)
        far = map_chunks(lambda o, b=bounds[i]: far_field(o, b, tau), FAR_CHUNK, ov)
        cand |= box & ~far  # else farther than tau from, and outside, the hand
    n_cand = jnp.sum(cand).astype(jnp.int32)
    P = max(1, min(int(max_obj), V_O))
    idx = jnp.nonzero(cand, size=P, fill_value=V_O)[0]
    ok = idx < V_O
    pts = ov[jnp.minimum(idx, V_O - 1)]
    hit = jnp.zeros((P,), bool)
    unsure = jnp.zeros((P,), bool)
    for i, (hv, valid, hf) in present:
        pseudo = _contact.mesh_pseudonormals(hv, hf, xp=jnp)
        c, u = map_chunks(lambda x, i=i, hv=hv, hf=hf, pseudo=pseudo: hand_side(
            hv, hf, ex.hand_clusters[i], pseudo, ex.hand_edge_bad[i], ex.hand_vert_bad[i], x,
            tau, open_hand=ex.hand_open[i], bounds=bounds[i]), MASK_CHUNK, pts)
        u &= ok & ~c
        if brute_points:  # a few uncertain vertices: brute force over the hand, on the device
            j = jnp.nonzero(u, size=brute_points, fill_value=P)[0]
            cb = hand_side_brute(hv, hf, pseudo, ex.hand_edge_bad[i], ex.hand_vert_bad[i],
                                 pts[jnp.minimum(j, P - 1)], tau)
            c = jnp.concatenate([c, c[:1]]).at[j].set(cb)[:P]
            u = u & ~jnp.zeros((P + 1,), bool).at[j].set(True)[:P]
        hit |= c & valid
        unsure |= u & valid
    out = jnp.zeros((V_O + 1,), bool).at[idx].set(hit & ok)[:V_O] | out
    unresolved = jnp.sum(unsure & ok & ~hit).astype(jnp.int32)
    return out, unresolved, n_cand


def scatter_rows(sa, idx, force, contact, dist, out: dict) -> dict:
    """Refined rows (slot ids `idx`, padding = num_slots) back onto both hands' vertices:
    `out` gains left_/right_ `force (V,3)`, `contact (V,)`, `dist (V,)` (+inf elsewhere)."""
    N, NL = sa.num_slots, sa.kept_left.shape[0]
    slot_force = jnp.zeros((N + 1, 3), force.dtype).at[idx].set(force)[:N]
    slot_contact = jnp.zeros((N + 1,), bool).at[idx].set(contact)[:N]
    slot_dist = jnp.full((N + 1,), jnp.inf, dist.dtype).at[idx].set(dist)[:N]
    for side, kept, sl, V in (("left", sa.kept_left, slice(0, NL), sa.num_left_verts),
                              ("right", sa.kept_right, slice(NL, N), sa.num_right_verts)):
        out[f"{side}_force"] = jnp.zeros((V, 3), force.dtype).at[kept].set(slot_force[sl])
        out[f"{side}_contact"] = jnp.zeros((V,), bool).at[kept].set(slot_contact[sl])
        out[f"{side}_dist"] = jnp.full((V,), jnp.inf, dist.dtype).at[kept].set(slot_dist[sl])
    return out


def frame_labels(sa, left_verts, right_verts, left_valid, right_valid, arti, rot, trans, k,
                 delta, tau, max_zone: int, max_obj: int) -> dict:
    """Exact labels of one frame (vmapped by `backend_mjx.label_frames_jax`).

    Returns:
      dict with left_/right_ `force (V,3)`, `contact (V,)`, `dist (V,)`, `object_force
      (V_O,3)`, `object_contact (V_O,)`, `overflow ()` (more zone rows or object candidates
      than the static sizes), `num_zone ()`, `num_obj ()`, `fallback ()` (recompute this
      frame with the exact reference), `ambiguous ()` (in-zone rows with |w - 1/2| < 0.3),
      `unresolved_rows ()`, `unresolved_object ()` (why a frame falls back).
    """
    from egophi.sim.mesh_check import AMBIGUOUS_BAND
    from egophi.sim.rotation import axis_angle_to_matrix_jax

    ex = sa.exact
    R = axis_angle_to_matrix_jax(rot)
    lv = (left_verts - trans) @ R  # object frame, row vectors
    rv = (right_verts - trans) @ R
    pts = jnp.concatenate([lv[sa.kept_left], rv[sa.kept_right]], 0)  # (N,3)
    NL, N = sa.kept_left.shape[0], sa.num_slots
    slot_valid = jnp.concatenate([jnp.broadcast_to(left_valid, (NL,)),
                                  jnp.broadcast_to(right_valid, (N - NL,))])
    Ra = axis_angle_to_matrix_jax(sa.axis * arti)
    zone = slot_valid & zone_of(sa, ex, jax.lax.stop_gradient(pts), jax.lax.stop_gradient(Ra))
    M = max(1, min(max_zone, N))
    num_zone = jnp.sum(zone).astype(jnp.int32)
    idx = jnp.nonzero(zone, size=M, fill_value=N)[0]
    row_ok = idx < N
    p_zone = pts[jnp.minimum(idx, N - 1)]
    dist, closest, normal, face, bary, unresolved, w = surface_rows(sa, ex, p_zone, row_ok, Ra)
    del closest
    normal_w = normal @ R.T
    has_face = row_ok & (face >= 0)
    params = _contact.ContactParams(delta=delta, tau=tau, k=k)
    force, contact, dist_out = _contact.penalty_forces(dist, normal_w, has_face, params, jnp)
    force = jnp.where(has_face[:, None], force, 0.0)
    contact = contact & has_face
    dist_out = jnp.where(has_face, dist_out, jnp.inf)
    V_O = sa.object_verts.shape[0]
    hand_force = jnp.where(contact[:, None], force, 0.0)
    obj_force = _contact.spread_reaction(hand_force[None], jnp.maximum(face, 0)[None],
                                         bary[None], sa.object_faces, V_O, jnp)[0]
    faces_l, faces_r = sa.meshes.side_faces()
    hands = ((lv, left_valid, faces_l), (rv, right_valid, faces_r))
    obj_contact, mask_unresolved, num_obj = object_mask(sa, ex, hands, contact, face, bary, tau,
                                                        Ra, max_obj)
    in_zone = has_face & jnp.isfinite(dist_out)
    ambiguous = (jnp.sum(in_zone & (jnp.abs(w - 0.5) < AMBIGUOUS_BAND)).astype(jnp.int32)
                 if w is not None else jnp.zeros((), jnp.int32))
    out = {"object_force": obj_force, "object_contact": obj_contact,
           "overflow": (num_zone > M) | (num_obj > max(1, min(int(max_obj), V_O))),
           "num_zone": num_zone, "num_obj": num_obj,
           "fallback": jnp.any(unresolved) | (mask_unresolved > 0), "ambiguous": ambiguous,
           "unresolved_rows": jnp.sum(unresolved).astype(jnp.int32),
           "unresolved_object": mask_unresolved}
    return scatter_rows(sa, idx, force, contact, dist_out, out)


# ---------------------------------------------------------------------------------------------
# Host-side preparation
# ---------------------------------------------------------------------------------------------

def _hand_arrays(faces, num_verts: int):
    """(clusters, edge_bad, vert_bad) of one hand's faces (placeholders without a hand)."""
    from egophi.sim.hand_mask import hand_clusters

    if faces is None or len(faces) == 0:
        return np.full((1, 1), -1, np.int32), np.zeros((1, 3), bool), np.zeros(1, bool)
    faces = np.asarray(faces, np.int64)
    topo = tg.mesh_topology(faces, max(int(num_verts), int(faces.max()) + 1))
    edge_bad, vert_bad, _ = tg.ambiguous_features(faces, topo, np.ones(len(faces), bool))
    return hand_clusters(faces), edge_bad, vert_bad


def make_exact_arrays(obj, r_cap: float, hand_faces: dict, num_hand_verts: dict, device=None,
                      cache_dir=None, use_cache: bool = True) -> tuple[ExactArrays, dict]:
    """`ExactArrays` of an object and the sequence's hand topology, and a build report.

    Args:
      obj: `ArticulatedObject`.
      r_cap: zone radius the grids are exact for, m (the scene's delta).
      hand_faces: side -> (T, 3) faces or None; num_hand_verts: side -> V.
      device: `jax.Device`.
      cache_dir, use_cache: grid cache (`tri_grid.build_object_grids`).

    Returns:
      (arrays on `device`, {"sign_rule", "mesh_problems", "grids": [GridStats as dicts]}).
    """
    from egophi.sim import tri_grid_build
    from egophi.sim.mesh_check import analyze_object
    from egophi.sim.tri_grid_jax import put_grid

    report = analyze_object(obj)
    grids, stats = tri_grid_build.build_object_grids(obj, r_cap, report.rule, cache_dir=cache_dir,
                                               use_cache=use_cache)
    verts = np.asarray(obj.verts, np.float64)
    faces = np.asarray(obj.faces, np.int64)
    pseudo = _contact.mesh_pseudonormals(verts, faces)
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
        hand_clusters=tuple(i32(h[0]) for h in hands),
        hand_edge_bad=tuple(to(jnp.asarray(h[1])) for h in hands),
        hand_vert_bad=tuple(to(jnp.asarray(h[2])) for h in hands),
        r_cap=f32(r_cap), hand_open=tuple(bool(np.any(h[1]) or np.any(h[2])) for h in hands),
        grid_moving=tuple(moving), winding=report.rule == "winding",
        num_span=int(len(span)))
    info = {"sign_rule": report.rule, "mesh_problems": list(report.problems),
            "grids": [dataclasses.asdict(s) for s in stats]}
    return ex, info
