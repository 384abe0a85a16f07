"""`mjx` labelling backend: MJX broad phase + exact point-triangle refinement, jitted over frames.

Per frame (all inside one `jax.jit(jax.vmap(...))`, no host round trip):

1. Hand vertices are moved into the object frame (`p_obj = R(rot)^T (p - trans)`), so the MJX
   model only needs the hinge angle; the free root joint stays at the template pose.
2. `mjx.kinematics` + `mjx.collision` (mirroring C MuJoCo's `mj_kinematics` / `mj_collision`)
   collide one sphere of radius delta per kept hand vertex with the convex pieces; a contact
   has `dist = s - delta` (DESIGN.md, "MuJoCo realization").
3. MJX's sphere-mesh depth is not trusted (DESIGN.md pitfalls): its contacts are only the broad
   phase that picks the hand vertices in the zone (at most `max_zone` of them are compacted).
   For each of those, the candidate TRUE object triangles are the one-rings of its `K` nearest
   template vertices (articulated; found exactly through a per-part grid built on the host,
   `knn_grid`, instead of a dense distance matrix per frame), and `contact.query_candidates_jax` computes the exact signed
   distance against them. (The scene's per-piece triangle lists are not used: a big convex
   piece holds thousands of triangles, i.e. thousands of exact tests per vertex, while the
   vertex one-rings bound the work at K x valence triangles; `tests/sim/test_backends.py`
   measures the result against the full-mesh reference.)
4. `contact.penalty_forces` (force law + tau mask), `contact.spread_reaction` (Newton's third
   law on the object) and the object contact mask (receives force, or within tau of / inside a
   hand surface; the proximity test runs only for the K object vertices nearest to each in-zone
   hand vertex, against the hand triangles around that hand vertex).

The differentiable entry point `label_frames_jax` exposes the same computation: gradients flow
through the exact refinement into hand vertices, object pose, k and delta (forces and
distances); candidate selection and masks are discrete and carry no gradient.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import functools
import logging
import math
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from egophi.sim import contact as _contact
from egophi.sim.labels import SIDES, empty_hand, hand_inputs, object_pose_inputs
from egophi.sim.rotation import axis_angle_to_matrix_jax

log = logging.getLogger(__name__)

FAR = 1.0e4  # m: where spheres of absent hands / padded frames are parked (no broad-phase hit)


def _static(**kw):
    return dataclasses.field(metadata={"static": True}, **kw)


class StaticMeshes:
    """Hashable holder of the numpy connectivity the traced code needs as constants.

    `contact.mesh_pseudonormals(..., xp=jnp)` builds its topology from numpy faces at trace
    time, so the faces must be static; hashing by content lets sequences that share a scene
    and a hand topology reuse one compiled function.

    Attributes:
      object_faces: (T,3) int64 object triangles.
      hand_faces:   (TL+TR,3) int64 left faces, then right faces offset by V_L.
      num_hand_verts: V_L + V_R.
      rigid_parts:  no object face spans both parts, so rotating template pseudonormals per
        part is exact (else they are recomputed per frame).
    """

    def __init__(self, object_faces, hand_faces, num_hand_verts: int, rigid_parts: bool):
        self.object_faces = np.ascontiguousarray(object_faces, np.int64)
        self.hand_faces = np.ascontiguousarray(hand_faces, np.int64)
        self.num_hand_verts = int(num_hand_verts)
        self.rigid_parts = bool(rigid_parts)
        import hashlib

        h = hashlib.blake2b(digest_size=16)
        for a in (self.object_faces, self.hand_faces):
            h.update(str(a.shape).encode())
            h.update(a.tobytes())
        h.update(f"{self.num_hand_verts},{self.rigid_parts}".encode())
        self._key = h.digest()

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, StaticMeshes) and other._key == self._key


@functools.partial(jax.tree_util.register_dataclass)
@dataclass(frozen=True)
class SceneArrays:
    """Device arrays of a scene, the argument of the jitted labelling function.

    Attributes:
      mjx_model:          mjx.Model       the scene on the device.
      mjx_data:           mjx.Data        template data (qpos0, mocap rest positions).
      qpos0:              (nq,)           qpos of the object at the template pose, arti = 0.
      qpos_arti:          (nq,)           d qpos / d arti (the hinge coordinate).
      mocap_of_slot:      (N,) int32      mocap index of each kept hand vertex (left then right).
      sphere_of_geom:     (ngeom,) int32  slot of each sphere geom, -1 for other geoms.
      piece_of_geom:      (ngeom,) int32  piece of each piece geom, -1 for other geoms.
      vert_faces:         (V_O, R) int32  object triangles around each object vertex (-1 pad).
      object_verts:       (V_O, 3)        template vertices, object frame.
      object_faces:       (T, 3) int32    object triangles.
      vert_moving:        (V_O,) bool     vertex belongs to the moving part.
      face_moving:        (T,) bool       face belongs to the moving part.
      axis, pivot:        (3,), (3,)      hinge axis (unit) and a point on it, object frame.
      pseudo_face:        (T, 3)          template face normals.
      pseudo_edge:        (T, 3, 3)       template edge pseudonormals.
      pseudo_vert:        (V_O, 3)        template vertex pseudonormals.
      kept_left:          (NL,) int32     left-hand vertex of each left slot.
      kept_right:         (NR,) int32     right-hand vertex of each right slot.
      hand_ring:          (N, R) int32    hand triangles around each slot's vertex (-1 pad).
      grids:              tuple[PartGrid] candidate-vertex grid per rigid part (`knn_grid`).
      meshes:             StaticMeshes    numpy connectivity (static).
      num_left_verts:     int             V_L of the sequence (static).
      num_right_verts:    int             V_R (static).
      num_near_verts:     int             K, nearest object vertices per hand vertex (static).
      has_hand_faces:     bool            hand faces given (object proximity test on) (static).
      grid_moving:        tuple[bool]     per grid: part hangs on the hinge (static).
      knn:                str             "grid" (default) or "dense" K-nearest search (static).
    """

    mjx_model: object
    mjx_data: object
    qpos0: jax.Array
    qpos_arti: jax.Array
    mocap_of_slot: jax.Array
    sphere_of_geom: jax.Array
    piece_of_geom: jax.Array
    vert_faces: jax.Array
    object_verts: jax.Array
    object_faces: jax.Array
    vert_moving: jax.Array
    face_moving: jax.Array
    axis: jax.Array
    pivot: jax.Array
    pseudo_face: jax.Array
    pseudo_edge: jax.Array
    pseudo_vert: jax.Array
    kept_left: jax.Array
    kept_right: jax.Array
    hand_ring: jax.Array
    grids: tuple = ()
    meshes: StaticMeshes = _static(default=None)
    num_left_verts: int = _static(default=0)
    num_right_verts: int = _static(default=0)
    num_near_verts: int = _static(default=8)
    has_hand_faces: bool = _static(default=True)
    grid_moving: tuple = _static(default=())
    knn: str = _static(default="grid")

    @property
    def num_slots(self) -> int:
        return int(self.mocap_of_slot.shape[0])

    def replace(self, **changes) -> SceneArrays:
        return dataclasses.replace(self, **changes)


# ---------------------------------------------------------------------------------------------
# Host-side preparation
# ---------------------------------------------------------------------------------------------

def scene_object(scene):
    """The `ArticulatedObject` a scene was built for."""
    obj = getattr(scene, "object", None)
    if obj is not None:
        return obj
    from egophi.sim.objects import load_object

    m = scene.manifest
    spec = m.get("object_source") or m.get("object_name") or m.get("object")
    if isinstance(spec, dict):
        spec = spec.get("source") or spec.get("name")
    if isinstance(spec, str) and spec.startswith("builtin:"):
        spec = spec.removeprefix("builtin:")
    return load_object(spec)


def hinge_qpos(scene) -> tuple[np.ndarray, np.ndarray]:
    """(qpos0, dqpos/darti) with the object at its template pose; checks linearity in arti."""
    z3 = np.zeros((1, 3))
    q = [np.asarray(scene.qpos_for(np.array([a]), z3, z3), np.float64)[0] for a in (0.0, 0.5, 1.0)]
    dq = q[2] - q[0]
    if not np.allclose(q[1], q[0] + 0.5 * dq, atol=1e-9):
        raise ValueError("scene.qpos_for is not linear in the articulation angle")
    return q[0], dq


def _ring_table(faces: np.ndarray, verts: np.ndarray, num_verts: int) -> np.ndarray:
    """(len(verts), R) faces incident to each vertex in `verts`, -1 padded."""
    inc: list[list[int]] = [[] for _ in range(num_verts)]
    for t, f in enumerate(faces):
        for v in f:
            inc[int(v)].append(t)
    R = max([len(inc[int(v)]) for v in verts] + [1])
    out = np.full((len(verts), R), -1, np.int32)
    for i, v in enumerate(verts):
        out[i, :len(inc[int(v)])] = inc[int(v)]
    return out


def make_scene_arrays(scene, left_faces=None, right_faces=None, num_left_verts=None,
                      num_right_verts=None, num_near_verts: int = 8, device=None,
                      knn: str = "grid") -> SceneArrays:
    """Put a scene (and the sequence's hand topology) on the device.

    Args:
      scene: `egophi.sim.scene.Scene`.
      left_faces, right_faces: (T,3) hand faces of the sequence, or None.
      num_left_verts, num_right_verts: V of each hand in the sequence (default: the scene's).
      num_near_verts: K, nearest object vertices whose one-rings are the exact candidates.
      device: a `jax.Device` (default: JAX's default device).
      knn: "grid" (per-part candidate grids, default) or "dense" (full distance matrix).

    Returns:
      `SceneArrays` on `device`.
    """
    from mujoco import mjx

    model = scene.model
    with jax.default_device(device) if device is not None else contextlib.nullcontext():
        m = mjx.put_model(model)
        d = mjx.make_data(m)
    obj = scene_object(scene)
    q0, dq = hinge_qpos(scene)
    kept = {s: np.asarray(scene.kept_verts.get(s, np.zeros(0, int)) if scene.kept_verts.get(s) is
                          not None else np.zeros(0, int), np.int64) for s in SIDES}
    mocap = {s: np.asarray(scene.mocap_ids.get(s) if scene.mocap_ids.get(s) is not None
                           else np.zeros(0, int), np.int64) for s in SIDES}
    sph = {s: np.asarray(scene.sphere_geom_ids.get(s) if scene.sphere_geom_ids.get(s) is not None
                         else np.zeros(0, int), np.int64) for s in SIDES}
    nv = {"left": num_left_verts, "right": num_right_verts}
    for s in SIDES:
        if nv[s] is None:
            nv[s] = int(scene.num_hand_verts.get(s, 0) or 0)
    sphere_of_geom = np.full(model.ngeom, -1, np.int32)
    slots = np.concatenate([sph["left"], sph["right"]]).astype(np.int64)
    sphere_of_geom[slots] = np.arange(len(slots), dtype=np.int32)
    piece_of_geom = np.full(model.ngeom, -1, np.int32)
    pg = np.asarray(scene.piece_geom_ids, np.int64)
    piece_of_geom[pg] = np.arange(len(pg), dtype=np.int32)

    faces = np.asarray(obj.faces, np.int64)
    pseudo = _contact.mesh_pseudonormals(np.asarray(obj.verts, np.float64), faces)
    vert_moving = np.asarray(obj.parts) == 1
    face_moving = np.asarray(obj.face_parts) == 1

    has_faces = left_faces is not None or right_faces is not None or (not kept["left"].size and
                                                                      not kept["right"].size)
    lf = np.zeros((0, 3), np.int64) if left_faces is None else np.asarray(left_faces, np.int64)
    rf = np.zeros((0, 3), np.int64) if right_faces is None else np.asarray(right_faces, np.int64)
    hand_faces = np.concatenate([lf, rf + nv["left"]]).astype(np.int32)
    slot_vertex = np.concatenate([kept["left"], kept["right"] + nv["left"]])
    ring = _ring_table(hand_faces, slot_vertex, nv["left"] + nv["right"])

    to = functools.partial(jax.device_put, device=device)
    f32 = lambda a: to(jnp.asarray(np.asarray(a, np.float32)))  # noqa: E731
    i32 = lambda a: to(jnp.asarray(np.asarray(a, np.int32)))  # noqa: E731
    K = int(max(1, min(num_near_verts, len(obj.verts))))
    grids, moving_flags = (), ()
    if knn == "grid":
        from egophi.sim.knn_grid import PartGrid, build_object_grids

        radius = 2.0 * float(getattr(scene, "sphere_radius", 0.0) or 0.02)
        g_np, flags, stats = build_object_grids(obj, K, radius)
        for st in stats:
            log.debug("knn grid: cell %.4f m, %d cells, list %d (mean %.1f), overflow %d",
                     st.cell, st.num_cells, st.list_len, st.mean_len, st.overflow_cells)
        grids = tuple(PartGrid(lo=f32(g["lo"]), inv_cell=f32(g["inv_cell"]),
                               shape=i32(g["shape"]), cells=i32(g["cells"])) for g in g_np)
        moving_flags = tuple(bool(f) for f in flags)
    elif knn != "dense":
        raise ValueError(f"knn must be 'grid' or 'dense', got {knn!r}")
    return SceneArrays(
        mjx_model=to(m), mjx_data=to(d), qpos0=f32(q0), qpos_arti=f32(dq),
        mocap_of_slot=i32(np.concatenate([mocap["left"], mocap["right"]])),
        sphere_of_geom=i32(sphere_of_geom), piece_of_geom=i32(piece_of_geom),
        vert_faces=i32(_ring_table(faces, np.arange(len(obj.verts)), len(obj.verts))),
        object_verts=f32(obj.verts), object_faces=i32(faces),
        vert_moving=to(jnp.asarray(vert_moving)), face_moving=to(jnp.asarray(face_moving)),
        axis=f32(obj.axis), pivot=f32(obj.pivot),
        pseudo_face=f32(pseudo.face), pseudo_edge=f32(pseudo.edge), pseudo_vert=f32(pseudo.vert),
        kept_left=i32(kept["left"]), kept_right=i32(kept["right"]),
        hand_ring=i32(ring), grids=grids, grid_moving=moving_flags, knn=knn,
        meshes=StaticMeshes(faces, hand_faces, nv["left"] + nv["right"],
                            rigid_parts=not np.any(obj.spanning_faces)),
        num_left_verts=int(nv["left"]), num_right_verts=int(nv["right"]),
        num_near_verts=K,
        has_hand_faces=bool(has_faces),
    )


# ---------------------------------------------------------------------------------------------
# Pure JAX kernels
# ---------------------------------------------------------------------------------------------

def _hinge_rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    return axis_angle_to_matrix_jax(axis * angle)


def _pose_template(sa: SceneArrays, arti: jax.Array):
    """Articulated template in the object frame: verts (V,3) and rotated pseudonormals.

    Each part is a rigid, closed surface, so rotating the template pseudonormals of the moving
    part is exact (and far cheaper than recomputing them per frame).
    """
    Ra = _hinge_rotation(sa.axis, arti)
    moved = (sa.object_verts - sa.pivot) @ Ra.T + sa.pivot
    verts = jnp.where(sa.vert_moving[:, None], moved, sa.object_verts)
    if not sa.meshes.rigid_parts:  # faces spanning both parts stretch: recompute
        return verts, _contact.mesh_pseudonormals(verts, sa.meshes.object_faces, xp=jnp)
    face = jnp.where(sa.face_moving[:, None], sa.pseudo_face @ Ra.T, sa.pseudo_face)
    edge = jnp.where(sa.face_moving[:, None, None], sa.pseudo_edge @ Ra.T, sa.pseudo_edge)
    vert = jnp.where(sa.vert_moving[:, None], sa.pseudo_vert @ Ra.T, sa.pseudo_vert)
    return verts, _contact.PseudoNormals(face=face, edge=edge, vert=vert)


def _params(k, delta, tau):
    return _contact.ContactParams(delta=delta, tau=tau, k=k)


def _broad_phase(sa: SceneArrays, points_obj: jax.Array, slot_valid: jax.Array, arti: jax.Array):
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


def frame_labels(sa: SceneArrays, left_verts, right_verts, left_valid, right_valid, arti, rot,
                 trans, k, delta, tau, max_zone: int) -> dict:
    """Labels of one frame (vmapped by `label_frames_jax`).

    Args:
      sa: the scene on the device.
      left_verts: (V_L,3) left-hand vertices, world frame (zeros when absent).
      right_verts: (V_R,3).
      left_valid, right_valid: () bool, hand present.
      arti: () hinge angle, rad.
      rot, trans: (3,) object axis-angle and translation.
      k: () spring constant N/m; delta: () zone m; tau: () contact threshold m.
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
    q = _contact.query_candidates_jax(p_zone, verts_t, sa.object_faces, tri, pseudo_t)
    normal_w = _on_surface_normal(q, pseudo_t, sa.object_faces) @ R.T
    has_face = row_ok & (q.face >= 0)
    force, contact, dist_out = _contact.penalty_forces(q.dist, normal_w, has_face,
                                                       _params(k, delta, tau), jnp)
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
                                               has_face & jnp.isfinite(dist_out), tau)

    out = {"object_force": obj_force, "object_contact": obj_contact,
           "overflow": num_zone > M, "num_zone": num_zone}
    slot_force = jnp.zeros((N + 1, 3), force.dtype).at[idx].set(force)[:N]
    slot_contact = jnp.zeros((N + 1,), bool).at[idx].set(contact)[:N]
    slot_dist = jnp.full((N + 1,), jnp.inf, dist_out.dtype).at[idx].set(dist_out)[:N]
    for side, kept, sl, V in (("left", sa.kept_left, slice(0, NL), sa.num_left_verts),
                              ("right", sa.kept_right, slice(NL, N), sa.num_right_verts)):
        out[f"{side}_force"] = jnp.zeros((V, 3), force.dtype).at[kept].set(slot_force[sl])
        out[f"{side}_contact"] = jnp.zeros((V,), bool).at[kept].set(slot_contact[sl])
        out[f"{side}_dist"] = jnp.full((V,), jnp.inf, dist_out.dtype).at[kept].set(slot_dist[sl])
    return out


# |s| below which a float32 vertex counts as lying on the surface (m): float32 posing leaves
# ~1e-8 m of noise in u = v - p, whose direction would then be arbitrary (float64: 1e-9 m).
ON_SURFACE_EPS32 = 1e-6


def _on_surface_normal(q, pseudo, faces):
    """`q.normal`, with the closest feature's pseudonormal where |s| < ON_SURFACE_EPS32.

    The feature is read from the exact barycentrics as in `contact`: no zero weight -> face, one
    zero at z -> local edge (z+1)%3, two zeros -> the corner with the non-zero weight.
    """
    zero = q.bary == 0
    nz = jnp.sum(zero, -1)
    z = jnp.argmax(zero, -1)
    m = jnp.argmax(~zero, -1)
    tri = jnp.maximum(q.face, 0)
    n_edge = pseudo.edge[tri, (z + 1) % 3]
    n_vert = pseudo.vert[faces[tri, m]]
    pn = jnp.where((nz == 1)[:, None], n_edge, pseudo.face[tri])
    pn = jnp.where((nz >= 2)[:, None], n_vert, pn)
    on = (jnp.abs(q.dist) < ON_SURFACE_EPS32) & (q.face >= 0)
    return jnp.where(on[:, None], pn, q.normal)


def _nearest_vertices(points, verts, k: int):
    """(M,k) indices of the k nearest `verts` of each point (|p|^2 - 2 p.v + |v|^2, a matmul)."""
    d2 = (jnp.sum(points * points, -1)[:, None] - 2.0 * points @ verts.T
          + jnp.sum(verts * verts, -1)[None, :])
    return jax.lax.top_k(-d2, k)[1]


def _nearest_object_vertices(sa: SceneArrays, points, verts_t, arti):
    """(M,K) nearest posed object vertices: through the part grids, or dense without them."""
    if sa.knn != "grid" or not sa.grids:
        return _nearest_vertices(points, verts_t, sa.num_near_verts)
    from egophi.sim.knn_grid import grid_nearest_jax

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
    hp = _contact.mesh_pseudonormals(hand_all, hand_faces, xp=jnp)
    q = _contact.query_candidates_jax(pts, hand_all, hand_faces, cand, hp)
    near = (q.face >= 0) & (q.dist < tau) & (q.dist > -jnp.inf)
    V_O = sa.object_verts.shape[0]
    return jnp.zeros((V_O,), bool).at[ov.reshape(-1)].max(near)


def label_frames_jax(scene_arrays: SceneArrays, left_verts, right_verts, arti, rot, trans, k,
                     delta, tau: float = 0.0025, left_valid=None, right_valid=None,
                     max_zone: int | None = None) -> dict:
    """Differentiable labels of a batch of frames.

    Gradients (e.g. `jax.grad` of the total force) flow through the exact refinement into
    `left_verts`, `right_verts`, `rot`, `trans`, `arti` (through the posed triangles), `k` and
    `delta`: the outputs `*_force`, `*_dist` (finite entries) and `object_force` are
    differentiable. The MJX broad phase (which vertices are in the zone), the candidate
    triangles (nearest template vertices), `*_contact`,
    `object_contact`, `overflow` and `num_zone` are discrete: no gradient. Not jitted here:
    wrap in `jax.jit` (with `max_zone` static) as `jitted_labeller` does.

    Args:
      scene_arrays: `make_scene_arrays(...)`.
      left_verts: (F,V_L,3) world-frame left-hand vertices (V_L as in `scene_arrays`).
      right_verts: (F,V_R,3).
      arti: (F,) hinge angle, rad.
      rot: (F,3) object axis-angle.
      trans: (F,3) object translation, m.
      k: () spring constant, N/m.
      delta: () contact zone, m (at most the scene's sphere radius).
      tau: () contact threshold, m.
      left_valid, right_valid: (F,) bool (default all True).
      max_zone: in-zone vertices refined per frame (default: all kept vertices, never overflows).

    Returns:
      dict of (F,...) arrays: `left_force (F,V_L,3)`, `left_contact (F,V_L)`, `left_dist
      (F,V_L)`, the same for `right_`, `object_force (F,V_O,3)`, `object_contact (F,V_O)`,
      `overflow (F,)`, `num_zone (F,)`.
    """
    F = arti.shape[0]
    lvalid = jnp.ones((F,), bool) if left_valid is None else jnp.asarray(left_valid, bool)
    rvalid = jnp.ones((F,), bool) if right_valid is None else jnp.asarray(right_valid, bool)
    M = scene_arrays.num_slots if max_zone is None else int(max_zone)
    fn = functools.partial(frame_labels, scene_arrays, max_zone=M)
    # Full float32 matmuls: TF32 (the GPU default) would move vertices by ~0.1 mm at 10 cm
    # and scramble the nearest-vertex ranking.
    with jax.default_matmul_precision("highest"):
        return jax.vmap(fn, in_axes=(0, 0, 0, 0, 0, 0, 0, None, None, None))(
            left_verts, right_verts, lvalid, rvalid, arti, rot, trans, k, delta, tau)


@functools.lru_cache(maxsize=8)
def _jitted(max_zone: int, device_kind: str):
    del device_kind  # part of the cache key only

    def run(sa, lv, rv, lval, rval, arti, rot, trans, k, delta, tau):
        return label_frames_jax(sa, lv, rv, arti, rot, trans, k, delta, tau, lval, rval,
                                max_zone=max_zone)

    return jax.jit(run)


def jitted_labeller(max_zone: int, device=None):
    """`jax.jit` of `label_frames_jax` for one `max_zone` (cached)."""
    return _jitted(int(max_zone), str(device))


# ---------------------------------------------------------------------------------------------
# Sequence driver
# ---------------------------------------------------------------------------------------------

def pick_device(device: str | None):
    """'cpu' | 'gpu' | 'auto'/None -> a `jax.Device`.

    Raises:
      InputError: 'gpu' requested but JAX sees none.
    """
    from egophi.sim.errors import InputError

    device = (device or "auto").lower()
    if device not in ("cpu", "gpu", "auto"):
        raise InputError(f"--device: expected cpu, gpu or auto, got {device!r}")
    if device in ("gpu", "auto"):
        try:
            gpus = jax.devices("gpu")
        except RuntimeError:
            gpus = []
        if gpus:
            return gpus[0]
        if device == "gpu":
            raise InputError("--device gpu: JAX sees no GPU (install jax[cuda])")
    return jax.devices("cpu")[0]


def _free_bytes(device) -> int:
    try:
        stats = device.memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))
    except Exception:  # CPU devices have no memory_stats
        pass
    try:
        import os

        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError):
        return 2 << 30


