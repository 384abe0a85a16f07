"""Exact candidate triangles for every point near a rigid part: a multi-level grid (host build).

Each rigid part of an object gets, once on the host (numpy / scipy, float64), a grid over its
bounding box grown by the zone radius `r_cap`, in the part's template frame. The part's
non-degenerate triangles are listed one by one (`L = 1`, the default) or, on meshes so fine
that leaves far from the surface would be tiny, bundled into spatially compact *groups* of `L`
triangles (median splits of their centroids), each bounded by a cylinder (axis,
half-thickness, radius) and a sphere. A top-level cell that would list more than `max_list`
groups is split into eight children, recursively, while that shortens the lists and up to
`max_depth` levels; the leaves hold the lists (disk-cached by mesh hash). `query` (numpy)
and `tri_grid_jax.query_part` (JAX) answer nearest-triangle queries from it.

Guarantee (leaf cell `B`, centre `c`, half-diagonal `h`, `d(x)` = distance from `x` to the
part, `lb(x, g)` = distance from `x` to the bounding cylinder/sphere of group `g`, a lower
bound of the distance to any of its triangles; `e` = `SLACK` for float32 rounding of which
cell a point falls in). Every leaf lists exactly the groups with

    lb(c, g) <= (h + e) + min(r_cap, d(c) + h + e).

For any point `p` that lands in `B`, `|p - c| <= h + e`, and `lb` and `d` are 1-Lipschitz, so
a group holding a triangle at distance `d(p)` from `p` has `lb(c, g) <= d(p) + h + e <=
d(c) + 2(h + e)`; if moreover `d(p) <= r_cap`, also `lb(c, g) <= r_cap + h + e`. Hence:

  (1) every `p` within `r_cap` of the part finds, in its leaf's list, a group holding a
      triangle closest to it. So the minimum `m` over the listed triangles is exact whenever
      `m <= r_cap` (if `d(p) > r_cap`, every listed triangle is farther than `r_cap` too);
  (2) with `L = 1` the query tests every listed triangle; with groups it tests the `k_eval`
      groups of smallest `lb(p, .)` and certifies the result: the minimum over the evaluated
      triangles is the minimum over the list when it does not exceed the lower bound of the
      first group not evaluated. Otherwise the point is reported (`uncertain`);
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

The sign rule decides `INSIDE` (ray crossings on closed parts; for the winding rule a centre
with `w > 0.1`, a conservative side). Uncertain points are never dropped: the device path
brute-forces a few per frame and hands the rest to the exact float64 reference.

A point outside the grid box is farther than `r_cap` from the part and, the box holding the
part, not inside it. Distances within a part are rigid, so articulated objects transform query
points into each part's template frame.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import logging
import time
from dataclasses import dataclass

import numpy as np

from egophi.sim import _trigeom as tg

log = logging.getLogger(__name__)

ACTIVE, INSIDE, OVERFLOW = 1, 2, 4  # leaf flags (bits)
SLACK = 2e-5  # m: float32 rounding of the cell a point falls in (~100 ulp at 1 m)
REVISION = 3  # bump when the build rule changes (disk cache key)
GROUP_SIZES = (1, 2, 4, 8, 16, 32)
PROGRESS = 0.8  # a child list longer than this fraction of its parent's stops the splitting
MIN_FAR_HALF = 1.5e-3  # m: smallest half-diagonal of far leaves before groups grow (memory)
K_EVAL = 16  # groups evaluated exactly per point when L > 1 (certificate on the next bound)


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

def _groups(verts: np.ndarray, faces: np.ndarray, ids: np.ndarray, size: int) -> np.ndarray:
    """(G, size) face ids in compact groups (median splits of the centroids), -1 padded."""
    if size <= 1:
        return ids[:, None].astype(np.int64)
    cen = verts[faces[ids]].mean(1)
    local = tg._median_clusters(cen, size)
    return np.where(local >= 0, ids[np.maximum(local, 0)], -1)


def group_bounds(verts: np.ndarray, faces: np.ndarray, groups: np.ndarray):
    """Cylinder (centre, unit axis, half-thickness, radius) and sphere radius of each group.

    The axis is the area-weighted mean normal, or the direction of least spread of the
    corners when the normals cancel; every corner (hence every triangle) lies in both bodies.
    """
    ok = groups >= 0
    f = faces[np.maximum(groups, 0)]  # (G, L, 3)
    tri = verts[f]  # (G, L, 3, 3)
    w = ok[..., None, None]
    pts = np.where(w, tri, np.nan).reshape(len(groups), -1, 3)
    lo, hi = np.nanmin(pts, 1), np.nanmax(pts, 1)
    centre = 0.5 * (lo + hi)
    n = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    n = np.where(ok[..., None], n, 0.0).sum(1)
    area = 0.5 * np.where(ok, np.linalg.norm(np.cross(tri[:, :, 1] - tri[:, :, 0],
                                                      tri[:, :, 2] - tri[:, :, 0]), axis=-1),
                          0.0).sum(1)
    nn = np.linalg.norm(n, axis=1)
    axis = n / np.maximum(nn, 1e-300)[:, None]
    weak = nn < 0.5 * 2 * area  # normals cancel (curved or folded group): least-spread axis
    for g in np.flatnonzero(weak):
        p = pts[g][~np.isnan(pts[g][:, 0])]
        _, _, vt = np.linalg.svd(p - p.mean(0), full_matrices=False)
        axis[g] = vt[-1]
    rel = pts - centre[:, None]
    hgt = np.einsum("gki,gi->gk", rel, axis)
    half = np.nanmax(np.abs(hgt), 1)
    rad = np.nanmax(np.sqrt(np.maximum(np.einsum("gki,gki->gk", rel, rel) - hgt * hgt, 0.0)), 1)
    sphere = np.nanmax(np.linalg.norm(rel, axis=-1), 1)
    return centre, axis, half, rad, sphere


def lower_bound(xp, p, centre, axis, half, radius, sphere):
    """Distance from points to groups' cylinders, at least their sphere bound (broadcast)."""
    rel = p - centre
    h = tg._dot(xp, rel, axis)
    r2 = xp.maximum(tg._dot(xp, rel, rel) - h * h, 0.0)
    dh = xp.maximum(xp.abs(h) - half, 0.0)
    dr = xp.maximum(xp.sqrt(r2) - radius, 0.0)
    cyl = xp.sqrt(dh * dh + dr * dr)
    sph = xp.sqrt(xp.maximum(tg._dot(xp, rel, rel), 0.0)) - sphere
    return xp.maximum(cyl, sph)


