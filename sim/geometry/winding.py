"""Private inside tests of triangle meshes, shared by the contact kernels and the grids.

* `inside_mesh`: signed ray-crossing counts on a 2D grid (exact on surfaces without boundary)
* `winding_numbers`: the generalized winding number (Jacobson et al. 2013) with the far-field
  dipole approximation of Barill et al. 2018 ("Fast winding numbers for soups and clouds") over
  median-split triangle clusters, exact near field; `_winding_exact`: the exact solid-angle sum.

Everything here is a pure function of arrays; no I/O.
"""

from __future__ import annotations

import numpy as np

from egophi.sim.geometry.triangles import _dot, safe_norm


def _cross2(x, y):
    return x[..., 0] * y[..., 1] - x[..., 1] * y[..., 0]


def _triangle_bins(lo, hi, tgi, K: int):
    """A 2D grid per group over the projected triangle boxes (lo, hi) (T, 2) of groups `tgi`:
    (origin (K, 2), cell, dims (2,), first (T, 2) and last (T, 2) cell of each box), cells of
    about one triangle each, coarsened until the binned entries stay O(T) (big or long
    triangles)."""
    if K == 1:
        g0, top = lo.min(axis=0)[None], hi.max(axis=0)[None]
    else:  # a grid per group (its own origin), cells of one size
        g0, top = np.full((K, 2), np.inf), np.full((K, 2), -np.inf)
        np.minimum.at(g0, tgi, lo)
        np.maximum.at(top, tgi, hi)
        used = np.isfinite(g0[:, 0])
        g0[~used], top[~used] = 0.0, 0.0
    spans = top - g0
    span = spans.max(axis=0)
    cover = float(np.sum(spans[:, 0] * spans[:, 1]))
    cell = max(float(np.sqrt(max(cover, 1e-300) / len(lo))), 1e-12)
    lo, hi = lo - g0[tgi], hi - g0[tgi]
    while True:
        dims = np.maximum(np.ceil(span / cell).astype(np.int64), 1)
        i0 = np.clip((lo / cell).astype(np.int64), 0, dims - 1)
        i1 = np.clip((hi / cell).astype(np.int64), 0, dims - 1)
        per = (i1[:, 0] - i0[:, 0] + 1) * (i1[:, 1] - i0[:, 1] + 1)
        if per.sum() <= 16 * len(lo) + 1024:
            return g0, cell, dims, i0, i1
        cell *= 2.0


