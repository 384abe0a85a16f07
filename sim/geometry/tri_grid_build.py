"""Host build of `tri_grid`'s part grids (numpy / scipy, float64) and their disk cache.

The rule each leaf list obeys, the guarantee it gives and the query are in `tri_grid`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import time

import numpy as np

from egophi.sim.geometry import triangles as tg
from egophi.sim.geometry import winding as wd
from egophi.sim.geometry.tri_grid import (
    ACTIVE,
    GROUP_SIZES,
    INSIDE,
    MIN_FAR_HALF,
    OVERFLOW,
    REVISION,
    SLACK,
    GridStats,
    PartGrid,
    lower_bound,
)
from egophi.sim.geometry.tri_grid_grow import GrowContext, Leaves, grow, top_level

log = logging.getLogger(__name__)
PICK_PERCENTILE = 50
MAX_AUTO_GROUP = 16  # largest picked L: a query evaluates k_eval (>= 32) groups of L triangles


def _groups(verts: np.ndarray, faces: np.ndarray, ids: np.ndarray, size: int) -> np.ndarray:
    """(G, size) face ids in compact groups (median splits of the centroids), -1 padded."""
    if size <= 1:
        return ids[:, None].astype(np.int64)
    cen = verts[faces[ids]].mean(1)
    local = wd._median_clusters(cen, size)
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


def _area_group_size(verts, faces, ids, r_cap: float, max_list: int,
                     min_half: float = MIN_FAR_HALF) -> int:
    """Smallest L whose far leaves at a locally flat surface of median triangle area `a`
    (lists of about 4 pi h r_cap / (L a) groups) keep a half-diagonal >= `min_half`."""
    tri = verts[faces[ids]]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    a = float(np.median(area))
    for size in GROUP_SIZES:
        if max_list * size * a / (4 * np.pi * max(r_cap, 1e-9)) >= min_half:
            return size
    return GROUP_SIZES[-1]


def _pick_group_size(verts, faces, ids, r_cap: float, max_list: int, far_half: float,
                     samples: int = 256) -> int:
    """Triangles per group: at least `_area_group_size`'s L, and the smallest L whose lists
    fit at the zone edge in leaves of half-diagonal `far_half` (the leaf count
    grows as the inverse cube of that size).

    Measured, not modelled: seeded points at `r_cap` from area-sampled surface points (both
    sides) count the groups a leaf of that size centred there would list (`tri_grid`'s rule
    and lower bound); L is the smallest of `GROUP_SIZES` whose median count fits `max_list`.
    That sees thin walls (two sheets in one list) and concave parts, which a triangle area
    does not. At most `MAX_AUTO_GROUP` (query cost). Only the build's size and time and the
    query's cost depend on L, never the guarantee.
    """
    from scipy.spatial import cKDTree

    if len(ids) == 0:
        return 1
    floor = _area_group_size(verts, faces, ids, r_cap, max_list)
    tri = verts[faces[ids]]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cr, axis=1)
    rng = np.random.default_rng(0)
    t = rng.choice(len(ids), samples, p=area / area.sum())
    u = rng.uniform(size=(samples, 2))
    u = np.where(u.sum(1, keepdims=True) > 1, 1 - u, u)
    x = tri[t, 0] + u[:, :1] * (tri[t, 1] - tri[t, 0]) + u[:, 1:] * (tri[t, 2] - tri[t, 0])
    nrm = cr[t] / np.maximum(2 * area[t], 1e-300)[:, None]
    p = np.concatenate([x + r_cap * nrm, x - r_cap * nrm])
    sub = faces[ids]
    topo = tg.mesh_topology(sub, len(verts))
    search = tg.MeshSearch(verts, sub, np.ones(len(ids), bool), topo)
    d = search.nearest(p, np.full(len(p), 2 * r_cap))[0]
    d = np.where(np.isfinite(d), d, 2 * r_cap)
    h = far_half
    reach = (h + SLACK) + np.minimum(r_cap, d + h + SLACK)
    sizes = [z for z in GROUP_SIZES if floor <= z <= max(floor, MAX_AUTO_GROUP)]
    for size in sizes:
        groups = _groups(verts, faces, ids, size)
        b = group_bounds(verts, faces, groups)
        tree = cKDTree(b[0])
        smax = float(b[4].max())
        counts = [int(np.sum(lower_bound(np, q, *(x[c] for x in b)) <= r))
                  for q, r, c in zip(p, reach, tree.query_ball_point(p, reach + smax))]
        if np.percentile(counts, PICK_PERCENTILE) <= max_list:
            return size
    return sizes[-1]


# ------------------------------------------------------------------------------ build

def _assemble(acc: Leaves, ncell: int):
    """(top codes, child codes, distinct (flags, list) rows, per-leaf flags and lists)."""
    if acc.lists:
        lists = np.concatenate(acc.lists)
        flags = np.concatenate(acc.flags)
        slots = np.concatenate(acc.slots)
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
    rows = uniq[perm]
    all_codes = np.zeros(ncell + acc.n_children, np.int64)
    all_codes[slots] = np.argsort(perm)[inv[1:]]
    for pair in acc.child_slots:
        all_codes[pair[:, 0]] = -(pair[:, 1] + 1)
    return (all_codes[:ncell].astype(np.int32), all_codes[ncell:].astype(np.int32), rows,
            flags, lists, len(slots))


def _radius_trees(centre, sphere):
    """[(group ids, KD-tree of their centres, largest radius)] per radius class (factors of 2):
    a long sliver's radius must not widen the ball query of every small group."""
    from scipy.spatial import cKDTree

    cls = np.floor(np.log2(np.maximum(sphere, 1e-9))).astype(np.int64)
    out = []
    for k in np.unique(cls):
        members = np.flatnonzero(cls == k)
        out.append((members, cKDTree(centre[members]), float(sphere[members].max())))
    return out