def _pick_group_size(verts, faces, ids, r_cap: float, max_list: int,
                     min_half: float = MIN_FAR_HALF) -> int:
    """Triangles per group: 1 unless the mesh is so fine that leaves far from it would be tiny.

    A leaf at distance D from a locally flat surface lists the triangles within about
    sqrt(4 h D) of the foot point, so lists of `max_list` groups of L triangles (median area
    a) need a half-diagonal h <= max_list L a / (4 pi r_cap) at the zone edge. L is the
    smallest power of two keeping that h >= `min_half`.
    """
    if len(ids) == 0:
        return 1
    tri = verts[faces[ids]]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    a = float(np.median(area))
    for size in GROUP_SIZES:
        if max_list * size * a / (4 * np.pi * max(r_cap, 1e-9)) >= min_half:
            return size
    return GROUP_SIZES[-1]


# ------------------------------------------------------------------------------ build

def _group_distances(verts, faces, groups, points, pt, gi, chunk: int = 1 << 17):
    """Exact distance from points[pt] to the nearest triangle of groups[gi] (float64)."""
    out = np.empty(len(pt))
    for s in range(0, len(pt), chunk):
        sl = slice(s, s + chunk)
        tri = groups[gi[sl]]  # (P, L)
        fv = faces[np.maximum(tri, 0)]  # (P, L, 3)
        p = np.broadcast_to(points[pt[sl]][:, None], fv.shape[:2] + (3,))
        q, _ = tg.closest_point_project_xp(np, p, verts[fv[..., 0]], verts[fv[..., 1]],
                                           verts[fv[..., 2]])
        d2 = np.where(tri >= 0, tg._dot(np, p - q, p - q), np.inf)
        out[sl] = np.sqrt(d2.min(1))
    return out


def _inside(ctx, points):
    """(N,) bool: points inside the part (its sign rule; w > 0.1 for the winding rule, a
    conservative side: such cells get the uncapped list rule)."""
    verts, faces, groups, good_faces, rule, balanced, r_cap = ctx[:7]
    if len(points) == 0:
        return np.zeros(0, bool)
    if rule == "winding":
        return tg.winding_numbers(points, verts, good_faces) > 0.1
    return tg.inside_mesh(points, verts, good_faces, balanced)


