"""Per-frame inputs of the labelling backends: hand vertices and object poses of a sequence,
checked, the check that a sequence fits a scene, and the host bound of its object-mask size."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from egophi.sim.core.errors import InputError
from egophi.sim.formats.sequence import SIDES

if TYPE_CHECKING:
    from egophi.sim.formats.sequence import Sequence
    from egophi.sim.scene.model import Scene


def hand_inputs(seq: Sequence, side: str) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray]:
    """(verts (F,V,3) float64 or None, faces (T,3) or None, valid (F,) bool) of one hand.

    Vertices of invalid frames are replaced by zeros so that garbage there never reaches a kernel.

    Raises:
      InputError: non-finite vertices in a valid frame.
    """
    F = len(np.asarray(seq.object_arti))
    verts = getattr(seq, f"{side}_verts", None)
    faces = getattr(seq, f"{side}_faces", None)
    valid = getattr(seq, f"{side}_valid", None)
    if verts is None:
        return None, None, np.zeros(F, bool)
    verts = np.asarray(verts, np.float64)
    if verts.ndim != 3 or verts.shape[0] != F or verts.shape[2] != 3:
        raise InputError(f"{side}_verts: shape {verts.shape}, expected ({F}, V, 3)",
                         getattr(seq, "path", None))
    valid = np.ones(F, bool) if valid is None else np.asarray(valid, bool).reshape(F)
    bad = valid & ~np.isfinite(verts).all(axis=(1, 2))
    if bad.any():
        raise InputError(f"{side}_verts: non-finite vertices in frame {int(np.flatnonzero(bad)[0])}",
                         getattr(seq, "path", None))
    if not valid.all():
        verts = np.where(valid[:, None, None], verts, 0.0)
    return verts, (None if faces is None else np.asarray(faces, np.int64)), valid


def hand_sets(seq: Sequence) -> tuple[dict, dict]:
    """Both hands' `hand_inputs` by side, and their vertex counts (0 for an absent hand)."""
    hands = {s: hand_inputs(seq, s) for s in SIDES}
    return hands, {s: (0 if hands[s][0] is None else hands[s][0].shape[1]) for s in SIDES}


