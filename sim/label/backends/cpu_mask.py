"""Exact object contact mask of a chunk of frames on the host (the `cpu` backend's).

`physics.contact.object_contact_reference` decides each object vertex in a hand's box grown by
`tau` with a full `reference_query` against the hand (`s < tau`, the sign of the closest sheet).
`object_contact` gives the same answer for every (frame, hand) of a chunk at once, deciding most
vertices without it:

  * a hand vertex within `tau`: the surface is within `tau`, so `s < tau`;
  * closed hands (every edge used once in each direction: signed ray crossings are winding
    numbers): no ray crossing and no hand vertex within `tau` + 2/3 of the longest hand edge
    (a triangle within `tau` has a corner that close): outside and farther than `tau` (a
    closest sheet whose side says inside would need a region of winding number -1 beyond it);
  * a hand triangle within `tau` (bounding-sphere ball query over the triangles near the
    points, exact point-triangle distances);
  * inside by ray parity and farther than `tau`: the closest sheet's pseudo-normal sign where it
    is certain (every equally close triangle says inside through a manifold, non-tangent
    feature).

The rest (open hands such as MANO's wrist, uncertain signs) get `reference_query`, hand by hand.
The K hands of a chunk are one mesh of K disjoint copies; the spatial searches (KD-trees, ray
bins) keep the copies apart with a fourth coordinate `k * BIG` (BIG a power of two beyond every
search radius, so same-copy distances are bit for bit the 3D ones and other copies are never
within reach).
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


def _sq(v: np.ndarray) -> np.ndarray:
    return v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2]


def _tagged(x: np.ndarray, group: np.ndarray, big: float) -> np.ndarray:
    """(N, 4) points with the fourth coordinate group * big (exact: big is a power of two)."""
    return np.column_stack([x, group * big])


RADIUS_CLASSES = (0.8,)  # quantiles of the triangles' bounding radii: one search per class


class _Spheres:
    """Bounding spheres (centroid, radius) of the triangles of all copies, searched in classes
    of similar radius (a few long hand edges would widen every search).

    Args:
      tri: (T, 3, 3) triangles; gt: (T,) their copies; big: the copies' separation.
      box, points, gp, reach: where given, only the triangles (boxes (lo, hi) (T, 3) each)
        within reach (N,) of some point of their copy (coarse cells, conservative:
        `_touching`) are searched."""

    def __init__(self, tri: np.ndarray, gt: np.ndarray, big: float, box=None, points=None,
                 gp=None, reach=None):
        from scipy.spatial import cKDTree

        self.big = big
        ids = np.arange(len(tri)) if points is None else _touching(box, gt, points, gp, reach)
        tri, gt = tri[ids], gt[ids]
        self.centroid = (tri[:, 0] + tri[:, 1] + tri[:, 2]) / 3
        self.radius = np.sqrt(np.max(np.sum((tri - self.centroid[:, None]) ** 2, -1), 1))
        cuts = np.unique(np.quantile(self.radius, RADIUS_CLASSES)) if len(tri) else []
        cls = np.searchsorted(cuts, self.radius)
        self.classes = []
        for c in np.unique(cls):
            sub = np.flatnonzero(cls == c)
            tree = cKDTree(_tagged(self.centroid[sub], gt[sub], big))
            self.classes.append((sub, tree, float(self.radius[sub].max())))
        self.ids = ids

    def pairs(self, points, gp, reach) -> tuple[np.ndarray, np.ndarray]:
        """(point, triangle) pairs, by point then triangle, of the points (N, 3) of copies `gp`
        whose own copy's triangle spheres lie within `reach` (N,): every triangle closer than
        `reach` is among them."""
        x4 = _tagged(points, gp, self.big)
        pis, tis = [], []
        for ids, tree, rmax in self.classes:
            res = tree.query_ball_point(x4, reach * (1 + 1e-9) + 1e-12 + rmax)
            lens = np.fromiter(map(len, res), np.int64, len(res))
            pi = np.repeat(np.arange(len(res)), lens)
            ti = ids[np.fromiter(itertools.chain.from_iterable(res), np.int64, int(lens.sum()))]
            rel = points[pi] - self.centroid[ti]
            lim = reach[pi] + self.radius[ti]
            keep = np.einsum("kj,kj->k", rel, rel) <= lim * lim * (1 + 1e-9) + 1e-24
            pis.append(pi[keep])
            tis.append(ti[keep])
        if not pis:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        pi, ti = np.concatenate(pis), self.ids[np.concatenate(tis)]
        order = np.lexsort((ti, pi))
        return pi[order], ti[order]


CELLS = 16  # coarse cells per axis and copy of `_touching`


def _touching(box, gt, points, gp, reach) -> np.ndarray:
    """Triangles (boxes (lo, hi) (T, 3) each) of copies `gt` whose box grown by the largest
    `reach` (N,) of their copy's points holds a point of that copy (a coarse grid per copy and
    3D prefix sums of its occupied cells: every triangle within reach of a point is kept)."""
    K = int(max(gt.max(initial=-1), gp.max(initial=-1))) + 1
    grow = np.zeros(K)
    np.maximum.at(grow, gp, reach * (1 + 1e-9) + 1e-12)  # (rounding of the grown boxes)
    tlo = box[0] - grow[gt, None]
    thi = box[1] + grow[gt, None]
    o = np.full((K, 3), np.inf)
    top = np.full((K, 3), -np.inf)
    np.minimum.at(o, gp, points)
    np.maximum.at(top, gp, points)
    o[~np.isfinite(o)], top[~np.isfinite(top)] = 0.0, 0.0
    cell = np.maximum((top - o).max(1), 1e-12) / CELLS  # (K,)
    n = CELLS
    pc = np.clip(np.floor((points - o[gp]) / cell[gp, None]).astype(np.int64), 0, n - 1)
    occ = np.zeros((K, n + 1, n + 1, n + 1), np.int64)
    np.add.at(occ, (gp, pc[:, 0] + 1, pc[:, 1] + 1, pc[:, 2] + 1), 1)
    occ = occ.cumsum(1).cumsum(2).cumsum(3)
    i0 = np.floor((tlo - o[gt]) / cell[gt, None])
    i1 = np.floor((thi - o[gt]) / cell[gt, None])
    outside = np.any((i1 < 0) | (i0 > n - 1), axis=1)
    i0 = np.clip(i0, 0, n - 1).astype(np.int64)
    i1 = np.clip(i1, 0, n - 1).astype(np.int64) + 1
    a, b = i0, i1
    count = (occ[gt, b[:, 0], b[:, 1], b[:, 2]] - occ[gt, a[:, 0], b[:, 1], b[:, 2]]
             - occ[gt, b[:, 0], a[:, 1], b[:, 2]] - occ[gt, b[:, 0], b[:, 1], a[:, 2]]
             + occ[gt, a[:, 0], a[:, 1], b[:, 2]] + occ[gt, a[:, 0], b[:, 1], a[:, 2]]
             + occ[gt, b[:, 0], a[:, 1], a[:, 2]] - occ[gt, a[:, 0], a[:, 1], a[:, 2]])
    return np.flatnonzero((count > 0) & ~outside)


def _separation(points, others, reach: float) -> float:
    """A power of two beyond every distance between points of one copy and any `reach`."""
    span = max(float(points.max()), float(others.max())) - min(float(points.min()),
                                                               float(others.min()))
    return float(2.0 ** np.ceil(np.log2(4 * (span + reach) + 1)))


def _within(points, gp, tri, spheres: _Spheres, r: float) -> np.ndarray:
    """(N,) bool: some triangle of the point's copy (`tri` (T, 3, 3), `spheres` of them) lies
    closer than `r` (exact: bounding-sphere searches, then point-triangle distances)."""
    from egophi.sim.geometry import triangles as tg

    pi, ti = spheres.pairs(points, gp, np.full(len(points), r))
    out = np.zeros(len(points), bool)
    if len(pi):
        x = points[pi]
        q, _ = tg.closest_point_xp(np, x, tri[ti, 0], tri[ti, 1], tri[ti, 2])
        hit = np.einsum("kj,kj->k", x - q, x - q) < r * r
        out[pi[hit]] = True
    return out


def _inside_by_sheet(points, gp, hv, gv, faces, spheres: _Spheres, d_vertex) -> np.ndarray:
    """(N,) bool: the closest sheet of the point's hand (copy `gp` of the hands `hv` (V, 3),
    vertex copies `gv`, `faces` (T, 3) into `hv`, `spheres` of them) says inside
    (pseudo-normal of the closest feature, as `reference_query(..., union=False)`), where that
    is certain; False where the sign is positive or not certain (open or non-manifold feature,
    nearly tangent approach, equally close triangles voting differently): the caller asks the
    reference for those.

    `d_vertex`: (N,) distance to the nearest vertex of the point's hand (an upper bound of the
    distance)."""
    from egophi.sim.geometry import triangles as tg
    from egophi.sim.geometry.mesh_check import weld_map
    from egophi.sim.physics.reference import _signs

    reach = d_vertex * (1 + 1e-9) + 1e-12
    pi, ti = spheres.pairs(points, gp, reach)
    out = np.zeros(len(points), bool)
    if not len(pi):
        return out
    # the searched faces and every face around their (welded) corners: their pseudo-normals
    # and open / non-manifold features are those of the whole mesh
    welded = weld_map(_tagged(hv, gv, spheres.big))[faces]  # welded within each copy only
    near = np.zeros(len(hv), bool)
    near[welded[np.unique(ti)]] = True
    ring = np.flatnonzero(near[welded].any(1))
    used, wf = np.unique(welded[ring], return_inverse=True)
    wf = wf.reshape(-1, 3)
    hv = hv[used]
    ti = np.searchsorted(ring, ti)
    topo = tg.mesh_topology(wf, len(hv))
    fn, en, vn, degenerate = tg.pseudonormals_xp(np, hv, topo)
    pseudo = surface_query.PseudoNormals(face=fn, edge=en, vert=vn)
    edge_bad, vert_bad, _ = tg.ambiguous_features(wf, topo, ~degenerate)
    good = ~degenerate[ti]  # by point, then by face id (the reference's order)
    pi, ti = pi[good], ti[good]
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


def object_contact(ov: np.ndarray, contact: np.ndarray, hands: list, tau: float) -> None:
    """Mark in `contact` (B, V_O) the object vertices `ov` (B, V_O, 3) of a chunk of B frames
    with signed distance below `tau` to some hand; vertices already marked are skipped.

    Args:
      ov: posed object vertices; contact: the mask so far (e.g. the vertices receiving force).
      hands: one (frames (k,), verts (k, N, 3), faces (T, 3), closed) per hand mesh (side):
        the frame (row of `ov`) of each of its k posed copies; `closed`:
        `hand_closed(faces, N)` (enables the ray-parity shortcuts).
    """
    from scipy.spatial import cKDTree

    from egophi.sim.geometry.winding import ray_crossings

    # the K hand copies as one mesh: vertices hv (K N, 3) of groups gv, faces into hv
    cf, hv, gv, hf, gt, closed, lo, hi, edge, base = ([] for _ in range(10))
    k0 = v0 = 0
    for frames, verts, faces, is_closed in hands:
        k, n = verts.shape[:2]
        if not k or not n:
            continue
        cf.append(np.asarray(frames, np.int64))
        hv.append(verts.reshape(-1, 3))
        gv.append(np.repeat(np.arange(k0, k0 + k), n))
        hf.append((faces[None] + v0 + n * np.arange(k)[:, None, None]).reshape(-1, 3))
        gt.append(np.repeat(np.arange(k0, k0 + k), len(faces)))
        closed.append(np.full(k, bool(is_closed)))
        lo.append(verts.min(1))
        hi.append(verts.max(1))
        a, b, c = verts[:, faces[:, 0]], verts[:, faces[:, 1]], verts[:, faces[:, 2]]
        e2 = np.maximum(np.maximum(_sq(a - c), _sq(b - a)), _sq(c - b))  # (k, T)
        edge.append(np.sqrt(e2.max(1)))
        base.append(v0 + n * np.arange(k))
        k0, v0 = k0 + k, v0 + k * n
    if not k0:
        return
    cf, hv, gv, hf, gt, closed, lo, hi, edge, base = map(
        np.concatenate, (cf, hv, gv, hf, gt, closed, lo, hi, edge, base))
    # candidates: (copy, object vertex) in the copy's box grown by tau, not yet marked
    box = np.all((ov[cf] >= lo[:, None] - tau) & (ov[cf] <= hi[:, None] + tau), -1)
    gp, vi = np.nonzero(box & ~contact[cf])
    if not len(gp):
        return
    x = ov[cf[gp], vi]
    tri = hv[hf]
    box = (np.minimum(np.minimum(tri[:, 0], tri[:, 1]), tri[:, 2]),
           np.maximum(np.maximum(tri[:, 0], tri[:, 1]), tri[:, 2]))
    big = _separation(hv, x, tau + float(edge.max()))
    tree = cKDTree(_tagged(hv, gv, big))
    d, _ = tree.query(_tagged(x, gp, big), distance_upper_bound=tau + float(edge.max()))
    near = d < tau  # a hand vertex within tau: the hand surface is within tau
    mark = near.copy()
    rest = np.flatnonzero(~near & closed[gp])
    if len(rest):
        count, unsure = ray_crossings(x[rest], tri[:, 0], tri[:, 1], tri[:, 2], 0,
                                      (gp[rest], gt, k0))
        outside = (count == 0) & ~unsure
        # a triangle within tau has a corner within tau + 2/3 of its longest edge
        mid = d[rest] < tau + edge[gp[rest]] * (2 / 3)
        within = np.zeros(len(rest), bool)
        if mid.any():
            m = rest[mid]
            spheres = _Spheres(tri, gt, big, box, x[m], gp[m], np.full(len(m), tau))
            within[mid] = _within(x[m], gp[m], tri, spheres, tau)
        mark[rest[within]] = True  # unsigned distance below tau: s < tau
        rest = rest[~outside & ~within]  # inside (or unsure), farther than tau
        if len(rest):  # the closest sheet's sign where it is certain
            d_rest = d[rest]
            far = ~np.isfinite(d_rest)
            if far.any():
                d_rest[far] = tree.query(_tagged(x[rest[far]], gp[rest[far]], big))[0]
            reach = d_rest * (1 + 1e-9) + 1e-12
            spheres = _Spheres(tri, gt, big, box, x[rest], gp[rest], reach)
            sure = _inside_by_sheet(x[rest], gp[rest], hv, gv, hf, spheres, d_rest)
            mark[rest[sure]] = True
            rest = rest[~sure]
    rest = np.concatenate([rest, np.flatnonzero(~near & ~closed[gp])])
    for k in np.unique(gp[rest]):  # the reference, hand by hand
        sel = rest[gp[rest] == k]
        own = gt == k
        vk = hv[gv == k]
        mark[sel] = _contact.reference_query(x[sel], vk, hf[own] - base[k], union=False).dist < tau
    contact[cf[gp[mark]], vi[mark]] = True