def _level(ctx, centres, h, pt, gi, inside, tested, max_list):
    """Lists of one level's cells from candidate (cell, group) pairs.

    Every cell lists the groups within its capped bound (module docstring); a cell entirely
    inside the part (`inside`, or found so here for cells not `tested` whose centre is farther
    than h from the part) is flagged. The pairs must include every group within the cell's
    bound (top level: a ball query; below: the parent's list, a superset). Returns (counts (n,),
    lists (n, max_list) sorted by distance, inside (n,), straddle (n,): the centre is within
    h of the part, pairs (pt, gi) of the kept groups).
    """
    verts, faces, groups = ctx[:3]
    r_cap, bounds = ctx[6], ctx[7]
    n = len(centres)
    # exact distances only where the cheap group bound allows: per cell, the group of least
    # lower bound gives D0 >= d(c), hence a bound >= the cell's; a pair whose lower bound
    # exceeds that is out of the list, and d(c) is exact wherever it matters (<= the bound)
    lb = lower_bound(np, centres[pt], *(b[gi] for b in bounds))
    first = np.full(n, -1)
    order = np.lexsort((lb, pt))
    starts = np.flatnonzero(np.r_[True, pt[order][1:] != pt[order][:-1]]) if len(pt) else []
    first[pt[order][starts]] = order[starts]
    has = first >= 0
    d0 = np.full(n, np.inf)
    d0[has] = _group_distances(verts, faces, groups, centres, pt[first[has]], gi[first[has]])
    upper = (h + SLACK) + np.minimum(r_cap, d0 + h + SLACK)
    near = lb <= upper[pt]
    pt, gi = pt[near], gi[near]
    dist = _group_distances(verts, faces, groups, centres, pt, gi)
    d = np.full(n, np.inf)
    np.minimum.at(d, pt, dist)  # exact d(c) wherever it is within the cell's bound
    inside = inside.copy()
    test = np.flatnonzero(~tested & ~inside & (d > h + SLACK))  # the whole cell on one side
    inside[test] = _inside(ctx, centres[test])
    bound = (h + SLACK) + np.minimum(r_cap, d + h + SLACK)
    keep = dist <= bound[pt]
    pt, gi, dist = pt[keep], gi[keep], dist[keep]
    order = np.lexsort((dist, pt))
    pt, gi = pt[order], gi[order]
    counts = np.bincount(pt, minlength=n)
    rank = np.arange(len(pt)) - (np.cumsum(counts) - counts)[pt]
    lists = np.full((n, max_list), -1, np.int32)
    fits = counts[pt] <= max_list
    lists[pt[fits], rank[fits]] = gi[fits]
    return counts, lists, inside, d <= h + SLACK, (pt, gi)


def _top_pairs(ctx, search, tree, rmax, cs, h):
    """Top-level cells: inside flags and (cell, group) pairs within each cell's bound."""
    r_cap = ctx[6]
    cap = r_cap + 2 * (h + SLACK)
    upper = search.upper_bound(cs)
    d = search.nearest(cs, np.minimum(upper, cap))[0]
    inside = np.zeros(len(cs), bool)
    side = np.flatnonzero(d > h + SLACK)
    inside[side] = _inside(ctx, cs[side])
    d = np.where(np.isfinite(d), d, cap)  # beyond the cap: the cap bounds the lists
    bound = (h + SLACK) + np.minimum(r_cap, d + h + SLACK)
    pts, gis = [], []
    for ids, ctree, crad in tree:  # one ball query per class of group radii
        res = ctree.query_ball_point(cs, bound + crad + 1e-12)
        lens = np.fromiter(map(len, res), np.int64, len(res))
        local = np.fromiter(itertools.chain.from_iterable(res), np.int64, int(lens.sum()))
        pts.append(np.repeat(np.arange(len(cs)), lens))
        gis.append(ids[local])
    pt, gi = np.concatenate(pts), np.concatenate(gis)
    order = np.argsort(pt, kind="stable")
    return inside, pt[order], gi[order]


