"""Exact candidate triangles for every point near a rigid part: a multi-level grid (host build).

Each rigid part of an object gets, once on the host (numpy / scipy, float64), a grid over its
bounding box grown by the zone radius `r_cap`, in the part's template frame. The part's
non-degenerate triangles are listed one by one (`L = 1`) or bundled into spatially compact
*groups* of `L` triangles (median splits of their centroids), each bounded by a cylinder (axis,
half-thickness, radius) and a sphere. `L` is the smallest size whose lists, measured at seeded
points on the zone edge, fit in leaves one level below the top grid (and at least the size an
area rule gives; `geometry.tri_grid_build._pick_group_size`): dense and thin-walled meshes get groups,
which keeps their leaf count (it grows as the inverse cube of the leaf size) and memory small.
A top-level cell that would list more than `max_list` groups is split into eight children,
recursively, while that shortens the lists and up to `max_depth` levels; the leaves hold the
lists (disk-cached by mesh hash). `query` (numpy) and `geometry.tri_grid_jax.query_part` (JAX) answer
nearest-triangle queries from it.

Guarantee (leaf cell `B`, centre `c`, half-diagonal `h`, `d(x)` = distance from `x` to the
part, `D(x, g)` = distance from `x` to the nearest triangle of group `g`, `lb(x, g)` <= `D(x, g)`
the distance to its bounding cylinder/sphere; `e` = `SLACK` for float32 rounding of which cell
a point falls in). Every leaf lists exactly the groups with

    D(c, g) <= (h + e) + min(r_cap, d(c) + h + e).

For any point `p` that lands in `B`, `|p - c| <= h + e`, and `D` and `d` are 1-Lipschitz, so
a group holding a triangle at distance `d(p)` from `p` has `D(c, g) <= d(p) + h + e <=
d(c) + 2(h + e)`; if moreover `d(p) <= r_cap`, also `D(c, g) <= r_cap + h + e`. Hence:

  (1) every `p` within `r_cap` of the part finds, in its leaf's list, a group holding a
      triangle closest to it. So the minimum `m` over the listed triangles is exact whenever
      `m <= r_cap` (if `d(p) > r_cap`, every listed triangle is farther than `r_cap` too);
  (2) with `L = 1` the query tests every listed triangle; with groups it tests the `k_eval`
      groups of smallest `lb(p, .)` (`default_k_eval`: at least 32 groups, about 128
      triangles) and certifies the result: the minimum over the evaluated triangles is the
      minimum over the list when it does not exceed the lower bound of the first group not
      evaluated. Otherwise the point is reported (`uncertain`);
  (3) when `m > r_cap`, `p` is farther than `r_cap` from the part, and either its leaf is
      flagged `INSIDE` (the centre is inside and farther than `h + e` from the part, so the
      whole leaf is inside: `p` penetrates deeper than `r_cap`; reported `uncertain`, the
      caller computes its exact depth by brute force), or `p` is outside: a leaf the surface
      passes through (`d(c) <= h + e`) is split until `2 (h + e) <= r_cap`, which puts all its
      points within `r_cap` of the part, and a leaf whose centre is outside and farther than
      `h + e` lies wholly outside. Leaves that are active (non-empty list, or `INSIDE`) hold
      every point within `r_cap` or inside: the zone test, whatever a broad phase says;
  (4) leaves whose list still exceeds `max_list` where splitting stops paying (near focal
      points and medial axes, where many triangles lie at one distance), or that are still
      too big at `max_depth`, are flagged `OVERFLOW`: their points are always `uncertain`.
      Lists are never truncated.

How the build meets the rule (`tri_grid_grow`): a child's list is a subset of its parent's
(`d(c') <= d(c) + h'` and `D(c, .) <= D(c', .) + h'` with `|c' - c| = h' = h / 2`), so children
start from the parent's pairs; a pair is dropped without its exact distance only when its lower
bound exceeds the bound (computed from an upper bound of `d(c')`, which only widens it), and
kept without it only when an upper bound (the distance to one of the group's triangles) is
within the cell's bound; every other pair, and every pair that could give `d(c)`, gets its
exact distance. The lists are thus exactly the rule's whatever the pre-filters do (float64
rounding of the bounds is covered by a 1 nm tolerance on the side of keeping).

The sign rule decides `INSIDE` (ray crossings on closed parts; for the winding rule a centre
with `w > 0.1`, a conservative side). On closed parts (exact ray parity, constant off the
surface) a cell wholly on one side (`d(c) > h + e`) passes its side to its children, untested.
Uncertain points are never dropped: the device path brute-forces a few per frame and hands the
rest to the exact float64 reference.

A point outside the grid box is farther than `r_cap` from the part and, the box holding the
part, not inside it. Distances within a part are rigid, so articulated objects transform query
points into each part's template frame.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass

import numpy as np

from egophi.sim.geometry import triangles as tg

log = logging.getLogger(__name__)

ACTIVE, INSIDE, OVERFLOW = 1, 2, 4  # leaf flags (bits)
SLACK = 2e-5  # m: float32 rounding of the cell a point falls in (~100 ulp at 1 m)
REVISION = 4  # bump when the build rule changes (disk cache key)
GROUP_SIZES = (1, 2, 4, 8, 16, 32)
PROGRESS = 0.8  # a child list longer than this fraction of its parent's stops the splitting
MIN_FAR_HALF = 1.5e-3  # m: far leaves of a flat surface stay this big (area-based floor of L)
K_EVAL = 32  # fewest groups evaluated exactly per point when L > 1 (certificate on the next bound)
K_EVAL_TRIANGLES = 128  # ... and about this many triangles (the lower bounds of small groups
# at the zone edge are loose: 16 groups of 4 (16 of 16) left the certificate failing for 9 %
# (1.6 %) of the points within r_cap on the open cup (the scan); 32 groups: 0.1 % (0 %))


def default_k_eval(group_size: int) -> int:
    """Groups a query evaluates exactly for groups of `group_size` triangles."""
    return max(K_EVAL, K_EVAL_TRIANGLES // max(1, int(group_size)))


@dataclass(frozen=True)
class PartGrid:
    """Grid of candidate triangle groups of one rigid part (template frame, numpy).

    Attributes:
      part: part id (0 static, 1 moving).
      lo: (3,) lower corner of the top-level grid, m.
      cell: top-level cell edge, m.
      shape: (3,) top-level cells per axis.
      top: (nx*ny*nz,) int32 node code of each top cell (x-major): >= 0 a leaf (row of
        `lists`), < 0 an internal node whose 8 children start at `children[-code - 1]`
        (child index = 4 ix + 2 iy + iz of the half-cell).
      children: (8 K,) int32 node codes of internal nodes' children.
      depth: levels below the top grid (0: no internal nodes).
      lists: (R, C) int32 group ids per leaf row, -1 padded; row 0 is empty and inactive.
      flags: (R,) uint8 leaf flags `ACTIVE | INSIDE | OVERFLOW`.
      groups: (G, L) int32 global face ids per group, -1 padded.
      centre, axis: (G, 3) cylinder centre and unit axis; half, radius, sphere: (G,)
        cylinder half-thickness and radius, bounding-sphere radius (about `centre`).
      r_cap: zone radius the grid is exact for, m.
    """

    part: int
    lo: np.ndarray
    cell: float
    shape: np.ndarray
    top: np.ndarray
    children: np.ndarray
    depth: int
    lists: np.ndarray
    flags: np.ndarray
    groups: np.ndarray
    centre: np.ndarray
    axis: np.ndarray
    half: np.ndarray
    radius: np.ndarray
    sphere: np.ndarray
    r_cap: float

    def arrays(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if isinstance(v, np.ndarray)}


@dataclass(frozen=True)
class GridStats:
    """Build report of one part's grid.

    Attributes:
      part, group_size (L), num_groups, top_cells, depth, leaves, rows (distinct lists),
      list_len (C), mean_len (over active leaves), overflow_leaves, inside_leaves, bytes (device
      arrays), seconds.
    """

    part: int
    group_size: int
    num_groups: int
    top_cells: int
    depth: int
    leaves: int
    rows: int
    list_len: int
    mean_len: float
    overflow_leaves: int
    inside_leaves: int
    bytes: int
    seconds: float


# ------------------------------------------------------------------------------ groups

def lower_bound(xp, p, centre, axis, half, radius, sphere):
    """Distance from points to groups' cylinders, at least their sphere bound (broadcast)."""
    return lower_bound_rel(xp, p - centre, axis, half, radius, sphere)


