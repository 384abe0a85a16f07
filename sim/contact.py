"""Exact contact and force kernels of the EgoPHI label definition (DESIGN.md, "Label definition").

The paper (Sec. 3.2, "Physically Simulating Contact and Force") labels each hand vertex with a
penalty-contact force of SOFA: a vertex at signed distance `s` from the object surface, inside
the contact proximity zone `s < delta`, is pushed out along the outward object normal `n` at its
closest surface point `p` with `f = k * (delta - s) * n`; contact masks keep `s < tau`; the
reaction `-f` acts on the object at `p` (Newton's third law).

This module holds the geometry and force maths only, as pure array functions:
  * point-triangle closest points (numpy float64 and JAX twins, same arithmetic),
  * angle-weighted pseudo-normals (sign of the distance at faces, edges and corners),
  * `reference_query`: exact float64 signed distance to a full triangle mesh (the `reference`
    backend and the yardstick every other backend is measured against),
  * `query_candidates[_jax]`: the same restricted to candidate triangles (the exact refinement
    behind the `mujoco` / `mjx` broad phases; differentiable in JAX),
  * `penalty_forces`, `spread_reaction`, `object_contact_reference`, `reference_labels`.

Normal convention (every function here): `n_i` is the outward object normal at `p_i`. With
`u = v_i - p_i`: when `p_i` lies inside a face, `n_i` is that face's normal (turned to point
from the surface towards the outside, `n . sign(s) u >= 0`; for an oriented mesh the face
normal itself), exact however close `v_i` is; on an edge or a corner, `n_i = sign(s_i) u / |u|`
when `|s_i| > FEATURE_EPS` (so `n_i` points from the surface towards the outside on both sides
of it), else the unit pseudo-normal of that edge or corner. `s_i = 0` when `|u| <= 1e-9` m.

Sign rules (`mesh_check`): "pseudonormal" (closed, consistently oriented meshes) or "winding"
(inside iff the generalized winding number exceeds 1/2; open meshes, overlapping shells,
self-intersections). Topology (pseudo-normals, open-edge tests) is taken after welding vertices
at identical positions.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from tqdm import tqdm

from egophi.sim import _trigeom as tg

# |u| below which a point counts as lying on the surface (m): its distance is 0.
ON_SURFACE_EPS = 1e-9
# |s| below which a closest point on an edge or a corner takes the feature's pseudo-normal
# instead of the direction of u = v - p (m): float32 posing leaves ~1e-7 m of noise in u, whose
# direction is meaningless close to the surface. Face-interior closest points always take the
# face normal (exact), so this only concerns edges and corners.
FEATURE_EPS = 1e-5
ON_SURFACE_EPS32 = 1e-7  # the same for float32 kernels (distance set to 0 below)
# Internal stand-in for +inf squared distances in the JAX path (keeps gradients finite).
_BIG = 1e30


# --------------------------------------------------------------------------------------------
# Containers


@dataclass(frozen=True)
class ContactParams:
    """Penalty-contact parameters of the label definition.

    SOFA's penalty contact (`BarycentricPenalityContact` -> `PenalityContactForceField`) gives
    each contact a spring of constant `ks = contactStiffness_1 * contactStiffness_2 / d0`, where
    `d0` is the contact distance, and force `ks * (d0 - dist) * n` while `dist < d0`. The
    reference scene sets `contactStiffness = 10` on every body and `d0 = 0.02 m`, hence
    `k = 10 * 10 / 0.02 = 5000 N/m`. Only the product matters for the labels, so `k` may be
    given directly instead.

    Attributes:
      stiffness: SOFA `contactStiffness` of each body (dimensionless in SOFA; both bodies equal).
      delta:     contact distance: width of the proximity zone, m.
      tau:       contact-mask threshold on the signed distance, m.
      k:         explicit spring constant, N/m; None derives it from `stiffness` and `delta`.
    """

    stiffness: float = 10.0
    delta: float = 0.02
    tau: float = 0.0025
    k: float | None = None

    @property
    def spring_constant(self):
        """k in N/m: `k` if given, else `stiffness * stiffness / delta` (5000 by default)."""
        if self.k is not None:
            return self.k
        return self.stiffness * self.stiffness / self.delta

    def validate(self) -> ContactParams:
        """Raise ValueError unless every parameter is a positive finite number; returns self."""
        for name in ("stiffness", "delta", "tau", "k"):
            value = getattr(self, name)
            if value is None and name == "k":
                continue
            try:
                ok = math.isfinite(float(value)) and float(value) > 0
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValueError(f"ContactParams.{name} must be a positive number, got {value!r}")
        return self


@dataclass(frozen=True)
class SurfaceQuery:
    """Closest-surface query of N points (leading batch axes allowed).

    Attributes:
      dist:    (..., N) float      signed distance, m (negative inside; +inf: not resolved/far).
      closest: (..., N, 3) float   closest surface point p_i (0 where dist is +inf).
      normal:  (..., N, 3) float   outward unit object normal n_i (module docstring; 0 if far).
      face:    (..., N) int        triangle holding p_i (-1 if far).
      bary:    (..., N, 3) float   barycentric weights of p_i in `face` where its reaction acts
                                   (`reaction_bary`: snapped to an edge or corner within
                                   FEATURE_EPS; 0 if far).
    """

    dist: Any
    closest: Any
    normal: Any
    face: Any
    bary: Any

    def replace(self, **changes) -> SurfaceQuery:
        import dataclasses

        return dataclasses.replace(self, **changes)


class PseudoNormals(NamedTuple):
    """Angle-weighted pseudo-normals of a mesh (unit; zero where undefined, e.g. degenerate).

    A NamedTuple, hence a JAX pytree as is.

    Attributes:
      face: (T, 3)     face normals.
      edge: (T, 3, 3)  edge[t, j]: pseudo-normal of local edge (f[t, j], f[t, (j+1) % 3]).
      vert: (V, 3)     vertex pseudo-normals.
    """

    face: Any
    edge: Any
    vert: Any


_REGISTERED = False


def _register_pytrees() -> None:
    """Make ContactParams and SurfaceQuery JAX pytrees (lazily: importing jax costs ~1 s)."""
    global _REGISTERED
    if _REGISTERED:
        return
    import jax

    jax.tree_util.register_dataclass(ContactParams, data_fields=["stiffness", "delta", "tau", "k"],
                                     meta_fields=[])
    jax.tree_util.register_dataclass(SurfaceQuery,
                                     data_fields=["dist", "closest", "normal", "face", "bary"],
                                     meta_fields=[])
    _REGISTERED = True


if "jax" in sys.modules:  # jax already paid for: register now, so containers can enter jit.
    _register_pytrees()


def _jnp():
    _register_pytrees()
    import jax.numpy as jnp

    return jnp


# --------------------------------------------------------------------------------------------
# Point-triangle kernels


def closest_point_on_triangle(p, a, b, c) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on triangles (a, b, c) to points p (Ericson's region method), float64.

    Args:
      p, a, b, c: (..., 3) arrays, broadcast against each other.

    Returns:
      (q (..., 3), bary (..., 3)): the closest point and its barycentric weights (exact 0 / 1
      in edge and vertex regions). Zero-area triangles (collinear or repeated vertices) use the
      closest point on their longest edge, so the result is never NaN.
    """
    p, a, b, c = (np.asarray(x, dtype=np.float64) for x in (p, a, b, c))
    return tg.closest_point_xp(np, p, a, b, c)


