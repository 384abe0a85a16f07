"""Exact float64 signed distance to a full triangle mesh (`reference_query`).

The `reference` backend and the yardstick every other backend is measured against; re-exported
by `contact`. Sign rules and the normal convention are stated in `contact`'s docstring.
"""

from __future__ import annotations

import math

import numpy as np

from egophi.sim.geometry import triangles as tg
from egophi.sim.geometry import winding as wd
from egophi.sim.physics.surface_query import (
    ON_SURFACE_EPS,
    TANGENT_REL,
    TIE_BAND,
    PseudoNormals,
    _check_mesh,
    _far_query,
    _feature_pseudonormal,
    outward_normal,
    reaction_bary,
)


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
    amb |= (r > ON_SURFACE_EPS) & (np.abs(dot) <= TANGENT_REL * r)
    return np.where(dot < 0, -1.0, 1.0), pn, amb


def reference_query(points, verts, faces, max_dist: float = np.inf,
                    sign_rule: str = "pseudonormal", return_winding: bool = False,
                    union: bool = True, face_rank=None):
    """Exact float64 signed distance from points to a triangle mesh (the `reference` backend).

    Distances are exact (closest point over every triangle that could be closer, found with
    bounding-sphere KD-trees; see `geometry.triangles.MeshSearch`), to the nearest triangle, internal
    surfaces of overlapping components included. Degenerate triangles are ignored (they hold
    no surface that their neighbours do not). Topology is that of the mesh welded at identical
    vertex positions.

    Sign, rule "pseudonormal" (closed, consistently oriented meshes; `mesh_check`): the
    angle-weighted pseudo-normal of the closest feature, replaced by an inside test (winding
    number > 1/2) where that guarantee fails: closest feature on an open or non-manifold
    edge/corner (e.g. MANO's wrist), nearly tangent approach, or several equally close
    triangles whose signs disagree (coincident surfaces); and for every positive sign on surfaces
    without boundary (`union`) or every negative sign (not `union`). The inside test counts
    signed ray crossings (exact on surfaces without boundary), else the generalized winding number.
    Rule "winding": inside iff the exact generalized winding number (solid-angle sum over every
    triangle) exceeds 1/2, for every point.

    Points farther than `max_dist` OUTSIDE the mesh are not resolved (dist = +inf, normal 0,
    face -1); points inside always get their exact (negative) distance, however deep.

    Args:
      points: (N, 3) query points (any float dtype; computed in float64).
      verts: (V, 3) mesh vertices.
      faces: (T, 3) int triangles (outward = counter-clockwise).
      max_dist: zone outside the mesh that is resolved, m (>= 0; inf = everything).
      sign_rule: "pseudonormal" or "winding".
      return_winding: also return the winding numbers (rule "winding"; NaN where not computed,
        None for the other rule).
      union: True: overlapping closed components count as their union. False (one surface, a
        hand): inside iff the inside test says so and the closest sheet does not say outside.
      face_rank: (T,) int, optional: the coincident-surface tie rule (DESIGN.md, `_tie_rule`;
        e.g. an object's `face_parts`). None: the nearest triangle gives everything.

    Returns:
      SurfaceQuery of (N,) points, float64 (and the (N,) winding numbers if asked).

    Raises:
      ValueError: bad shapes, indices, non-finite coordinates, max_dist or rule.
    """
    from egophi.sim.geometry.mesh_check import weld

    points, verts, faces, max_dist = _checked_args(points, verts, faces, max_dist, sign_rule)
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
        wind[sel], sign, pn, deep = _winding_signs(p, tri, bary, resolved, verts, faces, good,
                                                   pseudo)
    else:
        sign, pn, deep = _pseudonormal_signs(p, d, tri, q, bary, ties, resolved, pseudo, faces,
                                             topo, good, verts, union)
    if len(deep):  # inside, farther than max_dist: exact search bounded by the upper bound
        _resolve_deep(search, p, upper, deep, (d, tri, q, bary), pn, sign, resolved, pseudo,
                      faces)
    tri, q, bary, sw = _tie_rule(search, p, d, tri, q, bary, resolved, face_rank, len(faces))
    u = p - q
    on_surface = d <= ON_SURFACE_EPS
    tc = verts[faces[np.maximum(tri, 0)]]
    corners = (tc[:, 0], tc[:, 1], tc[:, 2])
    r_u = np.where(sw, np.linalg.norm(u, axis=-1), d)  # |u| of the tied face where switched
    normal = outward_normal(np, u, np.where(np.isfinite(d), r_u, 0.0), sign, bary,
                            np.maximum(tri, 0), corners, pseudo, faces)
    bary = reaction_bary(np, bary, *corners)
    r = sel[resolved]
    out.dist[r] = np.where(on_surface, 0.0, sign * d)[resolved]
    out.closest[r] = q[resolved]
    out.normal[r] = normal[resolved]
    out.face[r] = tri[resolved]
    out.bary[r] = bary[resolved]
    return done()