def lower_bound_rel(xp, rel, axis, half, radius, sphere):
    """`lower_bound` from the offsets rel = p - centre."""
    h = tg._dot(xp, rel, axis)
    rr = tg._dot(xp, rel, rel)
    r2 = xp.maximum(rr - h * h, 0.0)
    dh = xp.maximum(xp.abs(h) - half, 0.0)
    dr = xp.maximum(xp.sqrt(r2) - radius, 0.0)
    cyl = xp.sqrt(dh * dh + dr * dr)
    sph = xp.sqrt(xp.maximum(rr, 0.0)) - sphere
    return xp.maximum(cyl, sph)


# ------------------------------------------------------------------------------ query (numpy)

def leaf_rows(xp, grid_lo, cell, shape, top, children, depth: int, p):
    """(N,) leaf row of each point (part frame); row 0 for points outside the grid box."""
    rel = (p - grid_lo) / cell
    gi = xp.floor(rel).astype(xp.int32 if xp is not np else np.int64)
    inside = xp.all((gi >= 0) & (gi < shape), axis=-1)
    gi = xp.clip(gi, 0, shape - 1)
    flat = (gi[..., 0] * shape[1] + gi[..., 1]) * shape[2] + gi[..., 2]
    code = top[flat]
    frac = rel - gi  # position inside the cell, in cell units
    scale = 1.0
    for _ in range(depth):
        scale = scale * 2.0
        pos = frac * scale
        bit = xp.clip(xp.floor(pos).astype(gi.dtype), 0, 1)
        frac = frac - bit / scale
        sub = bit[..., 0] * 4 + bit[..., 1] * 2 + bit[..., 2]
        internal = code < 0
        child = children[xp.where(internal, -code - 1, 0) + sub] if children.shape[0] else code
        code = xp.where(internal, child, code)
    return xp.where(inside, code, 0)


