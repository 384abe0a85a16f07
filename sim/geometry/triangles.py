"""Private triangle geometry shared by the contact kernels (`egophi.sim.physics.contact`).

* `closest_point_xp`: Ericson's Voronoi-region closest point on a triangle (Real-Time Collision
  Detection, Sec. 5.1.5) with branch-free `where`s (numpy reference); `closest_point_project_xp`:
  the projection-else-nearest-edge form, same result, cheaper to compile (JAX paths).
* `MeshTopology` / `pseudonormals_xp`: angle-weighted pseudo-normals (Baerentzen & Aanaes,
  "Signed distance computation using the angle weighted pseudonormal", IEEE TVCG 2005).
* `MeshSearch`: exact nearest-triangle search (bounding-sphere KD-trees + plane/disk bounds).

The inside tests (ray crossings, winding numbers) are in `egophi.sim.geometry.winding`.

Everything here is a pure function of arrays; no I/O.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import dataclass

import numpy as np

# Degenerate triangle test: |ab x ac|^2 <= DEGENERATE_RTOL(dtype) * (longest edge^2)^2, i.e. the
# sine of the sharpest angle is below ~sqrt(rtol). Scaled by the dtype's epsilon because the
# interior barycentric formula loses all precision at that point.
_DEGENERATE_EPS_FACTOR = 64.0
# Two triangles are "equally close" to a point, for the sign consistency check, when their
# squared distances differ by at most this (relative, absolute m^2): a window wider than float32
# rounding, the same in the float64 reference and the float32 engines (`ties`), so that a sign
# which a rounding-size change could flip is decided by the inside test in both.
TIE_REL2, TIE_ABS2 = 1e-5, 1e-14


def ties(best2, second2):
    """The runner-up (squared distance `second2`) ties with the best (`best2`); any xp."""
    return second2 <= best2 * (1 + TIE_REL2) + TIE_ABS2


def _dot(xp, x, y):
    # numpy: explicit components, several times faster than sum(x * y, -1). JAX: one multiply
    # and one reduce, 2 ops of the program instead of 17 (slices, reshapes) at the same run
    # time; the reduce adds the three products in order, as the explicit form does.
    if xp is np:
        return x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1] + x[..., 2] * y[..., 2]
    return xp.sum(x * y, axis=-1)


def safe_div(xp, num, den):
    """num / den, 0 where den == 0, with finite gradients ("double where")."""
    ok = den != 0
    return xp.where(ok, num / xp.where(ok, den, 1), 0)


def safe_norm(xp, x):
    """|x| over the last axis with a finite gradient at 0 ("double where")."""
    sq = _dot(xp, x, x)
    ok = sq > 0
    return xp.where(ok, xp.sqrt(xp.where(ok, sq, 1)), 0)


def degenerate_rtol(dtype) -> float:
    return _DEGENERATE_EPS_FACTOR * float(np.finfo(dtype).eps)


def _closest_on_segment(xp, p, x, y):
    """Closest point on segment [x, y]; returns (point, t) with point = x + t (y - x)."""
    e = y - x
    t = xp.clip(safe_div(xp, _dot(xp, p - x, e), _dot(xp, e, e)), 0, 1)
    return x + t[..., None] * e, t


def _spokes(a, b, c, p):
    """Edges ab, ac and the offset ap of a triangle's first corner."""
    return b - a, c - a, p - a