def object_pose_inputs(seq: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(arti (F,), rot (F,3), trans (F,3)) as float64; rejects non-finite poses."""
    arti = np.asarray(seq.object_arti, np.float64).reshape(-1)
    rot = np.asarray(seq.object_rot, np.float64).reshape(-1, 3)
    trans = np.asarray(seq.object_trans, np.float64).reshape(-1, 3)
    F = arti.shape[0]
    for name, a in (("object_rot", rot), ("object_trans", trans)):
        if a.shape[0] != F:
            raise InputError(f"{name}: {a.shape[0]} frames, expected {F}", getattr(seq, "path", None))
    for name, a in (("object_arti", arti), ("object_rot", rot), ("object_trans", trans)):
        if not np.all(np.isfinite(a)):
            raise InputError(f"{name}: non-finite values", getattr(seq, "path", None))
    return arti, rot, trans


def check_scene_matches(seq: Sequence, scene: Scene) -> None:
    """Reject a sequence whose object or hand vertex counts differ from the scene's.

    Raises:
      InputError: naming the sequence file.
    """
    path = getattr(seq, "path", None)
    manifest = getattr(scene, "manifest", {}) or {}
    want = getattr(scene, "object_name", None) or manifest.get("object_name")
    have = str(seq.object)
    if want is not None and not _same_object(have, str(want), manifest):
        raise InputError(f"object {have!r} does not match the scene's object {want!r}", path)
    for side in SIDES:
        verts = getattr(seq, f"{side}_verts", None)
        n_scene = scene.num_hand_verts.get(side) if hasattr(scene, "num_hand_verts") else None
        if verts is None or n_scene is None:
            continue
        n = np.asarray(verts).shape[1]
        if int(n_scene) != n:
            raise InputError(f"{side}_verts: {n} vertices per frame, but the scene was built for "
                             f"{int(n_scene)}", path)


def _same_object(have: str, want: str, manifest: dict) -> bool:
    """The sequence's object names the scene's: built-in name, `zoo:NAME`, or a mesh file by
    any path to it (with or without `#units=`)."""
    from egophi.sim.objects.mesh_file import split_units

    def forms(x: str) -> set[str]:
        return {x, x.removeprefix("builtin:"), Path(x).name, Path(split_units(x)[0]).name}

    names = forms(want)
    src = manifest.get("object_source")
    if src:
        names |= forms(str(src))
    return bool(names & forms(have))


def chunk_map(fn, num: int, chunk: int) -> None:
    """`fn(slice)` over [0, num) in slices of `chunk`, on a thread pool (numpy releases the GIL
    in its array loops, so the host's cores share the per-frame bounds); each call writes its
    own rows, so the result does not depend on the order."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    slices = [slice(lo, min(num, lo + chunk)) for lo in range(0, num, chunk)]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    workers = min(len(slices), cores or 1)
    if workers <= 1:
        for sl in slices:
            fn(sl)
        return
    with ThreadPoolExecutor(workers) as pool:
        for _ in pool.map(fn, slices):  # re-raises a chunk's error
            pass


def mask_candidate_counts(obj, seq, tau: float, chunk: int = 256, inputs=None) -> np.ndarray:
    """(F, 2) per frame and hand (left, right): object vertices in the valid hand's box grown by
    `tau`, in the object frame (host, numpy). The exact mask's candidates of a frame and hand
    lie in that box (`object_mask`), so these counts bound them. `inputs`: the sequence's
    `(object_pose_inputs, hand_sets()[0])` if already made (else read again)."""
    from egophi.sim.core.rotation import axis_angle_to_matrix

    (arti, rot, trans), hands = inputs or (object_pose_inputs(seq), hand_sets(seq)[0])
    out = np.zeros((len(arti), len(SIDES)), np.int64)

    def run(sl):
        ov = obj.pose(arti[sl], np.zeros((len(arti[sl]), 3)), np.zeros((len(arti[sl]), 3)))
        ov = np.ascontiguousarray(np.moveaxis(ov, -1, 0))  # (3, f, V_O): each axis contiguous
        R = axis_angle_to_matrix(rot[sl])
        for i, side in enumerate(SIDES):
            verts, _, valid = hands[side]
            if verts is None:
                continue
            # object frame, coordinates as rows (f, 3, V): the min / max run along memory
            h = np.matmul(R.transpose(0, 2, 1), (verts[sl] - trans[sl, None]).transpose(0, 2, 1))
            lo_, hi_ = h.min(2) - tau, h.max(2) + tau  # (f, 3) the box grown by tau
            box = np.broadcast_to(valid[sl, None], ov.shape[1:]).copy()
            for k in range(3):  # per axis: no (f, V_O, 3) temporaries
                c = ov[k]
                box &= (c >= lo_[:, k:k + 1]) & (c <= hi_[:, k:k + 1])
            out[sl, i] = np.count_nonzero(box, axis=1)

    chunk_map(run, len(arti), chunk)
    return out


def mask_candidate_bound(obj, seq, tau: float, batch: int = 1, counts=None) -> int:
    """Smallest `max_obj` with which no batch of `seq` overflows the exact mask (host).

    The mask packs each hand's candidates of a batch of `batch` frames (frames lo, lo + batch,
    ... as the driver cuts them; the last one padded with empty frames) into `batch * max_obj`
    slots, each frame's rounded up to whole tiles (`label.hand_mask.TILE`), so this is the
    largest `ceil(sum / batch)` of the tiled `mask_candidate_counts` over those batches and the
    two hands (`label.zones.start_zone` uses it).
    """
    from egophi.sim.label.hand_mask import TILE

    counts = mask_candidate_counts(obj, seq, tau) if counts is None else counts
    if len(counts) == 0:
        return 0
    counts = -(-np.asarray(counts) // TILE) * TILE
    b = max(1, int(batch))
    pad = (-len(counts)) % b
    sums = np.concatenate([counts, np.zeros((pad, counts.shape[1]), counts.dtype)])
    sums = sums.reshape(-1, b, counts.shape[1]).sum(1)
    return int(-(-sums.max() // b))


def _abs_max(a: np.ndarray) -> np.ndarray:
    """(f,) largest |coordinate| of each frame of (f, ...) (two reductions, no |a| copy)."""
    a = a.reshape(len(a), -1)
    return np.maximum(a.max(1), -a.min(1))


def zone_row_counts(obj, seq, covers, moving, kept: dict, r_span: float,
                    chunk: int = 256, inputs=None) -> np.ndarray:
    """(F,) per frame: an upper bound of the `mjx` zone's rows (`label.exact.zone_of`), host.

    A kept vertex (of a valid hand) is counted if, within `eps` of it in the object frame,
    some point lies in a voxel of an active leaf of some part's grid (`covers`:
    `geometry.tri_grid.ActiveCover` per grid, `moving` per grid: in the hinge frame), or in
    the box of the frame's spanning faces grown by `r_span` (their zone test is a distance
    within `r_span`). `eps` = 1e-5 m x (1 + the frame's largest coordinate), some 100 x the
    float32 error of the device's object-frame points and cell arithmetic: every row the
    device's zone holds is counted (`tests/sim/test_zone_bound.py` tries to break it).
    `inputs`: as `mask_candidate_counts`'s.
    """
    from egophi.sim.core.rotation import axis_angle_to_matrix
    from egophi.sim.geometry.tri_grid import cover_hits

    (arti, rot, trans), hands = inputs or (object_pose_inputs(seq), hand_sets(seq)[0])
    F = len(arti)
    out = np.zeros(F, np.int64)
    faces = np.asarray(obj.faces, np.int64)
    span = faces[np.asarray(obj.spanning_faces, bool)].reshape(-1)
    axis, pivot = np.asarray(obj.axis, np.float64), np.asarray(obj.pivot, np.float64)

    def run(sl):
        f = sl.stop - sl.start
        R = axis_angle_to_matrix(rot[sl])
        Ra = axis_angle_to_matrix(axis[None] * arti[sl, None])
        if len(span):
            sv = obj.pose(arti[sl], np.zeros((f, 3)), np.zeros((f, 3)))[:, span]
            s_lo, s_hi = sv.min(1), sv.max(1)
        for side in SIDES:
            verts, _, valid = hands[side]
            ids = np.asarray(kept.get(side, ()), np.int64)
            if verts is None or not len(ids):
                continue
            every = len(ids) == verts.shape[1] and np.array_equal(ids, np.arange(len(ids)))
            v = verts[sl] if every else verts[sl][:, ids]  # (f, n, 3) world
            scale = _abs_max(v) + np.abs(trans[sl]).max(1)
            p = np.matmul(v - trans[sl, None], R)  # object frame, row vectors as on the device
            scale = np.maximum(scale, _abs_max(p))
            eps = np.repeat(1e-5 * (1.0 + scale), len(ids))
            hit = np.zeros(p.shape[:2], bool)
            for cov, mv in zip(covers, moving):
                q = np.matmul(p - pivot, Ra) + pivot if mv else p
                hit |= cover_hits(cov, q.reshape(-1, 3), eps).reshape(p.shape[:2])
            if len(span):  # per axis: no (f, n, 3) temporaries
                g = r_span + eps.reshape(f, -1)
                box = np.ones(p.shape[:2], bool)
                for k in range(3):
                    c = p[..., k]
                    box &= (c >= s_lo[:, k:k + 1] - g) & (c <= s_hi[:, k:k + 1] + g)
                hit |= box
            out[sl] += np.count_nonzero(hit & valid[sl, None], 1)

    chunk_map(run, F, chunk)
    return out
