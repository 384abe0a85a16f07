"""Scores of the bench: label errors against the reference, F1, the Pareto front, memory peaks,
and the timing of device calls.

Error definitions (per grid point, pooled over frames and both hands):
  * depth: `d = max(0, delta - s)` (0 beyond the zone); `|d - d_ref|` over the vertex-frames
    in the zone of either backend, so a vertex a broad phase misses counts with its full depth;
    p50 / p99 / max in mm.
  * force: `|f - f_ref| / max(|f_ref|, eps)` over vertex-frames in contact in either, with
    `eps = k (delta - tau)`: the smallest force an in-contact vertex can carry (87.5 N by
    default), so a spurious or missed contact counts as a relative error of about 1.
  * F1 of the hand contact masks and of the object contact mask (pooled).
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from egophi.sim.formats.label_schema import key_of
from egophi.sim.formats.sequence import SIDES

# ---------------------------------------------------------------------------------------------
# Error metrics
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ErrorStats:
    """Error of one backend's labels against the reference's on the same frames.

    Attributes:
      depth_p50_mm:   float  median |d - d_ref| over vertex-frames in the zone of either, mm.
      depth_p99_mm:   float  99th percentile of the same, mm.
      depth_max_mm:   float  largest, mm.
      force_rel_p99:  float  p99 of |f - f_ref| / max(|f_ref|, eps) over in-contact vertex-frames.
      hand_f1:        float  F1 of the hand contact masks (both hands pooled).
      object_f1:      float | None  F1 of the object contact mask (None: backend gives none).
      num_zone:       int    vertex-frames in the zone of either.
      num_contact:    int    vertex-frames in contact in either.
    """

    depth_p50_mm: float
    depth_p99_mm: float
    depth_max_mm: float
    force_rel_p99: float
    hand_f1: float
    object_f1: float | None
    num_zone: int
    num_contact: int


def f1_score(pred: np.ndarray, truth: np.ndarray) -> float:
    """Pooled F1 of two boolean masks (1.0 when both are empty)."""
    tp = float(np.sum(pred & truth))
    denom = float(np.sum(pred) + np.sum(truth))
    return 1.0 if denom == 0 else 2.0 * tp / denom


def label_errors(test: dict, ref: dict, delta: float, tau: float, k: float,
                 object_labels: bool = True) -> ErrorStats:
    """Compare two dense label dicts (DESIGN.md label arrays) of the same frames.

    Args:
      test, ref: dicts with `{side}_force (F,V,3)`, `{side}_contact (F,V)`, `{side}_dist (F,V)`
        (+inf beyond the zone), `object_contact (F,V_O)`.
      delta, tau, k: zone width m, contact threshold m, spring constant N/m.
      object_labels: the test backend produces object labels.

    Returns:
      `ErrorStats` (module docstring for the definitions).
    """
    eps = k * (delta - tau)
    derr, ferr, pc, tc = [], [], [], []
    for side in SIDES:
        st, sr = (np.asarray(x[key_of(side, "dist")], np.float64) for x in (test, ref))
        dt = np.where(np.isfinite(st), np.maximum(0.0, delta - st), 0.0)
        dr = np.where(np.isfinite(sr), np.maximum(0.0, delta - sr), 0.0)
        zone = np.isfinite(st) | np.isfinite(sr)
        derr.append(np.abs(dt - dr)[zone])
        ct, cr = (np.asarray(x[key_of(side, "contact")], bool) for x in (test, ref))
        ft, fr = (np.asarray(x[key_of(side, "force")], np.float64) for x in (test, ref))
        either = ct | cr
        rel = np.linalg.norm(ft - fr, axis=-1) / np.maximum(np.linalg.norm(fr, axis=-1), eps)
        ferr.append(rel[either])
        pc.append(ct.reshape(-1))
        tc.append(cr.reshape(-1))
    derr, ferr = np.concatenate(derr), np.concatenate(ferr)

    def pct(a, q):
        return float(np.percentile(a, q)) if a.size else 0.0

    obj_f1 = None
    if object_labels:
        obj_f1 = f1_score(np.asarray(test[key_of("object", "contact")], bool),
                          np.asarray(ref[key_of("object", "contact")], bool))
    return ErrorStats(depth_p50_mm=pct(derr, 50) * 1e3, depth_p99_mm=pct(derr, 99) * 1e3,
                      depth_max_mm=float(derr.max(initial=0.0)) * 1e3,
                      force_rel_p99=pct(ferr, 99),
                      hand_f1=f1_score(np.concatenate(pc), np.concatenate(tc)),
                      object_f1=obj_f1, num_zone=int(derr.size), num_contact=int(ferr.size))


def pareto_front(speed: np.ndarray, error: np.ndarray) -> np.ndarray:
    """Indices of the points no other point beats on both speed (higher) and error (lower),
    sorted by error."""
    speed, error = np.asarray(speed, float), np.asarray(error, float)
    order = np.lexsort((-speed, error))
    front, best = [], -np.inf
    for i in order:
        if np.isfinite(speed[i]) and np.isfinite(error[i]) and speed[i] > best:
            front.append(int(i))
            best = speed[i]
    return np.asarray(front, np.int64)


# ---------------------------------------------------------------------------------------------
# Memory
# ---------------------------------------------------------------------------------------------

def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError):
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


class PeakRSS:
    """Context manager sampling the host RSS every `interval` s; `.delta_mb` = peak - start."""

    def __init__(self, interval: float = 0.005):
        self.interval = interval
        self.start = self.peak = 0
        self._stop = threading.Event()

    def __enter__(self):
        self.start = self.peak = _rss_bytes()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, _rss_bytes())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, _rss_bytes())
        return False

    @property
    def delta_mb(self) -> float:
        return (self.peak - self.start) / 2**20


def device_peak_mb(device) -> float | None:
    """Process-wide peak device memory in MiB (`memory_stats()["peak_bytes_in_use"]`), if any."""
    try:
        stats = device.memory_stats() or {}
    except Exception:  # CPU devices raise or return None
        return None
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**20


def device_call_seconds(fn, repeats: int) -> tuple[list[float], object]:
    """Wall seconds of `repeats` calls of `fn()`, each waited for on the device
    (`jax.block_until_ready`), and the last call's result."""
    import jax

    secs, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        secs.append(time.perf_counter() - t0)
    return secs, out


def first_and_timed(run, repeats: int) -> tuple[object, float, list[float]]:
    """`run()` once (compile and warm-up: its seconds are reported apart) and `repeats` times
    more: (the last result, first-call seconds, [timed seconds]). `run` waits for its own
    results (the bench's runs fetch them to the host)."""
    t0 = time.perf_counter()
    out = run()
    first = time.perf_counter() - t0
    secs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = run()
        secs.append(time.perf_counter() - t0)
    return out, first, secs
