"""Culling: which hand vertices and convex pieces can ever touch in a sequence (bound tests).

A vertex can touch a piece only when it comes within the sphere radius of that piece's hull,
hence of its bounding box and its bounding sphere; vertices, pieces and hands that never pass
both tests in any valid frame are dropped by `build_scene` and checked again for other
sequences by `egophi.sim.label.scene_guard`. The tests are conservative, so labels are unchanged.
"""

from __future__ import annotations

import numpy as np

CULL_SLACK = 1e-6  # m: MuJoCo stores meshes in float32; keep bound tests conservative


def near_pieces(verts: np.ndarray, valid: np.ndarray, R: np.ndarray, t: np.ndarray,
                piece_part: np.ndarray, box_lo: np.ndarray, box_hi: np.ndarray,
                centre: np.ndarray, radius: np.ndarray, delta: float,
                chunk: int = 32) -> np.ndarray:
    """Which (vertex, piece) pairs ever come within `delta` of each other (bound tests).

    A vertex is near a piece in a frame if it lies within `delta` of both the piece's bounding
    box and its bounding sphere (template frame of the piece's part). Both contain the hull, so
    a vertex that is never near a piece can never touch it.

    Args:
      verts: (F, V, 3) world hand vertices.
      valid: (F,) bool frames in which the hand is present.
      R, t: (F, num_parts, 3, 3), (F, num_parts, 3) world <- template part transforms
        (`ArticulatedObject.part_transforms`).
      piece_part: (Q,) part of each piece.
      box_lo, box_hi: (Q, 3) piece bounding boxes; centre (Q, 3), radius (Q,) bounding spheres.
      delta: sphere radius, m.
      chunk: frames per step (memory: chunk * V * Q floats).

    Returns:
      (V, Q) bool.
    """
    V, Q = verts.shape[1], len(piece_part)
    near = np.zeros((V, Q), dtype=bool)
    reach = delta + CULL_SLACK
    frames = np.flatnonzero(np.asarray(valid, bool))
    for s in range(0, len(frames), chunk):
        f = frames[s:s + chunk]
        x = np.asarray(verts[f], np.float64)  # (c, V, 3)
        Rp, tp = R[f][:, piece_part], t[f][:, piece_part]  # (c, Q, 3, 3), (c, Q, 3)
        # template-frame vertex positions relative to each piece: R^T (x - t)
        local = np.einsum("cqji,cvqj->cvqi", Rp, x[:, :, None, :] - tp[:, None])
        gap = np.maximum(box_lo - local, 0.0) + np.maximum(local - box_hi, 0.0)
        in_box = np.einsum("cvqi,cvqi->cvq", gap, gap) <= reach * reach
        in_sphere = np.linalg.norm(local - centre, axis=-1) <= radius + reach
        near |= (in_box & in_sphere).any(0)
    return near


def cull_vertices(obj, sequence, hand: dict, all_pieces: list, reach: float):
    """(side -> kept vertex ids, (Q,) kept pieces); everything when `sequence` is None."""
    if sequence is None:
        return ({side: np.arange(h.num_verts, dtype=np.int64) for side, h in hand.items()},
                np.ones(len(all_pieces), bool))
    T = np.asarray(obj.part_transforms(sequence.object_arti, sequence.object_rot,
                                       sequence.object_trans), np.float64)
    R, t = T[..., :3, :3], T[..., :3, 3]
    piece_part = np.array([p for p, _ in all_pieces], np.int64)
    lo = np.stack([pc.verts.min(0) for _, pc in all_pieces])
    hi = np.stack([pc.verts.max(0) for _, pc in all_pieces])
    centre = np.stack([pc.bounding_sphere[0] for _, pc in all_pieces])
    radius = np.array([pc.bounding_sphere[1] for _, pc in all_pieces])
    kept, piece_kept = {}, np.zeros(len(all_pieces), bool)
    for side, h in hand.items():
        if h.verts is None:
            kept[side] = np.zeros(0, np.int64)
            continue
        near = near_pieces(h.verts, h.valid, R, t, piece_part, lo, hi, centre, radius, reach)
        kept[side] = np.flatnonzero(near.any(1))
        piece_kept |= near.any(0)
    return kept, piece_kept
