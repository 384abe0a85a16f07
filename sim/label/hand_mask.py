"""Exact object contact mask on the device: signed distance of object vertices to the hands.

Definition (DESIGN.md "Label definition", made precise): an object vertex `o` is in contact in
a frame iff it receives force (it is a corner, with non-zero barycentric weight, of the object
triangle holding the closest point of an in-contact hand vertex), or its signed distance to
some hand surface is below `tau`: `s_H(o) < tau`, with `s_H` the distance to the hand surface,
negative inside the hand as the last paragraph defines it (`physics.reference.reference_query`
against the hand mesh, `union=False`).

Device algorithm: dense tiles, no search structure. The candidates (`label.object_mask`) come
in tiles of `TILE` object vertices of one frame; each tile is tested against EVERY triangle of
its frame's hand, `TRI_CHUNK` triangles per step of a short scan (the tile's triangles are
gathered once per step and shared by its points, so memory is O(points x TRI_CHUNK)):

  1. the nearest triangle and the runner-up, by squared distance (ties to the lower face id,
     as a sequential scan would pick them): per chunk a min / argmin reduction over the
     chunk's triangles, coordinates as separate arrays, each triangle's own terms computed
     once per frame (`geometry.tri_grid_jax.triangle_terms`, `closest_dist2_terms`), merged
     into the running top 2;
  2. `dist < tau`: in contact whatever the side (`|s_H| <= dist`);
  3. otherwise outside where the pseudo-normal of the closest feature says so with certainty
     (`_pseudo_side`: the feature is closed and manifold, and no equally close triangle of an
     opposite sheet disagrees); everywhere else (it says inside, or it is uncertain: MANO's
     wrist rim, folded sheets) the exact winding number `w` summed over ALL the hand's
     triangles decides: inside iff `w > 1/2`. Only tiles holding such a point compute `w`,
     `_wind_tiles(N)` tiles per step of a loop that runs until all of them are done.

Guarantee: every candidate is evaluated against every triangle of its hand (no bound, no
certificate, no budget), so the nearest distance is the exact minimum in float32 (the formulas
of `geometry.triangles.closest_point_project_xp`, to a few ulps), and no candidate is ever left
uncertain or sent elsewhere. The mask therefore equals the float64 reference's except where
float32 rounding itself decides: a distance within ~10 nm of `tau`, two sheets equally close
within rounding (then the winding number decides, as above), or a winding number within float32
rounding of 1/2 (a point on the surface spanning the wrist's opening, where the reference's own
decision is a rounding choice too). `tests/sim/test_hand_mask_dense.py` tries to break it.

The hand's sign is `reference_query(..., union=False)`'s (`physics.contact.
object_contact_reference`): inside iff the winding number says so and the closest sheet does not
say outside. Where two fingers interpenetrate, a point inside one finger whose closest surface is
the other finger's outside counts as outside; behind a fold that went through the surface (an
inside-out pocket, as the ARCTIC fixture's MANO hands have: the closest sheet says inside, the
winding number is 0) a point is outside, as it is outside the hand's box (`object_mask`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from egophi.sim.geometry import triangles as tg

TILE = 32  # candidate object vertices per tile (all of one frame)
TRI_CHUNK = 128  # hand triangles per step of the dense scan
BLOCKS = 8  # a hand's tile list is evaluated in this many blocks, up to the last used one


def _wind_tiles(num_tiles: int) -> int:
    """Tiles per step of the winding-number loop: a 16th of the list (one step, usually)."""
    return max(1, -(-int(num_tiles) // 16))


def _pseudo_side(pts, tri, fac, pseudo, edge_bad, vert_bad, best2, face, second2, face2):
    """(inside by the closest feature's pseudo-normal, that sign cannot be trusted): the
    feature is open or non-manifold, the approach nearly tangent, or an equally close triangle
    says otherwise (folded sheets), as `physics.reference._signs` and its tie check."""
    import jax.numpy as jnp

    from egophi.sim.geometry.tri_grid_jax import ties
    from egophi.sim.physics.surface_query import TANGENT_REL, _feature_pseudonormal

    def side_of(f):
        fc = jnp.maximum(f, 0)
        t = tri[fc]
        q, bary = tg.closest_point_project_xp(jnp, pts, t[:, 0], t[:, 1], t[:, 2])
        pn = _feature_pseudonormal(jnp, bary, fc, pseudo, fac)
        return tg._dot(jnp, pts - q, pn), bary, fc

    dot, bary, fc = side_of(face)
    inside = dot < 0
    zero = bary == 0
    nz = jnp.sum(zero, -1)
    bad = jnp.where(nz == 1, jnp.asarray(edge_bad)[fc, (jnp.argmax(zero, -1) + 1) % 3], False)
    bad |= (nz >= 2) & jnp.asarray(vert_bad)[fac[fc, jnp.argmax(~zero, -1)]]
    bad |= jnp.abs(dot) <= TANGENT_REL * jnp.sqrt(best2)
    bad |= ties(best2, second2) & ((side_of(face2)[0] < 0) != inside)
    return inside, bad


TERMS = 30  # channels per triangle of a scan step: `tri_grid_jax.triangle_terms`, flattened


class HandBatch(NamedTuple):
    """One hand in every frame of a batch (JAX arrays; `hand_batch`).

    Flat ids: frame b's face f is face `b * num_faces + f`; its vertex v is vertex `b * V + v`.
    """

    steps: Any       # (n, B, TERMS, TRI_CHUNK) each triangle's own terms by scan step
                     # (`geometry.tri_grid_jax.triangle_terms` flattened: corners a, b, c
                     # first), computed once per frame; padding triangles are NaN
    tri: Any         # (B*T, 3, 3) triangles, flat ids
    fac: Any         # (B*T, 3) vertex ids, flat
    pseudo: Any      # `physics.surface_query.PseudoNormals`, flattened the same way
    edge_bad: Any    # (B*T, 3) open / non-manifold edges
    vert_bad: Any    # (B*V,) open / non-manifold vertices
    num_faces: int   # T


def _flat_terms(terms) -> list:
    """`triangle_terms`' arrays in channel order (TERMS of them)."""
    return [x for t in terms for x in t]


def hand_batch(hv, faces, edge_bad, vert_bad) -> HandBatch:
    """`HandBatch` of (B, V, 3) posed hand vertices with static (T, 3) faces."""
    import jax
    import jax.numpy as jnp

    from egophi.sim.geometry.tri_grid_jax import triangle_terms
    from egophi.sim.physics import surface_query

    B, V = hv.shape[:2]
    faces = np.asarray(faces)
    fac = jnp.asarray(faces.astype(np.int32))
    T = int(fac.shape[0])
    pseudo = jax.vmap(lambda h: surface_query.mesh_pseudonormals(h, faces, xp=jnp))(hv)
    flat = type(pseudo)(*(x.reshape((-1,) + x.shape[2:]) for x in pseudo))
    tri = hv[:, fac]  # (B, T, 3, 3)
    n, C = -(-T // TRI_CHUNK), TRI_CHUNK
    # the corners (9 channels) laid out by scan step, then the terms computed in that layout:
    # no transpose of the 30-channel table
    padded = jnp.concatenate([tri, jnp.zeros((B, n * C - T, 3, 3), tri.dtype)], 1)
    by_step = padded.reshape(B, n, C, 3, 3).transpose(1, 0, 3, 4, 2)  # (n, B, 3, 3, C)
    corners = tuple(tuple(by_step[:, :, k, i] for i in range(3)) for k in range(3))
    terms = jnp.stack(_flat_terms(triangle_terms(*corners)), 2)  # (n, B, TERMS, C)
    real = (jnp.arange(n * C) < T).reshape(n, 1, 1, C)
    steps = jnp.where(real, terms, jnp.nan)  # padding triangles: NaN, never the nearest
    offset = (jnp.arange(B, dtype=jnp.int32) * V)[:, None, None]
    return HandBatch(steps=steps, tri=tri.reshape(B * T, 3, 3),
                     fac=(fac[None] + offset).reshape(-1, 3), pseudo=flat,
                     edge_bad=jnp.tile(jnp.asarray(edge_bad), (B, 1)),
                     vert_bad=jnp.tile(jnp.asarray(vert_bad), B), num_faces=T)


def _top2_merge(x, y):
    """The two smallest (d2, face) pairs of two top-2 states, ordered by (d2, face)."""
    import jax.numpy as jnp

    b1, f1, s1, g1 = x
    b2, f2, s2, g2 = y
    first = (b1 < b2) | ((b1 == b2) & (f1 < f2))
    best, face = jnp.where(first, b1, b2), jnp.where(first, f1, f2)
    lb, lf = jnp.where(first, b2, b1), jnp.where(first, f2, f1)  # the loser's best ...
    ws, wg = jnp.where(first, s1, s2), jnp.where(first, g1, g2)  # ... against the winner's second
    sec = (ws < lb) | ((ws == lb) & (wg < lf))
    return best, face, jnp.where(sec, ws, lb), jnp.where(sec, wg, lf)


def _tile_terms(tc, tile_frame):
    """One scan step's triangle terms of each tile's frame (`triangle_terms`' structure, each
    array (N, 1, C)): gathered once per tile, shared by its points."""
    t = tc[tile_frame][:, None]  # (N, 1, TERMS, C)
    ch = iter(range(TERMS))
    vec = lambda: tuple(t[:, :, next(ch)] for _ in range(3))  # noqa: E731
    return tuple(vec() for _ in range(10))


def tile_nearest(hb: HandBatch, tile_pts, tile_frame):
    """Nearest and runner-up triangle of every point against all its frame's triangles.

    Args:
      hb: `hand_batch`.
      tile_pts: (N, S, 3) points, tile n of frame `tile_frame[n]`.
      tile_frame: (N,) int32.

    Returns:
      (best d2, face, second d2, face2), each (N, S); faces are flat ids (`HandBatch`).
    """
    import jax
    import jax.numpy as jnp

    from egophi.sim.geometry.tri_grid_jax import closest_dist2_terms

    N, S = tile_pts.shape[:2]
    C = TRI_CHUNK
    p = tuple(tile_pts[:, :, None, i] for i in range(3))  # (N, S, 1) each
    local = jnp.arange(C, dtype=jnp.int32)

    def body(carry, xs):
        k, tc = xs
        d2 = closest_dist2_terms(p, _tile_terms(tc, tile_frame))  # (N, S, C); padding: NaN
        d2 = jnp.where(jnp.isnan(d2), jnp.inf, d2)
        j = jnp.argmin(d2, 2).astype(jnp.int32)
        rest = jnp.where(local == j[..., None], jnp.inf, d2)
        j2 = jnp.argmin(rest, 2).astype(jnp.int32)
        found = (jnp.min(d2, 2), k * C + j, jnp.min(rest, 2), k * C + j2)
        return _top2_merge(carry, found), None

    # carries derived from the inputs, not constants: under shard_map a loop's carry must vary
    # over the mesh axis like its body's outputs do
    zero = jnp.zeros_like(tile_pts[..., 0])
    none = jnp.zeros_like(zero, jnp.int32) - 1
    n = hb.steps.shape[0]
    (best, face, second, face2), _ = jax.lax.scan(
        body, (zero + jnp.inf, none, zero + jnp.inf, none),
        (jnp.arange(n, dtype=jnp.int32), hb.steps))
    base = (tile_frame * hb.num_faces)[:, None]
    face = jnp.where(face >= 0, face + base, -1)
    face2 = jnp.where(face2 >= 0, face2 + base, -1)
    return best, face, second, face2


def tile_winding(hb: HandBatch, tile_pts, tile_frame):
    """(N, S) exact generalized winding numbers over all triangles of each tile's frame."""
    import jax
    import jax.numpy as jnp

    from egophi.sim.geometry import winding as wd

    p = tile_pts[:, :, None, :]

    def body(acc, tc):
        t = tc[:, :9][tile_frame][:, None]  # corners only: (N, 1, 9, C)
        a, b, c = (jnp.stack([t[:, :, 3 * k + i] for i in range(3)], -1) for k in range(3))
        om = wd.solid_angles_xp(jnp, p, a, b, c)
        return acc + jnp.sum(jnp.where(jnp.isnan(om), 0.0, om), 2), None

    acc, _ = jax.lax.scan(body, jnp.zeros_like(tile_pts[..., 0]), hb.steps)
    return acc / (4 * jnp.pi)


def _winding_where(hb: HandBatch, tile_pts, tile_frame, need):
    """(N, S) winding numbers of the tiles holding a `need` point (0 elsewhere): the needy
    tiles compacted, `_wind_tiles(N)` per step of a loop that stops when all are done."""
    import jax
    import jax.numpy as jnp

    N, S = need.shape
    W = _wind_tiles(N)
    tneed = jnp.any(need, 1)
    total = jnp.sum(tneed).astype(jnp.int32)
    steps = -(-N // W)
    order = jnp.nonzero(tneed, size=steps * W, fill_value=N)[0].astype(jnp.int32)

    def cond(c):
        return c[0] * W < total

    def body(c):
        i, w = c
        ids = jax.lax.dynamic_slice_in_dim(order, i * W, W)
        ic = jnp.minimum(ids, N - 1)
        got = tile_winding(hb, tile_pts[ic], tile_frame[ic])
        return i + 1, w.at[ids].set(got, mode="drop")

    _, w = jax.lax.while_loop(cond, body, (jnp.int32(0), jnp.zeros_like(tile_pts[..., 0])))
    return w


def _block_side(hb: HandBatch, tile_pts, tile_frame, tau):
    """(near, inside by pseudo-normal, needs the winding number) of tiles, each (n, S)."""
    import jax.numpy as jnp

    best2, face, second2, face2 = tile_nearest(hb, tile_pts, tile_frame)
    n, S = best2.shape
    flat = lambda x: x.reshape(n * S)  # noqa: E731
    inside, bad = _pseudo_side(tile_pts.reshape(n * S, 3), hb.tri, hb.fac, hb.pseudo,
                               hb.edge_bad, hb.vert_bad, flat(best2), flat(face),
                               flat(second2), flat(face2))
    near = jnp.sqrt(best2) < tau[:, None]
    return near, inside.reshape(n, S), bad.reshape(n, S) & (face >= 0)


def hand_contact(hb: HandBatch, tile_pts, tile_frame, ok, tau, used):
    """(N, S) bool `s_H < tau` of candidate tiles against their frame's hand (module docstring).

    The list is evaluated in `BLOCKS` blocks of tiles, by a loop that stops after the block
    holding the last used tile: the work follows the candidates, not the static list size.

    Args:
      hb: `hand_batch` of the frames' hands.
      tile_pts: (N, S, 3) object vertices (object frame of their frame).
      tile_frame: (N,) int32 frame of each tile.
      ok: (N, S) bool slot holds a candidate (others are False in the result).
      tau: (N,) contact threshold of each tile, m.
      used: () int32 tiles in use (the first `used`; tiles past them hold no candidate).
    """
    import jax
    import jax.numpy as jnp

    tile_pts = jax.lax.stop_gradient(tile_pts)  # discrete; no tangents through the loops
    N, S = ok.shape
    W = -(-N // BLOCKS)
    pad = W * BLOCKS - N
    padded = lambda x, v: jnp.concatenate([x, jnp.full((pad,) + x.shape[1:], v, x.dtype)])  # noqa: E731
    tp, tf, ta = padded(tile_pts, 0), padded(tile_frame, 0), padded(tau, 0)

    def body(c):
        i, near, inside, bad = c
        take = lambda x: jax.lax.dynamic_slice_in_dim(x, i * W, W)  # noqa: E731
        got = _block_side(hb, take(tp), take(tf), take(ta))
        put = lambda x, g: jax.lax.dynamic_update_slice_in_dim(x, g, i * W, 0)  # noqa: E731
        return (i + 1, *(put(x, g) for x, g in zip((near, inside, bad), got)))

    no = jnp.zeros_like(tp[..., 0], bool)
    _, near, inside, bad = jax.lax.while_loop(lambda c: c[0] * W < used, body,
                                              (jnp.int32(0), no, no, no))
    near, inside, bad = near[:N], inside[:N], bad[:N]
    test = bad | inside  # not certainly outside by the closest sheet: the winding number decides
    w = _winding_where(hb, tile_pts, tile_frame, ok & test & ~near)
    return ok & (near | (test & (w > 0.5)))
