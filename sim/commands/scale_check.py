"""Scale sanity of user inputs: a mesh or a sequence in the wrong units is refused, not labelled.

A mesh in millimetres read as metres becomes a 100 m object, and a sequence in millimetres
against a metre scene gives all-zero labels; both look like results. So the commands check what
they load (`--no-scale-check` turns it off for the rare real case):

- an object whose largest bounding-box side is above `OBJECT_MAX_M` or below `OBJECT_MIN_M`
  is an error naming the likely units and the flag that fixes it;
- a hand whose typical span (median over valid frames of its largest bounding-box side) is
  above `HAND_MAX_M` or below `HAND_MIN_M` is an error naming the likely units;
- a sequence whose hands are farther than `FAR_M` from the object's bounding box in every
  frame gives a one-line warning: every label of it will be zero.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from egophi.sim.core.errors import InputError

log = logging.getLogger("egophi.sim.commands.scale_check")

OBJECT_MAX_M = 5.0  # m: the largest object a hand manipulates is well under this
OBJECT_MIN_M = 1e-3  # m
HAND_MAX_M = 0.5  # m: an adult hand spans ~0.2 m
HAND_MIN_M = 0.005  # m: below 5 mm (toy hands of 2 cm, as in the tests, pass)
FAR_M = 0.1  # m: five times the contact sphere radius delta = 20 mm
FLAG = "--no-scale-check"


def add_scale_check(p: argparse.ArgumentParser) -> None:
    """The `--no-scale-check` switch."""
    p.add_argument(FLAG, dest="scale_check", action="store_false",
                   help="accept objects and hands whose size is implausible for their units "
                        f"(object side outside {OBJECT_MIN_M * 1e3:g} mm .. {OBJECT_MAX_M:g} m, "
                        f"hand span outside {HAND_MIN_M * 100:g} .. {HAND_MAX_M * 100:g} cm)")


def _likely(size_m: float, low: float, high: float) -> str:
    """The units under which `size_m` (read as metres) would be plausible."""
    for units, factor in (("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)):
        if low <= size_m * factor <= high:
            return units
    return "other units"


def object_size(obj) -> float:
    """Largest bounding-box side of the object's rest mesh, metres."""
    return float(np.ptp(np.asarray(obj.verts), axis=0).max())


def check_object(obj, source: str | None = None) -> None:
    """Refuse an object of implausible size (see the module docstring).

    Raises:
      InputError: naming the object, its size, the likely units and the flag.
    """
    size = object_size(obj)
    if OBJECT_MIN_M <= size <= OBJECT_MAX_M:
        return
    likely = _likely(size, 0.02, 1.0)
    fix = "pass --units mm" if likely == "mm" else "give the mesh in metres or millimetres"
    raise InputError(f"the object is {size:.4g} m across (largest side), implausible for a "
                     f"hand-held object; its file is probably in {likely}: {fix} (or "
                     f"{FLAG} if this size is real)", source or obj.source)


def hand_spans(seq) -> dict[str, float]:
    """Median over valid frames of each hand's largest bounding-box side, metres."""
    out = {}
    for side in ("left", "right"):
        verts = np.asarray(getattr(seq, f"{side}_verts"))
        valid = getattr(seq, f"{side}_valid")
        if valid is not None:
            verts = verts[np.asarray(valid, bool)]
        if len(verts):
            out[side] = float(np.median(np.ptp(verts, axis=1).max(axis=1)))
    return out


def check_hands(seq, source) -> None:
    """Refuse a sequence whose hands have an implausible span (see the module docstring)."""
    for side, span in hand_spans(seq).items():
        if HAND_MIN_M <= span <= HAND_MAX_M:
            continue
        likely = _likely(span, 0.1, 0.3)
        raise InputError(f"the {side} hand spans {span:.4g} m, implausible for a hand (about "
                         f"0.2 m); the sequence is probably in {likely} (sequences are in "
                         f"metres: convert it, or {FLAG} if this size is real)", source)


def nearest_hand_distance(seq, obj, max_frames: int = 64) -> float:
    """Smallest distance (m) over frames from any valid hand vertex to the posed object's
    bounding box (a lower bound on the distance to the object; frames subsampled)."""
    F = seq.num_frames
    frames = np.unique(np.linspace(0, F - 1, min(F, max_frames)).round().astype(int))
    verts = np.asarray(obj.verts)
    step = max(1, len(verts) // 4000)
    posed = obj.pose(np.asarray(seq.object_arti)[frames], np.asarray(seq.object_rot)[frames],
                     np.asarray(seq.object_trans)[frames])[:, ::step]
    lo, hi = posed.min(axis=1), posed.max(axis=1)  # (f,3)
    best = np.inf
    for side in ("left", "right"):
        hv = np.asarray(getattr(seq, f"{side}_verts"))[frames]
        valid = getattr(seq, f"{side}_valid")
        ok = np.ones(len(frames), bool) if valid is None else np.asarray(valid, bool)[frames]
        if not ok.any():
            continue
        gap = np.maximum(np.maximum(lo[:, None] - hv, hv - hi[:, None]), 0.0)  # (f,V,3)
        dist = np.linalg.norm(gap, axis=-1).min(axis=1)
        best = min(best, float(dist[ok].min()))
    return best


def warn_if_far(seq, obj, source) -> bool:
    """One warning line when the hands are never near the object; True if they are not."""
    dist = nearest_hand_distance(seq, obj)
    if not np.isfinite(dist) or dist <= FAR_M:
        return False
    log.warning("warning: %s: the hands are never within %g m of the object in any frame "
                "(nearest %.3g m): every label will be zero; check that the sequence and the "
                "object are in the same units and frame", source, FAR_M, dist)
    return True
