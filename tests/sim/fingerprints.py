"""Array fingerprints that survive the last-bit differences between CPUs.

The golden-label and converted-dataset tests pin outputs bit for bit with sha256 digests. But
float arithmetic is not bitwise the same on every CPU: XLA's CPU kernels and OpenBLAS pick
their code by instruction set (AVX2 or AVX-512), and so sums and products differ in their last
bits. Rarely, such a difference flips a threshold decision (a vertex exactly at tau). Seen on
2026-12-23: an AVX2 AMD EPYC gave other digests than the AVX-512 machine that recorded them,
for the float32 `mjx` labels and the MANO vertices of the converted ARCTIC and H2O fixtures.

So each test accepts the recorded digests (one per machine class seen) or, failing that, a
fingerprint match within tolerances far above the last-bit noise and far below any real change:
- float arrays: same shape and count of non-finite entries; 64 evenly spaced samples within
  1e-4 of the array's RMS, the sum and absolute sum within that times sqrt(size);
- bool arrays: the same shape and count of set entries, give or take 2 flips;
- integer arrays: the same shape and sum;
- an array of sparse label entries (one row per non-zero entry) may gain or lose 1 % of its
  rows (at least 2); its sums then match within that share.
"""

from __future__ import annotations

import numpy as np

SAMPLES = 64
RTOL = 1e-4
SPARSE_SHARE = 0.01
FLIPS = 2  # threshold decisions a dense array may flip


def fingerprint(a) -> dict:
    """Shape, dtype, sums over the finite entries, the count of the others and (floats) evenly
    spaced samples of an array, JSON-ready."""
    a = np.asarray(a)
    fp = {"dtype": a.dtype.str, "shape": list(a.shape)}
    if a.dtype.kind in "biuf":
        x = a.astype(np.float64).ravel()
        fin = x[np.isfinite(x)]
        fp["nonfinite"] = int(x.size - fin.size)
        fp["sum"] = float(fin.sum()) if fin.size else 0.0
        fp["abs_sum"] = float(np.abs(fin).sum()) if fin.size else 0.0
        fp["rms"] = float(np.sqrt(np.mean(fin * fin))) if fin.size else 0.0
        if a.dtype.kind == "f" and x.size:
            idx = np.unique(np.linspace(0, x.size - 1, min(SAMPLES, x.size)).astype(np.int64))
            fp["samples"] = [float(v) if np.isfinite(v) else str(v) for v in x[idx]]
    return fp


def mismatch(got: dict, want: dict, sparse: bool = False) -> str | None:
    """Why `got` is not `want` within the tolerances above (None when it is). `sparse`: the
    array holds sparse label entries, one row per non-zero entry."""
    if got["dtype"] != want["dtype"]:
        return f"dtype {got['dtype']} != {want['dtype']}"
    if "sum" not in want:  # strings: the digest decides
        return "differs"
    gs, ws = got["shape"], want["shape"]
    n_want = ws[0] if ws else 1
    slack = max(2.0, SPARSE_SHARE * n_want) if sparse else FLIPS
    if gs != ws and (not sparse or gs[1:] != ws[1:] or abs(gs[0] - ws[0]) > slack):
        return f"shape {gs} != {ws}"
    if abs(got["nonfinite"] - want["nonfinite"]) > slack:
        return f"{got['nonfinite']} non-finite entries != {want['nonfinite']}"
    if want["dtype"][1] == "b":  # flags: a few threshold flips
        ok = abs(got["sum"] - want["sum"]) <= slack
        return None if ok else f"{got['sum']} set != {want['sum']}"
    if want["dtype"][1] in "iu":  # indices and counts
        limit = SPARSE_SHARE * max(abs(want["sum"]), 2.0) if sparse else 0.0
        return None if abs(got["sum"] - want["sum"]) <= limit else f"sum {got['sum']} != {want['sum']}"
    if gs != ws or got["nonfinite"] != want["nonfinite"]:  # a changed entry set: totals only
        tol = 2 * SPARSE_SHARE * max(want["abs_sum"], 1e-30)
        ok = abs(got["abs_sum"] - want["abs_sum"]) <= tol
        return None if ok else f"abs sum {got['abs_sum']} != {want['abs_sum']}"
    scale = RTOL * max(want["rms"], 1e-30)
    spread = np.sqrt(float(np.prod(ws)) if ws else 1.0)  # last-bit noise adds up like sqrt(n)
    for key in ("sum", "abs_sum"):
        if abs(got[key] - want[key]) > scale * spread:
            return f"{key} {got[key]} != {want[key]}"
    for a, b in zip(got.get("samples", []), want.get("samples", []), strict=True):
        if isinstance(a, str) or isinstance(b, str):
            if a != b:
                return f"sample {a} != {b}"
        elif abs(a - b) > scale:
            return f"sample {a} != {b}"
    return None