def ray_crossings(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray, axis: int,
                  groups: tuple | None = None):
    """Signed crossings of the rays p + t e_axis (t > 0) with triangles (a, b, c).

    Triangles are binned by their projection on the plane normal to `axis` (a uniform 2D grid
    of about one cell per triangle), so each point tests only the triangles over its cell. Each
    hit counts sign(n_t . e_axis): on a surface without boundary the sum is the winding number
    (1 inside a closed outward mesh, 0 outside), whatever the ray.

    Args:
      points: (N, 3); a, b, c: (T, 3) triangle corners; axis: 0, 1 or 2.
      groups: None, or (point group (N,), triangle group (T,), number of groups K) of ints in
        [0, K): many meshes at once, each point crossing only its own group's triangles (the
        same counts as one call per group).

    Returns:
      (count (N,) int, unsure (N,) bool: the ray grazes an edge or corner within rounding, so
      the count may be off; cast another ray for those).
    """
    u, w = (axis + 1) % 3, (axis + 2) % 3
    a2, b2, c2 = a[:, [u, w]], b[:, [u, w]], c[:, [u, w]]
    area = _cross2(b2 - a2, c2 - a2)  # = n_t . e_axis (times 2 area)
    flat = area != 0
    ids = np.nonzero(flat)[0]
    n = len(points)
    count = np.zeros(n, dtype=np.int64)
    unsure = np.zeros(n, dtype=bool)
    if len(ids) == 0:
        return count, unsure
    pg, tg_, K = (np.zeros(n, np.int64), np.zeros(len(a), np.int64), 1) if groups is None \
        else (np.asarray(groups[0], np.int64), np.asarray(groups[1], np.int64), int(groups[2]))
    lo = np.minimum(np.minimum(a2, b2), c2)[ids]
    hi = np.maximum(np.maximum(a2, b2), c2)[ids]
    tgi = tg_[ids]
    g0, cell, dims, i0, i1 = _triangle_bins(lo, hi, tgi, K)
    nu = i1[:, 0] - i0[:, 0] + 1
    nw = i1[:, 1] - i0[:, 1] + 1
    per = nu * nw
    # the points' cells first: a triangle over no point's cell is never tested, so it is not
    # binned (2D prefix sums of the occupied cells per group)
    p2 = points[:, [u, w]]
    pc = np.floor((p2 - g0[pg]) / cell).astype(np.int64)
    in_grid = np.all((pc >= 0) & (pc < dims), axis=1)
    pid = np.nonzero(in_grid)[0]
    occ = np.zeros((K, dims[0] + 1, dims[1] + 1), np.int64)
    np.add.at(occ, (pg[pid], pc[pid, 0] + 1, pc[pid, 1] + 1), 1)
    occ = occ.cumsum(1).cumsum(2)
    g = tgi
    hits = (occ[g, i1[:, 0] + 1, i1[:, 1] + 1] - occ[g, i0[:, 0], i1[:, 1] + 1]
            - occ[g, i1[:, 0] + 1, i0[:, 1]] + occ[g, i0[:, 0], i0[:, 1]])
    keep = np.flatnonzero(hits > 0)
    tri = np.repeat(keep, per[keep])
    k = np.arange(len(tri)) - np.repeat(np.cumsum(per[keep]) - per[keep], per[keep])
    cu = i0[tri, 0] + k % nu[tri]
    cw = i0[tri, 1] + k // nu[tri]
    cid = (tgi[tri] * dims[0] + cu) * dims[1] + cw
    order = np.argsort(cid)  # any order within a cell (integer counts)
    cid, tri = cid[order], ids[tri[order]]
    ncell = int(K * dims[0] * dims[1])
    start = np.searchsorted(cid, np.arange(ncell + 1))
    pcell = (pg[pid] * dims[0] + pc[pid, 0]) * dims[1] + pc[pid, 1]
    lens = start[pcell + 1] - start[pcell]
    pt = np.repeat(pid, lens)
    first = np.repeat(start[pcell] - (np.cumsum(lens) - lens), lens)
    t = tri[np.arange(len(pt)) + first]
    # Edge functions of the projected point against the projected triangle.
    pa, pb, pcn = a2[t] - p2[pt], b2[t] - p2[pt], c2[t] - p2[pt]
    e0 = _cross2(pb, pcn)
    e1 = _cross2(pcn, pa)
    e2 = _cross2(pa, pb)
    s = np.sign(area[t])
    inside = (e0 * s > 0) & (e1 * s > 0) & (e2 * s > 0)
    sq = lambda x: x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1]  # noqa: E731
    scale = np.maximum(np.maximum(sq(pa), sq(pb)), sq(pcn))
    tol = 1e-10 * scale
    graze = ((np.abs(e0) <= tol) | (np.abs(e1) <= tol) | (np.abs(e2) <= tol)) & (
        (e0 * s >= -tol) & (e1 * s >= -tol) & (e2 * s >= -tol))
    x_hit = (e0 * a[t, axis] + e1 * b[t, axis] + e2 * c[t, axis]) / area[t]
    ahead = x_hit > points[pt, axis]
    hit = inside & ahead & ~graze
    np.add.at(count, pt[hit], s[hit].astype(np.int64))
    unsure[pt[graze & ahead]] = True
    return count, unsure


