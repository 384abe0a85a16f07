"""Static sizes of the jitted `mjx` labeller: zone rows and object-mask tests per frame.

`(max_zone, max_obj)` are compile-time sizes. A sequence starts from host upper bounds of
both, computed before the first compile (`start_zone`: the zone rows by
`label.inputs.zone_row_counts`, the object mask's candidates by
`label.inputs.mask_candidate_bound`), rounded up to `bucket` sizes (four per octave) so that
few shapes exist, or from the sizes already used on its scene arrays if larger
(`remembered_zone`). Neither bound can be exceeded, so a batch never overflows them; the
rerun at `grown_zone` stays as the safety net (sizes given by hand, a backend without the
host data), and the sizes are remembered per scene arrays, so later calls do not recompile.
"""

from __future__ import annotations

import math

import numpy as np

from egophi.sim.label.inputs import mask_candidate_bound

Zone = tuple  # (max_zone M, max_obj MO): refined hand vertices, object mask tests per frame

SMALL_ZONE = 1024  # kept vertices up to which all are refined (no compaction)
# Object vertices up to which all are mask candidates. Larger objects start at the sequence's
# host bound (`mask_candidate_bound`, rounded up to 128), grown on overflow: real grasps test
# few object vertices, and the exact mask's cost is linear in this size (labels bitwise equal).
SMALL_OBJECT = 512
_ZONE_SEEN: dict = {}  # id(scene arrays) -> (scene arrays, grown zone)


def _pow2_quarter(n: int) -> int:
    return int(2 ** math.ceil(math.log2(max(1, n // 4))))


def _round_up(n: int, step: int) -> int:
    return max(step, -(-int(n) // step) * step)


def bucket(n: int, step: int = 1) -> int:
    """The smallest size >= n of the form m * 2**e, m in 4..7 (at most 25 % above n; four
    sizes per octave), rounded up to a multiple of `step`: static sizes from few shapes."""
    n = max(1, int(n))
    if n > 4:
        e = (n - 1).bit_length() - 3  # n <= 8 * 2**e
        n = -(-n // 2 ** e) * 2 ** e
    return _round_up(n, step)


def start_zone(sa, obj, seq, tau: float, batch: int = 1, counts=None, zone_counts=None) -> Zone:
    """(max_zone, max_obj) a sequence starts with at `batch` frames per call (per device).

    max_zone: the `bucket` of the largest `zone_counts` (the sequence's
    `label.inputs.zone_row_counts`; None: `remembered_zone`'s). max_obj: every vertex of an
    object of at most `SMALL_OBJECT`, else the `bucket` of the sequence's
    `mask_candidate_bound` at that batch (`counts`: its `mask_candidate_counts`, if already
    computed). Either is raised to the size already used on `sa` if larger (no recompile).
    Both bounds hold for every batch: no overflow, no second compile."""
    zone = remembered_zone(sa)
    hit = _ZONE_SEEN.get(id(sa))
    seen = hit is not None and hit[0] is sa
    N, V = sa.num_slots, int(sa.object_verts.shape[0])
    M = zone[0]
    if zone_counts is not None:
        need = min(N, bucket(int(np.max(zone_counts, initial=1))))
        M = max(zone[0], need) if seen else need
    if V <= SMALL_OBJECT:
        return M, zone[1]
    bound = mask_candidate_bound(obj, seq, tau, batch, counts)
    return M, max(zone[1] if seen else 1, min(V, bucket(bound, 32)))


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
    """Sizes that hold what `res` (first n of its frames) needed, the safety net of
    `start_zone`'s bounds: the largest zone, and 1.25 x the batch's mask tests per frame
    (summed over the hands, so at least what either hand needs; the mask packs them across
    the batch, `object_mask`), each rounded up to a `bucket`."""
    N, V = sa.num_slots, int(sa.object_verts.shape[0])
    seen = int(np.max(res["num_zone"][:n], initial=1))
    num_obj = np.asarray(res.get("num_obj", np.ones(1, int)))
    per_frame = int(np.sum(num_obj[:n])) / max(1, len(num_obj))
    return (max(zone[0], min(N, bucket(seen))),
            max(zone[1], min(V, bucket(math.ceil(1.25 * per_frame), 32))))


def remember_zone(sa, zone: Zone) -> None:
    if len(_ZONE_SEEN) >= 8 and id(sa) not in _ZONE_SEEN:
        _ZONE_SEEN.pop(next(iter(_ZONE_SEEN)))
    _ZONE_SEEN[id(sa)] = (sa, tuple(int(z) for z in zone))