def closest_point_xp(xp, p, a, b, c):
    """Closest point on triangle (a, b, c) to p, broadcast over leading axes.

    Args:
      xp: `numpy` or `jax.numpy`.
      p, a, b, c: (..., 3) arrays of one float dtype (broadcastable).

    Returns:
      (q (..., 3), bary (..., 3)) with q = bary0 a + bary1 b + bary2 c. Barycentrics are exactly
      0 / 1 in edge and vertex regions (the sign code in `contact` relies on that). Zero-area
      triangles fall back to the nearest of their three edges (for a collinear or repeated-vertex
      triangle this is the longest edge, which covers it).
    """
    ab, ac, ap = _spokes(a, b, c, p)
    d1 = _dot(xp, ab, ap)
    d2 = _dot(xp, ac, ap)
    bp = p - b
    d3 = _dot(xp, ab, bp)
    d4 = _dot(xp, ac, bp)
    cp = p - c
    d5 = _dot(xp, ab, cp)
    d6 = _dot(xp, ac, cp)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4

    zero = xp.zeros_like(d1)
    one = xp.ones_like(d1)
    # Interior: v = vb / denom, w = vc / denom with denom = |ab x ac|^2 computed directly (more
    # accurate than va + vb + vc, which cancels when p is far from the plane).
    n = xp.cross(ab, ac)
    denom = _dot(xp, n, n)
    v_in = safe_div(xp, vb, denom)
    w_in = safe_div(xp, vc, denom)
    bary = xp.stack([1 - v_in - w_in, v_in, w_in], axis=-1)

    # Regions, applied from the last to the first so that the first matching test wins, as in
    # Ericson's early-return code.
    t_bc = xp.clip(safe_div(xp, d4 - d3, (d4 - d3) + (d5 - d6)), 0, 1)
    r_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
    bary = xp.where(r_bc[..., None], xp.stack([zero, 1 - t_bc, t_bc], -1), bary)
    t_ac = xp.clip(safe_div(xp, d2, d2 - d6), 0, 1)
    r_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    bary = xp.where(r_ac[..., None], xp.stack([1 - t_ac, zero, t_ac], -1), bary)
    r_c = (d6 >= 0) & (d5 <= d6)
    bary = xp.where(r_c[..., None], xp.stack([zero, zero, one], -1), bary)
    t_ab = xp.clip(safe_div(xp, d1, d1 - d3), 0, 1)
    r_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    bary = xp.where(r_ab[..., None], xp.stack([1 - t_ab, t_ab, zero], -1), bary)
    r_b = (d3 >= 0) & (d4 <= d3)
    bary = xp.where(r_b[..., None], xp.stack([zero, one, zero], -1), bary)
    r_a = (d1 <= 0) & (d2 <= 0)
    bary = xp.where(r_a[..., None], xp.stack([one, zero, zero], -1), bary)

    # Degenerate (zero-area) triangles: nearest of the three edges.
    lab = _dot(xp, ab, ab)
    lac = _dot(xp, ac, ac)
    bc = c - b
    lbc = _dot(xp, bc, bc)
    lmax = xp.maximum(xp.maximum(lab, lac), lbc)
    degenerate = denom <= degenerate_rtol(d1.dtype) * lmax * lmax
    do_fallback = True
    if xp is np:
        do_fallback = bool(np.any(degenerate))
    if do_fallback:
        q_ab, s_ab = _closest_on_segment(xp, p, a, b)
        q_bc, s_bc = _closest_on_segment(xp, p, b, c)
        q_ca, s_ca = _closest_on_segment(xp, p, c, a)
        e_ab = _dot(xp, p - q_ab, p - q_ab)
        e_bc = _dot(xp, p - q_bc, p - q_bc)
        e_ca = _dot(xp, p - q_ca, p - q_ca)
        bary_seg = xp.stack([1 - s_ab, s_ab, zero], -1)
        best = e_ab
        take_bc = e_bc < best
        bary_seg = xp.where(take_bc[..., None], xp.stack([zero, 1 - s_bc, s_bc], -1), bary_seg)
        best = xp.where(take_bc, e_bc, best)
        take_ca = e_ca < best
        bary_seg = xp.where(take_ca[..., None], xp.stack([s_ca, zero, 1 - s_ca], -1), bary_seg)
        bary = xp.where(degenerate[..., None], bary_seg, bary)

    q = bary[..., 0:1] * a + bary[..., 1:2] * b + bary[..., 2:3] * c
    return q, bary