@dataclass(frozen=True)
class NearestResult:
    """Nearest triangle of each point within one part.

    Attributes:
      dist: (N,) distance (inf: no listed group).
      face: (N,) global face id (-1: none).
      uncertain: (N,) the certificate failed, the leaf is OVERFLOW, or the point is inside
        deeper than r_cap: recompute by brute force.
      active: (N,) the leaf is active (the point may be within r_cap, or inside).
      inside: (N,) the leaf lies entirely inside the part.
    """

    dist: np.ndarray
    face: np.ndarray
    uncertain: np.ndarray
    active: np.ndarray
    inside: np.ndarray


def query(grid: PartGrid, verts: np.ndarray, faces: np.ndarray, points: np.ndarray,
          k_eval: int | None = None, tol: float = 1e-12) -> NearestResult:
    """Exact nearest triangle of the part for points in its frame (numpy float64).

    Single-triangle groups: every listed triangle is tested. Larger groups: the `k_eval`
    groups of smallest lower bound are tested and the result is certified against the next
    bound (within `tol`, m); `k_eval` None: `default_k_eval(L)`.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(p)
    row = leaf_rows(np, grid.lo, grid.cell, grid.shape, grid.top, grid.children, grid.depth, p)
    flags = grid.flags[row]
    lst = grid.lists[row]  # (N, C)
    L = grid.groups.shape[1]
    k_eval = default_k_eval(L) if k_eval is None else int(k_eval)
    lb_next = np.full(n, np.inf)
    if L > 1 and lst.shape[1] > k_eval:
        gid = np.maximum(lst, 0)
        lb = lower_bound(np, p[:, None], grid.centre[gid], grid.axis[gid], grid.half[gid],
                         grid.radius[gid], grid.sphere[gid])
        lb = np.where(lst >= 0, lb, np.inf)
        order = np.argsort(lb, axis=1, kind="stable")
        lb_next = np.take_along_axis(lb, order[:, k_eval:k_eval + 1], 1)[:, 0]
        lst = np.take_along_axis(lst, order[:, :k_eval], 1)
    tris = np.where(lst[..., None] >= 0, grid.groups[np.maximum(lst, 0)], -1).reshape(n, -1)
    tok = tris >= 0
    fv = faces[np.maximum(tris, 0)]
    pp = np.broadcast_to(p[:, None], fv.shape[:2] + (3,))
    q, _ = tg.closest_point_xp(np, pp, verts[fv[..., 0]], verts[fv[..., 1]], verts[fv[..., 2]])
    d2 = np.where(tok, np.sum((pp - q) ** 2, -1), np.inf)
    j = np.argmin(d2, 1) if d2.shape[1] else np.zeros(n, np.int64)
    best = np.sqrt(d2[np.arange(n), j]) if d2.shape[1] else np.full(n, np.inf)
    face = np.where(np.isfinite(best), tris[np.arange(n), j] if d2.shape[1] else -1, -1)
    uncertain = ((best > lb_next + tol) | ((flags & OVERFLOW) > 0)
                 | (((flags & INSIDE) > 0) & (best > grid.r_cap)))  # deeper than r_cap
    return NearestResult(dist=best, face=face, uncertain=uncertain,
                         active=(flags & ACTIVE) > 0, inside=(flags & INSIDE) > 0)


@dataclass(frozen=True)
class ActiveCover:
    """Voxels of one octree level of a grid, marked where an ACTIVE leaf lies (host, numpy).

    A voxel at level `L` (edge `cell / 2**L`) is a leaf, lies inside one, or is an internal
    node; it is marked iff that leaf is active or the node has an active leaf below it. So a
    point whose own leaf is active lies in a marked voxel: `cover_hits` is a superset of
    `ACTIVE` (the zone test), from the grid's own integer structure, no geometry.

    Attributes:
      lo: (3,) grid corner, m; h: voxel edge, m; occ: (nx, ny, nz) bool marked voxels.
    """

    lo: np.ndarray
    h: float
    occ: np.ndarray

    @functools.cached_property
    def marked_box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(first, last) (3,) integer voxel coordinates of the box of the marked voxels, None
        if none is marked: `cover_hits` skips points whose eps-cube lies outside it."""
        if not self.occ.any():
            return None
        ends = []
        for k in range(3):
            on = np.flatnonzero(self.occ.any(axis=tuple(a for a in range(3) if a != k)))
            ends.append((on[0], on[-1]))
        return np.array([a for a, _ in ends]), np.array([b for _, b in ends])