def build_part_grid(verts: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, r_cap: float,
                    part: int = 0, rule: str = "pseudonormal", group_size: int | None = None,
                    max_list: int = 128, max_depth: int = 5, top_cells: int = 8_192,
                    chunk: int = 32_768):
    """Grid of one rigid part (see the module docstring for the rule and the guarantee).

    Args:
      verts: (V, 3) template vertices of the object, m (part frame = template frame).
      faces: (T, 3) object triangles (global numbering).
      face_ids: ids of the part's faces.
      r_cap: zone radius, m (the largest delta the labels may use).
      part: part id (recorded).
      rule: sign rule of the object ("pseudonormal" | "winding"), for the inside tests.
      group_size: L triangles per group (None: automatic, `_pick_group_size`).
      max_list: C, longest list of groups per leaf.
      max_depth: most subdivision levels below the top grid.
      top_cells: about this many top-level cells.
      chunk: cells processed at once.

    Returns:
      (`PartGrid`, `GridStats`).
    """
    from scipy.spatial import cKDTree

    t0 = time.perf_counter()
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    face_ids = np.asarray(face_ids, np.int64)
    sub = faces[face_ids]
    good = ~tg.face_geometry(np, verts, sub)[2] if len(face_ids) else np.zeros(0, bool)
    ids = face_ids[good]
    L = int(group_size or _pick_group_size(verts, faces, ids, r_cap, max_list))
    groups = _groups(verts, faces, ids, L) if len(ids) else np.full((0, L), -1, np.int64)
    if len(groups):
        centre, axis, half, radius, sphere = group_bounds(verts, faces, groups)
    else:
        centre = axis = np.zeros((0, 3))
        half = radius = sphere = np.zeros(0)
    used = verts[np.unique(sub)] if len(sub) else np.zeros((1, 3))
    lo = used.min(0) - r_cap - 2 * SLACK
    ext = used.max(0) + r_cap + 2 * SLACK - lo
    cell = float(max(np.prod(ext) / top_cells, 1e-18) ** (1 / 3))
    shape = np.maximum(1, np.ceil(ext / cell).astype(np.int64))
    ncell = int(np.prod(shape))
    g = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, 3)
    # node codes: top cells first, then 8 per internal node; leaves get rows at the end
    leaf_lists, leaf_flags, leaf_slots, child_slots = [], [], [], []
    n_children = 0
    offs = (np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3) - 0.5)
    if len(groups):
        good_faces = faces[ids]
        topo = tg.mesh_topology(good_faces, len(verts))
        balanced = tg.ambiguous_features(good_faces, topo, np.ones(len(ids), bool))[2]
        ctx = (verts, faces, groups, good_faces, rule, balanced, r_cap,
               (centre, axis, half, radius, sphere))
        search = tg.MeshSearch(verts, good_faces, np.ones(len(ids), bool), topo)
        # groups by radius class (factors of 2): a long sliver's radius must not widen the
        # ball query of every small group
        cls = np.floor(np.log2(np.maximum(sphere, 1e-9))).astype(np.int64)
        tree = []
        for k in np.unique(cls):
            ids = np.flatnonzero(cls == k)
            tree.append((ids, cKDTree(centre[ids]), float(sphere[ids].max())))
        rmax = 0.0
        h = 0.5 * np.sqrt(3.0) * cell
        for s in range(0, ncell, chunk):
            sl = np.arange(s, min(ncell, s + chunk))
            cs = lo + (g[sl] + 0.5) * cell
            inside, pt, gi = _top_pairs(ctx, search, tree, rmax, cs, h)
            pending = [(cs, sl, pt, gi, inside, np.ones(len(cs), bool), cell, 0,
                        np.full(len(cs), np.inf))]
            while pending:  # depth-first over levels, one chunk of top cells at a time
                cs, sl, pt, gi, inside, tested, edge, level, parent_n = pending.pop()
                h = 0.5 * np.sqrt(3.0) * edge
                counts, lists, inside, straddle, (pt, gi) = _level(ctx, cs, h, pt, gi, inside,
                                                                   tested, max_list)
                # split while it pays: near a focal point or a medial axis (many triangles at
                # nearly one distance) halving the cell does not shorten the list
                progress = counts <= PROGRESS * parent_n
                long = (counts > max_list) & progress
                # a cell the surface passes through must be small against the zone (the query's
                # "farther than r_cap means outside or deep" rests on 2 (h + e) <= r_cap)
                big = straddle & (2 * (h + SLACK) > r_cap)
                split = (long | big) & (level < max_depth)
                over = ((counts > max_list) | big) & ~split
                leaf = ~split
                flag = (((counts > 0) | over | inside) * ACTIVE + inside * INSIDE
                        + over * OVERFLOW)
                lists[over] = -1
                leaf_lists.append(lists[leaf])
                leaf_flags.append(flag[leaf].astype(np.uint8))
                leaf_slots.append(sl[leaf])
                ns = int(split.sum())
                if not ns:
                    continue
                base = n_children + 8 * np.arange(ns)
                child_slots.append(np.stack([sl[split], base], 1))
                n_children += 8 * ns
                parent = np.flatnonzero(split)
                new_idx = np.full(len(cs), -1)
                new_idx[parent] = np.arange(ns)
                sel = split[pt]
                cpt = (new_idx[pt[sel]][:, None] * 8 + np.arange(8)).reshape(-1)
                cgi = np.repeat(gi[sel], 8)
                order = np.argsort(cpt, kind="stable")
                pending.append(((cs[parent][:, None] + offs * (0.5 * edge)).reshape(-1, 3),
                                ncell + (base[:, None] + np.arange(8)).reshape(-1),
                                cpt[order], cgi[order], np.repeat(inside[parent], 8),
                                np.repeat(inside[parent], 8), 0.5 * edge, level + 1,
                                np.repeat(counts[parent], 8)))
    if leaf_lists:
        lists = np.concatenate(leaf_lists)
        flags = np.concatenate(leaf_flags)
        slots = np.concatenate(leaf_slots)
    else:
        lists = np.full((ncell, 1), -1, np.int32)
        flags = np.zeros(ncell, np.uint8)
        slots = np.arange(ncell)
    C = max(1, int((lists >= 0).sum(1).max(initial=0)))
    lists = lists[:, :C]
    # distinct (flags, list) rows; row 0 = empty and inactive
    keyed = np.concatenate([flags[:, None].astype(np.int32), lists], 1)
    keyed = np.concatenate([np.concatenate([[0], np.full(C, -1)])[None].astype(np.int32), keyed])
    uniq, inv = np.unique(keyed, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    zero = int(inv[0])
    perm = np.arange(len(uniq))
    perm[[0, zero]] = perm[[zero, 0]]  # move the empty row to 0
    remap = np.argsort(perm)
    rows = uniq[perm]
    leaf_row = remap[inv[1:]]
    all_codes = np.zeros(ncell + n_children, np.int64)
    all_codes[slots] = leaf_row
    for pair in child_slots:
        all_codes[pair[:, 0]] = -(pair[:, 1] + 1)
    top = all_codes[:ncell].astype(np.int32)
    child_codes = all_codes[ncell:].astype(np.int32)
    lists_out = rows[:, 1:].astype(np.int32)
    flags_out = rows[:, 0].astype(np.uint8)
    depth = _depth(top, child_codes)
    grid = PartGrid(part=int(part), lo=lo, cell=cell, shape=shape, top=top, children=child_codes,
                    depth=depth, lists=lists_out, flags=flags_out, groups=groups.astype(np.int32),
                    centre=centre, axis=axis, half=half, radius=radius, sphere=sphere,
                    r_cap=float(r_cap))
    active = (flags & ACTIVE) > 0
    lens = (lists >= 0).sum(1)
    nbytes = sum(a.nbytes for a in (top, child_codes, lists_out, flags_out)) + (
        4 * groups.size + 4 * 11 * len(groups))
    stats = GridStats(part=int(part), group_size=L, num_groups=len(groups), top_cells=ncell,
                      depth=depth, leaves=len(slots), rows=len(rows), list_len=C,
                      mean_len=float(lens[active].mean()) if active.any() else 0.0,
                      overflow_leaves=int(((flags & OVERFLOW) > 0).sum()),
                      inside_leaves=int(((flags & INSIDE) > 0).sum()),
                      bytes=int(nbytes), seconds=time.perf_counter() - t0)
    return grid, stats


def _depth(top: np.ndarray, children: np.ndarray) -> int:
    """Levels below the top grid (longest chain of internal codes)."""
    depth, frontier = 0, top[top < 0]
    while len(frontier):
        depth += 1
        base = -frontier.astype(np.int64) - 1
        kids = children[(base[:, None] + np.arange(8)).reshape(-1)]
        frontier = kids[kids < 0]
    return depth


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
          k_eval: int = K_EVAL, tol: float = 1e-12) -> NearestResult:
    """Exact nearest triangle of the part for points in its frame (numpy float64).

    Single-triangle groups: every listed triangle is tested. Larger groups: the `k_eval`
    groups of smallest lower bound are tested and the result is certified against the next
    bound (within `tol`, m).
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    n = len(p)
    row = leaf_rows(np, grid.lo, grid.cell, grid.shape, grid.top, grid.children, grid.depth, p)
    flags = grid.flags[row]
    lst = grid.lists[row]  # (N, C)
    L = grid.groups.shape[1]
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


# ------------------------------------------------------------------------------ object level

def object_grid_key(obj, r_cap: float, rule: str, **options) -> str:
    h = hashlib.sha256()
    for a in (np.asarray(obj.verts, np.float64), np.asarray(obj.faces, np.int64),
              np.asarray(obj.parts, np.int64)):
        h.update(str(a.shape).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    h.update(repr((float(r_cap), rule, REVISION, sorted(options.items()))).encode())
    return h.hexdigest()


def build_object_grids(obj, r_cap: float, rule: str, cache_dir=None, use_cache: bool = True,
                       **options) -> tuple[list[PartGrid], list[GridStats]]:
    """Grids of every rigid part of `obj` (static part first), read from / written to a cache.

    Faces spanning both parts are left out (callers test them directly).

    Args:
      obj: `ArticulatedObject`.
      r_cap: zone radius, m.
      rule: sign rule ("pseudonormal" | "winding").
      cache_dir: cache folder (default `$EGOPHI_CACHE/grid`); use_cache: read / write it.
      **options: `build_part_grid` options (group_size, max_list, max_depth, top_cells).
    """
    from egophi.sim.decompose import default_cache_dir

    key = object_grid_key(obj, r_cap, rule, **options)
    root = (default_cache_dir().parent / "grid") if cache_dir is None else _path(cache_dir)
    path = root / f"{key}.npz"
    if use_cache:
        hit = _read(path)
        if hit is not None:
            return hit
    parts = np.asarray(obj.parts)
    faces = np.asarray(obj.faces, np.int64)
    span = parts[faces].min(1) != parts[faces].max(1)
    fp = np.asarray(obj.face_parts)
    grids, stats = [], []
    for p in sorted(set(fp[~span].tolist())):
        ids = np.flatnonzero((fp == p) & ~span)
        g, st = build_part_grid(obj.verts, faces, ids, r_cap, part=p, rule=rule, **options)
        log.info("grid part %d: L=%d, %d groups, %d top cells, depth %d, %d leaves, list %d "
                 "(mean %.1f), %d overflow, %d inside, %.1f MB, %.1f s", p, st.group_size,
                 st.num_groups, st.top_cells, st.depth, st.leaves, st.list_len, st.mean_len,
                 st.overflow_leaves, st.inside_leaves, st.bytes / 2**20, st.seconds)
        grids.append(g)
        stats.append(st)
    if use_cache:
        _write(path, grids, stats)
    return grids, stats


def _path(p):
    from pathlib import Path

    return Path(p)


def _write(path, grids, stats) -> None:
    from egophi.sim.fileio import save_npz

    arrays = {"num": np.array(len(grids))}
    for i, (g, st) in enumerate(zip(grids, stats)):
        for k, v in g.arrays().items():
            arrays[f"{i}_{k}"] = v
        arrays[f"{i}_scalars"] = np.array([g.part, g.cell, g.depth, g.r_cap], np.float64)
        arrays[f"{i}_stats"] = np.array(list(dataclasses.astuple(st)), np.float64)
    try:
        save_npz(path, **arrays)
    except OSError as e:  # a read-only cache only costs time
        log.warning("could not write grid cache %s: %s", path, e)


def _read(path):
    if not path.is_file():
        return None
    try:
        z = np.load(path)
        grids, stats = [], []
        for i in range(int(z["num"])):
            part, cell, depth, r_cap = z[f"{i}_scalars"]
            arr = {k: z[f"{i}_{k}"] for k in ("lo", "shape", "top", "children", "lists", "flags",
                                               "groups", "centre", "axis", "half", "radius",
                                               "sphere")}
            grids.append(PartGrid(part=int(part), cell=float(cell), depth=int(depth),
                                  r_cap=float(r_cap), **arr))
            st = z[f"{i}_stats"]
            fields = [f.name for f in dataclasses.fields(GridStats)]
            stats.append(GridStats(**{f: (float(v) if f in ("mean_len", "seconds") else int(v))
                                      for f, v in zip(fields, st)}))
        return grids, stats
    except (OSError, KeyError, ValueError) as e:
        log.warning("ignoring unreadable grid cache %s: %s", path, e)
        return None