def inside_test(points, verts, faces) -> np.ndarray:
    """(N,) bool: inside the mesh by `reference_query`'s inside test (winding number > 1/2: exact
    signed ray crossings on a surface without boundary, else the generalized winding number),
    over the same triangles (welded, degenerate ones dropped). It alone decides the side of
    every point that `reference_query(..., union=False)` re-tests."""
    from egophi.sim.geometry.mesh_check import weld

    points, verts, faces, _ = _checked_args(points, verts, faces, np.inf, "pseudonormal")
    faces = weld(verts, faces)
    topo = tg.mesh_topology(faces, len(verts))
    good = ~tg.pseudonormals_xp(np, verts, topo)[3]
    if not len(points) or not good.any():
        return np.zeros(len(points), bool)
    return wd.inside_mesh(points, verts, faces[good], tg.ambiguous_features(faces, topo, good)[2])


def _tie_rule(search, p, d, tri, q, bary, resolved, face_rank, num_faces):
    """The coincident-surface tie rule: of the triangles within `TIE_BAND` of a point's nearest
    distance, the lowest rank gives the normal, closest point and reaction; the distance and its
    sign stay the nearest triangle's. Returns (tri, q, bary, switched)."""
    sw = np.zeros(len(p), bool)
    if face_rank is None:
        return tri, q, bary, sw
    rank = np.asarray(face_rank, np.int64).reshape(-1)
    if rank.shape != (num_faces,):
        raise ValueError(f"face_rank must have shape ({num_faces},), got {rank.shape}")
    if rank.min() == rank.max():
        return tri, q, bary, sw
    t2, q2, b2, sw = _band_pick(search, p, np.where(resolved, d, np.inf), tri, rank, TIE_BAND)
    return (np.where(sw, t2, tri), np.where(sw[:, None], q2, q), np.where(sw[:, None], b2, bary),
            sw)


def _band_pick(search, points, d, tri, rank, band: float):
    """The coincident-surface tie rule: of the triangles within `band` of each point's
    nearest distance `d` (N,), those of the lowest `rank` (per ORIGINAL face, e.g. its
    part), and of these the nearest.

    Returns (tri (N,) ORIGINAL face id, q (N, 3), bary (N, 3), switched (N,) bool): where
    the nearest triangle `tri` (N,) already has the lowest rank in the band, `switched` is
    False and the caller keeps its own closest point (bit for bit).
    """
    n = len(points)
    out_tri = np.asarray(tri, np.int64).copy()
    out_q = np.zeros((n, 3))
    out_b = np.zeros((n, 3))
    switched = np.zeros(n, bool)
    live = np.flatnonzero(np.isfinite(d) & (out_tri >= 0))
    if len(live) == 0:
        return out_tri, out_q, out_b, switched
    pt, t = search.candidates(points[live], d[live] + band)
    if len(pt) == 0:
        return out_tri, out_q, out_b, switched
    q, bary = tg.closest_point_xp(np, points[live][pt], search.a[t], search.b[t], search.c[t])
    diff = points[live][pt] - q
    dd = np.sqrt(tg._dot(np, diff, diff))
    keep = np.flatnonzero(dd <= d[live][pt] + band)
    r = np.asarray(rank)[search.good_ids[t[keep]]]
    order = keep[np.lexsort((dd[keep], r, pt[keep]))]
    _, first = np.unique(pt[order], return_index=True)
    best = order[first]
    who = live[pt[best]]
    lower = np.asarray(rank)[search.good_ids[t[best]]] < np.asarray(rank)[out_tri[who]]
    who, best = who[lower], best[lower]
    out_tri[who] = search.good_ids[t[best]]
    out_q[who] = q[best]
    out_b[who] = bary[best]
    switched[who] = True
    return out_tri, out_q, out_b, switched


