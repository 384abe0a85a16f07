"""The one sequence driver of every labelling backend (`drive`), executors as plug-ins.

An `Executor` knows how to label frames [lo, hi) of one sequence: the jitted JAX labeller on
one device (`label.backends.mjx.MjxExecutor`), the same labeller sharded over local devices
(`label.backends.sharded.ShardedExecutor`), the exact grids on host processes
(`label.backends.cpu.CpuExecutor`), the float64 reference (`label.backends.reference.ReferenceExecutor`)
or the bench's C MuJoCo peer (`bench.c_mujoco.MujocoExecutor`). `drive` does the rest, once for all:

* allocates the dense outputs (`formats.labels.empty_outputs`), or hands each finished batch to a
  `sink` (streamed: memory bounded by the batch), and cuts the frames into the
  executor's batches, with one batch in flight while the previous one is fetched (JAX dispatch
  is asynchronous: the host copy and scatter of batch i overlap the device work of batch i+1);
* reruns a batch whose static sizes overflowed (`overflow`) with the executor's grown sizes;
* recomputes the frames the executor could not certify with its `fallback` (the exact
  float64 reference) and counts them;
* clears the hand labels of invalid frames (no force, no contact, +inf distance);
* returns the backend meta: the executor's and the driver's (zone reruns, fallback frames,
  sign ambiguity, first-call timing).
"""

from __future__ import annotations

import collections
import logging
import time

import numpy as np

from egophi.sim.formats.label_schema import key_of
from egophi.sim.formats.labels import empty_outputs
from egophi.sim.formats.sequence import SIDES

log = logging.getLogger(__name__)


class Executor:
    """What `drive` needs of a backend (subclasses set the attributes in their constructor).

    Attributes:
      num_frames: F.
      nv: side -> hand vertices (0 = hand absent).
      valid: side -> (F,) bool valid frames of that hand.
      num_object_verts: V_O.
      batch: frames per `dispatch`.
      zone: static sizes of a jitted executor ((max_zone, max_obj)), None for the host loops.
      idle: nothing can touch (every vertex culled, no frames): `dispatch` is never called.
      progress_bar: the driver shows its own bar (False where the executor shows one).
      desc: the bar's label.
    """

    num_frames: int
    nv: dict
    valid: dict
    num_object_verts: int
    batch: int = 1
    zone: tuple | None = None
    idle: bool = False
    progress_bar: bool = True
    desc: str = "label"

    def dispatch(self, lo: int, hi: int, zone):
        """Start labelling frames [lo, hi) (asynchronous where it can be); a handle."""
        raise NotImplementedError

    def fetch(self, handle) -> dict:
        """The handle's host arrays: label arrays and optional flags `overflow`, `num_zone`,
        `num_obj`, `fallback`, `ambiguous` (first axis >= hi - lo)."""
        return handle

    def grow(self, zone, res: dict, n: int):
        """Sizes that hold the first `n` frames of an overflowing result."""
        raise NotImplementedError

    def finish(self, zone) -> None:
        """Called once after the last batch with the sizes used."""

    def fallback(self, frames: np.ndarray) -> dict:
        """Exact labels of `frames` (first axis) and their `ambiguous` counts."""
        raise NotImplementedError

    def fallback_desc(self) -> str:
        """How the last `fallback` call labelled its frames (for the log line)."""
        return "float64 reference"

    def meta(self) -> dict:
        """The executor's part of the backend meta (may hold a `timing` dict)."""
        return {}


def mask_invalid(out: dict, valid: dict, nv: dict) -> None:
    """Clear the hand labels of invalid frames in place: no force, no contact, +inf distance."""
    for s in SIDES:
        if nv[s]:
            out[key_of(s, "force")][~valid[s]] = 0.0
            out[key_of(s, "contact")][~valid[s]] = False
            out[key_of(s, "dist")][~valid[s]] = np.inf


class _Tally:
    """What the loop counts: zone reruns, largest zone, flagged frames, per-frame ambiguity."""

    def __init__(self, num_frames: int):
        self.reruns = 0
        self.max_seen = 0
        self.flagged: list[int] = []
        self.has_fallback = self.has_ambiguous = False
        self.ambiguous = np.zeros(num_frames, np.int64)
        self.first_call_s = 0.0

    def take(self, res: dict, lo: int, hi: int) -> np.ndarray:
        """Note a batch's flags; its flagged frames (absolute indices)."""
        n = hi - lo
        flagged = np.zeros(0, np.int64)
        if "fallback" in res:
            self.has_fallback = True
            flagged = lo + np.flatnonzero(res["fallback"][:n])
            self.flagged += flagged.tolist()
        if "ambiguous" in res:
            self.has_ambiguous = True
            self.ambiguous[lo:hi] = res["ambiguous"][:n]
        return flagged