def build_part_grid(verts: np.ndarray, faces: np.ndarray, face_ids: np.ndarray, r_cap: float,
                    part: int = 0, rule: str = "pseudonormal", group_size: int | None = None,
                    max_list: int = 128, max_depth: int = 5, top_cells: int = 8_192,
                    chunk: int = 32_768):
    """Grid of one rigid part (see `tri_grid`'s docstring for the rule and the guarantee).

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
    t0 = time.perf_counter()
    verts = np.asarray(verts, np.float64)
    faces = np.asarray(faces, np.int64)
    face_ids = np.asarray(face_ids, np.int64)
    sub = faces[face_ids]
    good = ~tg.face_geometry(np, verts, sub)[2] if len(face_ids) else np.zeros(0, bool)
    ids = face_ids[good]
    used = verts[np.unique(sub)] if len(sub) else np.zeros((1, 3))
    lo = used.min(0) - r_cap - 2 * SLACK
    ext = used.max(0) + r_cap + 2 * SLACK - lo
    cell = float(max(np.prod(ext) / top_cells, 1e-18) ** (1 / 3))
    # far leaves one level below the top grid (half-diagonal sqrt(3) cell / 4)
    L = int(group_size or _pick_group_size(verts, faces, ids, r_cap, max_list,
                                           0.25 * np.sqrt(3.0) * cell))
    groups = _groups(verts, faces, ids, L) if len(ids) else np.full((0, L), -1, np.int64)
    if len(groups):
        bounds = group_bounds(verts, faces, groups)
    else:
        bounds = (np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0))
    shape = np.maximum(1, np.ceil(ext / cell).astype(np.int64))
    ncell = int(np.prod(shape))
    g = np.stack(np.meshgrid(*[np.arange(s) for s in shape], indexing="ij"), -1).reshape(-1, 3)
    acc = Leaves()
    if len(groups):
        good_faces = faces[ids]
        topo = tg.mesh_topology(good_faces, len(verts))
        balanced = tg.ambiguous_features(good_faces, topo, np.ones(len(ids), bool))[2]
        ctx = GrowContext(verts=verts, faces=faces, groups=groups, good_faces=good_faces,
                          rule=rule, balanced=bool(balanced), r_cap=float(r_cap),
                          bounds=np.concatenate([bounds[0], bounds[1], np.stack(bounds[2:], 1)],
                                                1))
        search = tg.MeshSearch(verts, good_faces, np.ones(len(ids), bool), topo)
        trees = _radius_trees(bounds[0], bounds[4])
        for s in range(0, ncell, chunk):
            sl = np.arange(s, min(ncell, s + chunk))
            cs = lo + (g[sl] + 0.5) * cell
            grow(ctx, top_level(ctx, search, trees, cs, sl, cell), max_list, max_depth, acc,
                 ncell)
    top, child_codes, rows, flags, lists, leaves = _assemble(acc, ncell)
    depth = _depth(top, child_codes)
    centre, axis, half, radius, sphere = bounds
    grid = PartGrid(part=int(part), lo=lo, cell=cell, shape=shape, top=top, children=child_codes,
                    depth=depth, lists=rows[:, 1:].astype(np.int32),
                    flags=rows[:, 0].astype(np.uint8), groups=groups.astype(np.int32),
                    centre=centre, axis=axis, half=half, radius=radius, sphere=sphere,
                    r_cap=float(r_cap))
    active = (flags & ACTIVE) > 0
    lens = (lists >= 0).sum(1)
    nbytes = sum(a.nbytes for a in (top, child_codes, grid.lists, grid.flags)) + (
        4 * groups.size + 4 * 11 * len(groups))
    stats = GridStats(part=int(part), group_size=L, num_groups=len(groups), top_cells=ncell,
                      depth=depth, leaves=leaves, rows=len(rows), list_len=lists.shape[1],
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
    from egophi.sim.scene.decompose import default_cache_dir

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
        log.debug("grid part %d: L=%d, %d groups, %d top cells, depth %d, %d leaves, list %d "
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
    from egophi.sim.core.fileio import save_npz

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