def closest_point_project_xp(xp, p, a, b, c):
    """Closest point on a triangle by plane projection, else the nearest of the three edges.

    Same results as `closest_point_xp` to rounding (exact 0 / 1 barycentrics on edges and
    corners too), with fewer operations and no region branches: it halves XLA's compile time
    of the differentiated kernel, so the JAX paths use it. Zero-area triangles never take the
    projection, so they fall back to their edges naturally.
    """
    ab, ac, ap = _spokes(a, b, c, p)
    d00 = _dot(xp, ab, ab)
    d11 = _dot(xp, ac, ac)
    bc = c - b
    d22 = _dot(xp, bc, bc)
    # |ab x ac|^2 and the barycentrics from cross products, not from the Gram determinant
    # d00 d11 - d01^2: on a sliver (two long, nearly parallel edges) that difference cancels
    # (float32: ~1 % of its value on a 300 mm x 0.8 mm triangle), the cross products do not
    n = xp.cross(ab, ac)
    den = _dot(xp, n, n)
    lmax = xp.maximum(xp.maximum(d00, d11), d22)
    # projection error ~ eps / sin(angle), the edge fallback's ~ the smallest height: the
    # projection wins while sin^2 > eps (the 64 eps of `degenerate_rtol` sent slivers of
    # 0.8 mm x 300 mm to their edges in float32, 0.27 mm off)
    ok = den > float(np.finfo(den.dtype).eps) * lmax * lmax
    inv = 1.0 / xp.where(ok, den, 1.0)
    v = _dot(xp, xp.cross(ap, ac), n) * inv
    w = _dot(xp, xp.cross(ab, ap), n) * inv
    inside = ok & (v >= 0) & (w >= 0) & (v + w <= 1)

    def edge(x, e, ee):
        s = xp.clip(safe_div(xp, _dot(xp, p - x, e), ee), 0, 1)
        r = p - x - s[..., None] * e
        return s, _dot(xp, r, r)

    s0, e0 = edge(a, ab, d00)
    s1, e1 = edge(b, bc, d22)
    s2, e2 = edge(a, ac, d11)
    zero = xp.zeros_like(v)
    bary = xp.stack([1 - s0, s0, zero], -1)
    bary = xp.where((e1 < e0)[..., None], xp.stack([zero, 1 - s1, s1], -1), bary)
    bary = xp.where((e2 < xp.minimum(e0, e1))[..., None], xp.stack([1 - s2, zero, s2], -1), bary)
    bary = xp.where(inside[..., None], xp.stack([1 - v - w, v, w], -1), bary)
    q = bary[..., 0:1] * a + bary[..., 1:2] * b + bary[..., 2:3] * c
    return q, bary


def closest_point(xp, p, a, b, c):
    """Ericson's region method in numpy (the reference), the projection form under JAX."""
    if xp is np:
        return closest_point_xp(np, p, a, b, c)
    return closest_point_project_xp(xp, p, a, b, c)


# --------------------------------------------------------------------------------------------
# Topology and pseudo-normals


@dataclass(frozen=True)
class MeshTopology:
    """Connectivity of a triangle mesh that does not depend on vertex positions.

    Attributes:
      faces:          (T, 3) int64   triangles.
      edge_id:        (T, 3) int64   undirected edge of local edge j = (f[j], f[(j+1)%3]).
      num_edges:      int            number of undirected edges E.
      edge_uses:      (E,) int64     number of triangles using each edge (2 = manifold).
      edge_oriented:  (E,) bool      used exactly twice, once in each direction.
      vert_faces:     (V, K) int64   up to K triangles incident to each vertex, -1 padded.
      num_verts:      int            V.
    """

    faces: np.ndarray
    edge_id: np.ndarray
    num_edges: int
    edge_uses: np.ndarray
    edge_oriented: np.ndarray
    vert_faces: np.ndarray
    num_verts: int


_TOPOLOGY_CACHE: dict[tuple, MeshTopology] = {}
_MAX_INCIDENT = 16