def closest_point_on_triangle_jax(p, a, b, c):
    """JAX twin of `closest_point_on_triangle` (jit / vmap / grad safe, finite gradients).

    Plane projection when it falls inside the triangle, else the nearest of the three edges:
    the same point as Ericson's region method to rounding, with half the XLA compile time.
    Divisions are guarded with the "double where" trick, so gradients are finite everywhere.

    Args:
      p, a, b, c: (..., 3) jax arrays of one float dtype.

    Returns:
      (q (..., 3), bary (..., 3)).
    """
    jnp = _jnp()
    p, a, b, c = jnp.broadcast_arrays(*(jnp.asarray(x) for x in (p, a, b, c)))
    return tg.closest_point(jnp, p, a, b, c)


def mesh_pseudonormals(verts, faces, xp=np) -> PseudoNormals:
    """Angle-weighted pseudo-normals (Baerentzen & Aanaes 2005) of a triangle mesh.

    For a closed, consistently oriented manifold, `(v - p) . n_feature > 0` iff v is outside,
    where p is v's closest surface point and n_feature the pseudo-normal of the face, edge or
    corner holding p. Degenerate (zero-area) triangles get zero weight.

    Args:
      verts: (V, 3) vertex positions (numpy, or traced jax arrays with xp=jax.numpy).
      faces: (T, 3) int numpy array (static connectivity; with numpy, welded at identical
        vertex positions first, so texture seams and STL soups are not open edges).
      xp: numpy or jax.numpy.

    Returns:
      PseudoNormals(face (T, 3), edge (T, 3, 3), vert (V, 3)), unit or zero.
    """
    faces = np.asarray(faces, dtype=np.int64)
    rep = None
    if xp is np:
        from egophi.sim.mesh_check import weld_map

        verts = np.asarray(verts, dtype=np.float64)
        _check_mesh(verts, faces)
        rep = weld_map(verts)
        faces = rep[faces]
    else:
        _register_pytrees()
        verts = xp.asarray(verts)
    _check_mesh(verts, faces)
    topo = tg.mesh_topology(faces, verts.shape[0])
    face, edge, vert, _ = tg.pseudonormals_xp(xp, verts, topo)
    if rep is not None:  # vertices at one position share its pseudo-normal
        vert = vert[rep]
    return PseudoNormals(face=face, edge=edge, vert=vert)


