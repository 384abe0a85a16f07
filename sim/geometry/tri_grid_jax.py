"""Device side of `tri_grid`: the exact nearest triangle of points in a rigid part (JAX, jit-able).

Fixed shapes throughout: a point's leaf row comes from a fixed number of descent steps, its
candidate triangles are a padded row of the leaf table (-1 = padding, masked), and they are
scanned in chunks with a running minimum, so no (points x candidates) float array outlives one
chunk. The guarantee and the certificate are `tri_grid`'s.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from egophi.sim.geometry import triangles as tg
from egophi.sim.geometry import winding as wd
from egophi.sim.geometry.tri_grid import (
    ACTIVE,
    INSIDE,
    OVERFLOW,
    PartGrid,
    default_k_eval,
    leaf_rows,
    lower_bound,
)

CHUNK = 16  # candidate triangles scanned per step


def static_field(**kw):
    """A dataclass field that is pytree metadata (static under `jax.jit`), not a leaf."""
    return dataclasses.field(metadata={"static": True}, **kw)


@functools.partial(jax.tree_util.register_dataclass)
@dataclass(frozen=True)
class GridArrays:
    """One part's `geometry.tri_grid.PartGrid` on the device.

    Attributes:
      lo: (3,) f32; cell: () f32; shape: (3,) i32; top: (n,) i32; children: (8K,) i32;
      lists: (R, C) i32; flags: (R,) i32; groups: (G, L) i32 global face ids;
      bounds: (G, 9) f32 cylinder centre (3), axis (3), half, radius, sphere radius;
      r_cap: () f32.
      depth, k_eval: static ints (descent levels; groups evaluated, 0 = all of the list).
    """

    lo: jax.Array
    cell: jax.Array
    shape: jax.Array
    top: jax.Array
    children: jax.Array
    lists: jax.Array
    flags: jax.Array
    groups: jax.Array
    bounds: jax.Array
    r_cap: jax.Array
    depth: int = static_field(default=0)
    k_eval: int = static_field(default=0)


def put_grid(grid: PartGrid, k_eval: int | None = None, device=None) -> GridArrays:
    """Copy a host grid to the device; `k_eval` = 0 (test every listed triangle) for L = 1,
    None: `geometry.tri_grid.default_k_eval(L)`."""
    to = functools.partial(jax.device_put, device=device)
    f32 = lambda a: to(jnp.asarray(np.asarray(a, np.float32)))  # noqa: E731
    i32 = lambda a: to(jnp.asarray(np.asarray(a, np.int32)))  # noqa: E731
    L, C = grid.groups.shape[1], grid.lists.shape[1]
    k_eval = default_k_eval(L) if k_eval is None else k_eval
    k = 0 if (L == 1 or C <= k_eval) else int(k_eval)
    bounds = np.concatenate([grid.centre, grid.axis, grid.half[:, None], grid.radius[:, None],
                             grid.sphere[:, None]], 1) if len(grid.centre) else np.zeros((1, 9))
    groups = grid.groups if len(grid.groups) else np.full((1, L), -1)
    children = grid.children if len(grid.children) else np.zeros(8, np.int32)
    return GridArrays(lo=f32(grid.lo), cell=f32(grid.cell), shape=i32(grid.shape),
                      top=i32(grid.top), children=i32(children), lists=i32(grid.lists),
                      flags=i32(grid.flags), groups=i32(groups), bounds=f32(bounds),
                      r_cap=f32(grid.r_cap), depth=int(grid.depth), k_eval=k)


def rows_of(ga: GridArrays, points):
    """(M,) leaf row of each point (part frame); 0 outside the grid box."""
    return leaf_rows(jnp, ga.lo, ga.cell, ga.shape, ga.top, ga.children, ga.depth, points)


def active(ga: GridArrays, points):
    """(M,) bool: the point's leaf is active (it may lie within r_cap of the part, or deep)."""
    return (ga.flags[rows_of(ga, points)] & ACTIVE) > 0