def mesh_topology(faces: np.ndarray, num_verts: int) -> MeshTopology:
    """Edge and vertex adjacency of `faces`, cached by content (meshes repeat across frames)."""
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    key = (faces.shape, int(num_verts), hashlib.blake2b(faces.tobytes(), digest_size=16).digest())
    topo = _TOPOLOGY_CACHE.get(key)
    if topo is not None:
        return topo
    t = faces.shape[0]
    start = faces.reshape(-1)
    end = np.roll(faces, -1, axis=1).reshape(-1)
    lo = np.minimum(start, end)
    hi = np.maximum(start, end)
    keys = lo * np.int64(num_verts) + hi
    uniq, inverse = np.unique(keys, return_inverse=True)
    inverse = inverse.reshape(t, 3)
    uses = np.bincount(inverse.ravel(), minlength=len(uniq))
    forward = np.bincount(inverse.ravel(), weights=(start < end).astype(np.float64),
                          minlength=len(uniq))
    oriented = (uses == 2) & (forward == 1)
    # Vertex -> incident faces, first _MAX_INCIDENT of each (only used for upper bounds).
    vf_v = faces.reshape(-1)
    vf_t = np.repeat(np.arange(t), 3)
    order = np.argsort(vf_v, kind="stable")
    vf_v = vf_v[order]
    vf_t = vf_t[order]
    first = np.searchsorted(vf_v, np.arange(num_verts))
    rank = np.arange(len(vf_v)) - first[vf_v]
    keep = rank < _MAX_INCIDENT
    vert_faces = np.full((num_verts, _MAX_INCIDENT), -1, dtype=np.int64)
    vert_faces[vf_v[keep], rank[keep]] = vf_t[keep]
    topo = MeshTopology(faces=faces, edge_id=inverse, num_edges=len(uniq), edge_uses=uses,
                        edge_oriented=oriented, vert_faces=vert_faces, num_verts=int(num_verts))
    if len(_TOPOLOGY_CACHE) >= 16:
        _TOPOLOGY_CACHE.pop(next(iter(_TOPOLOGY_CACHE)))
    _TOPOLOGY_CACHE[key] = topo
    return topo


def _unit(xp, x):
    return x * safe_div(xp, 1.0, safe_norm(xp, x))[..., None]


def face_geometry(xp, verts, faces):
    """Unit face normals (zero for degenerate faces), corner angles and a degenerate flag.

    Returns:
      (normal (T, 3), angle (T, 3), degenerate (T,)).
    """
    a = verts[faces[:, 0]]
    b = verts[faces[:, 1]]
    c = verts[faces[:, 2]]
    n = xp.cross(b - a, c - a)
    nn = _dot(xp, n, n)
    lmax = xp.maximum(xp.maximum(_dot(xp, b - a, b - a), _dot(xp, c - a, c - a)),
                      _dot(xp, c - b, c - b))
    degenerate = nn <= degenerate_rtol(nn.dtype) * lmax * lmax
    normal = xp.where(degenerate[:, None], 0.0, _unit(xp, n))

    def corner(p, q, r):  # interior angle at p, robust via atan2(|cross|, dot)
        e1 = q - p
        e2 = r - p
        return xp.arctan2(safe_norm(xp, xp.cross(e1, e2)), _dot(xp, e1, e2))

    angle = xp.stack([corner(a, b, c), corner(b, c, a), corner(c, a, b)], axis=-1)
    angle = xp.where(degenerate[:, None], 0.0, angle)
    return normal, angle, degenerate


def pseudonormals_xp(xp, verts, topo: MeshTopology):
    """Angle-weighted pseudo-normals at faces, edges and vertices (unit; zero if undefined).

    Returns:
      (face (T, 3), edge (T, 3, 3), vert (V, 3), degenerate (T,)); edge[t, j] belongs to the
      local edge (f[t, j], f[t, (j+1) % 3]). Degenerate faces contribute nothing.
    """
    faces = topo.faces
    normal, angle, degenerate = face_geometry(xp, verts, faces)
    t = faces.shape[0]
    # Edge pseudo-normal: each incident face weighted by pi (its angle seen from the edge).
    contrib = xp.broadcast_to(normal[:, None, :], (t, 3, 3)).reshape(-1, 3)
    vert_contrib = (angle[:, :, None] * normal[:, None, :]).reshape(-1, 3)
    if xp is np:  # bincount per component: several times faster than np.add.at
        def scatter(index, values, size):
            return np.stack([np.bincount(index, weights=values[:, i], minlength=size)
                             for i in range(3)], axis=-1)

        edge_id = topo.edge_id
        edge_sum, vert_sum = (scatter(edge_id.ravel(), contrib, topo.num_edges),
                              scatter(faces.ravel(), vert_contrib, topo.num_verts))
    else:  # int32 device indices, whatever the x64 mode (numpy int64 ones fail under x64)
        edge_id, corner = (xp.asarray(a, dtype=xp.int32) for a in (topo.edge_id, faces))
        edge_sum = xp.zeros((topo.num_edges, 3), normal.dtype).at[edge_id.ravel()].add(contrib)
        vert_sum = xp.zeros((topo.num_verts, 3), normal.dtype).at[corner.ravel()].add(vert_contrib)
    edge = _unit(xp, edge_sum)[edge_id]
    vert = _unit(xp, vert_sum)
    return normal, edge, vert, degenerate