def inside_mesh(points: np.ndarray, verts: np.ndarray, faces: np.ndarray,
                balanced: bool) -> np.ndarray:
    """(N,) bool: inside the mesh (winding number > 1/2).

    Surfaces without boundary (`balanced`, see `ambiguous_features`) use exact signed ray
    crossings along x, then y, then z for rays that graze an edge; anything still unsure, and
    every point of an open mesh, uses the generalized winding number.
    """
    n = len(points)
    inside = np.zeros(n, dtype=bool)
    todo = np.arange(n)
    if balanced and len(faces):
        a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
        for axis in range(3):
            if len(todo) == 0:
                break
            count, unsure = ray_crossings(points[todo], a, b, c, axis)
            inside[todo[~unsure]] = count[~unsure] > 0
            todo = todo[unsure]
    if len(todo):
        inside[todo] = winding_numbers(points[todo], verts, faces) > 0.5
    return inside



# --------------------------------------------------------------------------------------------
# Winding numbers


def solid_angles(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Signed solid angle of triangles (a, b, c) seen from points (Van Oosterom & Strackee 1983).

    All arrays (..., 3), broadcast; returns (...) in steradians (positive when the triangle's
    counter-clockwise side faces away from the point).
    """
    x = a - points
    y = b - points
    z = c - points
    lx = np.sqrt(np.einsum("...i,...i->...", x, x))
    ly = np.sqrt(np.einsum("...i,...i->...", y, y))
    lz = np.sqrt(np.einsum("...i,...i->...", z, z))
    det = np.einsum("...i,...i->...", x, np.cross(y, z))
    den = (lx * ly * lz + np.einsum("...i,...i->...", x, y) * lz
           + np.einsum("...i,...i->...", x, z) * ly + np.einsum("...i,...i->...", y, z) * lx)
    return 2.0 * np.arctan2(det, den)


def _median_clusters(centroids: np.ndarray, leaf: int) -> np.ndarray:
    """Group triangles into compact clusters of <= `leaf` by median splits along the longest axis
    (the leaves of a balanced kd-tree, built level by level); (C, leaf) indices, -1 padded."""
    t = len(centroids)
    order = np.arange(t)
    bounds = np.array([0, t])
    while True:
        lens = np.diff(bounds)
        if lens.max() <= leaf:
            break
        starts = bounds[:-1]
        seg = np.repeat(np.arange(len(lens)), lens)
        c = centroids[order]
        extent = np.maximum.reduceat(c, starts, axis=0) - np.minimum.reduceat(c, starts, axis=0)
        axis = np.argmax(extent, axis=1)
        key = c[np.arange(t), axis[seg]]
        order = order[np.lexsort((key, seg))]
        split = lens > leaf
        bounds = np.union1d(bounds, starts[split] + lens[split] // 2)
    lens = np.diff(bounds)
    out = np.full((len(lens), leaf), -1, dtype=np.int64)
    seg = np.repeat(np.arange(len(lens)), lens)
    out[seg, np.arange(t) - bounds[:-1][seg]] = order
    return out


def winding_numbers(points: np.ndarray, verts: np.ndarray, faces: np.ndarray,
                    beta: float = 2.0, leaf: int = 32, chunk: int = 1 << 18,
                    exact_band: float = 0.25) -> np.ndarray:
    """Generalized winding number of `points` w.r.t. the triangle soup (verts, faces).

    Near clusters (centre closer than `beta` x radius) are summed exactly; far clusters use the
    dipole term sum(area * n) . (centre - p) / |centre - p|^3 / 4 pi. Points whose value lands
    within `exact_band` of 1/2 (where the approximation could flip an inside/outside decision,
    e.g. near the opening of an open mesh) are recomputed exactly over all triangles.

    Args:
      points: (N, 3) float64.
      verts: (V, 3) float64.
      faces: (T, 3) int.
      beta: far-field opening ratio.
      leaf: triangles per cluster.
      chunk: point-triangle pairs evaluated at once (memory bound).
      exact_band: half-width of the band around 0.5 that is recomputed exactly.

    Returns:
      (N,) float64: ~1 inside a closed outward-oriented mesh, ~0 outside.
    """
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if n == 0 or len(faces) == 0:
        return np.zeros(n)
    a = verts[faces[:, 0]]
    b = verts[faces[:, 1]]
    c = verts[faces[:, 2]]
    if len(faces) <= 2 * leaf:
        return _winding_exact(points, a, b, c, chunk)
    centroid = (a + b + c) / 3.0
    area_vec = 0.5 * np.cross(b - a, c - a)
    area = np.linalg.norm(area_vec, axis=1)
    clusters = _median_clusters(centroid, leaf)
    valid = clusters >= 0
    idx = np.where(valid, clusters, 0)
    w_area = np.where(valid, area[idx], 0.0)
    tot_area = w_area.sum(axis=1)
    mean_c = (centroid[idx] * valid[..., None]).sum(1) / valid.sum(1)[:, None]
    centre = np.where(tot_area[:, None] > 0,
                      (centroid[idx] * w_area[..., None]).sum(1) / np.maximum(tot_area, 1e-300)[:, None],
                      mean_c)
    dipole = (area_vec[idx] * valid[..., None]).sum(1)  # (C, 3)
    corner = np.stack([a[idx], b[idx], c[idx]], axis=2)  # (C, L, 3, 3)
    radius = np.where(valid[..., None], np.linalg.norm(corner - centre[:, None, None, :], axis=-1),
                      0.0).max(axis=(1, 2))
    w = np.zeros(n)
    # Process points in blocks so the (N, C) tables stay small.
    block = max(1, chunk // max(1, len(clusters)))
    for s in range(0, n, block):
        p = points[s:s + block]
        rel = centre[None] - p[:, None]  # (B, C, 3)
        dist = np.linalg.norm(rel, axis=-1)
        far = dist > beta * radius[None]
        inv3 = np.where(far, 1.0 / np.where(far, dist, 1.0) ** 3, 0.0)
        w[s:s + block] = np.einsum("bci,ci,bc->b", rel, dipole, inv3) / (4 * np.pi)
        pi, ci = np.nonzero(~far)
        if len(pi):
            tri = clusters[ci]  # (P, L)
            pp, kk = np.nonzero(tri >= 0)
            tids = tri[pp, kk]
            pts_idx = pi[pp]
            w_near = np.zeros(len(p))
            for q in range(0, len(tids), chunk):
                sl = slice(q, q + chunk)
                t_ = tids[sl]
                om = solid_angles(p[pts_idx[sl]], a[t_], b[t_], c[t_])
                w_near += np.bincount(pts_idx[sl], weights=om, minlength=len(p))
            w[s:s + block] += w_near / (4 * np.pi)
    unsure = np.nonzero(np.abs(w - 0.5) < exact_band)[0]
    if len(unsure):
        w[unsure] = _winding_exact(points[unsure], a, b, c, chunk)
    return w


def _winding_exact(points, a, b, c, chunk):
    n = len(points)
    t = len(a)
    out = np.zeros(n)
    block = max(1, chunk // max(1, t))
    for s in range(0, n, block):
        p = points[s:s + block, None, :]
        out[s:s + block] = solid_angles(p, a[None], b[None], c[None]).sum(axis=1) / (4 * np.pi)
    return out


def solid_angles_xp(xp, p, a, b, c):
    """Signed solid angle of triangles (a, b, c) seen from p (Van Oosterom & Strackee)."""
    x, y, z = a - p, b - p, c - p
    lx, ly, lz = (safe_norm(xp, v) for v in (x, y, z))
    det = _dot(xp, x, xp.cross(y, z))
    den = lx * ly * lz + _dot(xp, x, y) * lz + _dot(xp, x, z) * ly + _dot(xp, y, z) * lx
    return 2.0 * xp.arctan2(det, den)