_COMPILED: dict = {}


def compiled_labeller(sa: SceneArrays, args: tuple, max_zone: int, device):
    """Ahead-of-time compiled labeller for these argument shapes (cached per scene arrays)."""
    B = int(args[0].shape[0])
    key = (id(sa), int(max_zone), B, str(device))
    hit = _COMPILED.get(key)
    if hit is not None and hit[0] is sa:
        return hit[1]
    exe = jitted_labeller(max_zone, device).lower(sa, *args).compile()
    if len(_COMPILED) >= 16:
        _COMPILED.pop(next(iter(_COMPILED)))
    _COMPILED[key] = (sa, exe)
    return exe


def _footprint(exe) -> float | None:
    try:
        mem = exe.memory_analysis()
        return float(mem.temp_size_in_bytes + mem.output_size_in_bytes
                     + mem.argument_size_in_bytes)
    except Exception:  # memory_analysis is not available on every backend
        return None


def batch_from_memory(sa, device, args_fn, max_zone, num_frames: int) -> int:
    """Frames per call that fit in 40% of the free device memory.

    Compiles at a first guess (1024 frames on GPU, 32 on CPU), reads the executable's memory
    footprint and halves until it fits; the compiled executable is kept for the run.
    """
    budget = 0.4 * _free_bytes(device)
    B = 1024 if device.platform == "gpu" else 32
    B = max(1, min(B, 2 ** math.ceil(math.log2(max(1, num_frames)))))
    while True:
        exe = compiled_labeller(sa, args_fn(B), max_zone, device)
        need = _footprint(exe)
        if need is None or need <= budget or B == 1:
            return B
        B = max(1, 2 ** int(math.floor(math.log2(max(1.0, B * budget / need)))))


