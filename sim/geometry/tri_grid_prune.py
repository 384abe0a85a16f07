"""Exact nearest triangle from a part grid with bound pruning (host, numpy float64).

`geometry.tri_grid.query` evaluates every listed triangle of a point's leaf (padded to the
longest list); here the listed groups are first bounded: a lower bound `lb(p, g)` (distance to
the group's bounding cylinder and sphere, `geometry.tri_grid.lower_bound`) and an upper bound
`ub(p)` of the distance to the nearest listed triangle: the distance to the nearest vertex or
centroid of the part (a KD-tree) where that is within `r_cap` (then the listed groups hold the
nearest triangle, grid guarantee (1)), else the smallest distance to an anchor point lying on
a listed group's surface (the centroid of its first triangle). The nearest triangle lies in a
group with `lb <= ub`, so only those are evaluated, as one flat list of (point, triangle)
pairs. The result is the same as `geometry.tri_grid.query` with every listed group evaluated
(same minimum, the first minimal triangle in list order); no certificate can fail, so only
`OVERFLOW` leaves and points inside deeper than `r_cap` are `uncertain`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from egophi.sim.geometry import triangles as tg
from egophi.sim.geometry.tri_grid import (
    ACTIVE,
    INSIDE,
    OVERFLOW,
    NearestResult,
    PartGrid,
    leaf_rows,
    lower_bound,
)

TOL = 1e-12  # m: kept on the side of evaluating (float64 rounding of the bounds)


@dataclass(frozen=True)
class PrunedGrid:
    """A `PartGrid` with its lists in CSR form and the bounds each query needs.

    Attributes:
      grid: the `PartGrid`; verts (V, 3), faces (T, 3): the template mesh (float64, int64).
      ptr: (R + 1,) start of each leaf row's list in `ids`; ids: (sum of list lengths,) groups.
      anchor: (G, 3) a point on each group's surface (the centroid of its first triangle).
      surface: `scipy.spatial.cKDTree` of the vertices and centroids of the part's triangles.
    """

    grid: PartGrid
    verts: np.ndarray
    faces: np.ndarray
    ptr: np.ndarray
    ids: np.ndarray
    anchor: np.ndarray
    surface: object


def prune_grid(grid: PartGrid, verts: np.ndarray, faces: np.ndarray) -> PrunedGrid:
    """`PrunedGrid` of a part grid and its template mesh (host, once per object)."""
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    ok = grid.lists >= 0
    ptr = np.concatenate([[0], np.cumsum(ok.sum(1))]).astype(np.int64)
    from scipy.spatial import cKDTree

    first = np.asarray(grid.groups)[:, 0]
    anchor = verts[faces[np.maximum(first, 0)]].mean(1)
    own = np.asarray(grid.groups).reshape(-1)
    own = faces[own[own >= 0]]
    sample = np.concatenate([verts[np.unique(own)], verts[own].mean(1)]) if len(own) \
        else np.zeros((1, 3)) + np.inf
    return PrunedGrid(grid=grid, verts=verts, faces=faces, ptr=ptr,
                      ids=grid.lists[ok].astype(np.int64), anchor=anchor,
                      surface=cKDTree(sample))


def query_pruned(pg: PrunedGrid, points: np.ndarray) -> NearestResult:
    """Exact nearest triangle of the part for points in its frame (see the module docstring).

    Args:
      pg: the part's `PrunedGrid`; points: (N, 3) points in the part's template frame.

    Returns:
      `geometry.tri_grid.NearestResult`.
    """
    grid, verts, faces = pg.grid, pg.verts, pg.faces
    p = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(p)
    row = leaf_rows(np, grid.lo, grid.cell, grid.shape, grid.top, grid.children, grid.depth, p)
    flags = grid.flags[row]
    best = np.full(n, np.inf)
    face = np.full(n, -1, np.int64)
    start = pg.ptr[row]
    lens = pg.ptr[row + 1] - start
    total = int(lens.sum())
    if total:
        pi = np.repeat(np.arange(n), lens)  # pairs grouped by point, in list order
        off = np.cumsum(lens) - lens
        g = pg.ids[np.arange(total) - np.repeat(off - start, lens)]
        # within r_cap (strictly: rounding) the nearest listed triangle is the nearest one
        ub = pg.surface.query(p, distance_upper_bound=grid.r_cap * (1 - 1e-9))[0]
        need = ~np.isfinite(ub) & (lens > 0)
        if need.any():  # else the nearest anchor of a listed group
            sel = np.flatnonzero(need[pi])
            rel = p[pi[sel]] - pg.anchor[g[sel]]
            seg = np.flatnonzero(np.r_[True, pi[sel][1:] != pi[sel][:-1]])
            ub[pi[sel][seg]] = np.sqrt(np.minimum.reduceat(np.einsum("kj,kj->k", rel, rel), seg))
        # sphere bound on every pair, then the cylinder bound on the survivors
        c = p[pi] - grid.centre[g]
        keep = np.sqrt(np.einsum("kj,kj->k", c, c)) - grid.sphere[g] <= ub[pi] + TOL
        pi, g = pi[keep], g[keep]
        lb = lower_bound(np, p[pi], grid.centre[g], grid.axis[g], grid.half[g], grid.radius[g],
                         grid.sphere[g])
        keep = lb <= ub[pi] + TOL
        pi, g = pi[keep], g[keep]
        tri = grid.groups[g]  # (K, L)
        L = tri.shape[1]
        if L > 1:
            pi = np.repeat(pi, L)
        tri = tri.reshape(-1)
        good = tri >= 0
        pi, tri = pi[good], tri[good]
        fv = faces[tri]
        pp = p[pi]
        q, _ = tg.closest_point_xp(np, pp, verts[fv[:, 0]], verts[fv[:, 1]], verts[fv[:, 2]])
        d2 = np.einsum("kj,kj->k", pp - q, pp - q)
        seg = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]]) if len(pi) else np.zeros(0, int)
        m2 = np.full(n, np.inf)
        if len(pi):
            m2[pi[seg]] = np.minimum.reduceat(d2, seg)
        first = np.flatnonzero(d2 == m2[pi])
        hit, at = np.unique(pi[first], return_index=True)
        face[hit] = tri[first[at]]
        best[hit] = np.sqrt(m2[hit])
    uncertain = ((flags & OVERFLOW) > 0) | (((flags & INSIDE) > 0) & (best > grid.r_cap))
    return NearestResult(dist=best, face=face, uncertain=uncertain,
                         active=(flags & ACTIVE) > 0, inside=(flags & INSIDE) > 0)