def active_cover(grid: PartGrid, max_voxels: int = 1 << 22) -> ActiveCover:
    """`ActiveCover` of a grid at its deepest level with at most `max_voxels` voxels."""
    shape = np.asarray(grid.shape, np.int64)
    level = 0
    while level < grid.depth and int(np.prod(shape)) * 8 ** (level + 1) <= max_voxels:
        level += 1
    live = (np.asarray(grid.flags) & ACTIVE) > 0
    children = np.asarray(grid.children, np.int64)
    # below[s]: the internal node whose children start at offset s has an active leaf below it
    below = np.zeros(len(children) + 1, bool)
    kids = children.reshape(-1, 8) if len(children) else np.zeros((0, 8), np.int64)
    for _ in range(max(1, grid.depth)):  # a node's flag depends on nodes at most depth below
        leaf_on = np.where(kids >= 0, live[np.maximum(kids, 0)], below[np.maximum(-kids - 1, 0)])
        below[np.arange(len(kids)) * 8] = leaf_on.any(1)
    n = shape * 2 ** level
    i, j, k = (a.reshape(-1) for a in np.meshgrid(*(np.arange(m) for m in n), indexing="ij"))
    code = np.asarray(grid.top, np.int64)[((i >> level) * shape[1] + (j >> level)) * shape[2]
                                           + (k >> level)]
    for lev in range(1, level + 1):
        sh = level - lev
        sub = ((i >> sh) & 1) * 4 + ((j >> sh) & 1) * 2 + ((k >> sh) & 1)
        internal = code < 0
        code = np.where(internal, children[np.where(internal, -code - 1, 0) + sub], code)
    occ = np.where(code >= 0, live[np.maximum(code, 0)], below[np.maximum(-code - 1, 0)])
    return ActiveCover(lo=np.asarray(grid.lo, np.float64), h=float(grid.cell) / 2 ** level,
                       occ=occ.reshape(tuple(n)))


