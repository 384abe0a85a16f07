"""The exact object contact mask of a batch of frames, candidates packed across the batch.

Which object vertices are in contact, and why the answer is exact, is `hand_mask`'s docstring.
This module decides which (frame, hand, vertex) triples are tested, and lays them out:

1. Per frame and hand (vmapped): the object vertices in the valid hand's box grown by `tau`.
   Every other vertex is farther than `tau` from that hand and outside it, exactly, so it is
   not tested against it.
2. Per hand, the candidates of all frames are packed into one list of `B * max_obj` slots
   (`jnp.nonzero` over the flattened (B, V_O) mask, frame-major). The static `max_obj` is
   therefore the *average* number of tests per frame and hand: a contact-rich frame may use
   more than a far one, so no frame pays for the largest one's size.
3. The list is tested against the hand of each point's own frame (`label.hand_mask.hand_batch`, the
   batch's hands as one triangle soup). The test starts with the point's far field over all
   hand clusters, and a point that it certifies as outside and farther than `tau` is out of
   contact (`hand_side_batch`), so the far field runs on the box candidates only, once. The
   first `brute_points` uncertain points of each frame and hand are recomputed by brute force
   over that hand.
4. A frame whose candidates do not all fit (the list is full before its turn) is flagged in
   `overflow`, and the executor reruns the batch with a larger `max_obj`: labels never come
   from a cut list.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from egophi.sim.geometry.tri_grid_jax import map_chunks
from egophi.sim.label.hand_mask import (
    cluster_bounds,
    hand_batch,
    hand_side_batch,
    hand_side_brute_batch,
)

MASK_CHUNK = 128  # candidates per frame per sequential step of the exact test (B x this a step)


def posed_object_verts(sa, Ra):
    """(V_O, 3) object vertices at one frame's articulation (object frame)."""
    moved = (sa.object_verts - sa.pivot) @ Ra.T + sa.pivot
    return jnp.where(sa.vert_moving[:, None], moved, sa.object_verts)


def force_receivers(sa, contact_rows, face, bary):
    """(V_O,) bool: corners, with non-zero weight, of the triangles holding in-contact rows'
    closest points (one frame)."""
    V_O = sa.object_verts.shape[0]
    face_c = jnp.maximum(face, 0)
    return jnp.zeros((V_O,), bool).at[sa.object_faces[face_c].reshape(-1)].max(
        jnp.repeat(contact_rows, 3) & (bary.reshape(-1) > 0))


def _candidates(ov, hv, valid, tau):
    """(V_O,) bool mask candidates of one frame and hand (step 1): inside the box grown by tau."""
    lo, hi = jnp.min(hv, 0) - tau, jnp.max(hv, 0) + tau
    return valid & jnp.all((ov >= lo) & (ov <= hi), -1)


def _first_per_frame(flags, frame, num_frames: int, k: int):
    """flags restricted to the first k True entries of each frame (entries frame-major)."""
    count = jax.ops.segment_sum(flags.astype(jnp.int32), frame, num_frames)
    before = jnp.cumsum(count) - count
    rank = jnp.cumsum(flags.astype(jnp.int32)) - 1 - before[frame]
    return flags & (rank < k)


def _one_hand(sa, ex, i: int, hv, valid, faces, ov, tau, max_obj: int, brute_points: int):
    """Step 2-4 for hand `i`: (hit (B*V_O,), unsure (B*V_O,), count (B,), overflow (B,))."""
    B, V_O = ov.shape[:2]
    clusters = ex.hand_clusters[i]
    bounds = jax.vmap(lambda h: cluster_bounds(h, faces, clusters))(hv)
    cand = jax.vmap(_candidates)(ov, hv, valid, tau)
    count = jnp.sum(cand, 1).astype(jnp.int32)
    N = B * max(1, min(int(max_obj), V_O))
    flat = jnp.nonzero(cand.reshape(-1), size=N, fill_value=B * V_O)[0]
    ok = flat < B * V_O
    slot = jnp.minimum(flat, B * V_O - 1)
    frame = (slot // V_O).astype(jnp.int32)
    pts = ov.reshape(-1, 3)[slot]
    hb = hand_batch(hv, faces, clusters, ex.hand_edge_bad[i], ex.hand_vert_bad[i], bounds)
    step = B * MASK_CHUNK  # as many sequential steps as a per-frame list of max_obj would take
    c, u = map_chunks(lambda x, f: hand_side_batch(hb, clusters, x, f, tau[f],
                                                   open_hand=ex.hand_open[i]),
                      step, pts, frame)
    u &= ok & ~c
    if brute_points:  # a few uncertain vertices per frame: brute force over the hand
        pick = _first_per_frame(u, frame, B, int(brute_points))
        j = jnp.nonzero(pick, size=min(N, B * int(brute_points)), fill_value=N)[0]
        jc = jnp.minimum(j, N - 1)
        cb = map_chunks(lambda x, f: hand_side_brute_batch(hb, x, f, tau[f]), step,
                        pts[jc], frame[jc])
        c = jnp.concatenate([c, c[:1]]).at[j].set(cb)[:N]
        u = u & ~jnp.zeros((N + 1,), bool).at[j].set(True)[:N]
    keep = ok & valid[frame]
    pad = B * V_O  # the scatter's dump slot for unused list entries
    at = jnp.where(keep, flat, pad)
    hit = jnp.zeros((pad + 1,), bool).at[at].max(c & keep)[:pad]
    unsure = jnp.zeros((pad + 1,), bool).at[at].max(u & keep)[:pad]
    overflow = jnp.cumsum(count) > N
    return hit, unsure, count, overflow


def object_mask_batch(sa, ex, hands, contact_rows, face, bary, tau, Ra, max_obj: int,
                      brute_points: int = 32):
    """Exact object contact masks of B frames (module docstring).

    Args:
      hands: per side (verts (B,V,3) object frame, valid (B,), faces (T,3) numpy or None).
      contact_rows, face, bary: (B, M), (B, M), (B, M, 3) in-contact refined rows and their
        triangles (their corners receive force).
      tau: (B,) contact threshold, m; Ra: (B, 3, 3) hinge rotations.
      max_obj: tests per frame and hand, on average over the batch (static).
      brute_points: uncertain vertices per frame and hand recomputed by brute force.

    Returns:
      (object_contact (B, V_O), unresolved (B,) vertices left uncertain, num_candidates (B,)
      tests summed over the hands, overflow (B,) the frame's candidates did not fit).
    """
    B, V_O = Ra.shape[0], sa.object_verts.shape[0]
    out = jax.vmap(lambda c, f, b: force_receivers(sa, c, f, b))(contact_rows, face, bary)
    zero = jnp.zeros((B,), jnp.int32)
    present = [(i, h) for i, h in enumerate(hands) if h[2] is not None and len(h[2])]
    if not sa.has_hand_faces or not present:
        return out, zero, zero, jnp.zeros((B,), bool)
    ov = jax.vmap(lambda r: posed_object_verts(sa, r))(Ra)
    hit = unsure = jnp.zeros((B * V_O,), bool)
    num, overflow = zero, jnp.zeros((B,), bool)
    for i, (hv, valid, faces) in present:
        h, u, n, o = _one_hand(sa, ex, i, hv, valid, faces, ov, tau, max_obj, brute_points)
        hit, unsure, num, overflow = hit | h, unsure | u, num + n, overflow | o
    unresolved = jnp.sum((unsure & ~hit).reshape(B, V_O), 1).astype(jnp.int32)
    return out | hit.reshape(B, V_O), unresolved, num, overflow