def _feature_pseudonormal(xp, bary, tri, pseudo: PseudoNormals, faces):
    """Pseudo-normal of the feature holding a closest point, read from its exact barycentrics.

    No zero weight: the face; one zero (index z): the edge opposite vertex z, i.e. local edge
    (z + 1) % 3; two zeros: the corner with the non-zero weight.
    """
    zero = bary == 0
    nz = xp.sum(zero, axis=-1)
    z = xp.argmax(zero, axis=-1)
    m = xp.argmax(~zero, axis=-1)
    n_face = pseudo.face[tri]
    n_edge = pseudo.edge[tri, (z + 1) % 3]
    n_vert = pseudo.vert[faces[tri, m]]
    out = xp.where((nz == 1)[..., None], n_edge, n_face)
    return xp.where((nz >= 2)[..., None], n_vert, out)


def _snap_bary(xp, bary, a, b, c):
    """Barycentrics of the point moved onto its nearest edge, then corner, when that is close.

    The point `p = bary . (a, b, c)` is projected orthogonally onto the edge it is nearest
    (`bary_i h_i` is its distance to the edge opposite corner i, `h_i` the triangle's height
    over that edge), clipped to the segment; the projection is taken only if it moves `p` by at
    most FEATURE_EPS, and then moved on to the nearer end of the edge if that end is within
    FEATURE_EPS. So `p` moves by at most 2 FEATURE_EPS, on slivers thinner than FEATURE_EPS
    too, and an on-surface point within rounding of an edge or a corner gets that feature
    (zero weights) whichever of its triangles found it. The result sums to 1.
    """
    corners = xp.stack([a, b, c], -2)  # (..., 3, 3)
    p = xp.sum(bary[..., None] * corners, -2)
    n2 = tg.safe_norm(xp, xp.cross(b - a, c - a))  # twice the area
    edges = xp.stack([tg.safe_norm(xp, c - b), tg.safe_norm(xp, a - c), tg.safe_norm(xp, b - a)],
                     -1)
    e = bary * (n2[..., None] * tg.safe_div(xp, 1.0, edges))  # distance to each edge
    i = xp.argmin(e, axis=-1)
    eye = xp.eye(3, dtype=bary.dtype)
    pick = lambda k: xp.sum(eye[k][..., None] * corners, -2)  # noqa: E731
    j, k = (i + 1) % 3, (i + 2) % 3
    pj, pk = pick(j), pick(k)
    ek = pk - pj
    length2 = tg._dot(xp, ek, ek)
    t = xp.clip(tg._dot(xp, p - pj, ek) * tg.safe_div(xp, 1.0, length2), 0.0, 1.0)
    q = pj + t[..., None] * ek
    on_edge = tg.safe_norm(xp, p - q) <= FEATURE_EPS
    length = xp.sqrt(length2)
    near_j = t * length <= FEATURE_EPS
    near_k = (1.0 - t) * length <= FEATURE_EPS
    t = xp.where(near_j & (~near_k | (t <= 0.5)), 0.0, xp.where(near_k, 1.0, t))
    snapped = eye[j] * (1.0 - t)[..., None] + eye[k] * t[..., None]
    return xp.where(on_edge[..., None], snapped, bary)


def reaction_bary(xp, bary, a, b, c):
    """Barycentrics of the point where a reaction acts (`_snap_bary`): the point moves by at
    most 2 FEATURE_EPS, and which object vertices share a reaction no longer depends on which
    of two triangles rounding picked on an edge or a corner."""
    return _snap_bary(xp, bary, a, b, c)


def outward_normal(xp, u, r, sign, bary, tri, corners, pseudo: PseudoNormals, faces):
    """Outward unit normal of the module's convention from the closest-point quantities.

    Args:
      u: (N, 3) v - p; r: (N,) |u|; sign: (N,) +1 outside / -1 inside; bary: (N, 3) exact
      barycentrics of p in triangle `tri` (N,) with corners (a, b, c) each (N, 3); pseudo,
      faces: the mesh's pseudo-normals and triangles.
    """
    a, b, c = corners
    far = r > FEATURE_EPS
    near_bary = _snap_bary(xp, bary, a, b, c)
    interior = xp.where(far, xp.all(bary > 0, axis=-1), xp.all(near_bary > 0, axis=-1))
    n_face = pseudo.face[tri]
    side = xp.where(tg._dot(xp, u, n_face) < 0, -1.0, 1.0).astype(r.dtype)
    n_face = n_face * xp.where(far, sign * side, 1.0).astype(r.dtype)[..., None]
    n_dir = u * (sign * tg.safe_div(xp, 1.0, r))[..., None]
    pn = _feature_pseudonormal(xp, near_bary, tri, pseudo, faces)
    return xp.where(interior[..., None], n_face, xp.where(far[..., None], n_dir, pn))