def _chunk_top2(d2, ids):
    """(best, face, second, face2) of (M, C) squared distances: the first minimum and the
    first minimum of the rest, as a sequential two-best scan over the row finds them (faces
    -1 where the value is inf, as the scan leaves them)."""
    col = jnp.arange(d2.shape[1], dtype=jnp.int32)
    j = jnp.argmin(d2, 1).astype(jnp.int32)
    rest = jnp.where(col == j[:, None], jnp.inf, d2)
    j2 = jnp.argmin(rest, 1).astype(jnp.int32)
    b = jnp.take_along_axis(d2, j[:, None], 1)[:, 0]
    s = jnp.take_along_axis(rest, j2[:, None], 1)[:, 0]
    f = jnp.take_along_axis(ids, j[:, None], 1)[:, 0]
    g = jnp.take_along_axis(ids, j2[:, None], 1)[:, 0]
    return b, jnp.where(jnp.isinf(b), -1, f), s, jnp.where(jnp.isinf(s), -1, g)


def _merge_earlier_first(x, y):
    """Two-best states of candidates scanned earlier (x) and later (y) merged; equal distances
    keep the earlier candidate: the result of one sequential scan over both."""
    b1, f1, s1, g1 = x
    b2, f2, s2, g2 = y
    first = b1 <= b2
    best, face = jnp.where(first, b1, b2), jnp.where(first, f1, f2)
    lb, lf = jnp.where(first, b2, b1), jnp.where(first, f2, f1)  # the loser's best ...
    ws, wg = jnp.where(first, s1, s2), jnp.where(first, g1, g2)  # ... against the winner's second
    sec = jnp.where(first, ws <= lb, ws < lb)
    return best, face, jnp.where(sec, ws, lb), jnp.where(sec, wg, lf)


def _scan_min(points, tri, cand, solid_angles: bool = False):
    """Running minimum of squared distances over `cand` (M, K) face ids (-1 = none).

    Returns (best d2 (M,), its face (M,), second-best d2 (M,), its face (M,)): the runner-up
    lets callers detect equally close triangles (folded or coincident sheets); with
    `solid_angles`, also the sum of the candidates' signed solid angles (M,).
    """
    M, K = cand.shape
    cand = cand.astype(jnp.int32)  # the carry's face ids are int32, also in x64 mode
    pad = (-K) % CHUNK
    if pad:
        cand = jnp.concatenate([cand, jnp.full((M, pad), -1, cand.dtype)], 1)
    steps = cand.shape[1] // CHUNK
    cand = cand.reshape(M, steps, CHUNK).transpose(1, 0, 2)  # (steps, M, CHUNK)

    def body(carry, ids):
        best, face, second, face2, omega = carry
        ok = ids >= 0
        t = tri[jnp.maximum(ids, 0)]  # (M, CHUNK, 3, 3)
        p = jnp.broadcast_to(points[:, None], t.shape[:2] + (3,))
        a, b, c = t[..., 0, :], t[..., 1, :], t[..., 2, :]
        comp = lambda x: tuple(x[..., i] for i in range(3))  # noqa: E731
        d2 = jnp.where(ok, closest_dist2_components(comp(p), comp(a), comp(b), comp(c)), jnp.inf)
        if solid_angles:
            omega = omega + jnp.sum(jnp.where(ok, wd.solid_angles_xp(jnp, p, a, b, c), 0.0), 1)
        d2 = jnp.where(jnp.isnan(d2), jnp.inf, d2)  # never chosen, as a scan's `<` would
        found = _chunk_top2(d2, ids)
        best, face, second, face2 = _merge_earlier_first((best, face, second, face2), found)
        return (best, face, second, face2, omega), None

    # initial carry derived from the inputs, not constants: under shard_map a scan's carry
    # must vary over the mesh axis like its body's outputs do
    zero = jnp.zeros_like(points[:, 0])
    inf = zero + jnp.inf
    none = jnp.zeros_like(points[:, 0], dtype=jnp.int32) - 1
    out, _ = jax.lax.scan(body, (inf, none, inf, none, zero), cand)
    return out if solid_angles else out[:4]


