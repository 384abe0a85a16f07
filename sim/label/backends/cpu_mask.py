"""Exact object contact mask of one frame and hand on the host (the `cpu` backend's).

`physics.contact.object_contact_reference` decides each object vertex in the hand's box grown by `tau`
with a full `reference_query` against the hand (`s < tau`, the sign of the closest sheet).
`hand_contact` gives the same answer deciding most vertices without it:

  * a hand vertex within `tau`: the surface is within `tau`, so `s < tau`;
  * closed hands (every edge used once in each direction: signed ray crossings are winding
    numbers): no ray crossing and no hand vertex within `tau` + the longest hand edge: outside
    and farther than `tau` (a closest sheet whose side says inside would need a region of
    winding number -1 beyond it);
  * a hand triangle within `tau` (bounding-sphere ball query, exact point-triangle distances);
  * inside by ray parity and farther than `tau`: the closest sheet's pseudo-normal sign where it
    is certain (every equally close triangle says inside through a manifold, non-tangent
    feature).

The rest (open hands such as MANO's wrist, uncertain signs) get `reference_query`.
"""

from __future__ import annotations

import itertools

import numpy as np

from egophi.sim.physics import contact as _contact
from egophi.sim.physics import surface_query


def hand_closed(faces: np.ndarray, num_verts: int) -> bool:
    """The hand's faces form a surface without boundary (ray parity = winding number)."""
    from egophi.sim.geometry import triangles as tg

    topo = tg.mesh_topology(faces, num_verts)
    return tg.ambiguous_features(faces, topo, np.ones(len(faces), bool))[2]


def _within(points: np.ndarray, tri: np.ndarray, r: float) -> np.ndarray:
    """(N,) bool: some triangle of `tri` (T, 3, 3) lies closer than `r` to the point (exact:
    bounding-sphere ball queries, then point-triangle distances)."""
    from scipy.spatial import cKDTree

    from egophi.sim.geometry import triangles as tg

    centroid = tri.mean(1)
    radius = np.sqrt(np.max(np.sum((tri - centroid[:, None]) ** 2, -1), 1))
    res = cKDTree(centroid).query_ball_point(points, r + float(radius.max()))
    lens = np.fromiter(map(len, res), np.int64, len(res))
    pi = np.repeat(np.arange(len(points)), lens)
    ti = np.fromiter(itertools.chain.from_iterable(res), np.int64, int(lens.sum()))
    out = np.zeros(len(points), bool)
    if len(pi):
        x = points[pi]
        q, _ = tg.closest_point_xp(np, x, tri[ti, 0], tri[ti, 1], tri[ti, 2])
        hit = np.einsum("kj,kj->k", x - q, x - q) < r * r
        out[pi[hit]] = True
    return out


def _inside_by_sheet(points, hv, faces, d_vertex) -> np.ndarray:
    """(N,) bool: the closest sheet of the hand says inside (pseudo-normal of the closest feature,
    as `reference_query(..., union=False)`), where that is certain; False where the sign is
    positive or not certain (open or non-manifold feature, nearly tangent approach, equally
    close triangles voting differently): the caller asks the reference for those.

    `d_vertex`: (N,) distance to the nearest hand vertex (an upper bound of the distance)."""
    from scipy.spatial import cKDTree

    from egophi.sim.geometry import triangles as tg
    from egophi.sim.geometry.mesh_check import weld
    from egophi.sim.physics.reference import _signs

    wf = weld(hv, faces)
    topo = tg.mesh_topology(wf, len(hv))
    fn, en, vn, degenerate = tg.pseudonormals_xp(np, hv, topo)
    pseudo = surface_query.PseudoNormals(face=fn, edge=en, vert=vn)
    edge_bad, vert_bad, _ = tg.ambiguous_features(wf, topo, ~degenerate)
    good = np.flatnonzero(~degenerate)
    tri = hv[wf[good]]
    centroid = tri.mean(1)
    radius = np.sqrt(np.max(np.sum((tri - centroid[:, None]) ** 2, -1), 1))
    r = d_vertex * (1 + 1e-9) + 1e-12 + float(radius.max())
    res = cKDTree(centroid).query_ball_point(points, r)
    lens = np.fromiter(map(len, res), np.int64, len(res))
    pi = np.repeat(np.arange(len(points)), lens)
    ti = good[np.fromiter(itertools.chain.from_iterable(res), np.int64, int(lens.sum()))]
    order = np.lexsort((ti, pi))  # pairs by point, then by face id (the reference's order)
    pi, ti = pi[order], ti[order]
    out = np.zeros(len(points), bool)
    if not len(pi):
        return out
    x = points[pi]
    t = hv[wf[ti]]
    q, bary = tg.closest_point_xp(np, x, t[:, 0], t[:, 1], t[:, 2])
    d = np.sqrt(np.einsum("kj,kj->k", x - q, x - q))
    seg = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
    best = np.full(len(points), np.inf)
    best[pi[seg]] = np.minimum.reduceat(d, seg)
    sign, _, amb = _signs(x, q, bary, ti, pseudo, wf, edge_bad, vert_bad)
    tie = d <= best[pi] * (1 + 1e-9) + 1e-12
    neg = np.ones(len(points), bool)
    np.logical_and.at(neg, pi[tie], (sign[tie] < 0) & ~amb[tie])
    out[np.unique(pi)] = neg[np.unique(pi)]
    return out


def hand_contact(ov: np.ndarray, contact: np.ndarray, hv: np.ndarray, faces: np.ndarray,
                 tau: float, closed: bool) -> None:
    """Mark in `contact` (V_O,) the object vertices `ov` (V_O, 3) with signed distance below
    `tau` to the hand (hv (N, 3), faces (T, 3)); vertices already marked are skipped.

    `closed`: `hand_closed(faces, N)` (enables the ray-parity shortcuts)."""
    from scipy.spatial import cKDTree

    from egophi.sim.geometry.winding import ray_crossings

    lo, hi = hv.min(0) - tau, hv.max(0) + tau
    cand = np.flatnonzero(~contact & np.all((ov >= lo) & (ov <= hi), axis=1))
    if not len(cand):
        return
    tri = hv[faces]
    edge = np.sqrt(np.max(np.sum((tri - np.roll(tri, 1, axis=1)) ** 2, -1)))
    tree = cKDTree(hv)
    d, _ = tree.query(ov[cand], distance_upper_bound=tau + edge)
    near = d < tau  # a hand vertex within tau: the hand surface is within tau
    contact[cand[near]] = True
    rest = cand[~near]
    if len(rest) and closed:
        count, unsure = ray_crossings(ov[rest], tri[:, 0], tri[:, 1], tri[:, 2], 0)
        outside = (count == 0) & ~unsure
        mid = d[~near] < tau + edge  # the surface may lie within tau
        within = np.zeros(len(rest), bool)
        if mid.any():
            within[mid] = _within(ov[rest[mid]], tri, tau)
        contact[rest[within]] = True  # unsigned distance below tau: s < tau
        keep = ~outside & ~within  # inside (or unsure), farther than tau
        rest, d_rest = rest[keep], d[~near][keep]
        if len(rest):  # the closest sheet's sign where it is certain
            d_rest = np.where(np.isfinite(d_rest), d_rest, tree.query(ov[rest])[0])
            sure = _inside_by_sheet(ov[rest], hv, faces, d_rest)
            contact[rest[sure]] = True
            rest = rest[~sure]
    if len(rest):
        contact[rest] = _contact.reference_query(ov[rest], hv, faces, union=False).dist < tau