SMALL_ZONE = 1024  # kept vertices up to which all are refined (no compaction)
_SCENE_CACHE: dict = {}
_ZONE_SEEN: dict = {}  # id(scene arrays) -> (scene arrays, grown max_zone)


def remembered_max_zone(sa: SceneArrays) -> int:
    """`max_zone` a sequence on these scene arrays starts with: the last grown one, else the rule.

    Refine every kept vertex when there are few (never overflows); else a quarter of them,
    grown (by doubling) on overflow and remembered per scene arrays, so later calls neither
    recompile nor rerun their first batch.
    """
    hit = _ZONE_SEEN.get(id(sa))
    if hit is not None and hit[0] is sa:
        return hit[1]
    N = sa.num_slots
    return N if N <= SMALL_ZONE else int(2 ** math.ceil(math.log2(max(1, N // 4))))


def _remember_max_zone(sa: SceneArrays, max_zone: int) -> None:
    if len(_ZONE_SEEN) >= 8 and id(sa) not in _ZONE_SEEN:
        _ZONE_SEEN.pop(next(iter(_ZONE_SEEN)))
    _ZONE_SEEN[id(sa)] = (sa, int(max_zone))


def cached_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                        num_near_verts=8, device=None) -> SceneArrays:
    """`make_scene_arrays`, reusing the device copy for the same scene and hand topology.

    `put_model` takes seconds; sequences of one scene share it (and the compiled function).
    """
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    for f in (left_faces, right_faces):
        a = np.zeros((0, 3), np.int64) if f is None else np.ascontiguousarray(f, np.int64)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    key = (id(scene), h.digest(), num_left_verts, num_right_verts, num_near_verts, str(device))
    hit = _SCENE_CACHE.get(key)
    if hit is not None and hit[0] is scene:
        return hit[1]
    sa = make_scene_arrays(scene, left_faces, right_faces, num_left_verts, num_right_verts,
                           num_near_verts=num_near_verts, device=device)
    if len(_SCENE_CACHE) >= 4:
        _SCENE_CACHE.pop(next(iter(_SCENE_CACHE)))
    _SCENE_CACHE[key] = (scene, sa)
    return sa


def label_sequence(seq, scene, params, batch=None, device=None, progress=True, num_near_verts=8):
    """Label a sequence with the jitted MJX path.

    Returns:
      (dense label arrays dict, backend meta dict).
    """
    from tqdm import tqdm

    dev = pick_device(device)
    arti, rot, trans = object_pose_inputs(seq)
    F = arti.shape[0]
    hands = {s: hand_inputs(seq, s) for s in SIDES}
    nv = {s: (0 if hands[s][0] is None else hands[s][0].shape[1]) for s in SIDES}
    t0 = time.perf_counter()
    sa = cached_scene_arrays(scene, hands["left"][1], hands["right"][1], nv["left"], nv["right"],
                             num_near_verts=num_near_verts, device=dev)
    t_put = time.perf_counter() - t0
    verts = {s: (np.zeros((F, nv[s], 3)) if hands[s][0] is None else hands[s][0]) for s in SIDES}
    valid = {s: hands[s][2] for s in SIDES}
    f32 = np.float32
    per_frame = (verts["left"].astype(f32), verts["right"].astype(f32), valid["left"],
                 valid["right"], arti.astype(f32), rot.astype(f32), trans.astype(f32))
    scalars = (f32(params.spring_constant), f32(params.delta), f32(params.tau))

    def args(lo, hi, B):
        """Frames lo:hi padded to B with invalid copies of the last frame (fixed shapes)."""
        out = []
        for a in per_frame:
            a = a[lo:hi]
            if B > len(a):
                pad = np.repeat(a[-1:], B - len(a), axis=0)
                if pad.dtype == bool:
                    pad[:] = False
                a = np.concatenate([a, pad])
            out.append(a)
        return (*out, *scalars)

    out = {}
    for s in SIDES:
        out.update(zip((f"{s}_force", f"{s}_contact", f"{s}_dist"), empty_hand(F, nv[s])))
    V_O = int(sa.object_verts.shape[0])
    out["object_force"] = np.zeros((F, V_O, 3), np.float32)
    out["object_contact"] = np.zeros((F, V_O), bool)
    if sa.num_slots == 0:  # every vertex culled: nothing can touch
        return out, {"device": dev.platform, "kept_vertices": 0, "timing": {}}
    max_zone = remembered_max_zone(sa)
    t_choose = 0.0
    if batch is None:
        tb = time.perf_counter()
        batch = batch_from_memory(sa, dev, lambda B: args(0, min(F, B), B), max_zone, F)
        t_choose = time.perf_counter() - tb
    else:
        batch = int(max(1, min(batch, F))) if F else 1
    t_compile, reruns, max_seen = 0.0, 0, 0
    bar = tqdm(total=F, unit="frame", disable=not progress, desc="label mjx")
    t_start = time.perf_counter()

    def dispatch(lo, zone):
        """Start batch `lo` on the device (asynchronous): (lo, hi, max_zone used, outputs)."""
        hi = min(F, lo + batch)
        a = jax.device_put(args(lo, hi, batch), dev)
        return lo, hi, zone, compiled_labeller(sa, a, zone, dev)(sa, *a)

    # One batch in flight while the previous one is fetched (JAX dispatch is asynchronous):
    # the host copy and scatter of batch i overlap the device work of batch i+1.
    todo = collections.deque(range(0, F, batch))
    inflight: collections.deque = collections.deque()

    def fill():
        while todo and len(inflight) < 1:
            inflight.append(dispatch(todo.popleft(), max_zone))

    tc = time.perf_counter()
    fill()
    while inflight:
        lo, hi, zone, res = inflight.popleft()
        fill()
        res = jax.device_get(res)
        if lo == 0 and not t_compile:
            t_compile = time.perf_counter() - tc
        seen = int(np.max(res["num_zone"][:hi - lo], initial=0))
        max_seen = max(max_seen, seen)
        if np.any(res["overflow"][:hi - lo]):
            # grow and remember; rerun this batch first (one in flight reruns if it overflows)
            max_zone = max(max_zone, int(min(sa.num_slots, 2 ** math.ceil(math.log2(seen)))))
            _remember_max_zone(sa, max_zone)
            reruns += 1
            inflight.appendleft(dispatch(lo, max_zone))
            continue
        for key in out:
            out[key][lo:hi] = res[key][:hi - lo]
        bar.update(hi - lo)
    _remember_max_zone(sa, max_zone)
    bar.close()
    for s in SIDES:
        if nv[s]:
            out[f"{s}_force"][~valid[s]] = 0.0
            out[f"{s}_contact"][~valid[s]] = False
            out[f"{s}_dist"][~valid[s]] = np.inf
    total = time.perf_counter() - t_start
    meta = {"device": dev.platform, "batch": batch, "max_zone": max_zone,
            "num_near_verts": sa.num_near_verts, "zone_reruns": reruns,
            "max_zone_vertices": max_seen, "kept_vertices": sa.num_slots,
            "timing": {"put_model_s": round(t_put, 3), "batch_choice_s": round(t_choose, 3),
                       "first_call_s": round(t_compile, 3),
                       "frames_per_s_after_compile": round(
                           (F - min(F, batch)) / max(total - t_compile, 1e-9), 2)
                       if F > batch else None}}
    return out, meta