def triangle_terms(a, b, c):
    """A triangle's own terms of `closest_dist2_terms`, computed once per triangle: corners
    a, b, c, edges ab, ac, bc, the barycentric rows qv, qw (v = ap . qv, w = ap . qw), the unit
    normal nu, all 3-tuples of arrays (x, y, z), and the edges' inverse squared lengths (r_ab,
    r_bc, r_ac) (0 for a zero edge). A degenerate triangle (`triangles.
    closest_point_project_xp`'s test) gets NaN rows and normal: no point projects inside it,
    its edges still count."""
    sub = lambda x, y: tuple(x[i] - y[i] for i in range(3))  # noqa: E731
    dot = lambda x, y: x[0] * y[0] + x[1] * y[1] + x[2] * y[2]  # noqa: E731

    def cross(x, y):
        return (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])

    ab, ac, bc = sub(b, a), sub(c, a), sub(c, b)
    d00, d11, d22 = dot(ab, ab), dot(ac, ac), dot(bc, bc)
    n = cross(ab, ac)
    den = dot(n, n)
    lmax = jnp.maximum(jnp.maximum(d00, d11), d22)
    ok = den > float(np.finfo(den.dtype).eps) * lmax * lmax
    inv = jnp.where(ok, 1.0 / jnp.where(ok, den, 1.0), jnp.nan)
    qv = tuple(x * inv for x in cross(ac, n))  # (ap x ac) . n = ap . (ac x n)
    qw = tuple(x * inv for x in cross(n, ab))  # (ab x ap) . n = ap . (n x ab)
    nu = tuple(x * jnp.sqrt(inv) for x in n)
    rinv = tuple(jnp.where(e != 0, 1.0 / jnp.where(e != 0, e, 1.0), 0.0) for e in (d00, d22, d11))
    return a, b, c, ab, ac, bc, qv, qw, nu, rinv


def closest_dist2_terms(p, terms):
    """Squared distance of points p (3-tuple) to triangles given by `triangle_terms`
    (broadcast): the projection closest point of `triangles.closest_point_project_xp` (inside
    the triangle, the plane's foot, whose squared distance is (ap . nu)^2 here, free of the
    in-plane cancellation of p - (u a + v b + w c); else the nearest of the three edges'
    closest points), to float32 rounding of those formulas. Coordinates as separate arrays: no trailing axis of 3,
    which dense kernels run faster (on an H200, XLA fuses a dense nearest search in this form
    at 86 G point-triangle pairs/s against 24 on (..., 3) arrays,
    `scripts/gpu_nearest_kernels.py`), and the triangle's own terms come precomputed: about
    100 flops per pair instead of 190. Used by the object mask's tiles (terms once per frame)
    and the grid's candidate scan (`closest_dist2_components`)."""
    a, b, _, ab, ac, bc, qv, qw, nu, (r0, r1, r2) = terms
    dot = lambda x, y: x[0] * y[0] + x[1] * y[1] + x[2] * y[2]  # noqa: E731
    ap = tuple(p[i] - a[i] for i in range(3))
    v, w = dot(ap, qv), dot(ap, qw)
    inside = (v >= 0) & (w >= 0) & (v + w <= 1)  # False on NaN rows (degenerate triangles)

    def edge(px, e, r):
        s = jnp.clip(dot(px, e) * r, 0, 1)
        d = tuple(px[i] - s * e[i] for i in range(3))
        return dot(d, d)

    e0 = edge(ap, ab, r0)
    e1 = edge(tuple(p[i] - b[i] for i in range(3)), bc, r1)
    e2 = edge(ap, ac, r2)
    h = dot(ap, nu)
    return jnp.where(inside, h * h, jnp.minimum(jnp.minimum(e0, e1), e2))


def closest_dist2_components(p, a, b, c):
    """`closest_dist2_terms` of triangles (a, b, c) given by their corners (3-tuples of arrays,
    broadcast), their terms computed here (per pair where the corners are gathered per pair)."""
    return closest_dist2_terms(p, triangle_terms(a, b, c))


ties = tg.ties  # (M,) the runner-up is as close as the best (the reference's window)


def query_part(ga: GridArrays, tri, points):
    """Exact nearest triangle of one part for points in its template frame.

    Args:
      ga: the part's grid.
      tri: (T, 3, 3) template triangle corners of the object (global face ids).
      points: (M, 3) points in the part's frame (stop-gradient: selection is discrete).

    Returns:
      (dist (M,) distance to the part's nearest listed triangle (inf: none), face (M,) its
      global id (-1: none), uncertain (M,) recompute by brute force (certificate failed,
      OVERFLOW leaf, inside deeper than r_cap), active (M,) leaf flag, tie (M,) an equally close second triangle's id,
      -1 if none, inside (M,) the leaf lies entirely inside the part).
    """
    row = rows_of(ga, points)
    flags = ga.flags[row]
    lst = ga.lists[row]  # (M, C)
    M = lst.shape[0]
    lb_next = jnp.full((M,), jnp.inf, points.dtype)
    if ga.k_eval:
        b = ga.bounds[jnp.maximum(lst, 0)]  # (M, C, 9)
        lb = lower_bound(jnp, points[:, None], b[..., 0:3], b[..., 3:6], b[..., 6], b[..., 7],
                         b[..., 8])
        lb = jnp.where(lst >= 0, lb, jnp.inf)
        neg, order = jax.lax.top_k(-lb, ga.k_eval + 1)
        lb_next = -neg[:, ga.k_eval]
        lst = jnp.take_along_axis(lst, order[:, :ga.k_eval], 1)
    cand = jnp.where(lst[..., None] >= 0, ga.groups[jnp.maximum(lst, 0)], -1).reshape(M, -1)
    best2, face, second2, face2 = _scan_min(points, tri, cand)
    dist = jnp.sqrt(best2)
    # float32 rounding of the bound against the exact distance: 1 um of tolerance
    uncertain = ((dist > lb_next + 1e-6) | ((flags & OVERFLOW) > 0)
                 | (((flags & INSIDE) > 0) & (dist > ga.r_cap)))  # inside, deeper than r_cap
    return (dist, face, uncertain, (flags & ACTIVE) > 0, jnp.where(ties(best2, second2), face2, -1),
            (flags & INSIDE) > 0)


