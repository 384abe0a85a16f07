"""The exact object contact mask of a batch of frames, candidates packed across the batch.

Which object vertices are in contact, and why the answer is exact, is `hand_mask`'s docstring.
This module decides which (frame, hand, vertex) triples are tested, and lays them out:

1. Per frame and hand (vmapped): the object vertices in the valid hand's box grown by `tau`.
   Every other vertex is farther than `tau` from that hand and outside it, exactly, so it is
   not tested against it.
2. Per hand, the candidates of all frames are packed into one list of tiles of
   `hand_mask.TILE` slots, each tile holding vertices of one frame only (frame b's candidates
   fill `ceil(count_b / TILE)` consecutive tiles, frame-major). The list has `B * max_obj`
   slots (`num_tiles`), so the static `max_obj` is the *average* number of slots per frame
   and hand (candidates rounded up to whole tiles, what `num_obj` reports and the host bound
   `label.inputs.mask_candidate_bound` counts): a contact-rich frame may use more than a far
   one, and no frame pays for the largest one's size.
3. Every tile is tested against every triangle of its frame's hand (`hand_mask.hand_contact`,
   the batch's hands in one `HandBatch`): exact, nothing left uncertain.
4. A frame whose tiles do not all fit (the list is full before its turn) is flagged in
   `overflow`, and the executor reruns the batch with a larger `max_obj`: labels never come
   from a cut list.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from egophi.sim.label.hand_mask import TILE, hand_batch, hand_contact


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


def num_tiles(B: int, V_O: int, max_obj: int) -> int:
    """Tiles of one hand's packed list: `B * max_obj` slots, all of every frame's vertices if
    `max_obj >= V_O` (then it never overflows)."""
    full = B * -(-V_O // TILE)
    return full if int(max_obj) >= V_O else min(full, -(-B * max(1, int(max_obj)) // TILE))


def _one_hand(ex, i: int, hv, valid, faces, ov, tau, max_obj: int):
    """Step 2-4 for hand `i`: (hit (B*V_O,), slots used (B,), overflow (B,))."""
    B, V_O = ov.shape[:2]
    cand = jax.vmap(_candidates)(ov, hv, valid, tau)
    count = jnp.sum(cand, 1).astype(jnp.int32)
    N = num_tiles(B, V_O, max_obj)
    tiles = (count + TILE - 1) // TILE
    end = jnp.cumsum(tiles)
    rank = jnp.cumsum(cand, 1, dtype=jnp.int32) - 1
    slot = ((end - tiles) * TILE)[:, None] + rank  # (B, V_O) slot of each candidate
    pad = B * V_O  # "no candidate" in the slot table, and the dump slot of the scatters
    slot = jnp.where(cand & (slot < N * TILE), slot, N * TILE)
    src = jnp.full((N * TILE + 1,), pad, jnp.int32).at[slot.reshape(-1)].set(
        jnp.arange(pad, dtype=jnp.int32))[:N * TILE]
    ok = src < pad
    srcc = jnp.minimum(src, pad - 1)
    frame = (srcc.reshape(N, TILE)[:, 0] // V_O).astype(jnp.int32)
    pts = ov.reshape(-1, 3)[srcc].reshape(N, TILE, 3)
    hb = hand_batch(jax.lax.stop_gradient(hv), faces, ex.hand_edge_bad[i], ex.hand_vert_bad[i])
    c = hand_contact(hb, pts, frame, ok.reshape(N, TILE), tau[frame],
                     jnp.minimum(end[-1], N)).reshape(-1)
    at = jnp.where(ok, src, pad)
    hit = jnp.zeros((pad + 1,), bool).at[at].max(c & ok)[:pad]
    return hit, tiles * TILE, end > N


def object_mask_batch(sa, ex, hands, contact_rows, face, bary, tau, Ra, max_obj: int):
    """Exact object contact masks of B frames (module docstring).

    Args:
      hands: per side (verts (B,V,3) object frame, valid (B,), faces (T,3) numpy or None).
      contact_rows, face, bary: (B, M), (B, M), (B, M, 3) in-contact refined rows and their
        triangles (their corners receive force).
      tau: (B,) contact threshold, m; Ra: (B, 3, 3) hinge rotations.
      max_obj: tests per frame and hand, on average over the batch (static).

    Returns:
      (object_contact (B, V_O), num_obj (B,) slots used (candidates rounded up to whole
      tiles) summed over the hands, overflow (B,) the frame's candidates did not fit).
    """
    B, V_O = Ra.shape[0], sa.object_verts.shape[0]
    out = jax.vmap(lambda c, f, b: force_receivers(sa, c, f, b))(contact_rows, face, bary)
    zero = jnp.zeros((B,), jnp.int32)
    present = [(i, h) for i, h in enumerate(hands) if h[2] is not None and len(h[2])]
    if not sa.has_hand_faces or not present:
        return out, zero, jnp.zeros((B,), bool)
    ov = jax.vmap(lambda r: posed_object_verts(sa, r))(jax.lax.stop_gradient(Ra))
    hit = jnp.zeros((B * V_O,), bool)
    num, overflow = zero, jnp.zeros((B,), bool)
    for i, (hv, valid, faces) in present:
        h, n, o = _one_hand(ex, i, hv, valid, faces, ov, tau, max_obj)
        hit, num, overflow = hit | h, num + n, overflow | o
    return out | hit.reshape(B, V_O), num, overflow
