"""Why `mjx` frames fall back to the float64 reference: per-frame counts from the device labeller.

  python3 scripts/fallback_diag.py --object box_lid --frames 64 [--hand-verts 778] [--device cpu]

Labels `bench`'s frames (`sim.bench.frames.make_frames`, seed 0) with the driver's compiled
labeller at the driver's zone sizes (grown until nothing overflows) and prints, for the frames
flagged `fallback`, the zone rows left unresolved on the device (`unresolved_rows`; the exact
object mask leaves none), and splits the rows by cause: left by the
grid past the device brute-force budget (`label.stages.BRUTE_ROWS`, after `candidates`), or
added by `exact_query` (a side conflict between parts, or a nearest face spanning the hinge).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--object", default="box_lid", help="built-in object name or directory")
    ap.add_argument("--frames", type=int, default=64, help="frames (one batch)")
    ap.add_argument("--hand-verts", type=int, default=778, help="hand vertices (634 = built-in)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "gpu"])
    ap.add_argument("--brute-rows", type=int, default=None,
                    help="what-if: rows per frame brute-forced on the device (default: "
                         "frame_stages.BRUTE_ROWS)")
    args = ap.parse_args()

    import time

    import jax

    from egophi.sim.label import stages as frame_stages

    if args.brute_rows is not None:  # read by label_frames_jax when the labeller is traced
        frame_stages.BRUTE_ROWS = int(args.brute_rows)

    from egophi.sim.bench.core import _build
    from egophi.sim.bench.frames import make_frames
    from egophi.sim.bench.settings import BenchSetting
    from egophi.sim.label.backends import mjx as backend_mjx
    from egophi.sim.objects.load import load_object
    from egophi.sim.physics.contact import ContactParams

    B = args.frames
    frames = make_frames(load_object(args.object), B, seed=0, hand_verts=args.hand_verts)
    scene, _ = _build(frames.object, frames.sequence, BenchSetting(f"mjx-{args.device}"),
                      Path(tempfile.mkdtemp()))
    ex = backend_mjx.MjxExecutor(frames.sequence, scene, ContactParams(), batch=B, device=args.device)
    zone, call = ex.zone, jax.device_put(ex.args(0, B, B), ex.dev)
    while True:
        labeller = backend_mjx.compiled_labeller(ex.sa, call, zone, ex.dev)
        out = jax.device_get(labeller(ex.sa, *call))
        if not np.any(out["overflow"]):
            break
        zone = ex.grow(zone, out, B)
    seconds = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(labeller(ex.sa, *call))
        seconds.append(time.perf_counter() - t0)
    fb = np.asarray(out["fallback"])
    print(f"{args.object}: BRUTE_ROWS {frame_stages.BRUTE_ROWS}, zone {zone}, {int(fb.sum())} of "
          f"{B} frames fall back ({100 * fb.mean():.1f} %); labeller {np.median(seconds):.3f} s "
          f"per call of {B} frames on {args.device}")
    print("  unresolved zone rows per fallback frame:", np.asarray(out["unresolved_rows"])[fb].tolist())
    grid, total = _row_causes(ex.sa, call, zone)
    grid, total = np.asarray(grid)[fb], np.asarray(total)[fb]
    print("  of those rows, left by the grid past the brute-force budget "
          f"(BRUTE_ROWS rows per frame): {grid.tolist()}")
    print("  added by exact_query (side conflict between parts, or a face spanning the hinge): "
          f"{(total - grid).tolist()}")
    print(f"  frames with grid leftovers: {int((grid > 0).sum())}; with exact_query rows: "
          f"{int((total > grid).sum())}; with both: {int(((grid > 0) & (total > grid)).sum())}")


def _row_causes(sa, call, zone):
    """Per frame: unresolved rows after `candidates` (the grid, past the brute-force budget),
    and after `exact_query` (those plus side conflicts and hinge-spanning faces)."""
    import jax
    import jax.numpy as jnp

    from egophi.sim.label import stages as fs

    def one(lv, rv, lval, rval, arti, rot, trans, params):
        inputs = fs.FrameInputs(left_verts=lv, right_verts=rv, left_valid=lval,
                                right_valid=rval, arti=arti, rot=rot, trans=trans, params=params)
        st = fs.FrameState(inputs=inputs, max_zone=zone[0], max_obj=zone[1],
                           brute_rows=fs.BRUTE_ROWS)
        st = fs.candidates(sa, fs.broad_phase(sa, st))
        after_grid = jnp.sum(st.candidates.unresolved)
        return after_grid, jnp.sum(fs.exact_query(sa, st).query.unresolved)

    with jax.default_matmul_precision("highest"):
        fn = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, 0, None)))
        return jax.device_get(fn(*call))


if __name__ == "__main__":
    main()
