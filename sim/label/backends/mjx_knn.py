"""Approximate fast mode of the `mjx` backend (`candidates="knn"`): MJX broad phase + K-nearest.

APPROXIMATE. Per frame: MJX's sphere-piece collision picks the hand vertices in the zone (it
can miss vertices near thin or elongated pieces), and each of them is refined against the
triangles around its K nearest object vertices (which misses the closest triangle on meshes
with long triangles, e.g. CAD exports); the object contact mask is a K-local proximity test.
Kept for speed comparisons (BENCHMARKS.md measures its error); the default is the exact grid
path (`exact_frame`).

Per frame (all inside one `jax.jit(jax.vmap(...))`):

1. Hand vertices are moved into the object frame (`p_obj = R(rot)^T (p - trans)`), so the MJX
   model only needs the hinge angle; the free root joint stays at the template pose.
2. `mjx.kinematics` + `mjx.collision` collide one sphere per kept hand vertex with the convex
   pieces; a contact has `dist = s - sphere radius`.
3. For each vertex in contact (at most `max_zone`), the candidate true triangles are the
   one-rings of its `K` nearest template vertices (`knn_grid`), and
   `physics.surface_query.query_candidates_jax` computes the exact signed distance against them.
4. `physics.contact.penalty_forces`, `physics.contact.spread_reaction` and the K-local object mask.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from egophi.sim.core.rotation import axis_angle_to_matrix_jax
from egophi.sim.formats.label_schema import key_of
from egophi.sim.physics import contact as _contact
from egophi.sim.physics import surface_query

FAR = 1.0e4  # m: where spheres of absent hands / padded frames are parked (no broad-phase hit)


# Pure JAX kernels
# ---------------------------------------------------------------------------------------------

def _hinge_rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    return axis_angle_to_matrix_jax(axis * angle)


def _pose_template(sa, arti: jax.Array):
    """Articulated template in the object frame: verts (V,3) and rotated pseudonormals.

    Each part is a rigid, closed surface, so rotating the template pseudonormals of the moving
    part is exact (and far cheaper than recomputing them per frame).
    """
    Ra = _hinge_rotation(sa.axis, arti)
    moved = (sa.object_verts - sa.pivot) @ Ra.T + sa.pivot
    verts = jnp.where(sa.vert_moving[:, None], moved, sa.object_verts)
    if not sa.meshes.rigid_parts:  # faces spanning both parts stretch: recompute
        return verts, surface_query.mesh_pseudonormals(verts, sa.meshes.object_faces, xp=jnp)
    face = jnp.where(sa.face_moving[:, None], sa.pseudo_face @ Ra.T, sa.pseudo_face)
    edge = jnp.where(sa.face_moving[:, None, None], sa.pseudo_edge @ Ra.T, sa.pseudo_edge)
    vert = jnp.where(sa.vert_moving[:, None], sa.pseudo_vert @ Ra.T, sa.pseudo_vert)
    return verts, surface_query.PseudoNormals(face=face, edge=edge, vert=vert)


def _broad_phase(sa, points_obj: jax.Array, slot_valid: jax.Array, arti: jax.Array):
    """MJX sphere-piece collision -> (N,) bool: the vertex's sphere touches some piece."""
    from mujoco import mjx

    N = points_obj.shape[0]
    pos = jnp.where(slot_valid[:, None], jax.lax.stop_gradient(points_obj), FAR)
    d = sa.mjx_data
    qpos = (sa.qpos0 + jax.lax.stop_gradient(arti) * sa.qpos_arti).astype(d.qpos.dtype)
    mocap = d.mocap_pos.at[sa.mocap_of_slot].set(pos.astype(d.mocap_pos.dtype))
    d = d.replace(qpos=qpos, mocap_pos=mocap)
    d = mjx.kinematics(sa.mjx_model, d)
    d = mjx.collision(sa.mjx_model, d)
    c = d._impl.contact
    g0, g1 = c.geom[:, 0], c.geom[:, 1]
    slot = jnp.maximum(sa.sphere_of_geom[g0], sa.sphere_of_geom[g1])
    piece = jnp.maximum(sa.piece_of_geom[g0], sa.piece_of_geom[g1])
    hit = (c.dist < 0) & (slot >= 0) & (piece >= 0)
    return jnp.zeros((N + 1,), bool).at[jnp.where(hit, slot, N)].set(True)[:N]