def _run_batches(ex: Executor, consume, tally: _Tally, bar) -> tuple:
    """The loop over batches (one in flight, overflow reruns), each finished batch handed to
    `consume(res, lo, hi)` in frame order; the sizes used at the end."""
    F, B = ex.num_frames, ex.batch
    zone = ex.zone

    def start(lo, zone):
        hi = min(F, lo + B)
        return lo, hi, ex.dispatch(lo, hi, zone)

    todo = collections.deque(range(0, F, B))
    inflight: collections.deque = collections.deque()
    t0 = time.perf_counter()
    if todo:
        inflight.append(start(todo.popleft(), zone))
    while inflight:
        lo, hi, handle = inflight.popleft()
        if todo and not inflight:
            inflight.append(start(todo.popleft(), zone))
        res = ex.fetch(handle)
        if not tally.first_call_s:
            tally.first_call_s = time.perf_counter() - t0
        n = hi - lo
        if "num_zone" in res:
            tally.max_seen = max(tally.max_seen, int(np.max(res["num_zone"][:n], initial=0)))
        if "overflow" in res and np.any(res["overflow"][:n]):
            # grow; rerun this batch first (the one in flight reruns too if it overflows)
            zone = ex.grow(zone, res, n)
            tally.reruns += 1
            inflight.appendleft(start(lo, zone))
            continue
        consume(res, lo, hi)
        bar.update(n)
    return zone


def drive(ex: Executor, progress: bool = True, sink=None) -> tuple[dict | None, dict]:
    """Label a whole sequence with an executor.

    Args:
      ex: the executor.
      progress: show a bar.
      sink: None: return dense arrays of every frame. Else `sink(lo, hi, arrays)` receives
        each batch's finished labels in frame order (flagged frames already recomputed,
        invalid frames cleared; dense arrays of frames [lo, hi) only), and nothing is kept:
        memory stays bounded by the batch, whatever the number of frames.

    Returns:
      (dense label arrays dict (`formats.labels.ARRAY_KEYS`), or None with a `sink`; backend meta).
    """
    from tqdm import tqdm

    F = ex.num_frames
    out = empty_outputs(F if sink is None else 0, ex.nv, ex.num_object_verts)
    keys = list(out)
    tally = _Tally(F)
    zone = ex.zone

    def keep(res, lo, hi):
        flagged = tally.take(res, lo, hi)
        if sink is None:
            for key in keys:
                out[key][lo:hi] = res[key][:hi - lo]
            return
        batch = {key: np.array(res[key][:hi - lo]) for key in keys}
        if len(flagged):  # streamed: the batch's uncertain frames now, not at the end
            ref = ex.fallback(flagged)
            for key in keys:
                batch[key][flagged - lo] = ref[key]
            tally.ambiguous[flagged] = ref["ambiguous"]
        mask_invalid(batch, {s: None if v is None else np.asarray(v)[lo:hi]
                             for s, v in ex.valid.items()}, ex.nv)
        sink(lo, hi, batch)

    t_start = time.perf_counter()
    if not ex.idle and F:
        bar = tqdm(total=F, unit="frame", disable=not (progress and ex.progress_bar),
                   desc=ex.desc)
        zone = _run_batches(ex, keep, tally, bar)
        bar.close()
        ex.finish(zone)
    elif sink is not None and F:  # nothing can touch: empty labels, in batches
        step = max(1, ex.batch)
        for lo in range(0, F, step):
            hi = min(F, lo + step)
            sink(lo, hi, empty_outputs(hi - lo, ex.nv, ex.num_object_verts))
    total = time.perf_counter() - t_start
    if tally.flagged and sink is None:
        flagged = np.asarray(tally.flagged)
        ref = ex.fallback(flagged)
        for key in out:
            out[key][flagged] = ref[key]
        tally.ambiguous[flagged] = ref["ambiguous"]
    if tally.flagged:
        log.info("%d frame(s) not certified by the batch pass, recomputed exactly (%s)",
                 len(tally.flagged), ex.fallback_desc())
    if sink is None:
        mask_invalid(out, ex.valid, ex.nv)
    meta = ex.meta()
    timing = meta.pop("timing", {})
    if zone is not None:
        rest = F - min(F, ex.batch)
        meta.update(max_zone=zone[0], max_obj=zone[1], zone_reruns=tally.reruns,
                    max_zone_vertices=tally.max_seen)
        timing.update(first_call_s=round(tally.first_call_s, 3),
                      frames_per_s_after_compile=round(
                          rest / max(total - tally.first_call_s, 1e-9), 2) if rest else None)
    if tally.has_fallback:
        meta["fallback_frames"] = len(tally.flagged)
    if tally.has_ambiguous:
        meta["sign_ambiguous"] = int(tally.ambiguous.sum())
    meta["timing"] = timing
    return (out if sink is None else None), meta