def _query_candidates_xp(xp, points, verts, faces, cand, pseudo: PseudoNormals) -> SurfaceQuery:
    """Shared body of `query_candidates` / `query_candidates_jax`."""
    valid = cand >= 0
    tri_all = xp.where(valid, cand, 0)
    fv = faces[tri_all]  # (N, C, 3)
    a = verts[fv[..., 0]]
    b = verts[fv[..., 1]]
    c = verts[fv[..., 2]]
    p = points[:, None, :]
    q_all, bary_all = tg.closest_point(xp, xp.broadcast_to(p, a.shape), a, b, c)
    # Degenerate candidates (zero face normal) are not surface: skip them.
    valid = valid & (xp.sum(pseudo.face[tri_all] ** 2, axis=-1) > 0)
    diff = p - q_all
    d2 = xp.where(valid, xp.sum(diff * diff, axis=-1), _BIG)
    j = xp.argmin(d2, axis=1)
    found = xp.any(valid, axis=1)
    take = lambda x: xp.take_along_axis(x, j[:, None, None], axis=1)[:, 0]  # noqa: E731
    q = take(q_all)
    bary = take(bary_all)
    tri = xp.take_along_axis(tri_all, j[:, None], axis=1)[:, 0]
    u = points - q
    r = tg.safe_norm(xp, u)
    pn = _feature_pseudonormal(xp, bary, tri, pseudo, faces)
    sign = xp.where(xp.sum(u * pn, axis=-1) < 0, -1.0, 1.0).astype(r.dtype)
    on_surface = r <= ON_SURFACE_EPS
    corners = (take(a), take(b), take(c))
    normal = outward_normal(xp, u, r, sign, bary, tri, corners, pseudo, faces)
    bary = reaction_bary(xp, bary, *corners)
    dist = xp.where(found, xp.where(on_surface, 0.0, sign * r), xp.inf)
    zero3 = xp.zeros_like(q)
    return SurfaceQuery(
        dist=dist,
        closest=xp.where(found[:, None], q, zero3),
        normal=xp.where(found[:, None], normal, zero3),
        face=xp.where(found, tri, -1),
        bary=xp.where(found[:, None], bary, zero3),
    )


def surface_at(points, verts, faces, face, pseudo: PseudoNormals, sign=None) -> SurfaceQuery:
    """Signed distance of points to one known triangle each (numpy float64).

    Args:
      points: (N, 3); verts (V, 3), faces (T, 3), pseudo: the mesh and its pseudo-normals.
      face: (N,) triangle of each point (-1: none: dist +inf).
      sign: (N,) +1 / -1 side of each point, or None: the pseudo-normal sign of its feature.

    Returns:
      SurfaceQuery (normals by the module's convention for that sign).
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    face = np.asarray(face, np.int64).reshape(-1)
    ok = face >= 0
    f = np.maximum(face, 0)
    tri = np.asarray(verts, np.float64)[np.asarray(faces)[f]]
    q, bary = tg.closest_point_xp(np, points, tri[:, 0], tri[:, 1], tri[:, 2])
    u = points - q
    r = np.linalg.norm(u, axis=-1)
    pn = _feature_pseudonormal(np, bary, f, pseudo, np.asarray(faces))
    if sign is None:
        sign = np.where(np.sum(u * pn, -1) < 0, -1.0, 1.0)
    sign = np.asarray(sign, np.float64)
    corners = (tri[:, 0], tri[:, 1], tri[:, 2])
    normal = outward_normal(np, u, r, sign, bary, f, corners, pseudo, np.asarray(faces))
    bary = reaction_bary(np, bary, *corners)
    dist = np.where(ok, np.where(r <= ON_SURFACE_EPS, 0.0, sign * r), np.inf)
    zero = np.zeros_like(q)
    return SurfaceQuery(dist=dist, closest=np.where(ok[:, None], q, zero),
                        normal=np.where(ok[:, None], normal, zero), face=np.where(ok, face, -1),
                        bary=np.where(ok[:, None], bary, zero))


def query_candidates(points, verts, faces, cand, pseudo: PseudoNormals) -> SurfaceQuery:
    """Exact signed distance of points to their candidate triangles only (numpy float64).

    The sign is the pseudo-normal sign of the closest feature, correct for closed, consistently
    oriented meshes (no winding-number cross-check here; see `reference_query`).

    Args:
      points: (N, 3) query points.
      verts: (V, 3) mesh vertices.
      faces: (T, 3) int triangles.
      cand: (N, C) int triangle indices per point, -1 = padding.
      pseudo: `mesh_pseudonormals(verts, faces)` (same vertex positions, or points expressed in
        the frame the pseudo-normals were computed in).

    Returns:
      SurfaceQuery of (N,) points; points without a valid (non-degenerate) candidate get
      dist = +inf, normal 0, face -1.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    cand = np.asarray(cand, dtype=np.int64).reshape(len(points), -1)
    pseudo = PseudoNormals(*(np.asarray(x, dtype=np.float64) for x in pseudo))
    if cand.shape[1] == 0:
        return _far_query(len(points))
    return _query_candidates_xp(np, points, verts, faces, cand, pseudo)


def query_candidates_jax(points, verts, faces, cand, pseudo: PseudoNormals) -> SurfaceQuery:
    """JAX twin of `query_candidates`: vectorised, jit-able, differentiable in points and verts.

    Args:
      points: (N, 3) jax array.
      verts: (V, 3) jax array.
      faces: (T, 3) int array.
      cand: (N, C) int32 triangle indices, -1 = padding.
      pseudo: PseudoNormals as arrays (see `query_candidates`).

    Returns:
      SurfaceQuery of (N,) points. Points without a valid candidate: dist = +inf (computed from
      a big finite stand-in, so gradients stay finite), normal 0, face -1.
    """
    jnp = _jnp()
    points = jnp.asarray(points)
    return _query_candidates_xp(jnp, points, jnp.asarray(verts, points.dtype), jnp.asarray(faces),
                                jnp.asarray(cand), PseudoNormals(
                                    *(jnp.asarray(x, points.dtype) for x in pseudo)))