def cover_hits(cover: ActiveCover, points: np.ndarray, eps) -> np.ndarray:
    """(N,) bool: some point within `eps` (per axis; scalar or (N,), m) of each point lies in
    a marked voxel. With `eps` at least the float32 error of the device's part-frame point
    and of its cell arithmetic, a superset of the points the device finds in an active leaf.
    `eps` of half a voxel or more marks the point (no finer test is needed)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    e = np.broadcast_to(np.asarray(eps, np.float64) / cover.h, p.shape[:1])
    out = e >= 0.5
    box = cover.marked_box
    if box is None:
        return out
    rel = [(p[:, k] - cover.lo[k]) / cover.h for k in range(3)]  # per axis: contiguous
    # points whose eps-cube ends a whole voxel short of the marked box's voxels hit nothing
    keep = ~out
    for k in range(3):
        keep &= (rel[k] + e >= box[0][k] - 1) & (rel[k] - e < box[1][k] + 2)
    sel = np.flatnonzero(keep)
    if len(sel) < len(p):
        rel, e = [r[sel] for r in rel], e[sel]
    out[sel] = _cover_hits_near(cover, rel, e)
    return out


def _cover_hits_near(cover: ActiveCover, rel: list, e: np.ndarray) -> np.ndarray:
    """`cover_hits` of points given as voxel coordinates per axis, `e` < 1/2 voxels."""
    n = cover.occ.shape
    occ = cover.occ.reshape(-1)

    def look(cells):  # floored cell coordinates per axis (float) -> marked
        ok = np.ones(len(cells[0]), bool)
        flat = np.zeros(len(cells[0]))
        for k in range(3):
            ok &= (cells[k] >= 0) & (cells[k] < n[k])
            flat = flat * n[k] + cells[k]  # whole numbers: exact where ok (< 2**53)
        return ok & occ[np.where(ok, flat, 0).astype(np.int64)]

    base = [np.floor(r) for r in rel]
    hit = look(base)
    near = np.zeros(len(e), bool)
    for r, b in zip(rel, base):
        f = r - b
        near |= (f < e) | (f > 1 - e)
    near &= ~hit
    if near.any():  # a voxel edge within eps: any voxel the eps-cube touches holds a corner
        idx = np.flatnonzero(near)
        r, en = [x[idx] for x in rel], e[idx]
        sub = np.zeros(len(idx), bool)
        for s in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T:
            sub |= look([np.floor(r[k] + s[k] * en) for k in range(3)])
        hit[idx] = sub
    return hit
