"""Exact nearest triangle from a part grid with bound pruning (host, float64, numba).

`geometry.tri_grid.query` evaluates every listed triangle of a point's leaf (padded to the
longest list); here the listed groups are first bounded: a lower bound `lb(p, g)` (distance to
the group's bounding cylinder and sphere, `geometry.tri_grid.lower_bound`) against an upper
bound of the distance to the nearest listed triangle: the smallest distance to an anchor point
lying on a listed group's surface (the centroid of its first triangle), then, as groups are
evaluated in list order, the nearest distance found so far. A group with `lb` above that bound
(by more than `TOL`) holds no triangle as near as the nearest listed one, nor one tied with it,
so skipping it changes nothing (one compiled loop per point over the closest points of
`triangles.closest_point_xp`, `triangles_nb`). The result is that of `geometry.tri_grid.query`
with every listed group evaluated (the minimum to float64 rounding, the first minimal triangle
in list order); no certificate can fail, so only `OVERFLOW` leaves and points inside deeper
than `r_cap` are `uncertain`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from egophi.sim.geometry.tri_grid import (
    ACTIVE,
    INSIDE,
    OVERFLOW,
    NearestResult,
    PartGrid,
    leaf_rows,
)
from egophi.sim.geometry.triangles_nb import dist2

TOL = 1e-12  # m: kept on the side of evaluating (float64 rounding of the bounds)


@dataclass(frozen=True)
class PrunedGrid:
    """A `PartGrid` with its lists in CSR form and the anchors of its groups.

    Attributes:
      grid: the `PartGrid`; verts (V, 3), faces (T, 3): the template mesh (float64, int64).
      ptr: (R + 1,) start of each leaf row's list in `ids`; ids: (sum of list lengths,) groups.
      anchor: (G, 3) a point on each group's surface (the centroid of its first triangle).
    """

    grid: PartGrid
    verts: np.ndarray
    faces: np.ndarray
    ptr: np.ndarray
    ids: np.ndarray
    anchor: np.ndarray


def prune_grid(grid: PartGrid, verts: np.ndarray, faces: np.ndarray) -> PrunedGrid:
    """`PrunedGrid` of a part grid and its template mesh (host, once per object)."""
    verts = np.array(verts, np.float64, order="C")  # own, writeable copies (the kernel's types)
    faces = np.array(faces, np.int64, order="C")
    ok = grid.lists >= 0
    ptr = np.concatenate([[0], np.cumsum(ok.sum(1))]).astype(np.int64)
    first = np.asarray(grid.groups)[:, 0]
    anchor = verts[faces[np.maximum(first, 0)]].mean(1)
    return PrunedGrid(grid=grid, verts=verts, faces=faces, ptr=ptr,
                      ids=grid.lists[ok].astype(np.int64), anchor=anchor)


@numba.njit("void(float64[:, ::1], int64[::1], int64[::1], int64[::1], float64[:, ::1], "
            "float64[:, ::1], float64[:, ::1], float64[::1], float64[::1], float64[::1], "
            "int32[:, ::1], int64[:, ::1], float64[:, ::1], float64[::1], int64[::1])",
            cache=True, nogil=True)
def _nearest(p, row, ptr, ids, anchor, centre, axis, half, radius, sphere, groups, faces,
             verts, best, face):
    """The pruned search of every point (in place: `best` (inf), `face` (-1))."""
    for n in range(len(p)):
        s, e = ptr[row[n]], ptr[row[n] + 1]
        if s == e:
            continue
        px, py, pz = p[n, 0], p[n, 1], p[n, 2]
        m = np.inf
        for k in range(s, e):
            g = ids[k]
            rx, ry, rz = px - anchor[g, 0], py - anchor[g, 1], pz - anchor[g, 2]
            m = min(m, rx * rx + ry * ry + rz * rz)
        lim = np.sqrt(m) + TOL
        m2 = np.inf
        f = -1
        for k in range(s, e):  # in list order: the first minimal triangle wins
            g = ids[k]
            cx, cy, cz = px - centre[g, 0], py - centre[g, 1], pz - centre[g, 2]
            rr = cx * cx + cy * cy + cz * cz
            sph = np.sqrt(rr) - sphere[g]
            if sph > lim:
                continue
            h = cx * axis[g, 0] + cy * axis[g, 1] + cz * axis[g, 2]
            dh = max(abs(h) - half[g], 0.0)
            dr = max(np.sqrt(max(rr - h * h, 0.0)) - radius[g], 0.0)
            if max(np.sqrt(dh * dh + dr * dr), sph) > lim:
                continue
            for j in range(groups.shape[1]):
                t = groups[g, j]
                if t < 0:
                    continue
                d2 = dist2(px, py, pz, verts, faces[t, 0], faces[t, 1], faces[t, 2])
                if d2 < m2:
                    m2, f = d2, t
                    lim = min(lim, np.sqrt(m2) + TOL)
        if f >= 0:
            best[n], face[n] = np.sqrt(m2), f


def query_pruned(pg: PrunedGrid, points: np.ndarray) -> NearestResult:
    """Exact nearest triangle of the part for points in its frame (see the module docstring).

    Args:
      pg: the part's `PrunedGrid`; points: (N, 3) points in the part's template frame.

    Returns:
      `geometry.tri_grid.NearestResult`.
    """
    grid = pg.grid
    p = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    n = len(p)
    row = leaf_rows(np, grid.lo, grid.cell, grid.shape, grid.top, grid.children, grid.depth, p)
    row = row.astype(np.int64)
    flags = grid.flags[row]
    best = np.full(n, np.inf)
    face = np.full(n, -1, np.int64)
    _nearest(p, row, pg.ptr, pg.ids, pg.anchor, grid.centre, grid.axis, grid.half, grid.radius,
             grid.sphere, grid.groups, pg.faces, pg.verts, best, face)
    uncertain = ((flags & OVERFLOW) > 0) | (((flags & INSIDE) > 0) & (best > grid.r_cap))
    return NearestResult(dist=best, face=face, uncertain=uncertain,
                         active=(flags & ACTIVE) > 0, inside=(flags & INSIDE) > 0)