# --------------------------------------------------------------------------------------------
# Force law and reactions


def _concrete(*values) -> bool:
    return all(v is None or isinstance(v, (int, float, np.number)) for v in values)


def penalty_forces(dist, normal, valid, params: ContactParams, xp=np):
    """Penalty force law and contact mask of the label definition.

        d = max(0, delta - s);  f = k d n;  contact = s < tau;  force = contact * f

    Args:
      dist: (..., N) signed distance s, m (+inf allowed).
      normal: (..., N, 3) outward unit object normal n.
      valid: (..., N) bool; invalid vertices get zero force, no contact, +inf distance.
      params: ContactParams (fields may be traced JAX values under xp=jax.numpy).
      xp: numpy or jax.numpy (differentiable in dist, normal, k and delta under JAX).

    Returns:
      (force (..., N, 3) N, contact (..., N) bool, dist_out (..., N) = s where s < delta,
      else +inf).
    """
    if xp is not np:
        _register_pytrees()
    if _concrete(params.stiffness, params.delta, params.tau, params.k):
        params.validate()
    k = params.spring_constant
    delta = params.delta
    dist = xp.asarray(dist)
    normal = xp.asarray(normal)
    valid = xp.asarray(valid, dtype=bool)
    in_zone = valid & (dist < delta)
    s_safe = xp.where(in_zone, dist, delta)  # keeps +inf out of the arithmetic (and gradients)
    depth = xp.maximum(delta - s_safe, 0.0)
    contact = valid & (dist < params.tau)
    force = xp.where(contact[..., None], (k * depth)[..., None] * normal, 0.0)
    dist_out = xp.where(in_zone, dist, xp.inf)
    return force, contact, dist_out


def spread_reaction(hand_force, face, bary, faces, num_object_verts: int, xp=np):
    """Newton's third law: spread each hand force's reaction over its object triangle.

    The reaction -f_i acts at p_i = sum_j bary_ij * v(faces[face_i, j]) and is split among the
    three vertices by the barycentric weights, so sum(object force) = -sum(hand force) per frame.

    Args:
      hand_force: (F, N, 3) masked hand forces, N.
      face: (F, N) int object triangle holding p_i (-1: none).
      bary: (F, N, 3) barycentric weights of p_i.
      faces: (T, 3) int object triangles.
      num_object_verts: V_O.
      xp: numpy or jax.numpy.

    Returns:
      (F, V_O, 3) object vertex forces, N.
    """
    hand_force = xp.asarray(hand_force)
    face = xp.asarray(face)
    bary = xp.asarray(bary, dtype=hand_force.dtype)
    nf = hand_force.shape[0]
    ok = face >= 0
    vid = xp.asarray(faces)[xp.where(ok, face, 0)]  # (F, N, 3)
    w = xp.where(ok[..., None], bary, 0.0)
    contrib = -w[..., :, None] * hand_force[..., None, :]  # (F, N, 3 corners, 3 xyz)
    flat = (xp.arange(nf)[:, None, None] * num_object_verts + vid).reshape(-1)
    contrib = contrib.reshape(-1, 3)
    size = nf * num_object_verts
    if xp is np:
        out = np.stack([np.bincount(flat, weights=contrib[:, i], minlength=size)
                        for i in range(3)], axis=-1).astype(hand_force.dtype, copy=False)
    else:
        out = xp.zeros((size, 3), hand_force.dtype).at[flat].add(contrib)
    return out.reshape(nf, num_object_verts, 3)


# --------------------------------------------------------------------------------------------
# Exact reference queries against the full mesh


