"""Closest points, pseudo-normals and candidate-triangle queries of the label definition.

The geometry kernels under `contact` (which re-exports every public name here): point-triangle
closest points (numpy float64 and JAX twins, same arithmetic), angle-weighted pseudo-normals,
the outward normal and reaction convention, and `query_candidates[_jax]`: the exact signed
distance restricted to candidate triangles (the refinement behind the `mujoco` / `mjx` broad
phases; differentiable in JAX). The normal convention is stated in `contact`'s docstring.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from egophi.sim.geometry import triangles as tg

# |u| below which a point counts as lying on the surface (m): its distance is 0.
ON_SURFACE_EPS = 1e-9
# |s| below which a closest point on an edge or a corner takes the feature's pseudo-normal
# instead of the direction of u = v - p (m): float32 posing leaves ~1e-7 m of noise in u, whose
# direction is meaningless close to the surface. Face-interior closest points always take the
# face normal (exact), so this only concerns edges and corners.
FEATURE_EPS = 1e-5
ON_SURFACE_EPS32 = 1e-7  # the same for float32 kernels (distance set to 0 below)
# Tie band of the coincident-surface rule (DESIGN.md, "Coincident surfaces"), m: a part whose
# nearest distance is within TIE_BAND of the object's nearest distance is tied with it, and of
# the tied parts the lowest part index gives the normal and receives the reaction. 100x the
# float32 distance noise of the `mjx` path (~1e-8 m at 0.1 m from the object origin).
TIE_BAND = 1e-6
# |u . n| / |u| at or below which the pseudo-normal sign of a point at distance |u| counts as a
# nearly tangent approach that rounding could flip: the inside test decides (the reference and
# the device's object mask alike).
TANGENT_REL = 1e-6
# Internal stand-in for +inf squared distances in the JAX path (keeps gradients finite).
_BIG = 1e30



# --------------------------------------------------------------------------------------------
# Containers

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




_LAZY_PYTREES: dict[type, list[str]] = {}  # dataclass -> data fields, not yet registered


def lazy_pytree(cls: type, fields: list[str]) -> type:
    """Register the dataclass `cls` as a JAX pytree once JAX is in use (importing jax costs
    ~1 s): now if it is already imported, else at the first `_jnp()` / `_register_pytrees()`."""
    _LAZY_PYTREES[cls] = list(fields)
    if "jax" in sys.modules:  # jax already paid for: register now, so containers can enter jit
        _register_pytrees()
    return cls


def _register_pytrees() -> None:
    if not _LAZY_PYTREES:
        return
    import jax

    for cls in list(_LAZY_PYTREES):
        jax.tree_util.register_dataclass(cls, data_fields=_LAZY_PYTREES.pop(cls), meta_fields=[])


lazy_pytree(SurfaceQuery, ["dist", "closest", "normal", "face", "bary"])


def _jnp():
    _register_pytrees()
    import jax.numpy as jnp

    return jnp


def tie_part(xp, part_dist):
    """The coincident-surface tie rule over parts: (lowest part index whose nearest distance is
    within TIE_BAND of the minimum (P, M) -> (M,), the minimum (M,)).

    `part_dist` (P, M) holds each part's exact nearest (unsigned) distance per point, parts in
    index order (static part first). Where only one part is that close this is the argmin."""
    dmin = xp.min(part_dist, axis=0)
    tied = part_dist <= dmin + TIE_BAND
    return xp.argmax(tied, axis=0), dmin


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
        from egophi.sim.geometry.mesh_check import weld_map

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