def frame_labels(sa, left_verts, right_verts, left_valid, right_valid, arti, rot,
                 trans, params, max_zone: int) -> dict:
    """Labels of one frame (vmapped by `label_frames_jax`).

    Args:
      sa: the scene on the device.
      left_verts: (V_L,3) left-hand vertices, world frame (zeros when absent).
      right_verts: (V_R,3).
      left_valid, right_valid: () bool, hand present.
      arti: () hinge angle, rad.
      rot, trans: (3,) object axis-angle and translation.
      params: `physics.contact.ContactParams` of scalars (k N/m, delta m, tau m).
      max_zone: M, in-zone hand vertices refined (static; `overflow` reports more).

    Returns:
      dict with left_/right_ `force (V,3)`, `contact (V,)`, `dist (V,)`, `object_force (V_O,3)`,
      `object_contact (V_O,)`, `overflow ()` bool and `num_zone ()` int32.
    """
    R = axis_angle_to_matrix_jax(rot)
    # object frame: p_obj = R^T (p - t), written for row vectors
    lv = (left_verts - trans) @ R
    rv = (right_verts - trans) @ R
    hand_all = jnp.concatenate([lv, rv], 0)  # (V_L+V_R, 3)
    pts = jnp.concatenate([lv[sa.kept_left], rv[sa.kept_right]], 0)  # (N,3)
    NL, N = sa.kept_left.shape[0], sa.num_slots
    slot_valid = jnp.concatenate([jnp.broadcast_to(left_valid, (NL,)),
                                  jnp.broadcast_to(right_valid, (N - NL,))])
    zone = slot_valid & _broad_phase(sa, pts, slot_valid, arti)  # (N,)
    M = max(1, min(max_zone, N))
    num_zone = jnp.sum(zone).astype(jnp.int32)
    idx = jnp.nonzero(zone, size=M, fill_value=N)[0]
    row_ok = idx < N
    idx_c = jnp.minimum(idx, N - 1)
    verts_t, pseudo_t = _pose_template(sa, arti)
    p_zone = pts[idx_c]  # (M,3)
    near_v = _nearest_object_vertices(sa, jax.lax.stop_gradient(p_zone),
                                      jax.lax.stop_gradient(verts_t), arti)  # (M,K)
    tri = sa.vert_faces[near_v].reshape(M, -1)  # (M,K*R)
    tri = jnp.where(row_ok[:, None], tri, -1)
    q = surface_query.query_candidates_jax(p_zone, verts_t, sa.object_faces, tri, pseudo_t)
    normal_w = q.normal @ R.T
    has_face = row_ok & (q.face >= 0)
    force, contact, dist_out = _contact.penalty_forces(q.dist, normal_w, has_face,
                                                       params, jnp)
    force = jnp.where(has_face[:, None], force, 0.0)
    contact = contact & has_face
    dist_out = jnp.where(has_face, dist_out, jnp.inf)

    V_O = sa.object_verts.shape[0]
    face_c = jnp.maximum(q.face, 0)
    hand_force = jnp.where(contact[:, None], force, 0.0)
    obj_force = _contact.spread_reaction(hand_force[None], face_c[None], q.bary[None],
                                         sa.object_faces, V_O, jnp)[0]
    obj_contact = jnp.zeros((V_O,), bool).at[sa.object_faces[face_c].reshape(-1)].max(
        jnp.repeat(contact, 3) & (q.bary.reshape(-1) > 0))
    if sa.has_hand_faces and sa.meshes.hand_faces.shape[0] > 0:
        obj_contact = obj_contact | _near_hand(sa, hand_all, verts_t, idx_c, near_v,
                                               has_face & jnp.isfinite(dist_out), params.tau)

    out = {key_of("object", "force"): obj_force, key_of("object", "contact"): obj_contact,
           "overflow": num_zone > M, "num_zone": num_zone}
    from egophi.sim.label.exact import scatter_rows

    return scatter_rows(sa, idx, force, contact, dist_out, out)


def _nearest_vertices(points, verts, k: int):
    """(M,k) indices of the k nearest `verts` of each point (|p|^2 - 2 p.v + |v|^2, a matmul)."""
    d2 = (jnp.sum(points * points, -1)[:, None] - 2.0 * points @ verts.T
          + jnp.sum(verts * verts, -1)[None, :])
    return jax.lax.top_k(-d2, k)[1]


def _nearest_object_vertices(sa, points, verts_t, arti):
    """(M,K) nearest posed object vertices: through the part grids, or dense without them."""
    if sa.knn != "grid" or not sa.grids:
        return _nearest_vertices(points, verts_t, sa.num_near_verts)
    from egophi.sim.geometry.knn_grid import grid_nearest_jax

    Ra = _hinge_rotation(sa.axis, jax.lax.stop_gradient(arti))

    def to_template(p):  # inverse of the hinge: (p - pivot) Ra + pivot, row vectors
        return (p - sa.pivot) @ Ra + sa.pivot

    frames = [to_template if m else (lambda p: p) for m in sa.grid_moving]
    return grid_nearest_jax(points, verts_t, sa.grids, frames, sa.num_near_verts)


def _near_hand(sa, hand_all, verts_t, idx_c, near_v, row_zone, tau):
    """Object vertices within tau of (or inside) a hand.

    Tested for the K object vertices nearest to each in-zone hand vertex, against the hand
    triangles around that hand vertex (the reference tests every object vertex against the
    whole hand; the test suite measures the F1 of this local version against it).
    """
    M, K = near_v.shape
    ov = near_v  # (M,K) object vertex ids
    pts = verts_t[ov].reshape(M * K, 3)
    ring = sa.hand_ring[idx_c]  # (M,R)
    ring = jnp.where(row_zone[:, None], ring, -1)
    cand = jnp.repeat(ring, K, axis=0)  # (KM,R)
    hand_faces = sa.meshes.hand_faces
    hp = surface_query.mesh_pseudonormals(hand_all, hand_faces, xp=jnp)
    q = surface_query.query_candidates_jax(pts, hand_all, hand_faces, cand, hp)
    near = (q.face >= 0) & (q.dist < tau) & (q.dist > -jnp.inf)
    V_O = sa.object_verts.shape[0]
    return jnp.zeros((V_O,), bool).at[ov.reshape(-1)].max(near)