# --------------------------------------------------------------------------------------------
# Exact nearest-triangle search


class MeshSearch:
    """Exact nearest-triangle search on one posed mesh (float64, numpy + scipy KD-trees).

    Triangles are bounded by spheres (centroid c_t, radius r_t); a triangle can be within
    distance R of p only if |p - c_t| <= R + r_t. Triangles are grouped by radius (factor-4
    classes) with one centroid KD-tree per class, so one huge triangle does not widen every
    query. The search radius per point is an upper bound on its distance (exact distance to the
    faces around its nearest vertex), capped by the caller's `max_dist`.
    """

    def __init__(self, verts, faces, good, topo: MeshTopology):
        from scipy.spatial import cKDTree

        self.verts = verts
        self.faces = faces
        self.topo = topo
        self.good_ids = np.nonzero(good)[0]
        tri = verts[faces[self.good_ids]]  # (G, 3, 3)
        self.a, self.b, self.c = tri[:, 0], tri[:, 1], tri[:, 2]
        centroid = tri.mean(axis=1)
        radius = np.linalg.norm(tri - centroid[:, None], axis=-1).max(axis=1)
        self.centroid = centroid
        self.radius = radius
        n = np.cross(self.b - self.a, self.c - self.a)
        self.normal = n / np.linalg.norm(n, axis=1, keepdims=True)  # good faces: non-zero
        rmin = max(float(radius.min()), 1e-12) if len(radius) else 1.0
        cls = np.floor(np.log(np.maximum(radius, rmin) / rmin) / np.log(4.0)).astype(np.int64)
        self.classes = []
        for k in np.unique(cls):
            members = np.nonzero(cls == k)[0]
            self.classes.append((cKDTree(centroid[members]), members, float(radius[members].max())))
        # Good faces incident to each vertex, in local (good) numbering.
        local = np.full(len(faces), -1, dtype=np.int64)
        local[self.good_ids] = np.arange(len(self.good_ids))
        vf = topo.vert_faces
        self.vert_faces = np.where(vf >= 0, local[np.maximum(vf, 0)], -1)
        used = np.zeros(len(verts), dtype=bool)
        used[faces[self.good_ids].ravel()] = True
        self.used_verts = np.nonzero(used)[0]
        self.vtree = cKDTree(verts[self.used_verts])

    def upper_bound(self, points):
        """(N,) exact distance to the good faces around each point's nearest vertex (>= true)."""
        _, iv = self.vtree.query(points)
        inc = self.vert_faces[self.used_verts[iv]]  # (N, K)
        ok = inc >= 0
        t = np.where(ok, inc, 0)
        q, _ = closest_point_xp(np, points[:, None, :], self.a[t], self.b[t], self.c[t])
        d2 = np.where(ok, np.sum((points[:, None, :] - q) ** 2, axis=-1), np.inf)
        return np.sqrt(d2.min(axis=1))

    def candidates(self, points, radius):
        """(point, local triangle) pairs that may lie within `radius` (N,) of the points.

        KD-tree ball queries on the bounding spheres, then the tighter plane-and-disk bound
        dist^2 >= h^2 + max(0, rho - r_t)^2 (h: distance to the triangle's plane, rho: in-plane
        distance of the projection to the centroid), which prunes most of the triangles a flat
        surface puts inside the ball. Pairs come out grouped by point.
        """
        radius = radius * (1 + 1e-9) + 1e-12  # rounding slack: never drop the closest triangle
        r2 = radius * radius
        pts_out, tri_out = [], []
        for tree, members, rmax in self.classes:
            res = tree.query_ball_point(points, np.minimum(radius + rmax, 1e300))
            lens = np.fromiter(map(len, res), dtype=np.int64, count=len(res))
            flat = np.fromiter(itertools.chain.from_iterable(res), dtype=np.int64,
                               count=int(lens.sum()))
            pt = np.repeat(np.arange(len(points)), lens)
            tri = members[flat]
            rel = points[pt] - self.centroid[tri]
            h = _dot(np, rel, self.normal[tri])
            h2 = h * h
            rho = np.sqrt(np.maximum(_dot(np, rel, rel) - h2, 0.0))
            lat = np.maximum(rho - self.radius[tri], 0.0)
            keep = h2 + lat * lat <= r2[pt]
            pts_out.append(pt[keep])
            tri_out.append(tri[keep])
        pt = np.concatenate(pts_out)
        tri = np.concatenate(tri_out)
        if len(self.classes) > 1:
            order = np.argsort(pt, kind="stable")
            pt, tri = pt[order], tri[order]
        return pt, tri

    def nearest(self, points, radius, chunk: int = 1 << 16):
        """Nearest triangle within `radius` of each point.

        Returns:
          (d (N,) unsigned distance, +inf if none within radius; tri (N,) ORIGINAL face id or -1;
          q (N, 3); bary (N, 3); ties: (pair_pt, pair_tri, pair_q, pair_bary) of every pair
          within the tie window (`ties`) of its point's minimum, for the sign consistency check).
        """
        n = len(points)
        radius = np.asarray(radius, np.float64)
        # the window's triangles too: a sheet just beyond `radius` may tie with the nearest
        pt, tri = self.candidates(points, np.sqrt(radius * radius * (1 + TIE_REL2) + TIE_ABS2))
        out_d = np.full(n, np.inf)
        out_tri = np.full(n, -1, dtype=np.int64)
        out_q = np.zeros((n, 3))
        out_b = np.zeros((n, 3))
        empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
        if len(pt) == 0:
            return out_d, out_tri, out_q, out_b, empty
        q = np.empty((len(pt), 3))
        bary = np.empty((len(pt), 3))
        for s in range(0, len(pt), chunk):  # chunks keep the temporaries in cache
            sl = slice(s, s + chunk)
            t = tri[sl]
            q[sl], bary[sl] = closest_point_xp(np, points[pt[sl]], self.a[t], self.b[t],
                                               self.c[t])
        diff = points[pt] - q
        d = np.sqrt(_dot(np, diff, diff))
        starts = np.flatnonzero(np.r_[True, pt[1:] != pt[:-1]])
        who = pt[starts]
        best_seg = np.minimum.reduceat(d, starts)
        best = np.full(n, np.inf)
        best[who] = best_seg
        tie = ties(best[pt] * best[pt], d * d)
        within = best <= radius * (1 + 1e-9) + 1e-12
        tie &= within[pt]
        # First pair reaching the minimum of each point.
        exact = np.flatnonzero(d == best[pt])
        _, first = np.unique(pt[exact], return_index=True)
        first = exact[first]
        has = within[pt[first]]
        first = first[has]
        who = pt[first]
        out_d[who] = d[first]
        out_tri[who] = self.good_ids[tri[first]]
        out_q[who] = q[first]
        out_b[who] = bary[first]
        pairs = (pt[tie], self.good_ids[tri[tie]], q[tie], bary[tie])
        return out_d, out_tri, out_q, out_b, pairs


def ambiguous_features(faces, topo: MeshTopology, good):
    """Edges / vertices where the pseudo-normal sign is not guaranteed (open or non-manifold).

    Returns:
      (edge_bad (T, 3) bool per local edge, vert_bad (V,) bool, balanced: every edge is used
      as often in each direction, i.e. the good faces form a surface without boundary, on
      which signed ray-crossing counts are exact winding numbers).
    """
    gid = topo.edge_id[good]
    uses = np.bincount(gid.ravel(), minlength=topo.num_edges)
    f = faces[good]
    fwd = (f < np.roll(f, -1, axis=1)).astype(np.float64)
    forward = np.bincount(gid.ravel(), weights=fwd.ravel(), minlength=topo.num_edges)
    bad_edge = ~((uses == 2) & (forward == 1))
    edge_bad = bad_edge[topo.edge_id]
    vert_bad = np.zeros(topo.num_verts, dtype=bool)
    ends = np.stack([faces, np.roll(faces, -1, axis=1)], axis=-1)  # (T, 3, 2)
    vert_bad[ends[edge_bad & good[:, None]].ravel()] = True
    balanced = bool(np.all(uses == 2 * forward))
    return edge_bad, vert_bad, balanced
