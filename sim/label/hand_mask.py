"""Exact object contact mask on the device: signed distance of object vertices to the hands.

Definition (DESIGN.md "Label definition", made precise): an object vertex `o` is in contact in
a frame iff it receives force (it is a corner, with non-zero barycentric weight, of the object
triangle holding the closest point of an in-contact hand vertex), or its signed distance to
some hand surface is below `tau`: `s_H(o) < tau`, with `s_H` the same signed distance the hand
labels use, roles swapped (`physics.reference.reference_query` against the hand mesh: negative inside the
hand by the pseudo-normal of the closest hand feature, by the inside test where that feature is
open or non-manifold).

Device algorithm per hand and frame (fixed shapes). The hand's triangles are bundled, once on
the host, into clusters of `size` edge-adjacent triangles; per frame each cluster gets a
bounding sphere (centre c_k, radius R_k), its area A_k and area vector D_k. For a candidate
object vertex `o` (inside the hand's bounding box grown by `tau`; others are farther than
`tau` and outside):

  1. the `k_near` clusters of smallest `|o - c_k| - R_k` (a lower bound of the distance to
     their triangles) are evaluated exactly: nearest triangle (and its feature's pseudo-normal)
     and solid angles;
  2. if the nearest evaluated triangle is closer than `tau`, `o` is in contact whatever its
     side (`|s_H| <= distance < tau`);
  3. the nearest triangle is *certified* when its distance does not exceed the bound of the
     first cluster not evaluated; then `s_H(o)` is exact, its sign from the pseudo-normal of
     the closest feature;
  4. where that feature is open or non-manifold (MANO's wrist rim), once `|s_H| >= tau` is
     known (certified, or the next bound is >= tau), only the side matters: the winding number
     `w = (sum exact near solid angles + sum far dipoles D_k . (c_k - o) / |c_k - o|^3) / 4 pi`,
     whose far-field error is at most `sum 2 R_k A_k / (|o - c_k| - R_k)^3 / 4 pi` (Taylor
     bound of `x / |x|^3`), decides it when `|w - 1/2|` exceeds that bound;
  5. anything else is `uncertain`: a few per frame are recomputed by brute force on the
     device (`hand_side_brute_batch`), the rest reported (the frame goes to the rescue pass or
     the host reference).

The hand's sign is that of its closest sheet (`reference_query(..., union=False)`): where two
fingers interpenetrate, a point inside one finger whose closest surface is the other finger's
counts as outside (the hand is one surface, not a union of solids).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from egophi.sim.geometry import triangles as tg

INF_GAP = 1e-4  # m: clusters closer than this count as holding the point (unbounded error)
CLUSTER_SIZE = 8  # hand triangles per cluster
K_NEAR = 32  # clusters evaluated exactly per object vertex (curled fingers need ~30)


def hand_clusters(faces: np.ndarray, size: int | None = None) -> np.ndarray:
    """(K, size) face ids of edge-connected clusters (breadth-first growth), -1 padded."""
    size = int(size or CLUSTER_SIZE)
    faces = np.asarray(faces, np.int64)
    t = len(faces)
    if t == 0:
        return np.full((1, size), -1, np.int32)
    topo = tg.mesh_topology(faces, int(faces.max()) + 1)
    by_edge: dict[int, list[int]] = {}
    for f, e in zip(np.repeat(np.arange(t), 3), topo.edge_id.reshape(-1)):
        by_edge.setdefault(int(e), []).append(int(f))
    nbrs = [[] for _ in range(t)]
    for fs in by_edge.values():
        for a in fs:
            nbrs[a] += [b for b in fs if b != a]
    owner = np.full(t, -1, np.int64)
    clusters = []
    for seed in range(t):
        if owner[seed] >= 0:
            continue
        members, queue = [], [seed]
        owner[seed] = len(clusters)
        while queue and len(members) < size:
            f = queue.pop(0)
            members.append(f)
            for g in nbrs[f]:
                if owner[g] < 0 and len(members) + len(queue) < size:
                    owner[g] = len(clusters)
                    queue.append(g)
        for f in queue:  # grown past the size: give them back
            owner[f] = -1
        clusters.append(members)
    out = np.full((len(clusters), size), -1, np.int32)
    for i, m in enumerate(clusters):
        out[i, :len(m)] = m
    return out


def cluster_bounds(hv, faces, clusters):
    """Per cluster (JAX): bounding-sphere centre (K,3) and radius (K,), area vector (K,3), area (K,).

    The centre is the middle of the cluster's bounding box; every corner lies within R.
    """
    import jax.numpy as jnp

    K = clusters.shape[0]
    tri = hv[jnp.asarray(faces)]
    ok = clusters >= 0
    ct = tri[jnp.maximum(clusters, 0)]  # (K, S, 3, 3)
    big = jnp.where(ok[..., None, None], ct, jnp.nan)
    centre = 0.5 * (jnp.nanmin(big.reshape(K, -1, 3), 1) + jnp.nanmax(big.reshape(K, -1, 3), 1))
    R = jnp.nanmax(jnp.linalg.norm(big - centre[:, None, None], axis=-1).reshape(K, -1), 1)
    av = jnp.where(ok[..., None], 0.5 * jnp.cross(ct[:, :, 1] - ct[:, :, 0],
                                                  ct[:, :, 2] - ct[:, :, 0]), 0.0)
    return centre, R, av.sum(1), jnp.linalg.norm(av, axis=-1).sum(1)


def _far_terms(pts, bounds):
    """Per point and cluster: lower bound, dipole winding term, its error bound, unbounded.

    `bounds` holds (K, ...) arrays shared by the points, or (P, K, ...) ones per point. Written
    per coordinate (no trailing axis of 3): XLA's CPU backend is slow at tiny inner reductions.
    """
    import jax.numpy as jnp

    centre, R, D, A = bounds
    rx, ry, rz = (centre[..., i] - pts[:, None, i] for i in range(3))  # (P, K) each
    d = jnp.sqrt(rx * rx + ry * ry + rz * rz)
    lb = d - R
    dot = rx * D[..., 0] + ry * D[..., 1] + rz * D[..., 2]
    dip = dot / (jnp.maximum(d, 1e-9) ** 3 * (4 * jnp.pi))
    unbounded = lb <= INF_GAP
    gap = jnp.maximum(lb, INF_GAP)
    bnd = jnp.where(unbounded, 0.0, (2.0 / (4 * jnp.pi)) * (R * A) / (gap * gap * gap))
    return lb, dip, bnd, unbounded


def _far_certified(lb, dip, bnd, unbounded, tau):
    """(P,) bool, from the per-cluster terms of `_far_terms`: points certainly farther than tau
    from the hand and outside it (no exact evaluation needed): every cluster's bound is beyond
    tau, and the dipole winding number is below 1/2 by more than its error bound."""
    import jax.numpy as jnp

    w = jnp.sum(dip, 1)
    err = jnp.sum(bnd, 1)
    return (jnp.min(lb, 1) >= tau) & ~jnp.any(unbounded, 1) & (w + err < 0.5)


def _pseudo_side(pts, tri, fac, pseudo, edge_bad, vert_bad, best2, face, second2, face2):
    """(inside by the closest feature's pseudo-normal, that sign cannot be trusted): the
    feature is open or non-manifold, or an equally close triangle says otherwise (folded
    sheets)."""
    import jax.numpy as jnp

    from egophi.sim.geometry.tri_grid_jax import ties
    from egophi.sim.physics.surface_query import _feature_pseudonormal

    def side_of(f):
        fc = jnp.maximum(f, 0)
        t = tri[fc]
        q, bary = tg.closest_point_project_xp(jnp, pts, t[:, 0], t[:, 1], t[:, 2])
        pn = _feature_pseudonormal(jnp, bary, fc, pseudo, fac)
        return tg._dot(jnp, pts - q, pn) < 0, bary, fc

    inside, bary, fc = side_of(face)
    zero = bary == 0
    nz = jnp.sum(zero, -1)
    bad = jnp.where(nz == 1, jnp.asarray(edge_bad)[fc, (jnp.argmax(zero, -1) + 1) % 3], False)
    bad |= (nz >= 2) & jnp.asarray(vert_bad)[fac[fc, jnp.argmax(~zero, -1)]]
    bad |= ties(best2, second2) & (side_of(face2)[0] != inside)
    return inside, bad


class HandBatch(NamedTuple):
    """One hand in every frame of a batch as one triangle soup (JAX arrays; `hand_batch`).

    Frame b's face f is face `b * num_faces + f`; its vertex v is vertex `b * V + v`.
    """

    tri: Any         # (B*T, 3, 3) triangles
    fac: Any         # (B*T, 3) vertex ids
    pseudo: Any      # `physics.surface_query.PseudoNormals`, flattened the same way
    edge_bad: Any    # (B*T, 3) open / non-manifold edges
    vert_bad: Any    # (B*V,) open / non-manifold vertices
    bounds: tuple    # `cluster_bounds` per frame: (B, K, ...) arrays
    num_faces: int   # T


def hand_batch(hv, faces, clusters, edge_bad, vert_bad, bounds=None) -> HandBatch:
    """`HandBatch` of (B, V, 3) posed hand vertices with static (T, 3) faces."""
    import jax
    import jax.numpy as jnp

    from egophi.sim.physics import surface_query

    B, V = hv.shape[:2]
    faces = np.asarray(faces)
    fac = jnp.asarray(faces.astype(np.int32))
    T = int(fac.shape[0])
    pseudo = jax.vmap(lambda h: surface_query.mesh_pseudonormals(h, faces, xp=jnp))(hv)
    flat = type(pseudo)(*(x.reshape((-1,) + x.shape[2:]) for x in pseudo))
    if bounds is None:
        bounds = jax.vmap(lambda h: cluster_bounds(h, faces, clusters))(hv)
    offset = (jnp.arange(B, dtype=jnp.int32) * V)[:, None, None]
    return HandBatch(tri=hv[:, fac].reshape(B * T, 3, 3), fac=(fac[None] + offset).reshape(-1, 3),
                     pseudo=flat, edge_bad=jnp.tile(jnp.asarray(edge_bad), (B, 1)),
                     vert_bad=jnp.tile(jnp.asarray(vert_bad), B), bounds=tuple(bounds),
                     num_faces=T)


def hand_side_batch(hb: HandBatch, clusters, pts, frame, tau, k_near: int | None = None,
                    open_hand: bool = True):
    """Contact of candidate object vertices with one hand (JAX; module docstring), for points
    of many frames at once: point p against frame `frame[p]`'s hand.

    Args:
      hb: `hand_batch` of the frames' hands.
      clusters: (K, S) int32 cluster face ids (-1 pad).
      pts: (P, 3) object vertices (object frame of their frame).
      frame: (P,) int32 frame of each point.
      tau: contact threshold, m: a scalar or (P,).
      k_near: clusters evaluated exactly.
      open_hand: the hand has open or non-manifold features (static): winding numbers are
        needed only then.

    Returns:
      (contact (P,) bool: s_H < tau, uncertain (P,) bool). A point whose far field over all
      clusters certifies it as outside and farther than tau (`_far_certified`) is out of contact
      and certain, whatever the near scan finds.
    """
    import jax
    import jax.numpy as jnp

    from egophi.sim.geometry.tri_grid_jax import _scan_min

    P = pts.shape[0]
    K, S = clusters.shape
    lb, dip, bnd, unbounded = _far_terms(pts, tuple(b[frame] for b in hb.bounds))
    far = _far_certified(lb, dip, bnd, unbounded, tau)
    kn = min(int(k_near or K_NEAR), K)
    neg, sel = jax.lax.top_k(-lb, min(kn + 1, K))
    lb_next = -neg[:, kn] if K > kn else jnp.full((P,), jnp.inf, pts.dtype)
    sel = sel[:, :kn]
    take = lambda x: jnp.sum(jnp.take_along_axis(x, sel, 1), 1)  # noqa: E731
    w_far = jnp.sum(dip, 1) - take(dip)
    e_far = jnp.sum(bnd, 1) - take(bnd)
    n_unb = jnp.sum(unbounded, 1) - take(unbounded.astype(jnp.int32))
    cand = clusters[sel].reshape(P, -1)  # (P, kn * S) faces of the point's frame
    cand = jnp.where(cand >= 0, cand + (frame * hb.num_faces)[:, None], -1)
    found = _scan_min(pts, hb.tri, cand, solid_angles=open_hand)
    best2, face, second2, face2 = found[:4]
    omega = found[4] if open_hand else jnp.zeros_like(best2)
    dist = jnp.sqrt(best2)

    inside_pn, bad = _pseudo_side(pts, hb.tri, hb.fac, hb.pseudo, hb.edge_bad, hb.vert_bad,
                                  best2, face, second2, face2)
    w = omega / (4 * jnp.pi) + w_far
    # closed hands skip the exact near solid angles: their rare ties go to brute force
    w_sure = (jnp.abs(w - 0.5) > e_far) & (n_unb == 0) & open_hand
    certified = (dist <= lb_next) & (face >= 0)
    near = dist < tau
    by_sign = certified & ~bad  # s_H exact, its sign from the feature's pseudo-normal
    far_enough = certified | (lb_next >= tau)  # |s_H| >= tau: only the side matters
    by_w = ~by_sign & far_enough & w_sure  # open or non-manifold feature: winding number
    contact = near | (by_sign & inside_pn) | (by_w & (w > 0.5))
    sure = near | by_sign | by_w
    return contact & ~far, ~(sure | far)


def hand_side_brute_batch(hb: HandBatch, pts, frame, tau):
    """`hand_side_batch` by brute force over every triangle of each point's hand (exact; for a
    few points): (P,) bool contact (s_H < tau; the winding number over all the hand's
    triangles where the closest feature is open, non-manifold or tied with an opposite sheet)."""
    import jax.numpy as jnp

    from egophi.sim.geometry.tri_grid_jax import _scan_min

    T = hb.num_faces
    cand = (frame * T)[:, None] + jnp.arange(T, dtype=jnp.int32)[None]
    best2, face, second2, face2, omega = _scan_min(pts, hb.tri, cand, solid_angles=True)
    inside, bad = _pseudo_side(pts, hb.tri, hb.fac, hb.pseudo, hb.edge_bad, hb.vert_bad, best2,
                               face, second2, face2)
    w = omega / (4 * jnp.pi)
    return (jnp.sqrt(best2) < tau) | jnp.where(bad, w > 0.5, inside)
