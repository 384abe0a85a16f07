"""Level-by-level growth of one part's `tri_grid` (host, numpy float64): the leaf lists.

`tri_grid`'s docstring states the list rule and the guarantee; this module computes, for every
cell of every level, exactly the groups the rule lists. Candidates of a cell come from its
parent's list (a superset, see `_children`), or from ball queries at the top level. Exact
distances are computed only for pairs that a cheap lower bound cannot exclude: a pair is kept
iff its exact distance is within the bound, and every such pair passes the pre-filter (its
lower bound <= exact distance <= bound <= the filter's threshold), so the lists do not depend on
the pre-filter. Everything is vectorised over cells and pairs; pairs are always sorted by cell.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from egophi.sim.geometry import triangles as tg
from egophi.sim.geometry import winding as wd
from egophi.sim.geometry.tri_grid import ACTIVE, INSIDE, OVERFLOW, PROGRESS, SLACK, lower_bound_rel

PAIRS_PER_BATCH = 1 << 19  # parent pairs expanded into children at once (8 x this in memory)
FILTER_TOL = 1e-9  # m: rounding of the lower bounds in the pre-filter (kept pairs never fail)


@dataclass(frozen=True)
class GrowContext:
    """One part's triangles, groups and sign rule for the growth (host arrays, float64).

    Attributes:
      verts (V, 3), faces (T, 3) global; groups (G, L) face ids, -1 padded; good_faces (T', 3);
      rule: "pseudonormal" | "winding"; balanced: the part has no boundary (exact ray parity);
      r_cap: zone radius, m; bounds (G, 9): cylinder centre, axis, half, radius, sphere radius.
    """

    verts: np.ndarray
    faces: np.ndarray
    groups: np.ndarray
    good_faces: np.ndarray
    rule: str
    balanced: bool
    r_cap: float
    bounds: np.ndarray

    @property
    def exact_sign(self) -> bool:
        """Inside tests are exact (ray parity on a closed part): constant off the surface."""
        return self.rule == "pseudonormal" and bool(self.balanced)


@dataclass
class Leaves:
    """Leaves and internal nodes collected while growing one part's grid."""

    lists: list = field(default_factory=list)
    flags: list = field(default_factory=list)
    slots: list = field(default_factory=list)
    child_slots: list = field(default_factory=list)
    n_children: int = 0


@dataclass
class _Level:
    """Cells of one level awaiting their lists: survivor pairs with exact distances."""

    cs: np.ndarray  # (n, 3) centres
    slots: np.ndarray  # (n,) node slots
    pt: np.ndarray  # (P,) cell of each pair, sorted
    gi: np.ndarray  # (P,) group of each pair
    dist: np.ndarray  # (P,) exact distance centre to group (L = 1), its lower bound (L > 1)
    inside: np.ndarray  # (n,) known inside
    tested: np.ndarray  # (n,) no inside test needed here
    sided: np.ndarray  # (n,) side of the centre known (tested or inherited)
    edge: float
    level: int
    parent_n: np.ndarray  # (n,) parent's list length (inf at the top)


_OFFS = np.stack(np.meshgrid([0, 1], [0, 1], [0, 1], indexing="ij"), -1).reshape(8, 3) - 0.5


def _lower_bound_packed(rel, b):
    """`geometry.tri_grid.lower_bound_rel` with the bounds packed as b (..., 9)."""
    return lower_bound_rel(np, rel, b[..., 3:6], b[..., 6], b[..., 7], b[..., 8])


def group_distances(ctx: GrowContext, points, pt, gi, chunk: int = 1 << 17,
                    first_only: bool = False):
    """Exact distance from points[pt] to the nearest triangle of groups[gi] (float64); with
    `first_only`, `gi` are face ids and the distance is to that one triangle."""
    out = np.empty(len(pt))
    verts, faces, groups = ctx.verts, ctx.faces, ctx.groups
    for s in range(0, len(pt), chunk):
        sl = slice(s, s + chunk)
        tri = gi[sl][:, None] if first_only else groups[gi[sl]]  # (P, L)
        fv = faces[np.maximum(tri, 0)]  # (P, L, 3)
        p = np.broadcast_to(points[pt[sl]][:, None], fv.shape[:2] + (3,))
        q, _ = tg.closest_point_project_xp(np, p, verts[fv[..., 0]], verts[fv[..., 1]],
                                           verts[fv[..., 2]])
        d2 = np.where(tri >= 0, tg._dot(np, p - q, p - q), np.inf)
        out[sl] = np.sqrt(d2.min(1))
    return out


def inside_test(ctx: GrowContext, points):
    """(N,) bool: points inside the part (its sign rule; w > 0.1 for the winding rule, a
    conservative side: more leaves flagged INSIDE, whose far points go to brute force)."""
    if len(points) == 0:
        return np.zeros(0, bool)
    if ctx.rule == "winding":
        return wd.winding_numbers(points, ctx.verts, ctx.good_faces) > 0.1
    return wd.inside_mesh(points, ctx.verts, ctx.good_faces, ctx.balanced)


def _segments(pt):
    """Start of each run of equal (sorted) cell ids."""
    if len(pt) == 0:
        return np.zeros(0, np.int64)
    return np.flatnonzero(np.r_[True, pt[1:] != pt[:-1]])


def finish_level(ctx: GrowContext, lv: _Level, max_list: int):
    """Lists of one level's cells from survivor pairs (a superset of the listed groups that
    holds each cell's nearest group wherever d(c) is within the cell's bound).

    Returns (counts (n,), lists (n, max_list) sorted by distance, inside (n,), sided (n,) the
    centre's side is known, d (n,) exact
    distance wherever it is within the bound (an upper bound elsewhere), kept pairs (pt, gi)).
    """
    n, h = len(lv.cs), 0.5 * np.sqrt(3.0) * lv.edge
    pt, gi, dist = lv.pt, lv.gi, lv.dist
    if ctx.groups.shape[1] > 1:
        d, keep = _resolve_groups(ctx, lv.cs, h, pt, gi, dist)
    else:
        d = np.full(n, np.inf)
        st = _segments(pt)
        if len(st):
            d[pt[st]] = np.minimum.reduceat(dist, st)
    inside = lv.inside.copy()
    test = np.flatnonzero(~lv.tested & ~inside & (d > h + SLACK))  # the whole cell on one side
    inside[test] = inside_test(ctx, lv.cs[test])
    sided = lv.sided.copy()
    sided[test] = True
    if ctx.groups.shape[1] == 1:
        keep = dist <= ((h + SLACK) + np.minimum(ctx.r_cap, d + h + SLACK))[pt]
    pt, gi, dist = pt[keep], gi[keep], dist[keep]
    order = np.lexsort((dist, pt))
    pt, gi = pt[order], gi[order]
    counts = np.bincount(pt, minlength=n)
    rank = np.arange(len(pt)) - (np.cumsum(counts) - counts)[pt]
    lists = np.full((n, max_list), -1, np.int32)
    fits = counts[pt] <= max_list
    lists[pt[fits], rank[fits]] = gi[fits]
    return counts, lists, inside, sided, d, (pt, gi)


def _resolve_groups(ctx: GrowContext, cs, h: float, pt, gi, lb):
    """L > 1: d(c) and the pairs with exact group distance <= the cell's bound, computing the
    (L-triangle) exact distance only where the lower bound `lb` and an upper bound (the exact
    distance to the group's first triangle) disagree about it or could give d(c)."""
    n = len(cs)
    ub = group_distances(ctx, cs, pt, ctx.groups[gi, 0], first_only=True)
    st = _segments(pt)
    u = np.full(n, np.inf)
    d = np.full(n, np.inf)
    ex = np.full(len(pt), np.inf)
    if len(st):
        u[pt[st]] = np.minimum.reduceat(ub, st)
    need = lb <= u[pt] + FILTER_TOL  # the nearest group is among these
    ex[need] = group_distances(ctx, cs, pt[need], gi[need])
    if len(st):
        d[pt[st]] = np.minimum.reduceat(ex, st)
    bound = ((h + SLACK) + np.minimum(ctx.r_cap, d + h + SLACK))[pt]
    amb = ~need & (lb <= bound + FILTER_TOL) & (ub > bound)
    ex[amb] = group_distances(ctx, cs, pt[amb], gi[amb])
    return d, (ub <= bound) | ((need | amb) & (ex <= bound))


def top_level(ctx: GrowContext, search, trees, cs, slots, cell: float) -> _Level:
    """Top-level cells: inside flags and survivor pairs (ball queries on the group spheres,
    then the cylinder bound against the cell's bound from the exact nearest distance)."""
    r_cap, h = ctx.r_cap, 0.5 * np.sqrt(3.0) * cell
    cap = r_cap + 2 * (h + SLACK)
    upper = search.upper_bound(cs)
    d = search.nearest(cs, np.minimum(upper, cap))[0]
    inside = np.zeros(len(cs), bool)
    side = np.flatnonzero(d > h + SLACK)
    inside[side] = inside_test(ctx, cs[side])
    d = np.where(np.isfinite(d), d, cap)  # beyond the cap: the cap bounds the lists
    bound = (h + SLACK) + np.minimum(r_cap, d + h + SLACK)
    pts, gis = [], []
    for ids, ctree, crad in trees:  # one ball query per class of group radii
        res = ctree.query_ball_point(cs, bound + crad + 1e-12)
        lens = np.fromiter(map(len, res), np.int64, len(res))
        local = np.fromiter(itertools.chain.from_iterable(res), np.int64, int(lens.sum()))
        pts.append(np.repeat(np.arange(len(cs)), lens))
        gis.append(ids[local])
    pt, gi = np.concatenate(pts), np.concatenate(gis)
    order = np.argsort(pt, kind="stable")
    pt, gi = pt[order], gi[order]
    lb = _lower_bound_packed(cs[pt] - ctx.bounds[gi, 0:3], ctx.bounds[gi])
    ok = lb <= bound[pt] + FILTER_TOL
    pt, gi, lb = pt[ok], gi[ok], lb[ok]
    dist = group_distances(ctx, cs, pt, gi) if ctx.groups.shape[1] == 1 else lb
    return _Level(cs=cs, slots=slots, pt=pt, gi=gi, dist=dist,
                  inside=inside, tested=np.ones(len(cs), bool), sided=d > h + SLACK, edge=cell,
                  level=0,
                  parent_n=np.full(len(cs), np.inf))


def _children(ctx: GrowContext, cs, d, pt, gi, edge: float):
    """Survivor pairs of the 8 children of each cell from the cell's kept pairs.

    A child (centre c', half-diagonal h' = h / 2, |c' - c| = h') lists groups within
    (h' + e) + min(r_cap, d(c') + h' + e) <= the parent's bound, since d(c') <= d(c) + h'
    and lb(c, .) <= lb(c', .) + h': the parent's list is a superset. The pre-filter threshold
    uses u >= d(c'): the smaller of d(c) + h' and the exact distance to the group of least lower
    bound. Returns (child centres (8n, 3), pt (sorted), gi, exact distances (L = 1) or lower
    bounds (L > 1, resolved by `_resolve_groups`)).
    """
    n, hc = len(cs), 0.25 * np.sqrt(3.0) * edge
    ccs = (cs[:, None] + _OFFS * (0.5 * edge)).reshape(-1, 3)
    if len(pt) == 0:
        z = np.zeros(0, np.int64)
        return ccs, z, z, np.zeros(0)
    b = ctx.bounds[gi]
    rel0 = cs[pt] - b[:, 0:3]
    lb = np.stack([_lower_bound_packed(rel0 + o * (0.5 * edge), b) for o in _OFFS])  # (8, P)
    st = _segments(pt)
    seg = np.repeat(np.arange(len(st)), np.diff(np.r_[st, len(pt)]))
    cells = pt[st]
    lbmin = np.minimum.reduceat(lb, st, axis=1)  # (8, S)
    idx = np.where(lb == lbmin[:, seg], np.arange(len(pt)), len(pt))
    first = np.minimum.reduceat(idx, st, axis=1)  # (8, S): pair of least lower bound
    cid = (cells[None] * 8 + np.arange(8)[:, None]).reshape(-1)
    d0 = group_distances(ctx, ccs, cid, gi[first.reshape(-1)]).reshape(8, -1)
    u = np.minimum(d0, d[cells][None] + hc)
    upper = (hc + SLACK) + np.minimum(ctx.r_cap, u + hc + SLACK) + FILTER_TOL  # (8, S)
    mask = lb <= upper[:, seg]  # (8, P)
    cnt = np.zeros((n, 8), np.int64)
    cnt[cells] = np.add.reduceat(mask, st, axis=1, dtype=np.int64).T
    off = (np.cumsum(cnt.reshape(-1)) - cnt.reshape(-1)).reshape(n, 8)
    total = int(cnt.sum())
    out_pt = np.empty(total, np.int64)
    out_gi = np.empty(total, np.int64)
    out_lb = np.empty(total)
    for k in range(8):  # child k of each cell: its parent's pairs in list order
        m = mask[k]
        csum = np.cumsum(m)
        before = np.r_[0, csum][st]  # survivors before each segment
        ii = np.flatnonzero(m)
        pos = off[pt[ii], k] + (csum[ii] - 1 - before[seg[ii]])
        out_pt[pos] = pt[ii] * 8 + k
        out_gi[pos] = gi[ii]
        out_lb[pos] = lb[k, ii]
    if ctx.groups.shape[1] > 1:
        return ccs, out_pt, out_gi, out_lb
    return ccs, out_pt, out_gi, group_distances(ctx, ccs, out_pt, out_gi)


def grow(ctx: GrowContext, top: _Level, max_list: int, max_depth: int, acc: Leaves,
         ncell: int) -> None:
    """Depth-first over the levels below one chunk of top cells; leaves go to `acc`.

    A cell splits while that shortens its list (near a focal point or a medial axis, where many
    triangles lie at nearly one distance, halving it does not), and always while the surface
    passes through it and `2 (h + e) > r_cap` (the query's "farther than r_cap means outside or
    deep" rests on it); what is left too long or too big at `max_depth` is OVERFLOW.
    """
    pending = [top]
    while pending:
        lv = pending.pop()
        h = 0.5 * np.sqrt(3.0) * lv.edge
        counts, lists, inside, sided, d, (pt, gi) = finish_level(ctx, lv, max_list)
        straddle = d <= h + SLACK
        long = (counts > max_list) & (counts <= PROGRESS * lv.parent_n)
        big = straddle & (2 * (h + SLACK) > ctx.r_cap)
        split = (long | big) & (lv.level < max_depth)
        over = ((counts > max_list) | big) & ~split
        leaf = ~split
        flag = ((counts > 0) | over | inside) * ACTIVE + inside * INSIDE + over * OVERFLOW
        lists[over] = -1
        acc.lists.append(lists[leaf])
        acc.flags.append(flag[leaf].astype(np.uint8))
        acc.slots.append(lv.slots[leaf])
        ns = int(split.sum())
        if not ns:
            continue
        base = acc.n_children + 8 * np.arange(ns)
        acc.child_slots.append(np.stack([lv.slots[split], base], 1))
        acc.n_children += 8 * ns
        # a parent wholly on one side of an exactly signed surface passes its side down
        known = (inside | (sided & ~straddle)) if ctx.exact_sign else inside
        pending.extend(_batches(ctx, lv, np.flatnonzero(split), base, counts, inside, known, d,
                                pt, gi, ncell))


def _batches(ctx, lv: _Level, parent, base, counts, inside, known, d, pt, gi, ncell):
    """Child levels of the split cells `parent`, in batches of at most PAIRS_PER_BATCH pairs."""
    new_idx = np.full(len(lv.cs), -1)
    new_idx[parent] = np.arange(len(parent))
    sel = new_idx[pt] >= 0
    ppt, pgi = new_idx[pt[sel]], gi[sel]  # sorted by parent (pt sorted, order kept)
    per = np.bincount(ppt, minlength=len(parent))
    cum = np.cumsum(per)
    out, s = [], 0
    while s < len(parent):
        e = max(s + 1, int(np.searchsorted(cum, (cum[s - 1] if s else 0) + PAIRS_PER_BATCH,
                                           "right")))
        lo_p, hi_p = (cum[s - 1] if s else 0), cum[e - 1]
        par = parent[s:e]
        ccs, cpt, cgi, cdist = _children(ctx, lv.cs[par], d[par], ppt[lo_p:hi_p] - s,
                                         pgi[lo_p:hi_p], lv.edge)
        kids = np.repeat(inside[par], 8)
        out.append(_Level(cs=ccs, slots=ncell + (base[s:e, None] + np.arange(8)).reshape(-1),
                          pt=cpt, gi=cgi, dist=cdist, inside=kids,
                          tested=np.repeat(known[par], 8), sided=np.repeat(known[par], 8),
                          edge=0.5 * lv.edge,
                          level=lv.level + 1, parent_n=np.repeat(counts[par], 8)))
        s = e
    return out
