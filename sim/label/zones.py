"""Static sizes of the jitted `mjx` labeller: zone rows and object-mask tests per frame.

`(max_zone, max_obj)` are compile-time sizes. A sequence starts from the sizes last grown on
its scene arrays (`remembered_zone`), or from a host bound of the object mask's candidates
(`start_zone`); a batch that overflows them is rerun at `grown_zone`, and the grown sizes are
remembered per scene arrays, so later calls neither recompile nor rerun their first batch.
"""

from __future__ import annotations

import math

import numpy as np

from egophi.sim.label.inputs import mask_candidate_bound

Zone = tuple  # (max_zone M, max_obj MO): refined hand vertices, object mask tests per frame

SMALL_ZONE = 1024  # kept vertices up to which all are refined (no compaction)
# Object vertices up to which all are mask candidates. Larger objects start at the sequence's
# host bound (`mask_candidate_bound`, rounded up to 128), grown on overflow: real grasps test
# few object vertices (box_lid synth sequences: at most 480 of 1564, bound 588), and the exact
# mask's cost is linear in this size (BENCHMARKS.md; labels bitwise equal).
SMALL_OBJECT = 512
_ZONE_SEEN: dict = {}  # id(scene arrays) -> (scene arrays, grown zone)


def _pow2_quarter(n: int) -> int:
    return int(2 ** math.ceil(math.log2(max(1, n // 4))))


def _round_up(n: int, step: int) -> int:
    return max(step, -(-int(n) // step) * step)


def start_zone(sa, obj, seq, tau: float, batch: int = 1, counts=None) -> Zone:
    """(max_zone, max_obj) a sequence starts with at `batch` frames per call (per device):
    `remembered_zone`, except that an object of more than `SMALL_OBJECT` vertices gets the
    sequence's `mask_candidate_bound` at that batch (rounded up to 128; no overflow, no second
    compile), or the size already grown on `sa` if larger. `counts`: the sequence's
    `mask_candidate_counts`, if already computed."""
    zone = remembered_zone(sa)
    V = int(sa.object_verts.shape[0])
    if V <= SMALL_OBJECT:
        return zone
    hit = _ZONE_SEEN.get(id(sa))
    grown = zone[1] if hit is not None and hit[0] is sa else 1
    bound = mask_candidate_bound(obj, seq, tau, batch, counts)
    return zone[0], max(grown, min(V, _round_up(bound, 128)))


def remembered_zone(sa) -> Zone:
    """(max_zone, max_obj) a sequence on these scene arrays starts with.

    The last grown sizes, else: every kept vertex (object vertex) when there are few (never
    overflows), a quarter of them otherwise, grown by doubling on overflow and remembered per
    scene arrays, so later calls neither recompile nor rerun their first batch.
    """
    hit = _ZONE_SEEN.get(id(sa))
    if hit is not None and hit[0] is sa:
        return hit[1]
    N, V = sa.num_slots, int(sa.object_verts.shape[0])
    return (N if N <= SMALL_ZONE else _pow2_quarter(N),
            V if V <= SMALL_OBJECT else _pow2_quarter(V))


def grown_zone(sa, zone: Zone, res: dict, n: int) -> Zone:
    """Sizes that hold what `res` (first n of its frames) needed: the largest zone (a power of
    two), and 1.25 x the batch's mask tests per frame (rounded up to 128; the mask packs them
    across the batch, `object_mask`)."""
    N, V = sa.num_slots, int(sa.object_verts.shape[0])
    seen = int(np.max(res["num_zone"][:n], initial=1))
    num_obj = np.asarray(res.get("num_obj", np.ones(1, int)))
    per_frame = int(np.sum(num_obj[:n])) / max(1, len(num_obj))
    return (max(zone[0], min(N, 2 ** math.ceil(math.log2(max(seen, 1))))),
            max(zone[1], min(V, _round_up(math.ceil(1.25 * per_frame), 128))))


def remember_zone(sa, zone: Zone) -> None:
    if len(_ZONE_SEEN) >= 8 and id(sa) not in _ZONE_SEEN:
        _ZONE_SEEN.pop(next(iter(_ZONE_SEEN)))
    _ZONE_SEEN[id(sa)] = (sa, tuple(int(z) for z in zone))