BRUTE_FACES = 256  # faces per step of `brute_nearest`'s scan, shared by all its points


def brute_nearest(points, tri, face_ids):
    """Nearest of the faces `face_ids` (F,) for each point by brute force (exact at any depth).

    A scan over `BRUTE_FACES` faces per step: each step's triangle terms are computed once and
    broadcast against every point (no per-point gather), the two best merged as one sequential
    scan in face order would keep them (`_merge_earlier_first`).

    Returns (dist (M,), face (M,) global id, -1 if `face_ids` is empty; tie (M,) an equally
    close second face, -1 if none).
    """
    F = face_ids.shape[0]
    C = max(1, min(BRUTE_FACES, F))
    ids = jnp.concatenate([face_ids.astype(jnp.int32), jnp.full(((-F) % C,), -1, jnp.int32)])
    if ids.shape[0] == 0:
        ids = jnp.full((C,), -1, jnp.int32)
    ids = ids.reshape(-1, C)
    p = tuple(points[:, None, i] for i in range(3))  # (M, 1) each

    def body(carry, idc):
        t = tri[jnp.maximum(idc, 0)]  # (C, 3, 3)
        corners = tuple(tuple(t[None, :, k, i] for i in range(3)) for k in range(3))
        d2 = jnp.where(idc >= 0, closest_dist2_components(p, *corners), jnp.inf)
        d2 = jnp.where(jnp.isnan(d2), jnp.inf, d2)  # never chosen, as a scan's `<` would
        found = _chunk_top2(d2, jnp.broadcast_to(idc[None], d2.shape))
        return _merge_earlier_first(carry, found), None

    zero = jnp.zeros_like(points[:, 0])
    none = jnp.zeros_like(zero, dtype=jnp.int32) - 1
    (best2, face, second2, face2), _ = jax.lax.scan(body, (zero + jnp.inf, none,
                                                           zero + jnp.inf, none), ids)
    return jnp.sqrt(best2), face, jnp.where(ties(best2, second2), face2, -1)


def map_chunks(fn, chunk: int, *arrays):
    """`fn` over the leading axis of `arrays` in sequential chunks (`lax.map`), so temporaries
    are those of one chunk; returns fn's pytree of arrays with the full leading axis."""
    n = arrays[0].shape[0]
    if n <= chunk:
        return fn(*arrays)
    pad = (-n) % chunk

    def split(a):
        if pad:
            a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)])
        return a.reshape((-1, chunk) + a.shape[1:])

    out = jax.lax.map(lambda xs: fn(*xs), tuple(split(a) for a in arrays))
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:])[:n], out)


def winding_numbers(points, tri, chunk: int = 64):
    """(M,) exact generalized winding numbers of points w.r.t. triangles (T, 3, 3) (scan)."""
    T = tri.shape[0]
    pad = (-T) % chunk
    t = jnp.concatenate([tri, jnp.zeros((pad, 3, 3), tri.dtype)]) if pad else tri
    t = t.reshape(-1, chunk, 3, 3)

    def body(acc, tc):
        om = wd.solid_angles_xp(jnp, points[:, None], tc[None, :, 0], tc[None, :, 1], tc[None, :, 2])
        return acc + jnp.sum(om, 1), None

    acc, _ = jax.lax.scan(body, jnp.zeros_like(points[:, 0]), t)  # varies like points
    return acc / (4 * jnp.pi)