def _check_mesh(verts, faces) -> None:
    if verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {tuple(verts.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (T, 3), got {tuple(faces.shape)}")
    if faces.size and (faces.min() < 0 or faces.max() >= verts.shape[0]):
        raise ValueError(f"faces index vertices outside [0, {verts.shape[0]})")


def _far_query(n: int) -> SurfaceQuery:
    return SurfaceQuery(dist=np.full(n, np.inf), closest=np.zeros((n, 3)),
                        normal=np.zeros((n, 3)), face=np.full(n, -1, dtype=np.int64),
                        bary=np.zeros((n, 3)))


def _signs(points, q, bary, tri, pseudo, faces, edge_bad, vert_bad):
    """Pseudo-normal sign (+1 / -1), feature pseudo-normal and an 'ambiguous' flag per point."""
    pn = _feature_pseudonormal(np, bary, tri, pseudo, faces)
    u = points - q
    dot = np.sum(u * pn, axis=-1)
    r = np.linalg.norm(u, axis=-1)
    zero = bary == 0
    nz = zero.sum(-1)
    z = np.argmax(zero, axis=-1)
    m = np.argmax(~zero, axis=-1)
    amb = np.where(nz == 1, edge_bad[tri, (z + 1) % 3], False)
    amb |= (nz >= 2) & vert_bad[faces[tri, m]]
    # Nearly tangent approach: rounding could flip the sign; let the winding number decide.
    amb |= (r > ON_SURFACE_EPS) & (np.abs(dot) <= 1e-6 * r)
    return np.where(dot < 0, -1.0, 1.0), pn, amb


def reference_query(points, verts, faces, max_dist: float = np.inf,
                    sign_rule: str = "pseudonormal", return_winding: bool = False,
                    union: bool = True):
    """Exact float64 signed distance from points to a triangle mesh (the `reference` backend).

    Distances are exact (closest point over every triangle that could be closer, found with
    bounding-sphere KD-trees; see `_trigeom.MeshSearch`), to the nearest triangle, internal
    surfaces of overlapping components included. Degenerate triangles are ignored (they hold
    no surface that their neighbours do not). Topology is that of the mesh welded at identical
    vertex positions.

    Sign, rule "pseudonormal" (closed, consistently oriented meshes; `mesh_check`): the
    angle-weighted pseudo-normal of the closest feature, replaced by an inside test (winding
    number > 1/2) where that guarantee fails: closest feature on an open or non-manifold
    edge/corner (e.g. MANO's wrist), nearly tangent approach, or several equally close
    triangles whose signs disagree (coincident surfaces); on surfaces without boundary also for
    every positive sign, so that a point inside one closed component near another (overlapping
    parts) counts as inside the union. The inside test counts signed ray crossings (exact on
    surfaces without boundary) and falls back to the generalized winding number on open meshes.
    Rule "winding": inside iff the exact generalized winding number (solid-angle sum over every
    triangle) exceeds 1/2, for every point.

    Points farther than `max_dist` OUTSIDE the mesh are not resolved (dist = +inf, normal 0,
    face -1). Points inside always get their exact (negative) distance, however deep.

    Args:
      points: (N, 3) query points (any float dtype; computed in float64).
      verts: (V, 3) mesh vertices.
      faces: (T, 3) int triangles (outward = counter-clockwise).
      max_dist: zone outside the mesh that is resolved, m (>= 0; inf = everything).
      sign_rule: "pseudonormal" or "winding".
      return_winding: also return the winding numbers (rule "winding"; NaN where not computed,
        None for the other rule).
      union: rule "pseudonormal" on a surface without boundary: re-test positive signs with
        ray crossings, so that overlapping closed components count as their union (False: the
        sign of the closest sheet, e.g. for hands whose fingers may interpenetrate).

    Returns:
      SurfaceQuery of (N,) points, float64 (and the (N,) winding numbers if asked).

    Raises:
      ValueError: bad shapes, indices, non-finite coordinates, max_dist or rule.
    """
    from egophi.sim.mesh_check import RULES, weld

    points = np.asarray(points, dtype=np.float64)
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    _check_mesh(verts, faces)
    if sign_rule not in RULES:
        raise ValueError(f"sign_rule must be one of {RULES}, got {sign_rule!r}")
    max_dist = float(max_dist)
    if not max_dist >= 0:
        raise ValueError(f"max_dist must be >= 0, got {max_dist}")
    if not (np.isfinite(points).all() and np.isfinite(verts).all()):
        raise ValueError("points and verts must be finite")
    n = len(points)
    out = _far_query(n)
    wind = np.full(n, np.nan) if sign_rule == "winding" else None
    done = (lambda: (out, wind)) if return_winding else (lambda: out)  # noqa: E731
    if n == 0 or len(faces) == 0:
        return done()
    faces = weld(verts, faces)
    topo = tg.mesh_topology(faces, len(verts))
    fn, en, vn, degenerate = tg.pseudonormals_xp(np, verts, topo)
    good = ~degenerate
    if not good.any():
        return done()
    pseudo = PseudoNormals(fn, en, vn)
    search = tg.MeshSearch(verts, faces, good, topo)
    sel = np.arange(n)
    if math.isfinite(max_dist):
        used = verts[search.used_verts]
        lo = used.min(axis=0) - max_dist
        hi = used.max(axis=0) + max_dist
        sel = np.nonzero(np.all((points >= lo) & (points <= hi), axis=1))[0]
    if len(sel) == 0:
        return done()
    p = points[sel]
    upper = search.upper_bound(p)
    d, tri, q, bary, ties = search.nearest(p, np.minimum(upper, max_dist))
    resolved = tri >= 0
    if sign_rule == "winding":
        gf = faces[good]
        w = tg._winding_exact(p, verts[gf[:, 0]], verts[gf[:, 1]], verts[gf[:, 2]], 1 << 18)
        wind[sel] = w
        sign = np.where(w > 0.5, -1.0, 1.0)
        pn = np.zeros((len(p), 3))
        r_idx = np.nonzero(resolved)[0]
        pn[r_idx] = _feature_pseudonormal(np, bary[r_idx], tri[r_idx], pseudo, faces)
        deep = np.nonzero(~resolved & (w > 0.5))[0]
    else:
        sign, pn, deep = _pseudonormal_signs(p, d, tri, q, bary, ties, resolved, pseudo, faces,
                                             topo, good, verts, union)
    if len(deep):  # inside, farther than max_dist: exact search bounded by the upper bound
        d2, tri2, q2, b2, _ = search.nearest(p[deep], upper[deep])
        if np.any(tri2 < 0):  # no incident-face bound: search everything
            miss = np.nonzero(tri2 < 0)[0]
            res = search.nearest(p[deep[miss]], np.full(len(miss), np.inf))
            d2[miss], tri2[miss], q2[miss], b2[miss] = res[:4]
        d[deep], tri[deep], q[deep], bary[deep] = d2, tri2, q2, b2
        pn[deep] = _feature_pseudonormal(np, b2, tri2, pseudo, faces)
        sign[deep] = -1.0
        resolved[deep] = True
    u = p - q
    on_surface = d <= ON_SURFACE_EPS
    tc = verts[faces[np.maximum(tri, 0)]]
    corners = (tc[:, 0], tc[:, 1], tc[:, 2])
    normal = outward_normal(np, u, np.where(np.isfinite(d), d, 0.0), sign, bary,
                            np.maximum(tri, 0), corners, pseudo, faces)
    bary = reaction_bary(np, bary, *corners)
    r = sel[resolved]
    out.dist[r] = np.where(on_surface, 0.0, sign * d)[resolved]
    out.closest[r] = q[resolved]
    out.normal[r] = normal[resolved]
    out.face[r] = tri[resolved]
    out.bary[r] = bary[resolved]
    return done()


def _pseudonormal_signs(p, d, tri, q, bary, ties, resolved, pseudo, faces, topo, good, verts,
                        union: bool = True):
    """Signs of the "pseudonormal" rule (see `reference_query`): (sign, feature pseudo-normal,
    indices of unresolved points that lie inside, i.e. deeper than max_dist)."""
    edge_bad, vert_bad, balanced = tg.ambiguous_features(faces, topo, good)
    sign = np.ones(len(p))
    pn = np.zeros((len(p), 3))
    amb = np.zeros(len(p), dtype=bool)
    r_idx = np.nonzero(resolved)[0]
    if len(r_idx):
        sign[r_idx], pn[r_idx], amb[r_idx] = _signs(p[r_idx], q[r_idx], bary[r_idx], tri[r_idx],
                                                    pseudo, faces, edge_bad, vert_bad)
        # Equally close triangles voting differently (coincident or mis-oriented surfaces).
        t_pt, t_tri, t_q, t_b = ties
        if len(t_pt):
            t_sign, _, _ = _signs(p[t_pt], t_q, t_b, t_tri, pseudo, faces, edge_bad, vert_bad)
            amb[t_pt[t_sign != sign[t_pt]]] = True
    if balanced and union:
        # A positive pseudo-normal sign only says "outside the component holding p". Where
        # closed components overlap (parts of one template interpenetrating at a hinge), the
        # point may still be inside another one: let the exact, cheap ray-crossing test decide
        # (a negative sign is always right: inside the component of p, hence inside the union).
        amb |= resolved & (sign > 0)
    amb &= d > ON_SURFACE_EPS  # on the surface the sign does not matter
    # Inside test for ambiguous signs and for points with no surface within max_dist.
    test = np.nonzero(amb | ~resolved)[0]
    deep = np.zeros(0, np.int64)
    if len(test):
        inside = tg.inside_mesh(p[test], verts, faces[good], balanced)
        is_amb = amb[test]
        sign[test[is_amb]] = np.where(inside[is_amb], -1.0, 1.0)
        deep = test[~is_amb & inside]
    return sign, pn, deep


def object_contact_reference(object_verts, object_force, hands, tau: float) -> np.ndarray:
    """Object contact mask: receives force, or signed distance to a hand surface below tau.

    The signed distance is `reference_query` against the hand mesh (the hand labels' quantity
    with the roles swapped): below `tau` means within `tau` of the hand surface or inside the
    hand (pseudo-normal of the closest hand feature; the inside test where that feature is open
    or non-manifold, e.g. at MANO's wrist, where the winding number > 1/2 decides). The hand is
    taken as one surface (`union=False`): where fingers interpenetrate, the closest sheet's
    side counts.

    Args:
      object_verts: (V_O, 3) posed object vertices.
      object_force: (V_O, 3) object vertex forces (any non-zero component counts), or (V_O,)
        bool: the vertices that receive force.
      hands: list of (verts (N, 3), faces (T, 3)) hand meshes present in the frame.
      tau: proximity threshold, m.

    Returns:
      (V_O,) bool.
    """
    object_verts = np.asarray(object_verts, dtype=np.float64)
    object_force = np.asarray(object_force)
    contact = (object_force.astype(bool).copy() if object_force.ndim == 1
               else np.any(object_force != 0, axis=-1))
    for hv, hf in hands:
        hv = np.asarray(hv, dtype=np.float64)
        hf = np.asarray(hf, dtype=np.int64)
        _check_mesh(hv, hf)
        lo = hv.min(axis=0) - tau
        hi = hv.max(axis=0) + tau
        cand = np.nonzero(~contact & np.all((object_verts >= lo) & (object_verts <= hi), axis=1))[0]
        if len(cand):
            # every candidate resolved (no max_dist): the closest sheet decides its side
            q = reference_query(object_verts[cand], hv, hf, union=False)
            contact[cand] = q.dist < tau
    return contact


def receives_force(contact, face, bary, faces, num_object_verts: int) -> np.ndarray:
    """(V_O,) bool: corners, with non-zero barycentric weight, of the triangles holding the
    closest points of in-contact hand vertices (contact (N,), face (N,), bary (N, 3))."""
    out = np.zeros(num_object_verts, bool)
    ok = np.asarray(contact, bool) & (np.asarray(face) >= 0)
    corners = np.asarray(faces)[np.asarray(face)[ok]]
    out[corners[np.asarray(bary)[ok] > 0]] = True
    return out


def reference_labels(hands: dict, object_verts, object_faces, params: ContactParams,
                     progress: bool = False, sign_rule: str = "pseudonormal"
                     ) -> dict[str, np.ndarray]:
    """Exact labels of a sequence against the full object mesh (the `reference` backend maths).

    Args:
      hands: side -> (verts (F, N, 3), faces (T, 3), valid (F,) bool or None).
      object_verts: (F, V_O, 3) posed object vertices.
      object_faces: (T_O, 3) object triangles.
      params: ContactParams.
      progress: show a tqdm bar over frames.
      sign_rule: the object's sign rule (`mesh_check`): "pseudonormal" or "winding".

    Returns:
      {side}_force (F, N, 3) float32, {side}_contact (F, N) bool, {side}_dist (F, N) float32
      (+inf beyond delta), object_force (F, V_O, 3) float32, object_contact (F, V_O) bool,
      ambiguous (F,) int: in-zone hand vertices with |w - 1/2| < `mesh_check.AMBIGUOUS_BAND`
      (rule "winding"; the sign is still w > 1/2, but the mesh does not say it clearly).

    Raises:
      ValueError: inconsistent shapes or invalid parameters.
    """
    params.validate()
    object_verts = np.asarray(object_verts, dtype=np.float64)
    object_faces = np.asarray(object_faces, dtype=np.int64)
    if object_verts.ndim != 3 or object_verts.shape[2] != 3:
        raise ValueError(f"object_verts must have shape (F, V_O, 3), got {object_verts.shape}")
    nf, nv = object_verts.shape[:2]
    prepared = {}
    for side, entry in hands.items():
        hv, hf, valid = entry
        hv = np.asarray(hv)
        if hv.ndim != 3 or hv.shape[0] != nf or hv.shape[2] != 3:
            raise ValueError(f"{side} verts must have shape ({nf}, N, 3), got {hv.shape}")
        valid = np.ones(nf, bool) if valid is None else np.asarray(valid, dtype=bool).reshape(-1)
        if valid.shape != (nf,):
            raise ValueError(f"{side} valid must have shape ({nf},), got {valid.shape}")
        prepared[side] = (hv, np.asarray(hf, dtype=np.int64), valid)
    out: dict[str, np.ndarray] = {}
    for side, (hv, _, _) in prepared.items():
        out[f"{side}_force"] = np.zeros(hv.shape, np.float32)
        out[f"{side}_contact"] = np.zeros(hv.shape[:2], bool)
        out[f"{side}_dist"] = np.full(hv.shape[:2], np.inf, np.float32)
    out["object_force"] = np.zeros((nf, nv, 3), np.float32)
    out["object_contact"] = np.zeros((nf, nv), bool)
    out["ambiguous"] = np.zeros(nf, np.int64)
    from egophi.sim.mesh_check import AMBIGUOUS_BAND

    for f in tqdm(range(nf), desc="reference labels", unit="frame", disable=not progress):
        ov = object_verts[f]
        obj_force = np.zeros((nv, 3))
        receives = np.zeros(nv, bool)
        present = []
        for side, (hv, hf, valid) in prepared.items():
            if not valid[f]:
                continue
            if not np.isfinite(hv[f]).all():
                raise ValueError(f"{side} hand vertices of frame {f} are not finite "
                                 "(mark the frame invalid instead)")
            q, w = reference_query(hv[f], ov, object_faces, max_dist=params.delta,
                                   sign_rule=sign_rule, return_winding=True)
            force, contact, dist = penalty_forces(q.dist, q.normal, np.ones(len(q.dist), bool),
                                                  params)
            obj_force += spread_reaction(force[None], q.face[None], q.bary[None], object_faces,
                                         nv)[0]
            receives |= receives_force(contact, q.face, q.bary, object_faces, nv)
            if w is not None:
                amb = np.isfinite(dist) & (np.abs(np.nan_to_num(w, nan=0.0) - 0.5) < AMBIGUOUS_BAND)
                out["ambiguous"][f] += int(amb.sum())
            out[f"{side}_force"][f] = force
            out[f"{side}_contact"][f] = contact
            out[f"{side}_dist"][f] = dist
            present.append((hv[f], hf))
        out["object_force"][f] = obj_force
        out["object_contact"][f] = object_contact_reference(ov, receives, present, params.tau)
    return out