def _checked_args(points, verts, faces, max_dist, sign_rule: str):
    """`reference_query`'s inputs as float64 / int64 arrays and a float `max_dist`, checked."""
    from egophi.sim.geometry.mesh_check import RULES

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
    return points, verts, faces, max_dist


def _winding_signs(p, tri, bary, resolved, verts, faces, good, pseudo):
    """Signs of the "winding" rule: (winding numbers, sign, feature pseudo-normal, indices of
    unresolved points that lie inside)."""
    gf = faces[good]
    w = wd._winding_exact(p, verts[gf[:, 0]], verts[gf[:, 1]], verts[gf[:, 2]], 1 << 18)
    sign = np.where(w > 0.5, -1.0, 1.0)
    pn = np.zeros((len(p), 3))
    r_idx = np.nonzero(resolved)[0]
    pn[r_idx] = _feature_pseudonormal(np, bary[r_idx], tri[r_idx], pseudo, faces)
    deep = np.nonzero(~resolved & (w > 0.5))[0]
    return w, sign, pn, deep


def _resolve_deep(search, p, upper, deep, nearest, pn, sign, resolved, pseudo, faces) -> None:
    """Closest points of the `deep` points (inside, beyond max_dist), written in place into
    `nearest` = (d, tri, q, bary), `pn`, `sign` and `resolved`."""
    d, tri, q, bary = nearest
    d2, tri2, q2, b2, _ = search.nearest(p[deep], upper[deep])
    if np.any(tri2 < 0):  # no incident-face bound: search everything
        miss = np.nonzero(tri2 < 0)[0]
        res = search.nearest(p[deep[miss]], np.full(len(miss), np.inf))
        d2[miss], tri2[miss], q2[miss], b2[miss] = res[:4]
    d[deep], tri[deep], q[deep], bary[deep] = d2, tri2, q2, b2
    pn[deep] = _feature_pseudonormal(np, b2, tri2, pseudo, faces)
    sign[deep] = -1.0
    resolved[deep] = True


def _pseudonormal_signs(p, d, tri, q, bary, ties, resolved, pseudo, faces, topo, good, verts,
                        union: bool = True, face_rank=None):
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
    if not union:
        # One surface (a hand): inside needs the inside test to agree. A negative sign only says
        # "behind the closest sheet"; behind a sheet of a fold that went through the surface
        # (an inside-out pocket) the winding number is 0, even outside the mesh's box.
        amb |= resolved & (sign < 0)
    amb &= d > ON_SURFACE_EPS  # on the surface the sign does not matter
    # Inside test for ambiguous signs and for points with no surface within max_dist.
    test = np.nonzero(amb | ~resolved)[0]
    deep = np.zeros(0, np.int64)
    if len(test):
        inside = wd.inside_mesh(p[test], verts, faces[good], balanced)
        is_amb = amb[test]
        sign[test[is_amb]] = np.where(inside[is_amb], -1.0, 1.0)
        deep = test[~is_amb & inside]
    return sign, pn, deep
